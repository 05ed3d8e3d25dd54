#![allow(deprecated)]
use super::*;
use mavlink::dialects::ardupilotmega::MavParamType;
use mavlink::dialects::ardupilotmega::{
    MavCmd, MavDataStream, MavModeFlag, MavResult, MavState, COMMAND_LONG_DATA,
    PARAM_REQUEST_LIST_DATA, PARAM_REQUEST_READ_DATA, PARAM_SET_DATA, REQUEST_DATA_STREAM_DATA,
    SET_MODE_DATA,
};
use nalgebra::UnitQuaternion;

const DT: f64 = 1.0 / PHYSICS_HZ;
const GCS: MavHeader = MavHeader {
    system_id: 255,
    component_id: 190,
    sequence: 0,
};

struct Sim {
    fc: FlightStack,
    t: f64,
    out: Vec<MavMessage>,
}

impl Sim {
    fn new() -> Self {
        Self {
            fc: FlightStack::new(1, Vector3::new(0.0, 0.0, 0.0), 0.0, 0.0),
            t: 0.0,
            out: Vec::new(),
        }
    }
    fn run(&mut self, seconds: f64) {
        for _ in 0..(seconds * PHYSICS_HZ).round() as usize {
            self.t += DT;
            self.fc.step(DT, &FlatGround::default(), self.t);
            self.out.extend(self.fc.drain_outgoing());
        }
    }
    fn send(&mut self, m: MavMessage) {
        self.fc.handle(&GCS, &m, self.t);
        self.out.extend(self.fc.drain_outgoing());
    }
    fn cmd(&mut self, command: MavCmd, p: [f32; 7]) -> MavResult {
        self.out.clear();
        self.send(MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            param5: p[4],
            param6: p[5],
            param7: p[6],
            command,
            target_system: 1,
            target_component: 1,
            confirmation: 0,
        }));
        self.out
            .iter()
            .find_map(|m| match m {
                MavMessage::COMMAND_ACK(a) if a.command == command => Some(a.result),
                _ => None,
            })
            .expect("COMMAND_ACK")
    }
    fn set_mode(&mut self, m: u32) -> MavResult {
        self.cmd(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [1.0, m as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
    }
    fn arm(&mut self, arm: bool, p2: f32) -> MavResult {
        self.cmd(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [if arm { 1.0 } else { 0.0 }, p2, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
    }
    fn texts(&self) -> Vec<String> {
        self.out
            .iter()
            .filter_map(|m| match m {
                MavMessage::STATUSTEXT(s) => s.text.to_str().ok().map(|s| s.to_string()),
                _ => None,
            })
            .collect()
    }
    fn count(&self, name: &str) -> usize {
        self.out
            .iter()
            .filter(|m| mavlink::Message::message_name(*m) == name)
            .count()
    }
    fn alt(&self) -> f64 {
        -self.fc.state().pos_ned.z
    }
}

fn att_target(q: [f32; 4], rates: [f32; 3], thrust: f32, mask: u8) -> MavMessage {
    MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
        time_boot_ms: 1234,
        q,
        body_roll_rate: rates[0],
        body_pitch_rate: rates[1],
        body_yaw_rate: rates[2],
        thrust,
        target_system: 1,
        target_component: 1,
        type_mask: AttitudeTargetTypemask::from_bits_retain(mask),
    })
}

fn q_euler(r: f64, p: f64, y: f64) -> [f32; 4] {
    let q = UnitQuaternion::from_euler_angles(r, p, y);
    [q.w as f32, q.i as f32, q.j as f32, q.k as f32]
}

const LEVEL: [f32; 4] = [1.0, 0.0, 0.0, 0.0];

fn flying_guided_nogps() -> Sim {
    let mut s = Sim::new();
    assert_eq!(
        s.set_mode(mode::GUIDED_NOGPS),
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert_eq!(s.arm(true, 0.0), MavResult::MAV_RESULT_ACCEPTED);
    for _ in 0..40 {
        s.send(att_target(LEVEL, [0.0; 3], 1.0, 0));
        s.run(0.1);
    }
    assert!(s.alt() > 5.0, "alt {}", s.alt());
    s
}

#[test]
fn heartbeat_at_1hz_with_arducopter_fields() {
    let mut s = Sim::new();
    s.run(3.0);
    let hbs: Vec<_> = s
        .out
        .iter()
        .filter_map(|m| {
            if let MavMessage::HEARTBEAT(h) = m {
                Some(h.clone())
            } else {
                None
            }
        })
        .collect();
    assert!((3..=4).contains(&hbs.len()), "{}", hbs.len());
    let h = hbs[0].clone();
    assert_eq!(h.custom_mode, mode::STABILIZE);
    assert!(h
        .base_mode
        .contains(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED));
    assert!(!h
        .base_mode
        .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED));
    assert_eq!(h.system_status, MavState::MAV_STATE_STANDBY);
    // telemetry is off by default
    assert_eq!(
        s.count("ATTITUDE") + s.count("LOCAL_POSITION_NED") + s.count("SYS_STATUS"),
        0
    );
    s.set_mode(mode::GUIDED_NOGPS);
    s.arm(true, 0.0);
    s.out.clear();
    s.run(1.01);
    let MavMessage::HEARTBEAT(h) = s.fc.heartbeat() else {
        unreachable!()
    };
    assert_eq!(h.custom_mode, 20);
    assert!(h
        .base_mode
        .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED));
    assert_eq!(h.system_status, MavState::MAV_STATE_ACTIVE);
    s.fc.set_failsafe(true);
    let MavMessage::HEARTBEAT(h) = s.fc.heartbeat() else {
        unreachable!()
    };
    assert_eq!(h.system_status, MavState::MAV_STATE_CRITICAL);
}

