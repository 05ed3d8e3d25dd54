//! Link tests against the real simulated ArduCopter flight stack (`gril_sim::fc`) over TCP:
//! an [`FcServer`] and a real-time [`FlightStack`] loop run in a test thread on an ephemeral port.

use super::*;
use gril_sim::fc::{FcServer, FlightStack};
use gril_sim::vehicle::FlatGround;
use nalgebra::Vector3;

/// Real-time FC loop; records the arrival time of every SET_ATTITUDE_TARGET at the FC side.
struct SimFc {
    port: u16,
    stop: Arc<AtomicBool>,
    setpoints: Arc<Mutex<Vec<Instant>>>,
    accepted: Arc<AtomicU64>,
    /// Frames the FC server dropped for their signature; whether it signs.
    sign_rejects: Arc<AtomicU64>,
    signing: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl SimFc {
    fn start() -> SimFc {
        SimFc::start_signed(None)
    }

    /// The simulated FC; with `key` it signs and requires signing from the start (a key given
    /// by SETUP_SIGNING is applied as gril-sim's episode server does).
    fn start_signed(key: Option<[u8; 32]>) -> SimFc {
        let server = FcServer::bind("127.0.0.1:0").expect("bind FC server");
        server.set_signing_key(key);
        let sign_rejects = Arc::new(AtomicU64::new(0));
        let signing = Arc::new(AtomicBool::new(server.signing_enabled()));
        let (rej, sig) = (Arc::clone(&sign_rejects), Arc::clone(&signing));
        let port = server.local_addr().port();
        let stop = Arc::new(AtomicBool::new(false));
        let setpoints = Arc::new(Mutex::new(Vec::new()));
        let accepted = Arc::new(AtomicU64::new(0));
        let (st, sp, acc) = (
            Arc::clone(&stop),
            Arc::clone(&setpoints),
            Arc::clone(&accepted),
        );
        let thread = std::thread::spawn(move || {
            let mut fc = FlightStack::new(1, Vector3::new(0.0, 0.0, 0.0), 0.0, 0.0);
            let ground = FlatGround::default();
            let t0 = Instant::now();
            let mut last_s = 0.0;
            while !st.load(Ordering::SeqCst) {
                let now_s = t0.elapsed().as_secs_f64();
                while let Some((h, m)) = server.try_recv() {
                    if matches!(m, MavMessage::SET_ATTITUDE_TARGET(_)) {
                        lock(&sp).push(Instant::now());
                    }
                    fc.handle(&h, &m, now_s);
                    if let Some(k) = fc.take_signing_key() {
                        server.set_signing_key(Some(k));
                    }
                }
                rej.store(server.signing_rejects(), Ordering::SeqCst);
                sig.store(server.signing_enabled(), Ordering::SeqCst);
                fc.step(now_s - last_s, &ground, now_s);
                last_s = now_s;
                acc.store(fc.stats().setpoints_accepted, Ordering::SeqCst);
                for m in fc.drain_outgoing() {
                    server.send(&m);
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        });
        SimFc {
            port,
            stop,
            setpoints,
            accepted,
            sign_rejects,
            signing,
            thread: Some(thread),
        }
    }
    fn url(&self) -> LinkUrl {
        LinkUrl::Tcp {
            host: "127.0.0.1".into(),
            port: self.port,
        }
    }
}

impl Drop for SimFc {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[test]
fn handshake_stream_and_latch_against_simulated_flight_stack() {
    let fc = SimFc::start();
    let o = LinkOptions {
        command_timeout_s: 0.5,
        connect_timeout_s: 3.0,
        ..LinkOptions::default()
    };
    let link = Link::start(&fc.url(), o, None).unwrap();
    let tel = link.wait_heartbeat(Duration::from_secs(3)).unwrap();
    assert_eq!(tel.mav_type, apm::MavType::MAV_TYPE_QUADROTOR as u8);
    link.request_telemetry().unwrap();
    let guid = link.read_param("GUID_OPTIONS").unwrap();
    assert_eq!(guid.as_i64(), Some(0));
    link.set_mode(copter_mode::GUIDED_NOGPS).unwrap();
    link.arm().unwrap();
    let t = link.telemetry();
    assert!(t.armed && t.custom_mode == copter_mode::GUIDED_NOGPS);
    assert!(wait(Duration::from_secs(2), || link
        .telemetry()
        .attitude
        .is_some()
        && link.telemetry().local_position.is_some()));

    // Level hover setpoint, re-posted at 5 Hz like a slow pilot loop; count at the FC side.
    let hover = LinkSetpoint {
        q: [1.0, 0.0, 0.0, 0.0],
        body_yaw_rate_rads: 0.0,
        thrust: 0.5,
        type_mask: 0,
        time_boot_ms: 0,
    };
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(2) {
        link.post_setpoint(hover).unwrap();
        std::thread::sleep(Duration::from_millis(200));
    }
    std::thread::sleep(Duration::from_millis(50));
    let times = lock(&fc.setpoints).clone();
    let span = times.last().unwrap().duration_since(times[0]).as_secs_f64();
    let rate = (times.len() - 1) as f64 / span;
    eprintln!(
        "sim FC received {} SET_ATTITUDE_TARGET in {span:.3} s = {rate:.1} Hz; accepted {}",
        times.len(),
        fc.accepted.load(Ordering::SeqCst)
    );
    assert!((35.0..=70.0).contains(&rate), "{rate} Hz");
    assert!(
        fc.accepted.load(Ordering::SeqCst) > 50,
        "FC accepted the setpoints"
    );

    link.stop_setpoints();
    let sent = link.stats().setpoints_sent;
    std::thread::sleep(Duration::from_millis(800));
    assert_eq!(
        lock(&fc.setpoints).len() as u64,
        sent,
        "no setpoint reached the FC after the latch"
    );
    assert!(link.fc_alive());
    link.land().unwrap();
    assert_eq!(link.telemetry().custom_mode, copter_mode::LAND);
}

fn wait(timeout: Duration, mut f: impl FnMut() -> bool) -> bool {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    f()
}

fn signed(key: [u8; 32], require_signed: bool) -> Option<SigningOptions> {
    Some(SigningOptions { key: SigningKey(key), link_id: 1, require_signed })
}

fn quick(signing: Option<SigningOptions>) -> LinkOptions {
    LinkOptions { command_timeout_s: 0.5, connect_timeout_s: 3.0, fc_sysid: 0, fc_compid: 0, signing, ..LinkOptions::default() }
}

/// Signing end to end against gril-sim's flight stack: SETUP_SIGNING makes it sign and
/// require signing; a link with the key then flies (commands acknowledged, setpoints
/// accepted, every FC frame validly signed); an unsigned link is ignored by the FC; a link with
/// another key hears nothing it trusts and says why.
#[test]
fn signing_setup_then_signed_commands_and_the_wrong_key_is_diagnosed() {
    let key = [0x42; 32];
    let fc = SimFc::start();
    // 1. SETUP_SIGNING over a link that signs and accepts either (gril-pilot signing setup).
    let setup = Link::start(&fc.url(), quick(signed(key, false)), None).unwrap();
    setup.wait_heartbeat(Duration::from_secs(3)).unwrap();
    assert_eq!(setup.fc_ids(), Some((1, 1)), "learned from the first autopilot heartbeat");
    assert_eq!(setup.own_ids(), (1, 191));
    setup.setup_signing(&SigningKey(key)).unwrap();
    assert!(wait(Duration::from_secs(3), || fc.signing.load(Ordering::SeqCst)), "the FC took the key");
    let before = setup.stats().signed_ok;
    assert!(wait(Duration::from_secs(3), || setup.stats().signed_ok > before + 2), "the FC signs now");
    setup.close();

    // 2. A signed link with require_signed: commands, setpoints, all FC frames valid.
    let link = Link::start(&fc.url(), quick(signed(key, true)), None).unwrap();
    link.wait_heartbeat(Duration::from_secs(3)).unwrap();
    link.request_telemetry().unwrap();
    link.set_mode(copter_mode::GUIDED_NOGPS).unwrap();
    link.arm().unwrap();
    // Armed: the FC refuses a new key, and so does the link before sending it.
    assert!(matches!(link.setup_signing(&SigningKey([1; 32])), Err(LinkError::Armed)));
    let hover = LinkSetpoint { q: [1.0, 0.0, 0.0, 0.0], body_yaw_rate_rads: 0.0, thrust: 0.5, type_mask: 0, time_boot_ms: 0 };
    for _ in 0..10 {
        link.post_setpoint(hover).unwrap();
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(wait(Duration::from_secs(2), || fc.accepted.load(Ordering::SeqCst) > 10), "signed setpoints accepted");
    let st = link.stats();
    assert!(st.signed_ok > 20 && st.unsigned == 0 && st.bad_signature == 0 && st.replayed == 0, "{st:?}");
    let rejects_before = fc.sign_rejects.load(Ordering::SeqCst);

    // 3. An unsigned link: the FC ignores it (it cannot even read a parameter).
    let plain = Link::start(&fc.url(), quick(None), None).unwrap();
    plain.wait_heartbeat(Duration::from_secs(3)).unwrap(); // the FC's frames are readable (signed)
    assert!(plain.read_param("GUID_OPTIONS").is_err(), "the FC answered an unsigned request");
    assert!(fc.sign_rejects.load(Ordering::SeqCst) > rejects_before, "the FC counted the unsigned frames");
    plain.close();

    // 4. Another key: nothing from the FC is trusted, and the diagnosis says why.
    let wrong = Link::start(&fc.url(), quick(signed([0x43; 32], true)), None).unwrap();
    assert!(wrong.wait_heartbeat(Duration::from_millis(1500)).is_err());
    assert_eq!(wrong.fc_ids(), None, "a badly signed heartbeat must not lock the FC ids");
    let why = wrong.signing_diagnosis().expect("a diagnosis");
    assert!(why.contains("bad signature") && why.contains("another key"), "{why}");
    wrong.close();
    link.close();
}
