//! Link tests over real TCP sockets against a scripted ArduCopter-like MAVLink peer (used until
//! the simulated flight stack `gril_sim::fc` is available to these tests).

use super::*;
use mavlink::MavlinkReader;
use std::collections::BTreeSet;
use std::io::Write;
use std::net::{TcpListener, TcpStream};
use std::sync::mpsc;

const FC_SYS: u8 = 1;
const FC_COMP: u8 = 1;

#[derive(Default)]
struct PeerState {
    mode: u32,
    armed: bool,
    refuse_arm: bool,
    intervals_us: Vec<(u32, f32)>,
    /// (arrival, time_boot_ms) of every SET_ATTITUDE_TARGET.
    setpoints: Vec<(Instant, u32)>,
    /// Sender ids of every frame from the pilot.
    pilot_ids: BTreeSet<(u32, u8)>,
    pilot_heartbeats: Vec<apm::HEARTBEAT_DATA>,
    v1_frames: u64,
    frames: u64,
    statustexts: Vec<String>,
    /// (arrival, name, value, time_boot_ms) of every NAMED_VALUE_FLOAT.
    named: Vec<(Instant, String, f32, u32)>,
    connections: u32,
    time_boot_ms: u32,
}

enum PeerCmd {
    Raw(Vec<u8>),
    Foreign(u32, u8, MavMessage),
    Drop,
}

/// A scripted flight controller on 127.0.0.1:ephemeral: 5 Hz heartbeat, ACKs commands,
/// GUID_OPTIONS = 8, ATTITUDE at the requested interval, records what the pilot sends.
struct Peer {
    port: u16,
    state: Arc<Mutex<PeerState>>,
    cmds: mpsc::Sender<PeerCmd>,
    stop: Arc<AtomicBool>,
}

fn write_msg(
    s: &mut TcpStream,
    seq: &mut u8,
    sys: u32,
    comp: u8,
    msg: &MavMessage,
) -> std::io::Result<()> {
    let h = MavHeader {
        system_id: sys,
        component_id: comp,
        sequence: *seq,
    };
    *seq = seq.wrapping_add(1);
    mavlink::write_versioned_msg(s, MavlinkVersion::V2, h, msg)
        .map(|_| ())
        .map_err(|e| std::io::Error::other(e.to_string()))
}

fn ack(command: apm::MavCmd, result: apm::MavResult) -> MavMessage {
    MavMessage::COMMAND_ACK(apm::COMMAND_ACK_DATA {
        command,
        result,
        ..apm::COMMAND_ACK_DATA::DEFAULT
    })
}

