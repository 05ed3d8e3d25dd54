//! End-to-end over real TCP: FcServer + FlightStack stepping at 400 Hz (4x real time) in a thread,
//! a mavlink-crate client connecting to it: heartbeat, streams, GUIDED_NOGPS, arm, climb via
//! SET_ATTITUDE_TARGET, garbage bytes and a client dropping mid-frame, mixed rate bits ignored.
#![allow(deprecated)]

use std::io::Write;
use std::net::TcpStream;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use gril_sim::fc::{mode, FcServer, FlightStack};
use gril_sim::vehicle::{FlatGround, PHYSICS_HZ};
use mavlink::dialects::ardupilotmega::*;
use mavlink::{MavHeader, MavlinkReader};
use nalgebra::Vector3;

const SPEEDUP: f64 = 4.0;

fn run_server(server: FcServer, stop: Arc<AtomicBool>) {
    let mut fc = FlightStack::new(1, Vector3::new(0.0, 0.0, 0.0), 0.0, 0.0);
    let ground = FlatGround::default();
    let dt = 1.0 / PHYSICS_HZ;
    let start = Instant::now();
    let mut t = 0.0;
    while !stop.load(Ordering::Relaxed) {
        let sim_target = start.elapsed().as_secs_f64() * SPEEDUP;
        while t < sim_target {
            while let Some((h, m)) = server.try_recv() {
                fc.handle(&h, &m, t);
            }
            t += dt;
            fc.step(dt, &ground, t);
            for m in fc.drain_outgoing() {
                server.send(&m);
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

struct Client {
    stream: TcpStream,
    rx: mpsc::Receiver<MavMessage>,
    seq: u8,
}

impl Client {
    fn connect(addr: std::net::SocketAddr) -> Self {
        let stream = TcpStream::connect(addr).expect("connect");
        let read = stream.try_clone().unwrap();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let mut r = MavlinkReader::new(read);
            while let Ok((_, m)) = r.read_any_message::<MavMessage>() {
                if tx.send(m).is_err() {
                    break;
                }
            }
        });
        Self { stream, rx, seq: 0 }
    }
    fn send(&mut self, m: &MavMessage) {
        let h = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        mavlink::write_v2_msg(&mut self.stream, h, m).expect("write");
    }
    fn wait<T>(&self, timeout_s: f64, mut f: impl FnMut(&MavMessage) -> Option<T>) -> Option<T> {
        let end = Instant::now() + Duration::from_secs_f64(timeout_s);
        while Instant::now() < end {
            if let Ok(m) = self.rx.recv_timeout(Duration::from_millis(20)) {
                if let Some(v) = f(&m) {
                    return Some(v);
                }
            }
        }
        None
    }
    fn command(&mut self, command: MavCmd, p1: f32, p2: f32) -> MavResult {
        self.send(&MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p1,
            param2: p2,
            param3: 0.0,
            param4: 0.0,
            param5: 0.0,
            param6: 0.0,
            param7: 0.0,
            command,
            target_system: 1,
            target_component: 1,
            confirmation: 0,
        }));
        self.wait(3.0, |m| match m {
            MavMessage::COMMAND_ACK(a) if a.command == command => Some(a.result),
            _ => None,
        })
        .expect("COMMAND_ACK")
    }
    fn setpoint(&mut self, thrust: f32, mask: u8) {
        self.send(&MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
            time_boot_ms: 0,
            q: [1.0, 0.0, 0.0, 0.0],
            body_roll_rate: 0.0,
            body_pitch_rate: 0.0,
            body_yaw_rate: 0.0,
            thrust,
            target_system: 1,
            target_component: 1,
            type_mask: AttitudeTargetTypemask::from_bits_retain(mask),
        }));
    }
    /// Stream setpoints for `sim_s` of sim time (at 20 Hz wall), return the last (z, vz) seen.
    fn fly(&mut self, sim_s: f64, thrust: f32, mask: u8) -> (f32, f32) {
        let end = Instant::now() + Duration::from_secs_f64(sim_s / SPEEDUP);
        let mut last = (f32::NAN, f32::NAN);
        while Instant::now() < end {
            self.setpoint(thrust, mask);
            let until = Instant::now() + Duration::from_millis(50);
            while let Some(rem) = until.checked_duration_since(Instant::now()) {
                if let Ok(MavMessage::LOCAL_POSITION_NED(p)) = self.rx.recv_timeout(rem) {
                    last = (p.z, p.vz);
                }
            }
        }
        last
    }
}