#[test]
fn modes_via_command_and_set_mode() {
    let mut s = Sim::new();
    for m in [
        mode::ALT_HOLD,
        mode::GUIDED,
        mode::LAND,
        mode::GUIDED_NOGPS,
        mode::STABILIZE,
    ] {
        assert_eq!(s.set_mode(m), MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(s.fc.mode(), m);
    }
    assert_eq!(s.set_mode(17), MavResult::MAV_RESULT_FAILED);
    assert!(s.texts().iter().any(|t| t == "No such mode 17"));
    // base mode without CUSTOM_MODE_ENABLED is denied
    assert_eq!(
        s.cmd(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [0.0, 4.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        ),
        MavResult::MAV_RESULT_DENIED
    );
    s.send(MavMessage::SET_MODE(SET_MODE_DATA {
        custom_mode: 2,
        target_system: 1,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    }));
    assert_eq!(s.fc.mode(), mode::ALT_HOLD);
    // addressed to another system: ignored
    s.send(MavMessage::SET_MODE(SET_MODE_DATA {
        custom_mode: 4,
        target_system: 7,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    }));
    assert_eq!(s.fc.mode(), mode::ALT_HOLD);
    assert_eq!(s.fc.stats().rx_not_for_us, 1);
}

/// Issue 16: ArduCopter sends a heartbeat at once on a mode change (measured on its SITL: 2-7 ms
/// after DO_SET_MODE); ours waited for the 1 Hz beat, so a takeover was seen up to 1 s late.
#[test]
fn a_mode_change_sends_a_heartbeat_at_once() {
    let mut s = Sim::new();
    s.run(0.1);
    for (m, how) in [(mode::GUIDED_NOGPS, "command"), (mode::ALT_HOLD, "SET_MODE")] {
        s.out.clear();
        if how == "command" {
            assert_eq!(s.set_mode(m), MavResult::MAV_RESULT_ACCEPTED);
        } else {
            s.send(MavMessage::SET_MODE(SET_MODE_DATA {
                custom_mode: m,
                target_system: 1,
                base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            }));
        }
        let beat = s.out.iter().position(|x| matches!(x, MavMessage::HEARTBEAT(h) if h.custom_mode == m));
        assert!(beat.is_some(), "{how}: heartbeat with the new mode in the same answer");
        // After the COMMAND_ACK, as ArduCopter sends them.
        let ack = s.out.iter().position(|x| matches!(x, MavMessage::COMMAND_ACK(_)));
        if let Some(a) = ack {
            assert!(a < beat.unwrap(), "ACK first");
        }
    }
    // The same mode again: no extra heartbeat.
    s.out.clear();
    s.set_mode(mode::ALT_HOLD);
    assert_eq!(s.count("HEARTBEAT"), 0);
}

#[test]
fn before_the_estimate_is_ready_there_is_no_local_position_and_no_arming() {
    let mut s = Sim::new();
    s.fc.set_param("SIM_EKF_READY_S", 5.0).unwrap();
    s.set_mode(mode::GUIDED_NOGPS);
    assert!(s.fc.telemetry_message(32).is_none(), "no LOCAL_POSITION_NED at boot");
    assert!(s.fc.telemetry_message(33).is_some(), "GLOBAL_POSITION_INT (relative_alt) still comes");
    assert_eq!(s.arm(true, 0.0), MavResult::MAV_RESULT_FAILED);
    assert!(s.texts().iter().any(|t| t == "Arm: Need Position Estimate"), "{:?}", s.texts());
    s.run(5.1);
    assert!(s.fc.estimate_ready() && s.fc.telemetry_message(32).is_some());
    assert_eq!(s.arm(true, 0.0), MavResult::MAV_RESULT_ACCEPTED);
}

#[test]
fn arming_rules_follow_arducopter() {
    let mut s = Sim::new();
    s.set_mode(mode::LAND);
    assert_eq!(s.arm(true, 0.0), MavResult::MAV_RESULT_FAILED);
    assert!(
        s.texts().iter().any(|t| t == "Arm: Mode not armable"),
        "{:?}",
        s.texts()
    );
    assert!(!s.fc.armed());
    assert_eq!(
        s.arm(true, MAGIC_FORCE_ARM_F),
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert!(s.fc.armed());
    assert_eq!(s.arm(false, 0.0), MavResult::MAV_RESULT_ACCEPTED);
    let mut s = flying_guided_nogps();
    assert_eq!(
        s.arm(true, 0.0),
        MavResult::MAV_RESULT_ACCEPTED,
        "already armed is success"
    );
    assert_eq!(
        s.arm(false, 0.0),
        MavResult::MAV_RESULT_FAILED,
        "no disarm in flight"
    );
    assert!(s.fc.armed());
    assert_eq!(
        s.arm(false, MAGIC_FORCE_DISARM_F),
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert!(!s.fc.armed());
    assert_eq!(
        s.cmd(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        ),
        MavResult::MAV_RESULT_UNSUPPORTED
    );
}

const MAGIC_FORCE_ARM_F: f32 = stack::MAGIC_FORCE_ARM;
const MAGIC_FORCE_DISARM_F: f32 = stack::MAGIC_FORCE_DISARM;

#[test]
fn set_attitude_target_validation() {
    let mut s = Sim::new();
    s.send(att_target(LEVEL, [0.0; 3], 0.8, 0));
    assert_eq!(s.fc.last_setpoint_reject(), Some(SetpointReject::WrongMode));
    s.set_mode(mode::GUIDED_NOGPS);
    s.send(att_target(LEVEL, [0.0; 3], 0.8, 0b001));
    assert_eq!(
        s.fc.last_setpoint_reject(),
        Some(SetpointReject::MixedRateBits)
    );
    s.send(att_target(LEVEL, [0.0; 3], 0.8, 0b110));
    assert_eq!(
        s.fc.last_setpoint_reject(),
        Some(SetpointReject::MixedRateBits)
    );
    s.send(att_target(LEVEL, [0.0; 3], 0.8, 64));
    assert_eq!(
        s.fc.last_setpoint_reject(),
        Some(SetpointReject::ThrottleIgnored)
    );
    s.send(att_target([1.0, 0.0, 0.0, 0.01], [0.0; 3], 0.8, 0)); // |q|^2 - 1 = 1e-4: accepted
    assert_eq!(s.fc.last_setpoint_reject(), None);
    s.send(att_target([1.0, 0.0, 0.0, 0.05], [0.0; 3], 0.8, 0)); // 2.5e-3: rejected
    assert_eq!(
        s.fc.last_setpoint_reject(),
        Some(SetpointReject::BadQuaternion)
    );
    s.send(att_target([f32::NAN, 0.0, 0.0, 0.0], [0.0; 3], 0.8, 0));
    assert_eq!(s.fc.last_setpoint_reject(), Some(SetpointReject::NotFinite));
    s.send(att_target(LEVEL, [0.0; 3], f32::INFINITY, 0));
    assert_eq!(s.fc.last_setpoint_reject(), Some(SetpointReject::NotFinite));
    // ATTITUDE_IGNORE ignores a bad quaternion (rate control)
    s.send(att_target([0.0; 4], [0.0; 3], 0.5, 128));
    assert_eq!(s.fc.last_setpoint_reject(), None);
    s.send(att_target(LEVEL, [0.0; 3], 0.5, 7));
    assert_eq!(s.fc.last_setpoint_reject(), None);
    assert_eq!(s.fc.last_setpoint_time_boot_ms(), Some(1234));
    assert_eq!(s.fc.stats().setpoints_accepted, 3);
    assert_eq!(s.fc.stats().setpoints_rejected, 7);
}

#[test]
fn thrust_is_climb_rate_by_default() {
    let s = Sim::new();
    assert_eq!(s.fc.thrust_to_climb_mps(0.5), 0.0);
    assert!((s.fc.thrust_to_climb_mps(1.0) - 2.5).abs() < 1e-9);
    assert!((s.fc.thrust_to_climb_mps(0.0) + 1.5).abs() < 1e-9);
    assert!((s.fc.thrust_to_climb_mps(0.8) - 1.5).abs() < 1e-6);
    assert!((s.fc.thrust_to_climb_mps(0.25) + 0.75).abs() < 1e-9);

    let mut s = flying_guided_nogps();
    for thrust in [0.8f32, 0.5, 0.2] {
        for _ in 0..30 {
            s.send(att_target(LEVEL, [0.0; 3], thrust, 0));
            s.run(0.1);
        }
        let climb = -s.fc.state().vel_ned.z;
        let want = s.fc.thrust_to_climb_mps(thrust as f64);
        assert!(
            (climb - want).abs() < 0.1,
            "thrust {thrust}: climb {climb} want {want}"
        );
    }
}

#[test]
fn raw_thrust_with_guid_options_bit_3() {
    let mut s = flying_guided_nogps();
    s.send(MavMessage::PARAM_SET(PARAM_SET_DATA {
        param_value: 8.0,
        target_system: 1,
        target_component: 1,
        param_id: "GUID_OPTIONS".into(),
        param_type: MavParamType::MAV_PARAM_TYPE_INT32,
    }));
    assert_eq!(s.fc.param("GUID_OPTIONS"), Some(8.0));
    // hover thrust holds roughly; 0.8 raw thrust accelerates far beyond 2.5 m/s
    let hover = s.fc.vehicle().hover_thrust() as f32;
    for _ in 0..10 {
        s.send(att_target(LEVEL, [0.0; 3], hover, 0));
        s.run(0.1);
    }
    let vz0 = s.fc.state().vel_ned.z;
    for _ in 0..20 {
        s.send(att_target(LEVEL, [0.0; 3], 0.8, 0));
        s.run(0.1);
    }
    let climb = -s.fc.state().vel_ned.z;
    assert!(climb > 6.0 && climb + vz0 > 5.0, "raw thrust climb {climb}");
}

#[test]
fn yaw_rate_integrates_target_between_messages() {
    let mut s = flying_guided_nogps();
    s.send(att_target(LEVEL, [0.0; 3], 0.5, 0));
    s.run(1.0);
    s.send(att_target(LEVEL, [0.0, 0.0, 0.5], 0.5, 0));
    s.run(2.0);
    let yaw = s.fc.state().euler_rad().2;
    assert!((yaw - 1.0).abs() < 0.1, "yaw {yaw}");
    // rate control (ATTITUDE_IGNORE): body rate followed
    s.send(att_target(LEVEL, [0.0, 0.0, -0.3], 0.5, 128));
    s.run(1.0);
    assert!((s.fc.state().rates_body_rads.z + 0.3).abs() < 0.03);
}

#[test]
fn guided_timeout_levels_and_holds_altitude_in_same_mode() {
    let mut s = flying_guided_nogps();
    let yaw = 0.7;
    s.send(att_target(
        q_euler(10f64.to_radians(), 0.0, yaw),
        [0.0; 3],
        0.9,
        0,
    ));
    s.run(2.9);
    assert!(!s.fc.guided_timed_out());
    assert!(s.fc.state().euler_rad().0 > 8f64.to_radians());
    assert!(-s.fc.state().vel_ned.z > 1.5);
    s.run(0.2);
    assert!(s.fc.guided_timed_out());
    s.run(3.0);
    let alt0 = s.alt();
    s.run(2.0);
    let (r, p, y) = s.fc.state().euler_rad();
    assert!(r.abs() < 0.01 && p.abs() < 0.01, "level {r} {p}");
    assert!((y - yaw).abs() < 0.02, "yaw kept {y}");
    assert!(
        (s.alt() - alt0).abs() < 0.1,
        "altitude held {} -> {}",
        alt0,
        s.alt()
    );
    assert_eq!(s.fc.mode(), mode::GUIDED_NOGPS);
    assert!(s.fc.armed());
}

#[test]
fn takeoff_needs_positive_climb_and_auto_disarm_after_delay() {
    let mut s = Sim::new();
    s.set_mode(mode::GUIDED_NOGPS);
    s.arm(true, 0.0);
    for _ in 0..20 {
        s.send(att_target(LEVEL, [0.0; 3], 0.5, 0));
        s.run(0.1);
    }
    assert!(
        s.fc.state().landed && s.alt().abs() < 1e-9,
        "0.5 keeps it on the ground"
    );
    s.run(8.5);
    assert!(!s.fc.armed(), "auto-disarm after DISARM_DELAY");
    assert!(s.texts().iter().any(|t| t == "Disarming motors"));
    s.arm(true, 0.0);
    s.send(att_target(LEVEL, [0.0; 3], 0.7, 0));
    s.run(1.0);
    assert!(
        !s.fc.state().landed && s.alt() > 0.2,
        "takes off: alt {}",
        s.alt()
    );
    s.run(15.0); // timed out -> hovers, armed
    assert!(s.fc.armed() && s.alt() > 1.0);
}

#[test]
fn land_mode_descends_and_disarms() {
    let mut s = flying_guided_nogps();
    assert_eq!(s.set_mode(mode::LAND), MavResult::MAV_RESULT_ACCEPTED);
    s.run(3.0);
    let v = s.fc.state().vel_ned.z;
    assert!(
        (v - 0.5).abs() < 0.05,
        "LAND_SPEED descent below LAND_ALT_LOW: {v}"
    );
    s.run(30.0);
    assert!(s.fc.state().landed);
    assert!(!s.fc.armed());
}

#[test]
fn telemetry_streams_on_request() {
    let mut s = Sim::new();
    assert_eq!(
        s.cmd(
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            [32.0, 100_000.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        ),
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert_eq!(
        s.cmd(
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            [30.0, 50_000.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        ),
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert_eq!(
        s.cmd(
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            [999.0, 50_000.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        ),
        MavResult::MAV_RESULT_FAILED
    );
    s.out.clear();
    s.run(2.0);
    let lp = s.count("LOCAL_POSITION_NED");
    let at = s.count("ATTITUDE");
    assert!((20..=21).contains(&lp), "{lp}");
    assert!((40..=41).contains(&at), "{at}");
    s.cmd(
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        [32.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    );
    s.out.clear();
    s.run(1.0);
    assert_eq!(s.count("LOCAL_POSITION_NED"), 0);
    s.send(MavMessage::REQUEST_DATA_STREAM(REQUEST_DATA_STREAM_DATA {
        req_message_rate: 4,
        target_system: 1,
        target_component: 1,
        req_stream_id: MavDataStream::MAV_DATA_STREAM_POSITION,
        start_stop: 1,
    }));
    s.out.clear();
    s.run(1.0);
    assert!((4..=5).contains(&s.count("GLOBAL_POSITION_INT")));
    assert_eq!(
        s.cmd(
            MavCmd::MAV_CMD_REQUEST_MESSAGE,
            [2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        ),
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert_eq!(s.count("SYSTEM_TIME"), 1);
    let gp = s.fc.telemetry_message(33).unwrap();
    let MavMessage::GLOBAL_POSITION_INT(g) = gp else {
        unreachable!()
    };
    assert_eq!(g.lat, (stack::HOME_LAT_DEG * 1e7).round() as i32);
    assert_eq!(g.relative_alt, 0);
}

#[test]
fn parameters_over_mavlink() {
    let mut s = Sim::new();
    s.send(MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
        target_system: 1,
        target_component: 1,
    }));
    let n = s.fc.params().len();
    assert_eq!(s.count("PARAM_VALUE"), n);
    s.out.clear();
    s.send(MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
        param_index: -1,
        target_system: 1,
        target_component: 0,
        param_id: "WPNAV_SPEED_UP".into(),
    }));
    let v = s
        .out
        .iter()
        .find_map(|m| {
            if let MavMessage::PARAM_VALUE(p) = m {
                Some(p.clone())
            } else {
                None
            }
        })
        .unwrap();
    assert_eq!(v.param_id.to_str().unwrap(), "WPNAV_SPEED_UP");
    assert_eq!(v.param_value, 250.0);
    assert_eq!(v.param_count as usize, n);
    s.out.clear();
    s.send(MavMessage::PARAM_SET(PARAM_SET_DATA {
        param_value: 500.0,
        target_system: 1,
        target_component: 1,
        param_id: "WPNAV_SPEED_UP".into(),
        param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
    }));
    assert_eq!(s.count("PARAM_VALUE"), 1);
    assert!((s.fc.thrust_to_climb_mps(1.0) - 5.0).abs() < 1e-9);
    s.out.clear();
    s.send(MavMessage::PARAM_SET(PARAM_SET_DATA {
        param_value: 1.0,
        target_system: 1,
        target_component: 1,
        param_id: "NO_SUCH_PARAM".into(),
        param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
    }));
    assert_eq!(s.count("PARAM_VALUE"), 0);
}

#[test]
fn sim_faults_link_drop_and_wind() {
    let mut s = flying_guided_nogps();
    s.fc.set_param("SIM_LINK_DROP", 1.0).unwrap();
    s.out.clear();
    s.run(2.0);
    assert_eq!(s.count("HEARTBEAT"), 0);
    let before = s.fc.stats().setpoints_accepted;
    s.send(att_target(LEVEL, [0.0; 3], 0.5, 0));
    assert_eq!(s.fc.stats().setpoints_accepted, before);
    s.fc.set_param("SIM_LINK_DROP", 0.0).unwrap();
    s.fc.set_param("SIM_WIND_SPD", 5.0).unwrap();
    s.fc.set_param("SIM_WIND_DIR", 0.0).unwrap(); // from the north: pushes south
    let x0 = s.fc.state().pos_ned.x;
    for _ in 0..30 {
        s.send(att_target(LEVEL, [0.0; 3], 0.5, 0));
        s.run(0.1);
    }
    assert!(
        s.fc.state().pos_ned.x < x0 - 1.0,
        "wind drift {}",
        s.fc.state().pos_ned.x - x0
    );
}

#[test]
fn deterministic_for_same_inputs() {
    let run = || {
        let mut s = flying_guided_nogps();
        s.fc.set_param("SIM_LINK_DROP", 0.3).unwrap();
        for i in 0..50 {
            s.send(att_target(
                q_euler(0.1, -0.05, i as f64 * 0.01),
                [0.0, 0.0, 0.2],
                0.6,
                0,
            ));
            s.run(0.05);
        }
        (s.fc.state().pos_ned, s.out.len())
    };
    assert_eq!(run(), run());
}

#[test]
fn bench_physics_runs() {
    let rate = bench_physics(30.0);
    eprintln!("bench_physics: {rate:.0} simulated s per wall s (informational, not asserted)");
    assert!(rate.is_finite() && rate > 0.0);
}

#[test]
fn power_off_stops_the_motors_in_flight_and_reboot_comes_back_disarmed_with_a_new_boot_time() {
    let mut s = flying_guided_nogps();
    assert!(s.fc.armed() && s.fc.mode() == mode::GUIDED_NOGPS);
    let z0 = s.fc.state().pos_ned.z;
    s.fc.power_off();
    assert!(!s.fc.armed());
    // It was climbing: up a little, then down (1.5 s unpowered: about 7 m).
    s.run(1.5);
    assert!(s.fc.state().pos_ned.z > z0 + 4.0, "unpowered, the vehicle falls: z {z0} -> {}", s.fc.state().pos_ned.z);
    let before_ms = FlightStack::time_boot_ms(s.t);
    s.fc.reboot();
    s.out.clear();
    s.run(1.2);
    assert!(!s.fc.armed());
    assert_eq!(s.fc.mode(), mode::STABILIZE);
    assert!((s.fc.boot_s() - (s.t - 1.2)).abs() < 1e-9);
    // Heartbeats again (the first at once), and the clock counts from the new boot.
    assert!(s.out.iter().filter(|m| matches!(m, MavMessage::HEARTBEAT(_))).count() >= 2);
    let t_ms = match s.fc.telemetry_message(2) {
        Some(MavMessage::SYSTEM_TIME(t)) => t.time_boot_ms,
        other => panic!("{other:?}"),
    };
    assert!(t_ms <= 1_300 && t_ms < before_ms, "time_boot_ms {t_ms} after the reboot (was {before_ms})");
}