impl Peer {
    fn start() -> Peer {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        let state = Arc::new(Mutex::new(PeerState::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let (tx, rx) = mpsc::channel();
        let (st, sp) = (Arc::clone(&state), Arc::clone(&stop));
        std::thread::spawn(move || {
            listener.set_nonblocking(true).unwrap();
            while !sp.load(Ordering::SeqCst) {
                match listener.accept() {
                    Ok((s, _)) => {
                        s.set_nonblocking(false).unwrap();
                        lock(&st).connections += 1;
                        serve(s, &st, &rx, &sp);
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(5)),
                }
            }
        });
        Peer {
            port,
            state,
            cmds: tx,
            stop,
        }
    }
    fn url(&self) -> LinkUrl {
        LinkUrl::parse(&format!("tcp:127.0.0.1:{}", self.port)).unwrap()
    }
    fn st(&self) -> MutexGuard<'_, PeerState> {
        lock(&self.state)
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
    }
}

fn serve(s: TcpStream, st: &Mutex<PeerState>, rx: &mpsc::Receiver<PeerCmd>, stop: &AtomicBool) {
    s.set_read_timeout(Some(Duration::from_millis(2))).unwrap();
    let mut w = s.try_clone().unwrap();
    let mut reader = MavlinkReader::new(s);
    let mut seq = 0u8;
    let t0 = Instant::now();
    let mut next_hb = Instant::now();
    let mut next_att = Instant::now();
    let mut att_interval: Option<Duration> = None;
    while !stop.load(Ordering::SeqCst) {
        let now = Instant::now();
        let boot_ms = t0.elapsed().as_millis() as u32;
        lock(st).time_boot_ms = boot_ms;
        if now >= next_hb {
            next_hb = now + Duration::from_millis(200);
            let (mode, armed) = {
                let g = lock(st);
                (g.mode, g.armed)
            };
            let mut base = apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
            if armed {
                base |= apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
            }
            let hb = MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
                custom_mode: mode,
                mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
                autopilot: apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                base_mode: base,
                system_status: apm::MavState::MAV_STATE_STANDBY,
                mavlink_version: 3,
                ..apm::HEARTBEAT_DATA::DEFAULT
            });
            if write_msg(&mut w, &mut seq, FC_SYS as u32, FC_COMP, &hb).is_err() {
                return;
            }
        }
        if let Some(iv) = att_interval {
            if now >= next_att {
                next_att = now + iv;
                let att = MavMessage::ATTITUDE(apm::ATTITUDE_DATA {
                    time_boot_ms: boot_ms,
                    roll: 0.1,
                    pitch: -0.05,
                    yaw: 1.0,
                    ..apm::ATTITUDE_DATA::DEFAULT
                });
                if write_msg(&mut w, &mut seq, FC_SYS as u32, FC_COMP, &att).is_err() {
                    return;
                }
            }
        }
        while let Ok(cmd) = rx.try_recv() {
            match cmd {
                PeerCmd::Raw(b) => {
                    let _ = w.write_all(&b);
                }
                PeerCmd::Foreign(sys, comp, m) => {
                    let _ = write_msg(&mut w, &mut seq, sys, comp, &m);
                }
                PeerCmd::Drop => {
                    let _ = w.shutdown(std::net::Shutdown::Both);
                    return;
                }
            }
        }
        let raw = match reader.read_any_raw_message::<MavMessage>() {
            Ok(r) => r,
            Err(MessageReadError::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                continue
            }
            Err(_) => return,
        };
        let Ok(msg) = MavMessage::parse(raw.version(), raw.message_id(), raw.payload()) else {
            continue;
        };
        let mut reply: Vec<MavMessage> = Vec::new();
        {
            let mut g = lock(st);
            g.frames += 1;
            if raw.version() == MavlinkVersion::V1 {
                g.v1_frames += 1;
            }
            g.pilot_ids.insert((raw.system_id(), raw.component_id()));
            match msg {
                MavMessage::HEARTBEAT(h) => g.pilot_heartbeats.push(h),
                MavMessage::SET_ATTITUDE_TARGET(t) => {
                    g.setpoints.push((Instant::now(), t.time_boot_ms))
                }
                MavMessage::STATUSTEXT(t) => g
                    .statustexts
                    .push(t.text.to_str().unwrap_or("").to_string()),
                MavMessage::NAMED_VALUE_FLOAT(n) => {
                    let name = n.name.to_str().unwrap_or("").trim_end_matches('\0').to_string();
                    g.named.push((Instant::now(), name, n.value, n.time_boot_ms));
                }
                MavMessage::PARAM_REQUEST_READ(p) => {
                    if p.param_id.to_str().unwrap_or("") == "GUID_OPTIONS" {
                        reply.push(MavMessage::PARAM_VALUE(apm::PARAM_VALUE_DATA {
                            param_value: 8.0,
                            param_count: 1200,
                            param_index: 17,
                            param_id: CharArray::from("GUID_OPTIONS"),
                            param_type: apm::MavParamType::MAV_PARAM_TYPE_INT32,
                            ..apm::PARAM_VALUE_DATA::DEFAULT
                        }));
                    }
                }
                MavMessage::COMMAND_LONG(c) => match c.command {
                    apm::MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                        g.intervals_us.push((c.param1 as u32, c.param2));
                        if c.param1 as u32 == msg_id::ATTITUDE && c.param2 > 0.0 {
                            att_interval = Some(Duration::from_micros(c.param2 as u64));
                        }
                        reply.push(ack(c.command, apm::MavResult::MAV_RESULT_ACCEPTED));
                    }
                    apm::MavCmd::MAV_CMD_DO_SET_MODE => {
                        g.mode = c.param2 as u32;
                        reply.push(ack(c.command, apm::MavResult::MAV_RESULT_ACCEPTED));
                    }
                    apm::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                        if g.refuse_arm && c.param1 == 1.0 {
                            reply.push(MavMessage::STATUSTEXT(apm::STATUSTEXT_DATA {
                                severity: apm::MavSeverity::MAV_SEVERITY_CRITICAL,
                                text: CharArray::from("PreArm: Throttle below failsafe"),
                                ..apm::STATUSTEXT_DATA::DEFAULT
                            }));
                            reply.push(ack(c.command, apm::MavResult::MAV_RESULT_FAILED));
                        } else {
                            g.armed = c.param1 == 1.0;
                            reply.push(ack(c.command, apm::MavResult::MAV_RESULT_ACCEPTED));
                        }
                    }
                    other => reply.push(ack(other, apm::MavResult::MAV_RESULT_UNSUPPORTED)),
                },
                _ => {}
            }
        }
        for m in &reply {
            if write_msg(&mut w, &mut seq, FC_SYS as u32, FC_COMP, m).is_err() {
                return;
            }
        }
    }
}

fn opts() -> LinkOptions {
    LinkOptions {
        command_timeout_s: 0.5,
        confirm_timeout_s: 2.0,
        connect_timeout_s: 3.0,
        ..LinkOptions::default()
    }
}