#[test]
fn fly_over_tcp_with_mavlink_client() {
    let server = FcServer::bind("127.0.0.1:0").expect("bind");
    let addr = server.local_addr();
    let stop = Arc::new(AtomicBool::new(false));
    let sim = {
        let stop = stop.clone();
        std::thread::spawn(move || run_server(server, stop))
    };

    let mut c = Client::connect(addr);
    let hb = c
        .wait(5.0, |m| {
            if let MavMessage::HEARTBEAT(h) = m {
                Some(h.clone())
            } else {
                None
            }
        })
        .expect("heartbeat");
    assert_eq!(hb.mavtype, MavType::MAV_TYPE_QUADROTOR);
    assert_eq!(hb.autopilot, MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA);

    // Garbage, a frame with a bad CRC and a truncated frame header: skipped, link keeps working.
    c.stream
        .write_all(b"\x00\xffhello garbage\xfe\x01\x02")
        .unwrap();
    let mut raw = mavlink::MAVLinkV2MessageRaw::new();
    raw.serialize_message(
        MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 9,
        },
        &MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()),
    );
    let mut bad = raw.raw_bytes().to_vec();
    let n = bad.len();
    bad[n - 1] ^= 0x5a;
    c.stream.write_all(&bad).unwrap();
    // an unknown message id (0xABCDE) with a plausible frame
    c.stream
        .write_all(&[
            0xfd, 2, 0, 0, 1, 255, 190, 0xde, 0xbc, 0x0a, 1, 2, 0x11, 0x22,
        ])
        .unwrap();

    // A second client that vanishes in the middle of a frame.
    {
        let mut c2 = TcpStream::connect(addr).unwrap();
        c2.write_all(&raw.raw_bytes()[..7]).unwrap();
    }

    assert_eq!(
        c.command(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 32.0, 50_000.0),
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert_eq!(
        c.command(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, mode::GUIDED_NOGPS as f32),
        MavResult::MAV_RESULT_ACCEPTED
    );
    let hb = c.wait(3.0, |m| match m {
        MavMessage::HEARTBEAT(h) if h.custom_mode == mode::GUIDED_NOGPS => Some(h.clone()),
        _ => None,
    });
    assert!(hb.is_some(), "heartbeat shows GUIDED_NOGPS");
    assert_eq!(
        c.command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0),
        MavResult::MAV_RESULT_ACCEPTED
    );

    let (z0, _) = c.fly(0.5, 0.5, 0);
    let (z1, vz1) = c.fly(4.0, 0.8, 0);
    assert!(z0 - z1 > 2.0, "climbed from {z0} to {z1}");
    assert!((vz1 + 1.5).abs() < 0.3, "climb rate {vz1} for thrust 0.8");

    // Mixed rate bits with thrust 0.0: if accepted it would descend at 1.5 m/s; ignored, the
    // previous target (climb 1.5 m/s) keeps going (GUID_TIMEOUT is 3 s of sim time).
    let (z2, vz2) = c.fly(1.5, 0.0, 0b001);
    assert!(vz2 < -1.0, "mixed rate bits must be ignored: vz {vz2}");
    assert!(z2 < z1, "still climbing: {z1} -> {z2}");

    // Still alive and answering after all that.
    assert_eq!(
        c.command(MavCmd::MAV_CMD_REQUEST_MESSAGE, 2.0, 0.0),
        MavResult::MAV_RESULT_ACCEPTED
    );
    stop.store(true, Ordering::Relaxed);
    sim.join().expect("sim thread did not panic");
}
