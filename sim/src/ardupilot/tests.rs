//! The JSON backend against a scripted SITL (this test plays ArduCopter's side of the UDP
//! exchange); the flights with the real `arducopter` are in hil_tests/ardupilot.rs.

use super::*;
use crate::vehicle::AirframeParams;

struct FakeSitl {
    sock: UdpSocket,
    to: SocketAddr,
    count: u32,
}

impl FakeSitl {
    fn new(to: SocketAddr) -> FakeSitl {
        let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
        sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        FakeSitl { sock, to, count: 0 }
    }

    /// Sends one frame with all four motors at `pwm` (`resend`: the same count again) and reads
    /// the reply.
    fn frame(&mut self, pwm: u16, resend: bool) -> serde_json::Value {
        if !resend {
            self.count += 1;
        }
        let mut pwm_us = [0u16; 32];
        pwm_us[..4].fill(pwm);
        let pkt = ServoPacket { frame_rate_hz: 400, frame_count: self.count, pwm_us, channels: 16 };
        self.sock.send_to(&pkt.to_bytes(), self.to).unwrap();
        let mut buf = [0u8; 1024];
        let n = self.sock.recv(&mut buf).unwrap();
        let text = std::str::from_utf8(&buf[..n]).unwrap();
        assert!(text.starts_with('\n') && text.ends_with('\n'), "{text:?}");
        serde_json::from_str(text.trim()).unwrap()
    }
}

fn backend(start: StartRef) -> (JsonBackend, Arc<World>) {
    let world = Arc::new(World::generate(7));
    let opts = JsonBackendOptions {
        start,
        fdm_addr: "127.0.0.1:0".into(),
        camera_addr: "127.0.0.1:0".into(),
        realtime_when_armed: false,
        ..JsonBackendOptions::default()
    };
    (JsonBackend::bind(world.clone(), opts).unwrap(), world)
}

fn v3(v: &serde_json::Value) -> Vector3<f64> {
    Vector3::new(v[0].as_f64().unwrap(), v[1].as_f64().unwrap(), v[2].as_f64().unwrap())
}

/// PWM at which the four motors together hold the default airframe.
fn hover_pwm() -> u16 {
    let c = MotorCurve::default();
    let a = c.throttle_for_thrust(AirframeParams::default().hover_thrust_fraction());
    (c.pwm_min_us + (c.pwm_max_us - c.pwm_min_us) * (c.spin_min + a * (c.spin_max - c.spin_min))).round() as u16
}

#[test]
fn answers_every_frame_with_the_state_sitl_needs_and_flies_on_its_motors() {
    let (b, _) = backend(StartRef::Train(0));
    let to = b.fdm_addr();
    let stop = Arc::new(AtomicBool::new(false));
    let stop2 = Arc::clone(&stop);
    let th = std::thread::spawn(move || b.run(&stop2));
    let mut sitl = FakeSitl::new(to);

    // Disarmed on the pad: at rest, the accelerometer reads -g, time advances one step a frame.
    let r0 = sitl.frame(1000, false);
    let r1 = sitl.frame(1000, false);
    let dt = r1["timestamp"].as_f64().unwrap() - r0["timestamp"].as_f64().unwrap();
    assert!((dt - 1.0 / PHYSICS_HZ).abs() < 1e-6, "{dt}");
    assert!((v3(&r1["imu"]["accel_body"]) - Vector3::new(0.0, 0.0, -9.80665)).norm() < 1e-3);
    assert!(v3(&r1["position"]).norm() < 1e-6, "the start pad is SITL's origin");
    // A resend (same count) is answered without a step.
    let again = sitl.frame(1000, true);
    assert_eq!(again["timestamp"], r1["timestamp"]);

    // Armed at the hover throttle from the ground: not enough to climb with ground effect off,
    // so a little more lifts it; then the hover throttle about holds the climb rate.
    for _ in 0..400 {
        sitl.frame(hover_pwm() + 60, false);
    }
    let climbing = sitl.frame(hover_pwm() + 60, false);
    let z1 = v3(&climbing["position"]).z;
    assert!(z1 < -0.5, "climbed: {z1}");
    let vz1 = v3(&climbing["velocity"]).z;
    for _ in 0..400 {
        sitl.frame(hover_pwm(), false);
    }
    let holding = sitl.frame(hover_pwm(), false);
    let vz2 = v3(&holding["velocity"]).z;
    assert!((vz2 - vz1).abs() < 0.3, "hover thrust holds the climb rate (drag aside): {vz1} -> {vz2}");
    // In flight at constant velocity the accelerometer reads about -g along body z.
    let f = v3(&holding["imu"]["accel_body"]);
    assert!((f.z + 9.80665).abs() < 0.5 && f.x.abs() < 0.5, "{f}");
    assert!(holding["rng_1"].as_f64().unwrap() > 0.5);

    stop.store(true, Ordering::SeqCst);
    let ep = th.join().unwrap();
    assert_eq!(ep.exchange.resent, 1);
    assert_eq!(ep.exchange.bad_packets, 0);
    assert!(ep.armed_at_s.is_some_and(|t| (t - 2.0 / PHYSICS_HZ).abs() < 1e-9), "{:?}", ep.armed_at_s);
    assert!(ep.served.stats.frames >= 3, "camera frames rendered from the backend's state");
    assert_eq!(ep.served.report.outcome, "none");
}