fn wait_until(timeout: Duration, mut f: impl FnMut() -> bool) -> bool {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    f()
}

fn sp(t: u32) -> LinkSetpoint {
    LinkSetpoint {
        q: [1.0, 0.0, 0.0, 0.0],
        body_yaw_rate_rads: 0.1,
        thrust: 0.5,
        type_mask: 0,
        time_boot_ms: t,
    }
}

#[test]
fn options_are_validated_with_named_errors() {
    let bad = LinkOptions {
        setpoint_rate_hz: 0.0,
        ..LinkOptions::default()
    };
    match bad.validate() {
        Err(LinkError::BadOption { name, .. }) => assert_eq!(name, "setpoint_rate_hz"),
        other => panic!("{other:?}"),
    }
    let bad = LinkOptions {
        fc_heartbeat_timeout_s: f64::NAN,
        ..LinkOptions::default()
    };
    assert!(matches!(
        bad.validate(),
        Err(LinkError::BadOption {
            name: "fc_heartbeat_timeout_s",
            ..
        })
    ));
    let bad = LinkOptions {
        own_compid: 0,
        ..LinkOptions::default()
    };
    assert!(matches!(
        bad.validate(),
        Err(LinkError::BadOption {
            name: "own_compid",
            ..
        })
    ));
    LinkOptions::default().validate().unwrap();
}

#[test]
fn open_error_names_the_url() {
    // A port nobody listens on (bind then drop to get a free one).
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let url = LinkUrl::parse(&format!("tcp:127.0.0.1:{port}")).unwrap();
    let o = LinkOptions {
        connect_timeout_s: 0.0,
        ..LinkOptions::default()
    };
    let err = Link::start(&url, o, None).err().expect("must fail");
    assert!(matches!(err, LinkError::Open { .. }));
    assert!(err.to_string().contains(&port.to_string()), "{err}");
}

#[test]
fn handshake_against_scripted_fc() {
    let peer = Peer::start();
    let link = Link::start(&peer.url(), opts(), None).unwrap();
    let tel = link.wait_heartbeat(Duration::from_secs(3)).unwrap();
    assert_eq!(tel.mav_type, apm::MavType::MAV_TYPE_QUADROTOR as u8);
    assert_eq!(
        tel.autopilot,
        apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA as u8
    );
    assert!(!tel.armed);
    link.request_telemetry().unwrap();
    let guid = link.read_param("GUID_OPTIONS").unwrap();
    assert_eq!(guid.name(), "GUID_OPTIONS");
    assert_eq!(guid.as_i64(), Some(8));
    assert_eq!(
        guid.param_type,
        apm::MavParamType::MAV_PARAM_TYPE_INT32 as u8
    );
    link.set_mode(copter_mode::GUIDED_NOGPS).unwrap();
    assert_eq!(link.telemetry().custom_mode, 20);
    link.arm().unwrap();
    assert!(link.telemetry().armed);
    link.send_statustext(
        Severity::Info,
        "gril-pilot: handshake done, this text is longer than fifty bytes",
    )
    .unwrap();
    // ATTITUDE arrives once requested.
    assert!(wait_until(Duration::from_secs(2), || link
        .telemetry()
        .attitude
        .is_some()));
    let att = link.telemetry().attitude.unwrap();
    assert!((att.roll_rad - 0.1).abs() < 1e-6 && (att.yaw_rad - 1.0).abs() < 1e-6);
    assert!(wait_until(Duration::from_secs(2), || !peer
        .st()
        .statustexts
        .is_empty()));
    let g = peer.st();
    let ids: Vec<u32> = g.intervals_us.iter().map(|x| x.0).collect();
    assert_eq!(
        ids,
        vec![
            msg_id::ATTITUDE,
            msg_id::LOCAL_POSITION_NED,
            msg_id::SYS_STATUS
        ]
    );
    assert!(
        (g.intervals_us[0].1 - 20_000.0).abs() < 1.0,
        "{:?}",
        g.intervals_us
    );
    assert_eq!(g.statustexts[0].len(), 50);
    assert!(g.statustexts[0].starts_with("gril-pilot: handshake done"));
    // Everything we sent: MAVLink 2, from (FC sysid, 191), heartbeats ONBOARD_CONTROLLER/INVALID.
    assert_eq!(g.v1_frames, 0);
    assert_eq!(
        g.pilot_ids,
        BTreeSet::from([(FC_SYS as u32, ONBOARD_COMPID)])
    );
    let hb = g.pilot_heartbeats.first().expect("pilot heartbeat");
    assert_eq!(hb.mavtype, apm::MavType::MAV_TYPE_ONBOARD_CONTROLLER);
    assert_eq!(hb.autopilot, apm::MavAutopilot::MAV_AUTOPILOT_INVALID);
    drop(g);
    let s = link.stats();
    assert_eq!(s.garbage, 0);
    assert!(s.received > 5 && s.sent > 5, "{s:?}");
    assert_eq!(link.state(), LinkState::Connected);
}

