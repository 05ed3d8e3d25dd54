//! Lockstep episode server over real sockets: a MAVLink client (the mavlink crate) and an MJPEG
//! client answer every frame with a setpoint stamped with the frame's capture time. The world
//! must wait for each answer (no guard trips), deliver every frame once the client answers, and
//! apply each setpoint after the modelled compute latency.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::thread;
use std::time::Duration;

use gril_sim::episode::EpisodeConfig;
use gril_sim::render::{CameraConfig, Renderer};
use gril_sim::server::{EpisodeServer, ServeOptions, ServedEpisode, StartRef};
use gril_sim::world::{Task, World};
use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};
use mavlink::{MavConnection, MavHeader};

/// Reads one multipart part; returns (X-Timestamp seconds, X-Frame-Seq, FNV-1a of the JPEG).
fn read_part(r: &mut BufReader<TcpStream>) -> Option<(f64, u64, u64)> {
    let mut ts = None;
    let mut seq = None;
    let mut len = None;
    let mut line = String::new();
    loop {
        line.clear();
        if r.read_line(&mut line).ok()? == 0 {
            return None;
        }
        let l = line.trim_end();
        if l.is_empty() {
            if len.is_some() {
                break;
            }
            continue;
        }
        if let Some(v) = l.strip_prefix("X-Timestamp: ") {
            ts = v.parse().ok();
        } else if let Some(v) = l.strip_prefix("X-Frame-Seq: ") {
            seq = v.parse().ok();
        } else if let Some(v) = l.strip_prefix("Content-Length: ") {
            len = v.parse().ok();
        }
    }
    let n: usize = len?;
    let mut body = vec![0u8; n];
    r.read_exact(&mut body).ok()?;
    let digest = body.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3));
    Some((ts?, seq?, digest))
}

fn command(conn: &impl MavConnection<MavMessage>, hdr: MavHeader, cmd: apm::MavCmd, p1: f32, p2: f32) {
    let msg = MavMessage::COMMAND_LONG(apm::COMMAND_LONG_DATA {
        target_system: 1,
        target_component: 1,
        command: cmd,
        confirmation: 0,
        param1: p1,
        param2: p2,
        param3: 0.0,
        param4: 0.0,
        param5: 0.0,
        param6: 0.0,
        param7: 0.0,
    });
    conn.send(&hdr, &msg).expect("send command");
}