#[test]
fn motors_off_after_take_off_is_a_ground_collision_and_the_wreck_comes_to_rest() {
    let (b, _) = backend(StartRef::Train(0));
    let to = b.fdm_addr();
    let stop = Arc::new(AtomicBool::new(false));
    let stop2 = Arc::clone(&stop);
    let th = std::thread::spawn(move || b.run(&stop2));
    let mut sitl = FakeSitl::new(to);
    // Garbage on the port is ignored, not fatal.
    sitl.sock.send_to(b"hello", to).unwrap();
    for _ in 0..800 {
        sitl.frame(hover_pwm() + 120, false);
    }
    // Cut the motors: it falls and hits the ground fast.
    let mut last = sitl.frame(1000, false);
    for _ in 0..2000 {
        last = sitl.frame(1000, false);
    }
    assert!(v3(&last["velocity"]).norm() < 1e-6, "wreck at rest on the ground");
    let t0 = last["timestamp"].as_f64().unwrap();
    let later = sitl.frame(1000, false);
    assert!(later["timestamp"].as_f64().unwrap() > t0, "SITL's time goes on after the outcome");
    stop.store(true, Ordering::SeqCst);
    let ep = th.join().unwrap();
    assert_eq!(ep.served.report.outcome_name(), "collision: ground");
    assert_eq!(ep.exchange.bad_packets, 1);
}

#[test]
fn a_gentle_touchdown_is_a_landing_not_a_collision() {
    let cfg = EpisodeConfig { touchdown_ok_mps: 1.0, ..EpisodeConfig::default() };
    let world = Arc::new(World::generate(7));
    let sp = StartRef::Train(0).resolve(&world).unwrap();
    let mut ep = Episode::new(world.clone(), Task::Stationary, &sp, sp.heading_rad, cfg);
    let hover = AirframeParams::default().hover_thrust_fraction();
    // Climb to about 2 m, then descend at a controlled 0.5 m/s (a P loop on the climb rate).
    for _ in 0..800 {
        ep.step_motors(&[hover * 1.3; 4]);
    }
    assert!(ep.airborne());
    for _ in 0..(PHYSICS_HZ as usize * 20) {
        let vz = ep.state().vel_ned.z;
        let u = (hover * (1.0 + 0.6 * (vz - 0.5))).clamp(0.0, 1.0);
        if ep.step_motors(&[u; 4]).is_some() {
            break;
        }
    }
    assert!(ep.state().landed || ep.outcome().is_none(), "{:?}", ep.outcome());
    assert_ne!(ep.outcome(), Some(Outcome::Collision(crate::world::HitKind::Ground)));
}