#[test]
fn refused_arm_reports_result_and_reason() {
    let peer = Peer::start();
    peer.st().refuse_arm = true;
    let link = Link::start(&peer.url(), opts(), None).unwrap();
    link.wait_heartbeat(Duration::from_secs(3)).unwrap();
    match link.arm() {
        Err(LinkError::CommandRejected {
            command,
            result,
            statustext,
        }) => {
            assert_eq!(command, cmd::COMPONENT_ARM_DISARM);
            assert_eq!(result, 4);
            assert_eq!(
                statustext.as_deref(),
                Some("PreArm: Throttle below failsafe")
            );
        }
        other => panic!("expected a refusal, got {other:?}"),
    }
    let e = link.arm().unwrap_err().to_string();
    assert!(e.contains("FAILED") && e.contains("PreArm"), "{e}");
    assert!(!link.telemetry().armed);
}

#[test]
fn unanswered_param_times_out_after_retries() {
    let peer = Peer::start();
    let o = LinkOptions {
        command_timeout_s: 0.1,
        command_retries: 2,
        ..opts()
    };
    let link = Link::start(&peer.url(), o, None).unwrap();
    link.wait_heartbeat(Duration::from_secs(3)).unwrap();
    match link.read_param("NO_SUCH_PARAM") {
        Err(LinkError::NoParam { attempts, .. }) => assert_eq!(attempts, 3),
        other => panic!("{other:?}"),
    }
    assert!(matches!(
        link.read_param("THIS_NAME_IS_TOO_LONG"),
        Err(LinkError::BadParamName(_))
    ));
}

#[test]
fn setpoint_stream_rate_and_takeover_latch() {
    let peer = Peer::start();
    let link = Link::start(&peer.url(), opts(), None).unwrap();
    link.wait_heartbeat(Duration::from_secs(3)).unwrap();
    assert_eq!(
        peer.st().setpoints.len(),
        0,
        "nothing streams before the first post"
    );
    link.post_setpoint(sp(1)).unwrap();
    // Keep the setpoint young (setpoint_max_age_s = 1) the way the pilot loop would.
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(2) {
        std::thread::sleep(Duration::from_millis(200));
        link.post_setpoint(sp(1)).unwrap();
    }
    let n0 = peer.st().setpoints.len();
    std::thread::sleep(Duration::from_millis(50));
    let g = peer.st();
    let times: Vec<Instant> = g.setpoints.iter().map(|x| x.0).collect();
    drop(g);
    let span = times.last().unwrap().duration_since(times[0]).as_secs_f64();
    let rate = (times.len() - 1) as f64 / span;
    eprintln!(
        "setpoint stream: {} frames in {span:.3} s = {rate:.1} Hz (configured 50)",
        times.len()
    );
    assert!((35.0..=70.0).contains(&rate), "rate {rate} Hz, n0 {n0}");

    link.stop_setpoints();
    let sent_at_stop = link.stats().setpoints_sent;
    assert!(link.setpoints_stopped());
    assert!(matches!(
        link.post_setpoint(sp(2)),
        Err(LinkError::SetpointsStopped)
    ));
    // Heartbeats still flow; setpoints never again.
    let hb0 = link.stats().heartbeats_sent;
    std::thread::sleep(Duration::from_millis(1200));
    assert_eq!(link.stats().setpoints_sent, sent_at_stop);
    assert!(link.stats().heartbeats_sent > hb0);
    let g = peer.st();
    assert_eq!(
        g.setpoints.len() as u64,
        sent_at_stop,
        "peer got exactly what was sent before the latch"
    );
    assert!(g.setpoints.iter().all(|x| x.1 == 1));
}