/// Flies one lockstep episode: climb for `frames` frames, then stop answering. Returns the
/// episode and each frame's (sequence number, stamp, JPEG digest). `renderer`: one to share
/// (`ServeOptions::renderer`).
fn fly(world: Arc<World>, frames: usize, renderer: Option<Arc<Renderer>>) -> (ServedEpisode, Vec<(u64, f64, u64)>) {
    let opts = ServeOptions {
        task: Task::Stationary,
        start: StartRef::Eval(1),
        lockstep: true,
        mavlink_addr: "127.0.0.1:0".into(),
        camera_addr: "127.0.0.1:0".into(),
        episode: EpisodeConfig { max_time_s: 8.0, ..EpisodeConfig::default() },
        linger_s: 0.0,
        lockstep_guard_s: 5.0,
        renderer,
        ..ServeOptions::default()
    };
    let server = EpisodeServer::bind(world, opts).expect("bind");
    let mav = server.mavlink_addr();
    let cam = server.camera_addr();
    let stop = Arc::new(AtomicBool::new(false));
    let stop2 = stop.clone();
    let runner = thread::spawn(move || server.run(&stop2));

    let mut conn = mavlink::connect::<MavMessage>(&format!("tcpout:{mav}")).expect("connect");
    conn.set_protocol_version(mavlink::MavlinkVersion::V2);
    let hdr = MavHeader { system_id: 1, component_id: 191, sequence: 0 };
    // Heartbeat from the FC (the start hold keeps the clock at 0 until commanding starts; its
    // heartbeats come on the wall clock).
    loop {
        if let Ok((_, MavMessage::HEARTBEAT(_))) = conn.recv() {
            break;
        }
    }
    let mut http = TcpStream::connect(cam).expect("camera");
    http.write_all(b"GET /stream HTTP/1.1\r\n\r\n").unwrap();
    http.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut reader = BufReader::new(http);

    command(&conn, hdr, apm::MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 20.0);
    command(&conn, hdr, apm::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0);
    // Wait until the heartbeat shows armed.
    loop {
        if let Ok((_, MavMessage::HEARTBEAT(h))) = conn.recv() {
            if h.base_mode.contains(apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED) && h.custom_mode == 20 {
                break;
            }
        }
    }
    // Drain the telemetry on a thread so the socket never backs up.
    let conn = Arc::new(conn);
    let reader_conn = conn.clone();
    thread::spawn(move || while reader_conn.recv().is_ok() {});

    let mut stamps = Vec::new();
    while stamps.len() < frames {
        let Some((ts, seq, digest)) = read_part(&mut reader) else { break };
        stamps.push((seq, ts, digest));
        let sp = MavMessage::SET_ATTITUDE_TARGET(apm::SET_ATTITUDE_TARGET_DATA {
            time_boot_ms: (ts * 1000.0).round() as u32,
            target_system: 1,
            target_component: 1,
            type_mask: apm::AttitudeTargetTypemask::empty(),
            q: [1.0, 0.0, 0.0, 0.0],
            body_roll_rate: 0.0,
            body_pitch_rate: 0.0,
            body_yaw_rate: 0.0,
            thrust: 0.8,
            ..Default::default()
        });
        conn.send(&hdr, &sp).expect("send setpoint");
    }
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let served = runner.join().expect("server thread");
    (served, stamps)
}

#[test]
fn lockstep_waits_for_every_answer() {
    let world = Arc::new(World::generate(7));
    let (a, stamps) = fly(world, 90, None);
    assert_eq!(stamps.len(), 90);
    // The start hold serves the frame at t = 0 and releases the clock on the client's first
    // answer while armed; from there every frame is delivered, one per 1/15 s of simulated time.
    assert_eq!((stamps[0].0, stamps[0].1), (0, 0.0), "the first frame is the start hold's, at t = 0");
    for w in stamps.windows(2) {
        assert_eq!(w[1].0, w[0].0 + 1, "lockstep must deliver every frame: {w:?}");
        let gap = w[1].1 - w[0].1;
        assert!((gap - 1.0 / 15.0).abs() < 0.0026, "frame gap {gap}");
    }
    assert_eq!(a.stats.guard_trips, 0, "every frame was answered, the guard must not trip");
    assert!(a.stats.held_setpoints >= 20, "setpoints are held for the compute latency: {}", a.stats.held_setpoints);
    // Climbing at 1.5 m/s (thrust 0.8) for the answered frames.
    let z_end = a.report.trajectory.last().unwrap().pos_ned[2];
    let z_start = a.report.trajectory.first().unwrap().pos_ned[2];
    assert!(z_start - z_end > 2.0, "vehicle climbed: {z_start} -> {z_end}");
    // Lockstep runs faster than real time here: 60 frames = 4 s of sim time.
    println!("lockstep: {} frames, {:.2} s sim in {:.2} s wall", a.stats.frames, a.stats.sim_s, a.stats.wall_s);
}