/// Issue 16 (low): the takeover latch is set by the link's reader on the FC's heartbeat itself
/// (not at the pilot loop's next tick): no setpoint leaves after it, and heartbeats of other
/// systems or components in other modes do not latch.
#[test]
fn reader_latches_the_stream_on_the_takeover_heartbeat() {
    let peer = Peer::start();
    {
        let mut g = peer.st();
        g.mode = 20;
        g.armed = true;
    }
    let link = Link::start(&peer.url(), opts(), None).unwrap();
    link.wait_heartbeat(Duration::from_secs(3)).unwrap();
    assert!(wait_until(Duration::from_secs(2), || link.telemetry().custom_mode == 20));
    link.arm_takeover_latch(20);
    let hb = |mode| {
        MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
            custom_mode: mode,
            base_mode: apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
            ..apm::HEARTBEAT_DATA::DEFAULT
        })
    };
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(600) {
        link.post_setpoint(sp(1)).unwrap();
        // A GCS and another vehicle in other modes: not the FC, no takeover.
        peer.cmds.send(PeerCmd::Foreign(1, 190, hb(2))).unwrap();
        peer.cmds.send(PeerCmd::Foreign(7, 1, hb(5))).unwrap();
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(!link.setpoints_stopped(), "foreign heartbeats must not latch");
    assert!(peer.st().setpoints.len() > 10);
    // Someone switches the FC to ALT_HOLD; the pilot keeps posting as a loop would.
    peer.st().mode = 2;
    assert!(
        wait_until(Duration::from_secs(2), || {
            let _ = link.post_setpoint(sp(1));
            link.setpoints_stopped()
        }),
        "the reader latched the stream on the ALT_HOLD heartbeat"
    );
    let sent = link.stats().setpoints_sent;
    std::thread::sleep(Duration::from_millis(400));
    assert!(matches!(link.post_setpoint(sp(3)), Err(LinkError::SetpointsStopped)));
    assert_eq!(link.stats().setpoints_sent, sent);
    assert_eq!(peer.st().setpoints.len() as u64, sent);

    // Disarmed (the same mode) latches too; a disarmed latch (the pilot's own LAND) does not.
    let peer = Peer::start();
    {
        let mut g = peer.st();
        g.mode = 20;
        g.armed = true;
    }
    let link = Link::start(&peer.url(), opts(), None).unwrap();
    assert!(wait_until(Duration::from_secs(3), || link.telemetry().armed));
    link.arm_takeover_latch(20);
    link.disarm_takeover_latch();
    peer.st().mode = 9;
    assert!(wait_until(Duration::from_secs(2), || link.telemetry().custom_mode == 9));
    assert!(!link.setpoints_stopped(), "the pilot's own mode change");
    peer.st().mode = 20;
    assert!(wait_until(Duration::from_secs(2), || link.telemetry().custom_mode == 20));
    link.arm_takeover_latch(20);
    peer.st().armed = false;
    assert!(wait_until(Duration::from_secs(2), || link.setpoints_stopped()), "disarmed by someone else");
}

#[test]
fn every_posted_setpoint_is_sent_immediately() {
    // With a 1 Hz repeat rate, only the immediate-on-post path can deliver 20 distinct
    // setpoints posted within ~0.4 s.
    let peer = Peer::start();
    let o = LinkOptions {
        setpoint_rate_hz: 1.0,
        ..opts()
    };
    let link = Link::start(&peer.url(), o, None).unwrap();
    link.wait_heartbeat(Duration::from_secs(3)).unwrap();
    let mut posted = Vec::new();
    for k in 0..20 {
        posted.push(Instant::now());
        link.post_setpoint(sp(1000 + k)).unwrap();
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(wait_until(Duration::from_secs(1), || {
        let g = peer.st();
        g.setpoints
            .iter()
            .map(|x| x.1)
            .collect::<BTreeSet<_>>()
            .len()
            == 20
    }));
    // Post -> arrival at the peer (reported, not asserted: timing depends on machine load).
    let g = peer.st();
    let mut lat_ms: Vec<f64> = (0..20u32)
        .filter_map(|k| {
            let arr = g.setpoints.iter().find(|x| x.1 == 1000 + k)?.0;
            Some(arr.duration_since(posted[k as usize]).as_secs_f64() * 1e3)
        })
        .collect();
    lat_ms.sort_by(f64::total_cmp);
    eprintln!(
        "post->peer latency ms: p50 {:.3} max {:.3}",
        lat_ms[lat_ms.len() / 2],
        lat_ms[lat_ms.len() - 1]
    );
}

#[test]
fn stale_setpoint_stops_repeating() {
    let peer = Peer::start();
    let o = LinkOptions {
        setpoint_max_age_s: 0.2,
        ..opts()
    };
    let link = Link::start(&peer.url(), o, None).unwrap();
    link.wait_heartbeat(Duration::from_secs(3)).unwrap();
    link.post_setpoint(sp(5)).unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let n = link.stats().setpoints_sent;
    // 0.2 s of repeats at 50 Hz plus the immediate one: about 11.
    assert!((3..=16).contains(&n), "{n}");
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(link.stats().setpoints_sent, n);
}

#[test]
fn foreign_systems_are_ignored() {
    let peer = Peer::start();
    let link = Link::start(&peer.url(), opts(), None).unwrap();
    link.wait_heartbeat(Duration::from_secs(3)).unwrap();
    let hb = |mode| {
        MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
            custom_mode: mode,
            base_mode: apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
            ..apm::HEARTBEAT_DATA::DEFAULT
        })
    };
    for _ in 0..10 {
        peer.cmds.send(PeerCmd::Foreign(7, 1, hb(99))).unwrap(); // other system
        peer.cmds.send(PeerCmd::Foreign(1, 190, hb(98))).unwrap(); // other component (a GCS)
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(wait_until(Duration::from_secs(2), || link
        .stats()
        .dropped_foreign
        >= 20));
    std::thread::sleep(Duration::from_millis(300));
    let t = link.telemetry();
    assert_eq!(t.custom_mode, 0);
    assert!(!t.armed);
    assert_eq!(link.stats().dropped_foreign, 20);
}

#[test]
fn garbage_on_the_stream_does_not_break_the_link() {
    let peer = Peer::start();
    let link = Link::start(&peer.url(), opts(), None).unwrap();
    link.wait_heartbeat(Duration::from_secs(3)).unwrap();
    // Deterministic junk, including MAVLink start markers, a truncated frame and a bad CRC.
    let mut x: u32 = 12345;
    let mut junk: Vec<u8> = (0..4000)
        .map(|_| {
            x = x.wrapping_mul(1_103_515_245).wrapping_add(12_345);
            (x >> 16) as u8
        })
        .collect();
    junk.extend_from_slice(&[0xFD, 9, 0, 0, 0, 1, 1, 0, 0, 0]); // truncated heartbeat header
    let mut good = Vec::new();
    let mut seq = 0u8;
    {
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: seq,
        };
        seq = seq.wrapping_add(1);
        mavlink::write_versioned_msg(
            &mut good,
            MavlinkVersion::V2,
            h,
            &MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
                custom_mode: 77,
                ..apm::HEARTBEAT_DATA::DEFAULT
            }),
        )
        .unwrap();
    }
    let _ = seq;
    let n = good.len();
    good[n - 1] ^= 0xFF; // bad CRC: must not be accepted
    junk.extend_from_slice(&good);
    for chunk in junk.chunks(512) {
        peer.cmds.send(PeerCmd::Raw(chunk.to_vec())).unwrap();
    }
    let hb0 = link.telemetry().fc_heartbeats;
    assert!(wait_until(Duration::from_secs(3), || link
        .telemetry()
        .fc_heartbeats
        >= hb0 + 3));
    assert_ne!(link.telemetry().custom_mode, 77);
    // Commands still work afterwards.
    link.set_mode(copter_mode::GUIDED_NOGPS).unwrap();
    let s = link.stats();
    eprintln!("after 4 kB of junk: {s:?}");
    assert_eq!(link.state(), LinkState::Connected);
}

#[test]
fn dropped_tcp_connection_reconnects() {
    let peer = Peer::start();
    let link = Link::start(&peer.url(), opts(), None).unwrap();
    link.wait_heartbeat(Duration::from_secs(3)).unwrap();
    peer.cmds.send(PeerCmd::Drop).unwrap();
    assert!(wait_until(Duration::from_secs(3), || link
        .stats()
        .reconnects
        >= 1));
    assert!(wait_until(Duration::from_secs(3), || peer.st().connections == 2));
    let hb0 = link.telemetry().fc_heartbeats;
    assert!(wait_until(Duration::from_secs(3), || link
        .telemetry()
        .fc_heartbeats
        > hb0 + 1));
    assert_eq!(link.state(), LinkState::Connected);
    link.set_mode(copter_mode::GUIDED_NOGPS).unwrap();
}

struct VecSink(Arc<Mutex<Vec<(PacketDirection, Vec<u8>)>>>);
impl PacketSink for VecSink {
    fn on_packet(&mut self, d: PacketDirection, _t: f64, b: &[u8]) {
        lock(&self.0).push((d, b.to_vec()));
    }
}

#[test]
fn sink_sees_both_directions_and_lockstep_clock_is_fed() {
    let peer = Peer::start();
    let log = Arc::new(Mutex::new(Vec::new()));
    let times = Arc::new(Mutex::new(Vec::<u32>::new()));
    let tc = Arc::clone(&times);
    let o = LinkOptions {
        on_time_boot_ms: Some(Box::new(move |t| lock(&tc).push(t))),
        ..opts()
    };
    let link = Link::start(&peer.url(), o, Some(Box::new(VecSink(Arc::clone(&log))))).unwrap();
    link.wait_heartbeat(Duration::from_secs(3)).unwrap();
    link.request_message_interval(msg_id::ATTITUDE, 50.0)
        .unwrap();
    assert!(wait_until(Duration::from_secs(2), || lock(&times).len() >= 10));
    let t = lock(&times).clone();
    assert!(t.windows(2).all(|w| w[0] <= w[1]), "{t:?}");
    assert_eq!(
        link.telemetry().last_time_boot_ms,
        t.last().copied().max(link.telemetry().last_time_boot_ms)
    );
    let l = lock(&log);
    let sent: Vec<_> = l.iter().filter(|x| x.0 == PacketDirection::Sent).collect();
    let recv: Vec<_> = l
        .iter()
        .filter(|x| x.0 == PacketDirection::Received)
        .collect();
    assert!(!sent.is_empty() && !recv.is_empty());
    assert!(
        sent.iter().all(|x| x.1[0] == 0xFD),
        "outgoing frames are MAVLink 2"
    );
    // Sent frames re-parse and carry consecutive sequence numbers.
    let seqs: Vec<u8> = sent.iter().map(|x| x.1[4]).collect();
    assert!(
        seqs.windows(2).all(|w| w[1] == w[0].wrapping_add(1)),
        "{seqs:?}"
    );
    assert_eq!(sent.len() as u64, link.stats().sent);
}