/// Lockstep is a function of the seeds and of what the client answers: two clients that answer
/// alike fly the same trajectory and see the same frames, however the host schedules them, and
/// whether the episode builds its renderer or is given one built for its world and camera.
#[test]
fn lockstep_episode_is_reproducible() {
    let world = Arc::new(World::generate(7));
    let shared = Arc::new(Renderer::new(Arc::clone(&world), CameraConfig::default()));
    let bind = |renderer: Option<Arc<Renderer>>, camera: CameraConfig| {
        let opts = ServeOptions { lockstep: true, mavlink_addr: "127.0.0.1:0".into(), camera_addr: "127.0.0.1:0".into(), renderer, camera, ..ServeOptions::default() };
        EpisodeServer::bind(Arc::clone(&world), opts).expect("bind")
    };
    let used = bind(Some(Arc::clone(&shared)), CameraConfig::default());
    assert!(Arc::ptr_eq(used.renderer(), &shared), "the shared renderer is used");
    let other = bind(Some(Arc::clone(&shared)), CameraConfig { width_px: 64, ..CameraConfig::default() });
    assert!(!Arc::ptr_eq(other.renderer(), &shared) && other.renderer().camera().width_px == 64);
    drop((used, other));
    let (a, sa) = fly(world.clone(), 60, None);
    let (b, sb) = fly(world.clone(), 60, Some(shared));
    assert_eq!(sa, sb, "frame stamps and bytes");
    // A renderer for another camera is not used: the episode renders its own camera's frames.
    let small = CameraConfig { width_px: 64, height_px: 48, ..CameraConfig::default() };
    let (_, sc) = fly(world.clone(), 3, Some(Arc::new(Renderer::new(Arc::clone(&world), small))));
    assert_eq!(sc, sa[..3], "a renderer for another camera is not used");
    // The client stops on the wall clock after its last answer, so whether the world had
    // already stepped on to the next frame when it saw the stop is a race: the episodes may end
    // one frame apart. Up to the last answered frame they must be the same, sample for sample.
    let last_answered_s = sa.last().unwrap().1;
    for (e, name) in [(&a, "first"), (&b, "second")] {
        assert!(e.stats.sim_s + 1e-9 >= last_answered_s, "{name} episode ended at {} s, before the last answered frame at {last_answered_s} s", e.stats.sim_s);
    }
    let common = a.report.trajectory.len().min(b.report.trajectory.len());
    assert!(
        a.report.trajectory[common - 1].t_s + 1e-9 >= last_answered_s - 0.1,
        "the common part covers the answered frames"
    );
    for (x, y) in a.report.trajectory[..common].iter().zip(&b.report.trajectory[..common]) {
        assert_eq!(x, y, "trajectory sample");
    }
}

/// Faults that move stamps or delivery times (issue 17) need the real-time clock; their
/// ranges are checked at bind, by name.
#[test]
fn timing_faults_are_refused_in_lockstep_and_out_of_range_values_everywhere() {
    use gril_sim::server::{Faults, ServeError};
    let world = std::sync::Arc::new(gril_sim::world::World::generate(7));
    let bind = |lockstep: bool, faults: Faults| {
        let opts = ServeOptions {
            lockstep,
            mavlink_addr: "127.0.0.1:0".into(),
            camera_addr: "127.0.0.1:0".into(),
            faults,
            ..ServeOptions::default()
        };
        EpisodeServer::bind(world.clone(), opts).err()
    };
    for f in [
        Faults { camera_clock_back_s: Some(1.0), ..Faults::default() },
        Faults { link_delay_s: 0.2, ..Faults::default() },
        Faults { link_loss: 0.2, ..Faults::default() },
        Faults { fc_reboot_s: Some(5.0), ..Faults::default() },
    ] {
        assert!(matches!(bind(true, f.clone()), Some(ServeError::FaultNeedsRealtime(_))), "{f:?}");
        assert!(bind(false, f).is_none());
    }
    // Repeating camera parts changes no time: fine in lockstep too.
    assert!(bind(true, Faults { camera_repeat_parts: true, ..Faults::default() }).is_none());
    let e = bind(false, Faults { link_loss: 1.0, ..Faults::default() }).unwrap().to_string();
    assert!(e.contains("link loss") && e.contains("[0, 1)"), "{e}");
    let e = bind(false, Faults { link_delay_s: 9.0, ..Faults::default() }).unwrap().to_string();
    assert!(e.contains("link delay"), "{e}");
}