#[test]
fn udp_link_talks_to_a_udp_peer() {
    // udpout from the pilot to a UDP "FC" socket that answers heartbeats.
    let fc = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    fc.set_read_timeout(Some(Duration::from_secs(3))).unwrap();
    let port = fc.local_addr().unwrap().port();
    let url = LinkUrl::parse(&format!("udpout:127.0.0.1:{port}")).unwrap();
    let link = Link::start(&url, opts(), None).unwrap();
    let mut buf = [0u8; 512];
    let (n, from) = fc.recv_from(&mut buf).expect("pilot heartbeat over UDP");
    assert_eq!(buf[0], 0xFD);
    assert!(n > 10);
    let mut out = Vec::new();
    mavlink::write_versioned_msg(
        &mut out,
        MavlinkVersion::V2,
        MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 0,
        },
        &MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
            custom_mode: 20,
            ..apm::HEARTBEAT_DATA::DEFAULT
        }),
    )
    .unwrap();
    fc.send_to(&out, from).unwrap();
    let tel = link.wait_heartbeat(Duration::from_secs(2)).unwrap();
    assert_eq!(tel.custom_mode, 20);
}

#[test]
fn link_is_shareable_between_threads() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<Link>();
    assert_send_sync::<Telemetry>();
}

#[test]
fn fc_ids_are_learned_from_the_first_autopilot_heartbeat_then_locked() {
    let peer = Peer::start();
    let o = LinkOptions { fc_sysid: 0, fc_compid: 0, ..opts() };
    let link = Link::start(&peer.url(), o, None).unwrap();
    link.wait_heartbeat(Duration::from_secs(3)).unwrap();
    assert_eq!(link.fc_ids(), Some((FC_SYS, FC_COMP)));
    assert_eq!(link.own_ids(), (FC_SYS, 191));
    // Another autopilot (a second vehicle) and a ground station never become the FC, never
    // change the telemetry.
    let hb = |autopilot, mavtype| {
        MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
            custom_mode: 77,
            autopilot,
            mavtype,
            base_mode: apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
            ..apm::HEARTBEAT_DATA::DEFAULT
        })
    };
    let att = MavMessage::ATTITUDE(apm::ATTITUDE_DATA { roll: 1.0, ..apm::ATTITUDE_DATA::DEFAULT });
    for _ in 0..5 {
        let ap = hb(apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, apm::MavType::MAV_TYPE_QUADROTOR);
        peer.cmds.send(PeerCmd::Foreign(42, 1, ap)).unwrap();
        peer.cmds.send(PeerCmd::Foreign(42, 1, att.clone())).unwrap();
        let gcs = hb(apm::MavAutopilot::MAV_AUTOPILOT_INVALID, apm::MavType::MAV_TYPE_GCS);
        peer.cmds.send(PeerCmd::Foreign(255, 190, gcs)).unwrap();
    }
    assert!(wait_until(Duration::from_secs(2), || link.stats().dropped_foreign >= 15));
    assert_eq!(link.fc_ids(), Some((FC_SYS, FC_COMP)), "locked");
    let t = link.telemetry();
    assert_ne!(t.custom_mode, 77);
    assert!(!t.armed);
    assert!(t.attitude.is_none_or(|a| a.roll_rad != 1.0), "a foreign ATTITUDE reached the telemetry");
}

#[test]
fn attention_telemetry_is_rate_limited_newest_wins_and_gaze_only_with_a_gaze_head() {
    let peer = Peer::start();
    let o = LinkOptions { attention_rate_hz: 5.0, ..opts() };
    let link = Link::start(&peer.url(), o, None).unwrap();
    link.wait_heartbeat(Duration::from_secs(3)).unwrap();
    // Posted at 200 Hz for 1.3 s, value = post index: at most ~7 samples go out, each one
    // newer than the last, at least 200 ms apart.
    let t0 = Instant::now();
    let mut i = 0u32;
    while t0.elapsed() < Duration::from_millis(1300) {
        let v = i as f32;
        link.post_attention(AttentionSample { time_boot_ms: i, gaze: Some([v, -v]), action: [v, 0.5, -0.5, 0.25] });
        i += 1;
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(300));
    let named = peer.st().named.clone();
    let gx: Vec<_> = named.iter().filter(|n| n.1 == "GAZE_X").collect();
    assert!((5..=8).contains(&gx.len()), "{} GAZE_X in 1.3 s at 5 Hz", gx.len());
    for w in gx.windows(2) {
        assert!(w[1].0.duration_since(w[0].0) >= Duration::from_millis(190), "rate limit");
        assert!(w[1].2 > w[0].2, "newest wins: {} then {}", w[0].2, w[1].2);
    }
    // One sample = six values with one stamp, GAZE_Y = -GAZE_X, the action as posted.
    let last = gx.last().unwrap();
    let of = |name: &str| named.iter().rev().find(|n| n.1 == name && n.3 == last.3).map(|n| n.2);
    assert_eq!(of("GAZE_Y"), Some(-last.2));
    assert_eq!((of("ACT_ROLL"), of("ACT_PITCH"), of("ACT_YAW"), of("ACT_THR")), (Some(last.2), Some(0.5), Some(-0.5), Some(0.25)));
    assert_eq!(link.stats().attention_sent, named.len() as u64);
    // A model without a gaze head: actions only.
    let n0 = named.len();
    link.post_attention(AttentionSample { time_boot_ms: 99_999, gaze: None, action: [0.0; 4] });
    assert!(wait_until(Duration::from_secs(1), || peer.st().named.len() >= n0 + 4));
    std::thread::sleep(Duration::from_millis(100));
    let names: Vec<String> = peer.st().named[n0..].iter().map(|n| n.1.clone()).collect();
    assert_eq!(names, ["ACT_ROLL", "ACT_PITCH", "ACT_YAW", "ACT_THR"]);
    // Rate 0: nothing.
    drop(link);
    let off = Link::start(&peer.url(), opts(), None).unwrap();
    off.post_attention(AttentionSample { time_boot_ms: 1, gaze: Some([0.5, 0.5]), action: [0.0; 4] });
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(off.stats().attention_sent, 0);
}

#[test]
fn nothing_is_sent_before_the_fc_is_known() {
    use std::io::Read;
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = LinkUrl::parse(&format!("tcp:127.0.0.1:{}", listener.local_addr().unwrap().port())).unwrap();
    let link = Link::start(&url, LinkOptions { fc_sysid: 0, fc_compid: 0, ..opts() }, None).unwrap();
    let (s, _) = listener.accept().unwrap();
    assert!(matches!(link.send_statustext(Severity::Info, "x"), Err(LinkError::FcUnknown)));
    assert!(matches!(link.setup_signing(&SigningKey([1; 32])), Err(LinkError::FcUnknown)));
    link.post_setpoint(sp(1)).unwrap();
    std::thread::sleep(Duration::from_millis(1200));
    // Not even a heartbeat: our system id is to be the FC's.
    s.set_nonblocking(true).unwrap();
    let mut buf = [0u8; 64];
    assert!(matches!((&s).read(&mut buf), Err(e) if e.kind() == std::io::ErrorKind::WouldBlock));
    assert_eq!(link.own_ids(), (0, 191));
    assert!(link.stats().send_skipped > 0);
}

/// The fuzzing harness's receive path is the link's: a takeover heartbeat latches, an
/// unsigned one does not when signing is required, garbage around frames is skipped.
#[test]
fn the_fuzzing_harness_reads_frames_like_the_link() {
    use super::fuzzing::RxHarness;
    let hb = |mode: u32| {
        MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
            custom_mode: mode,
            autopilot: apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
            base_mode: apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
            ..apm::HEARTBEAT_DATA::DEFAULT
        })
    };
    let frame = |m: &MavMessage| {
        let mut r = MAVLinkV2MessageRaw::new();
        r.serialize_message(MavHeader { system_id: 1, component_id: 1, sequence: 0 }, m);
        r.raw_bytes().to_vec()
    };
    let mut stream = b"garbage\xfd\x01".to_vec();
    stream.extend(frame(&hb(20)));
    stream.extend(b"\xfe\x00junk");
    stream.extend(frame(&hb(2))); // ALT_HOLD: someone took over
    let mut rx = RxHarness::new(None, false, true, Some(20));
    assert_eq!(rx.feed(&stream), 2);
    assert_eq!(rx.fc_ids(), Some((1, 1)));
    assert!(rx.stopped(), "the takeover heartbeat latched the stream");
    assert_eq!(rx.telemetry().custom_mode, 2);
    let mut signed_rx = RxHarness::new(Some([0x5a; 32]), true, true, Some(20));
    signed_rx.feed(&stream);
    assert!(!signed_rx.stopped() && signed_rx.fc_ids().is_none(), "unsigned frames are not believed");
}
