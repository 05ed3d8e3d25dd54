#![allow(deprecated)]
// SET_MODE and REQUEST_DATA_STREAM are deprecated in MAVLink but ArduPilot (and pymavlink) still use them
//! [`FlightStack`]: a synchronous ArduCopter-like flight stack. It owns the [`Quadrotor`], reacts
//! to MAVLink messages ([`FlightStack::handle`]), runs modes, control and physics
//! ([`FlightStack::step`]) and queues its replies and telemetry ([`FlightStack::drain_outgoing`]).
//! No threads, no sockets, no wall clock: the caller owns time, so runs are deterministic.

use std::collections::BTreeMap;

use mavlink::dialects::ardupilotmega::{
    AttitudeTargetTypemask, MavAutopilot, MavCmd, MavDataStream, MavMessage, MavModeFlag,
    MavResult, MavSeverity, MavState, MavSysStatusSensor, MavType, ATTITUDE_DATA, COMMAND_ACK_DATA,
    COMMAND_LONG_DATA, GLOBAL_POSITION_INT_DATA, HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA,
    MESSAGE_INTERVAL_DATA, PARAM_VALUE_DATA, SET_ATTITUDE_TARGET_DATA, STATUSTEXT_DATA,
    SYSTEM_TIME_DATA, SYS_STATUS_DATA, VFR_HUD_DATA,
};
use mavlink::MavHeader;
use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::params::ParamTable;
use crate::vehicle::{
    AttitudeTarget, QuadParams, Quadrotor, Terrain, VehicleState, VerticalCommand, PHYSICS_HZ,
};

/// ArduCopter flight-mode numbers (HEARTBEAT custom_mode) this stack implements.
pub mod mode {
    /// Self-levelling, pilot throttle (no RC here: throttle stick at minimum).
    pub const STABILIZE: u32 = 0;
    /// Self-levelling, altitude held (sticks centred).
    pub const ALT_HOLD: u32 = 2;
    /// Guided; here it accepts SET_ATTITUDE_TARGET like GUIDED_NOGPS (no position targets).
    pub const GUIDED: u32 = 4;
    /// Descend at LAND_SPEED and disarm on touchdown.
    pub const LAND: u32 = 9;
    /// Guided without GPS: attitude + climb-rate/thrust targets from SET_ATTITUDE_TARGET.
    pub const GUIDED_NOGPS: u32 = 20;

    /// Name of a mode number, if implemented.
    pub fn name(mode: u32) -> Option<&'static str> {
        match mode {
            STABILIZE => Some("STABILIZE"),
            ALT_HOLD => Some("ALT_HOLD"),
            GUIDED => Some("GUIDED"),
            LAND => Some("LAND"),
            GUIDED_NOGPS => Some("GUIDED_NOGPS"),
            _ => None,
        }
    }
}

/// Battery voltage at rest (SYS_STATUS; the arming check's reference), V.
pub const RESTING_BATTERY_V: f64 = 12.6;

/// COMPONENT_ARM_DISARM param2 that skips arming checks (ArduPilot).
pub const MAGIC_FORCE_ARM: f32 = 2989.0;
/// COMPONENT_ARM_DISARM param2 that disarms even in flight (ArduPilot).
pub const MAGIC_FORCE_DISARM: f32 = 21196.0;
/// Fake home: ArduPilot SITL's default location (CMAC), placed at the world origin.
pub const HOME_LAT_DEG: f64 = -35.363261;
/// Fake home longitude (deg).
pub const HOME_LON_DEG: f64 = 149.165230;
/// AMSL altitude of world elevation 0 (m).
pub const HOME_ALT_AMSL_M: f64 = 584.0;
/// SYSTEM_TIME.time_unix_usec at boot (fixed, so runs are deterministic): 2024-01-01T00:00:00Z.
pub const BOOT_UNIX_US: u64 = 1_704_067_200_000_000;
/// ArduCopter's land detector needs this long on the ground (s).
pub const LAND_DETECT_S: f64 = 1.0;
/// Our component id (autopilot).
pub const COMPONENT_ID: u8 = 1;

const EARTH_RADIUS_M: f64 = 6_378_137.0;
const GUID_OPTION_THRUST: u32 = 8;

/// Message ids this stack can stream or send on request.
pub const STREAMABLE_IDS: [u32; 7] = [0, 1, 2, 30, 32, 33, 74];

#[derive(Debug, Clone, Copy, PartialEq)]
enum GuidedVertical {
    Climb(f64),
    Thrust(f64),
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct GuidedTarget {
    /// None: body-rate control.
    q: Option<UnitQuaternion<f64>>,
    ang_vel_body_rads: Vector3<f64>,
    vertical: GuidedVertical,
    update_time_s: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Stream {
    interval_s: f64,
    next_due_s: f64,
}

/// Counters for what came in over MAVLink.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LinkStats {
    /// Messages handed to [`FlightStack::handle`].
    pub rx_messages: u64,
    /// Dropped by SIM_LINK_DROP (incoming).
    pub rx_dropped: u64,
    /// Addressed to another system/component.
    pub rx_not_for_us: u64,
    /// Accepted SET_ATTITUDE_TARGET messages.
    pub setpoints_accepted: u64,
    /// Rejected SET_ATTITUDE_TARGET messages (wrong mode, bad quaternion, mask, non-finite).
    pub setpoints_rejected: u64,
    /// Outgoing messages dropped by SIM_LINK_DROP.
    pub tx_dropped: u64,
}

/// Why a SET_ATTITUDE_TARGET was not taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SetpointReject {
    /// Not in GUIDED or GUIDED_NOGPS.
    WrongMode,
    /// THROTTLE_IGNORE set.
    ThrottleIgnored,
    /// Quaternion not unit length within 1e-3.
    BadQuaternion,
    /// Some but not all body-rate ignore bits set.
    MixedRateBits,
    /// NaN or infinite field.
    NotFinite,
}

/// The ArduCopter-like flight stack. See the module docs.
#[derive(Debug, Clone)]
pub struct FlightStack {
    sysid: u8,
    quad: Quadrotor,
    mode: u32,
    armed: bool,
    failsafe: bool,
    params: ParamTable,
    guided: GuidedTarget,
    guided_timed_out: bool,
    hold_yaw_rad: f64,
    streams: BTreeMap<u32, Stream>,
    next_heartbeat_s: f64,
    outgoing: Vec<MavMessage>,
    /// A SETUP_SIGNING key accepted (disarmed), for the transport to apply.
    signing_key_request: Option<[u8; 32]>,
    /// The mode changed: a heartbeat goes out after the message's answer (like ArduCopter).
    mode_heartbeat_due: bool,
    rng: ChaCha8Rng,
    now_s: f64,
    /// Sim time of the last boot ([`Self::reboot`]); `time_boot_ms` counts from it.
    boot_s: f64,
    physics_accum_s: f64,
    landed_since_s: Option<f64>,
    auto_disarm_begin_s: f64,
    last_setpoint_time_boot_ms: Option<u32>,
    last_reject: Option<SetpointReject>,
    home_ned: Vector3<f64>,
    stats: LinkStats,
}

impl FlightStack {
    /// New flight stack, disarmed in STABILIZE, with the default airframe and seed 0.
    /// If `initial_pos_ned` is at or below the ground (`z >= -ground_height_m`) the vehicle is put
    /// on the ground, landed; otherwise it starts in the air (see [`Self::start_airborne`]).
    pub fn new(
        sysid: u8,
        initial_pos_ned: Vector3<f64>,
        initial_yaw_rad: f64,
        ground_height_m: f64,
    ) -> Self {
        Self::with_params(
            sysid,
            initial_pos_ned,
            initial_yaw_rad,
            ground_height_m,
            QuadParams::default(),
            0,
        )
        .expect("default vehicle parameters are valid")
    }

    /// Like [`Self::new`] with explicit vehicle parameters and a seed for the SIM_* faults.
    pub fn with_params(
        sysid: u8,
        initial_pos_ned: Vector3<f64>,
        initial_yaw_rad: f64,
        ground_height_m: f64,
        params: QuadParams,
        seed: u64,
    ) -> Result<Self, crate::vehicle::VehicleError> {
        let mut pos = initial_pos_ned;
        let on_ground = pos.z >= -ground_height_m;
        if on_ground {
            pos.z = -ground_height_m;
        }
        let mut quad = Quadrotor::new(params, pos, initial_yaw_rad)?;
        quad.state.landed = on_ground;
        let mut table = ParamTable::default();
        let _ = table.set("SYSID_THISMAV", sysid as f32);
        let _ = table.set(
            "ANGLE_MAX",
            (params.control.angle_max_rad.to_degrees() * 100.0) as f32,
        );
        let _ = table.set("MOT_THST_HOVER", quad.hover_thrust() as f32);
        Ok(Self {
            sysid,
            quad,
            mode: mode::STABILIZE,
            armed: false,
            failsafe: false,
            params: table,
            guided: GuidedTarget {
                q: Some(UnitQuaternion::from_euler_angles(0.0, 0.0, initial_yaw_rad)),
                ang_vel_body_rads: Vector3::zeros(),
                vertical: GuidedVertical::Climb(0.0),
                update_time_s: 0.0,
            },
            guided_timed_out: false,
            hold_yaw_rad: initial_yaw_rad,
            streams: BTreeMap::new(),
            next_heartbeat_s: 0.0,
            outgoing: Vec::new(),
            signing_key_request: None,
            mode_heartbeat_due: false,
            rng: ChaCha8Rng::seed_from_u64(seed),
            now_s: 0.0,
            boot_s: 0.0,
            physics_accum_s: 0.0,
            landed_since_s: if on_ground {
                Some(f64::NEG_INFINITY)
            } else {
                None
            },
            auto_disarm_begin_s: 0.0,
            last_setpoint_time_boot_ms: None,
            last_reject: None,
            home_ned: pos,
            stats: LinkStats::default(),
        })
    }

    /// Start already flying: armed, GUIDED_NOGPS, hovering level at the current position and yaw,
    /// guided target "hold" stamped `now_s` (so GUID_TIMEOUT runs from here).
    pub fn start_airborne(&mut self, now_s: f64) {
        self.quad.set_hovering();
        self.armed = true;
        self.mode = mode::GUIDED_NOGPS;
        self.landed_since_s = None;
        self.now_s = now_s;
        self.init_guided(now_s);
    }

    // ----------------------------------------------------------------------------- accessors

    /// Vehicle state.
    pub fn state(&self) -> &VehicleState {
        &self.quad.state
    }
    /// The vehicle (read only).
    pub fn vehicle(&self) -> &Quadrotor {
        &self.quad
    }
    /// The vehicle, for the runtime (e.g. to put it back after a reset).
    pub fn vehicle_mut(&mut self) -> &mut Quadrotor {
        &mut self.quad
    }
    /// Current flight mode (ArduCopter number).
    pub fn mode(&self) -> u32 {
        self.mode
    }
    /// Motors armed.
    pub fn armed(&self) -> bool {
        self.armed
    }
    /// Our MAVLink system id.
    pub fn sysid(&self) -> u8 {
        self.sysid
    }
    /// ArduCopter's land_complete: on the ground for at least [`LAND_DETECT_S`].
    pub fn land_complete(&self) -> bool {
        matches!(self.landed_since_s, Some(t) if self.now_s - t >= LAND_DETECT_S)
    }
    /// time_boot_ms of the last accepted SET_ATTITUDE_TARGET (lockstep handshake).
    pub fn last_setpoint_time_boot_ms(&self) -> Option<u32> {
        self.last_setpoint_time_boot_ms
    }
    /// Why the last rejected SET_ATTITUDE_TARGET was rejected.
    pub fn last_setpoint_reject(&self) -> Option<SetpointReject> {
        self.last_reject
    }
    /// True after GUID_TIMEOUT passed without a new target (until the next one).
    pub fn guided_timed_out(&self) -> bool {
        self.guided_timed_out
    }
    /// Link counters.
    pub fn stats(&self) -> LinkStats {
        self.stats
    }
    /// Parameter value by name.
    pub fn param(&self, name: &str) -> Option<f32> {
        self.params.get(name)
    }
    /// The parameter table.
    pub fn params(&self) -> &ParamTable {
        &self.params
    }
    /// Set a parameter (clamped to its range); returns the stored value.
    pub fn set_param(&mut self, name: &str, value: f32) -> Result<f32, super::params::ParamError> {
        self.params.set(name, value).map(|(_, v)| v)
    }
    /// Mark a failsafe (HEARTBEAT system_status CRITICAL), e.g. after a collision.
    pub fn set_failsafe(&mut self, on: bool) {
        self.failsafe = on;
    }
    /// Sim time of the last step/handle (s).
    pub fn now_s(&self) -> f64 {
        self.now_s
    }
    /// time_boot_ms for a sim time.
    pub fn time_boot_ms(t_s: f64) -> u32 {
        (t_s.max(0.0) * 1000.0).round().min(u32::MAX as f64) as u32
    }
    /// Home position (NED), the start position.
    pub fn home_ned(&self) -> Vector3<f64> {
        self.home_ned
    }

    /// Queue a STATUSTEXT (truncated to 50 bytes).
    pub fn statustext(&mut self, severity: MavSeverity, text: &str) {
        let mut end = text.len().min(50);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        log::info!("STATUSTEXT {:?}: {}", severity, &text[..end]);
        self.outgoing.push(MavMessage::STATUSTEXT(STATUSTEXT_DATA {
            severity,
            text: text[..end].into(),
        }));
    }

    /// Queues the heartbeat of a mode change, after whatever answered the message.
    fn flush_mode_heartbeat(&mut self) {
        if std::mem::take(&mut self.mode_heartbeat_due) {
            let hb = self.heartbeat();
            self.outgoing.push(hb);
        }
    }

    /// The key of an accepted SETUP_SIGNING, once (all zero: signing off); the transport signs
    /// with it from then on ([`super::transport::FcServer::set_signing_key`]).
    pub fn take_signing_key(&mut self) -> Option<[u8; 32]> {
        self.signing_key_request.take()
    }

    /// Take everything queued for sending (SIM_LINK_DROP applied here).
    pub fn drain_outgoing(&mut self) -> Vec<MavMessage> {
        self.flush_mode_heartbeat();
        let drop_p = self.params.get("SIM_LINK_DROP").unwrap_or(0.0) as f64;
        let msgs = std::mem::take(&mut self.outgoing);
        if drop_p <= 0.0 {
            return msgs;
        }
        let mut kept = Vec::with_capacity(msgs.len());
        for m in msgs {
            if self.rng.random::<f64>() < drop_p {
                self.stats.tx_dropped += 1;
            } else {
                kept.push(m);
            }
        }
        kept
    }

    // ----------------------------------------------------------------------------- input

    fn for_us(&self, target_system: u8, target_component: u8) -> bool {
        (target_system == 0 || target_system == self.sysid)
            && (target_component == 0 || target_component == COMPONENT_ID)
    }

    /// Process one received message at sim time `now_s`; replies are queued.
    /// Messages for another system or component are ignored, as ArduPilot's router does.
    pub fn handle(&mut self, header: &MavHeader, msg: &MavMessage, now_s: f64) {
        self.now_s = self.now_s.max(now_s);
        self.stats.rx_messages += 1;
        let drop_p = self.params.get("SIM_LINK_DROP").unwrap_or(0.0) as f64;
        if drop_p > 0.0 && self.rng.random::<f64>() < drop_p {
            self.stats.rx_dropped += 1;
            return;
        }
        match msg {
            MavMessage::HEARTBEAT(_) => {}
            MavMessage::SETUP_SIGNING(k) => {
                if !self.for_us(k.target_system, k.target_component) {
                    self.stats.rx_not_for_us += 1;
                    return;
                }
                if self.armed() {
                    // ArduPilot's own refusal.
                    self.statustext(MavSeverity::MAV_SEVERITY_ERROR, "ERROR: Won't setup signing when armed");
                    return;
                }
                self.signing_key_request = Some(k.secret_key);
            }
            MavMessage::COMMAND_LONG(c) => {
                if !self.for_us(c.target_system, c.target_component) {
                    self.stats.rx_not_for_us += 1;
                    return;
                }
                let result = self.handle_command(c);
                self.outgoing
                    .push(MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                        command: c.command,
                        result,
                    }));
            }
            MavMessage::SET_MODE(m) => {
                if !(m.target_system == 0 || m.target_system == self.sysid) {
                    self.stats.rx_not_for_us += 1;
                    return;
                }
                // ArduPilot acks SET_MODE with COMMAND_ACK(command = 11); MAV_CMD has no 11 in
                // the mavlink crate, so no ack is sent. The mode shows in the next HEARTBEAT.
                let _ = self.set_mode_common(m.base_mode.bits() as u32, m.custom_mode);
            }
            MavMessage::SET_ATTITUDE_TARGET(s) => {
                if !self.for_us(s.target_system, s.target_component) {
                    self.stats.rx_not_for_us += 1;
                    return;
                }
                match self.set_attitude_target(s) {
                    Ok(()) => {
                        self.stats.setpoints_accepted += 1;
                        self.last_reject = None;
                    }
                    Err(r) => {
                        self.stats.setpoints_rejected += 1;
                        self.last_reject = Some(r);
                        log::debug!(
                            "SET_ATTITUDE_TARGET from {}/{} rejected: {r:?}",
                            header.system_id,
                            header.component_id
                        );
                    }
                }
            }
            MavMessage::PARAM_REQUEST_LIST(p) => {
                if !self.for_us(p.target_system, p.target_component) {
                    self.stats.rx_not_for_us += 1;
                    return;
                }
                for i in 0..self.params.len() {
                    self.queue_param_value(i);
                }
            }
            MavMessage::PARAM_REQUEST_READ(p) => {
                if !self.for_us(p.target_system, p.target_component) {
                    self.stats.rx_not_for_us += 1;
                    return;
                }
                let idx = if p.param_index >= 0 {
                    Some(p.param_index as usize).filter(|&i| i < self.params.len())
                } else {
                    p.param_id
                        .to_str()
                        .ok()
                        .and_then(|n| self.params.find(n).map(|(i, _)| i))
                };
                match idx {
                    Some(i) => self.queue_param_value(i),
                    None => log::debug!(
                        "PARAM_REQUEST_READ for unknown parameter {:?} / {}",
                        p.param_id.to_str(),
                        p.param_index
                    ),
                }
            }
            MavMessage::PARAM_SET(p) => {
                if !self.for_us(p.target_system, p.target_component) {
                    self.stats.rx_not_for_us += 1;
                    return;
                }
                let Ok(name) = p.param_id.to_str() else {
                    log::debug!("PARAM_SET with a non-UTF-8 name ignored");
                    return;
                };
                let name = name.to_string();
                match self.params.set(&name, p.param_value) {
                    Ok((i, v)) => {
                        log::info!("param {name} = {v}");
                        self.queue_param_value(i);
                    }
                    Err(e) => log::debug!("PARAM_SET ignored: {e}"),
                }
            }
            MavMessage::REQUEST_DATA_STREAM(r) => {
                if !self.for_us(r.target_system, r.target_component) {
                    self.stats.rx_not_for_us += 1;
                    return;
                }
                let ids: &[u32] = match r.req_stream_id {
                    MavDataStream::MAV_DATA_STREAM_ALL => &[1, 30, 32, 33, 74, 2],
                    MavDataStream::MAV_DATA_STREAM_EXTENDED_STATUS => &[1],
                    MavDataStream::MAV_DATA_STREAM_POSITION => &[33, 32],
                    MavDataStream::MAV_DATA_STREAM_EXTRA1 => &[30],
                    MavDataStream::MAV_DATA_STREAM_EXTRA2 => &[74],
                    MavDataStream::MAV_DATA_STREAM_EXTRA3 => &[2],
                    _ => &[],
                };
                let rate = r.req_message_rate as f64;
                for &id in ids {
                    if r.start_stop == 0 || rate <= 0.0 {
                        self.streams.remove(&id);
                    } else {
                        self.set_stream(id, 1.0 / rate);
                    }
                }
            }
            other => log::trace!("ignored message {}", mavlink::Message::message_name(other)),
        }
    }

    fn set_stream(&mut self, id: u32, interval_s: f64) {
        let interval_s = interval_s.max(1.0 / PHYSICS_HZ);
        if id == 0 {
            self.next_heartbeat_s = self.now_s;
        }
        self.streams.insert(
            id,
            Stream {
                interval_s,
                next_due_s: self.now_s,
            },
        );
    }

    fn handle_command(&mut self, c: &COMMAND_LONG_DATA) -> MavResult {
        match c.command {
            MavCmd::MAV_CMD_DO_SET_MODE => self.set_mode_common(c.param1 as u32, c.param2 as u32),
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                if c.param1 == 1.0 {
                    if self.arm(c.param2 == MAGIC_FORCE_ARM) {
                        MavResult::MAV_RESULT_ACCEPTED
                    } else {
                        MavResult::MAV_RESULT_FAILED
                    }
                } else if c.param1 == 0.0 {
                    if self.disarm(c.param2 == MAGIC_FORCE_DISARM) {
                        MavResult::MAV_RESULT_ACCEPTED
                    } else {
                        MavResult::MAV_RESULT_FAILED
                    }
                } else {
                    MavResult::MAV_RESULT_UNSUPPORTED
                }
            }
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                let id = c.param1;
                if !(id.is_finite() && id >= 0.0 && STREAMABLE_IDS.contains(&(id as u32))) {
                    return MavResult::MAV_RESULT_FAILED;
                }
                let id = id as u32;
                let us = c.param2;
                if !us.is_finite() {
                    return MavResult::MAV_RESULT_FAILED;
                }
                if us == 0.0 {
                    // back to the default: HEARTBEAT 1 Hz, everything else off
                    self.streams.remove(&id);
                } else if us < 0.0 {
                    if id == 0 {
                        // ArduPilot never stops its heartbeat
                        return MavResult::MAV_RESULT_DENIED;
                    }
                    self.streams.remove(&id);
                } else {
                    self.set_stream(id, us as f64 * 1e-6);
                }
                MavResult::MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_GET_MESSAGE_INTERVAL => {
                let id = c.param1 as u32;
                let interval_us = if id == 0 && !self.streams.contains_key(&0) {
                    1_000_000
                } else {
                    self.streams
                        .get(&id)
                        .map(|s| (s.interval_s * 1e6).round() as i32)
                        .unwrap_or(-1)
                };
                self.outgoing
                    .push(MavMessage::MESSAGE_INTERVAL(MESSAGE_INTERVAL_DATA {
                        interval_us,
                        message_id: id as u16,
                    }));
                MavResult::MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_REQUEST_MESSAGE => {
                let id = c.param1;
                if id.is_finite() && id >= 0.0 {
                    if let Some(m) = self.telemetry_message(id as u32) {
                        self.outgoing.push(m);
                        return MavResult::MAV_RESULT_ACCEPTED;
                    }
                }
                MavResult::MAV_RESULT_FAILED
            }
            other => {
                log::debug!("unsupported command {other:?}");
                MavResult::MAV_RESULT_UNSUPPORTED
            }
        }
    }

    /// ArduPilot `_set_mode_common`: only custom modes are accepted.
    fn set_mode_common(&mut self, base_mode: u32, custom_mode: u32) -> MavResult {
        if base_mode & MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as u32 != 0 {
            if self.set_mode(custom_mode) {
                MavResult::MAV_RESULT_ACCEPTED
            } else {
                MavResult::MAV_RESULT_FAILED
            }
        } else {
            MavResult::MAV_RESULT_DENIED
        }
    }

    /// Change mode; false (with a STATUSTEXT) for a mode this stack does not have.
    pub fn set_mode(&mut self, new_mode: u32) -> bool {
        if new_mode == self.mode {
            return true;
        }
        let Some(name) = mode::name(new_mode) else {
            self.statustext(
                MavSeverity::MAV_SEVERITY_WARNING,
                &format!("No such mode {new_mode}"),
            );
            return false;
        };
        log::info!("mode {name}");
        self.mode = new_mode;
        // Like ArduCopter (its GCS sends MSG_HEARTBEAT on a mode change): a heartbeat with the
        // new mode goes out at once after the answer, not at the next 1 Hz beat, so a companion
        // computer sees a takeover within milliseconds (measured on ArduCopter SITL: 0-7 ms
        // after the COMMAND_ACK).
        self.mode_heartbeat_due = true;
        self.hold_yaw_rad = self.quad.state.euler_rad().2;
        self.quad.reset_controllers();
        if new_mode == mode::GUIDED || new_mode == mode::GUIDED_NOGPS {
            let now = self.now_s;
            self.init_guided(now);
        }
        true
    }

    fn init_guided(&mut self, now_s: f64) {
        let yaw = self.quad.state.euler_rad().2;
        self.guided = GuidedTarget {
            q: Some(UnitQuaternion::from_euler_angles(0.0, 0.0, yaw)),
            ang_vel_body_rads: Vector3::zeros(),
            vertical: GuidedVertical::Climb(0.0),
            update_time_s: now_s,
        };
        self.guided_timed_out = false;
    }

    /// Arm like ArduCopter (already armed: success; `force` skips the checks).
    pub fn arm(&mut self, force: bool) -> bool {
        if self.armed {
            return true;
        }
        if !force {
            if self.mode == mode::LAND {
                self.statustext(MavSeverity::MAV_SEVERITY_CRITICAL, "Arm: Mode not armable");
                return false;
            }
            let angle_max_rad =
                (self.params.get("ANGLE_MAX").unwrap_or(3000.0) as f64 / 100.0).to_radians();
            let tilt = self.quad.state.att.to_rotation_matrix()[(2, 2)]
                .clamp(-1.0, 1.0)
                .acos();
            if tilt > angle_max_rad {
                self.statustext(MavSeverity::MAV_SEVERITY_CRITICAL, "Arm: Leaning");
                return false;
            }
            // SIM_EKF_READY_S: ArduCopter refuses to arm until its EKF has a position estimate.
            if !self.estimate_ready() {
                self.statustext(MavSeverity::MAV_SEVERITY_CRITICAL, "Arm: Need Position Estimate");
                return false;
            }
            // ArduCopter's battery arming check (BATT_ARM_VOLT, 0 = off) against the resting
            // voltage SYS_STATUS reports.
            let arm_volt = self.params.get("BATT_ARM_VOLT").unwrap_or(0.0);
            if arm_volt > 0.0 && f64::from(arm_volt) > RESTING_BATTERY_V {
                self.statustext(MavSeverity::MAV_SEVERITY_CRITICAL, "PreArm: Battery 1 below minimum arming voltage");
                return false;
            }
        }
        self.armed = true;
        self.auto_disarm_begin_s = self.now_s;
        self.hold_yaw_rad = self.quad.state.euler_rad().2;
        if self.mode == mode::GUIDED || self.mode == mode::GUIDED_NOGPS {
            let yaw = self.hold_yaw_rad;
            if self.quad.state.landed {
                self.guided.q = Some(UnitQuaternion::from_euler_angles(0.0, 0.0, yaw));
            }
        }
        self.statustext(MavSeverity::MAV_SEVERITY_INFO, "Arming motors");
        true
    }

    /// Whether the position estimate is ready (`SIM_EKF_READY_S` after boot; ArduCopter SITL's
    /// EKF takes 24-42 s), as far as LOCAL_POSITION_NED and the arming check are concerned.
    pub fn estimate_ready(&self) -> bool {
        self.now_s - self.boot_s >= f64::from(self.params.get("SIM_EKF_READY_S").unwrap_or(0.0))
    }

    /// Power lost (a brown-out, or the moment a reboot begins): the motors stop at once, in
    /// flight too, and nothing is sent or answered until [`Self::reboot`] (the server stops
    /// routing messages meanwhile). The vehicle's physics go on: a flying vehicle falls.
    pub fn power_off(&mut self) {
        self.armed = false;
        self.outgoing.clear();
    }

    /// Boots again (after [`Self::power_off`]): disarmed in STABILIZE, no failsafe, no guided
    /// target, no requested streams, `time_boot_ms` from 0 again; the parameters (SYSID_THISMAV,
    /// SIM_*) and the vehicle's state are kept. The first heartbeat is due at once.
    pub fn reboot(&mut self) {
        self.armed = false;
        self.mode = mode::STABILIZE;
        self.failsafe = false;
        self.guided_timed_out = false;
        self.init_guided(self.now_s);
        self.streams.clear();
        self.outgoing.clear();
        self.mode_heartbeat_due = false;
        self.signing_key_request = None;
        self.last_setpoint_time_boot_ms = None;
        self.last_reject = None;
        self.boot_s = self.now_s;
        self.next_heartbeat_s = self.now_s;
    }

    /// Sim time of the last boot, s (0 unless [`Self::reboot`]ed).
    pub fn boot_s(&self) -> f64 {
        self.boot_s
    }

    /// Disarm like ArduCopter: refused in flight unless forced.
    pub fn disarm(&mut self, force: bool) -> bool {
        if !self.armed {
            return true;
        }
        if !force && !self.land_complete() {
            return false;
        }
        self.armed = false;
        self.statustext(MavSeverity::MAV_SEVERITY_INFO, "Disarming motors");
        true
    }

    /// ArduCopter's SET_ATTITUDE_TARGET handling (GCS_MAVLINK_Copter, ModeGuided::set_angle).
    fn set_attitude_target(&mut self, s: &SET_ATTITUDE_TARGET_DATA) -> Result<(), SetpointReject> {
        if self.mode != mode::GUIDED && self.mode != mode::GUIDED_NOGPS {
            return Err(SetpointReject::WrongMode);
        }
        let mask = s.type_mask;
        if mask.contains(AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE) {
            return Err(SetpointReject::ThrottleIgnored);
        }
        let q = if mask.contains(AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE) {
            None
        } else {
            let [w, x, y, z] = s.q.map(|v| v as f64);
            let n2 = w * w + x * x + y * y + z * z;
            if !n2.is_finite() {
                return Err(SetpointReject::NotFinite);
            }
            // ArduPilot Quaternion::is_unit_length: |length^2 - 1| < 1e-3
            if (n2 - 1.0).abs() >= 1e-3 {
                return Err(SetpointReject::BadQuaternion);
            }
            Some(UnitQuaternion::new_normalize(nalgebra::Quaternion::new(
                w, x, y, z,
            )))
        };
        let rate_bits = mask.bits()
            & (AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                | AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                | AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
                .bits();
        let ang_vel = match rate_bits {
            0 => Vector3::new(
                s.body_roll_rate as f64,
                s.body_pitch_rate as f64,
                s.body_yaw_rate as f64,
            ),
            7 => Vector3::zeros(),
            _ => return Err(SetpointReject::MixedRateBits),
        };
        if !ang_vel.iter().all(|v| v.is_finite()) || !s.thrust.is_finite() {
            return Err(SetpointReject::NotFinite);
        }
        let thrust = (s.thrust as f64).clamp(0.0, 1.0);
        let use_thrust =
            (self.params.get("GUID_OPTIONS").unwrap_or(0.0) as u32) & GUID_OPTION_THRUST != 0;
        let vertical = if use_thrust {
            GuidedVertical::Thrust(thrust)
        } else {
            GuidedVertical::Climb(self.thrust_to_climb_mps(thrust))
        };
        self.guided = GuidedTarget {
            q,
            ang_vel_body_rads: ang_vel,
            vertical,
            update_time_s: self.now_s,
        };
        self.guided_timed_out = false;
        self.last_setpoint_time_boot_ms = Some(s.time_boot_ms);
        Ok(())
    }

    /// ArduCopter's climb-rate reading of SET_ATTITUDE_TARGET.thrust: 0.5 holds, 1.0 climbs at
    /// WPNAV_SPEED_UP, 0.0 descends at WPNAV_SPEED_DN, linear in between (m/s, up positive).
    pub fn thrust_to_climb_mps(&self, thrust: f64) -> f64 {
        let up = self.params.get("WPNAV_SPEED_UP").unwrap_or(250.0) as f64 / 100.0;
        let dn = self.params.get("WPNAV_SPEED_DN").unwrap_or(150.0) as f64 / 100.0;
        if thrust == 0.5 {
            0.0
        } else if thrust > 0.5 {
            (thrust - 0.5) * 2.0 * up
        } else {
            -(0.5 - thrust) * 2.0 * dn
        }
    }

    // ----------------------------------------------------------------------------- stepping

    /// Advance by `dt_s` to sim time `now_s`: modes, timeouts, control and physics at
    /// [`PHYSICS_HZ`] (a remainder shorter than one physics step is carried to the next call),
    /// then telemetry that has come due.
    pub fn step(&mut self, dt_s: f64, terrain: &impl Terrain, now_s: f64) {
        if !(dt_s.is_finite() && dt_s >= 0.0) {
            return;
        }
        let h = 1.0 / PHYSICS_HZ;
        self.now_s = now_s;
        self.apply_sim_params();
        self.physics_accum_s += dt_s;
        let mut steps = 0usize;
        while self.physics_accum_s >= h - 1e-12 {
            self.physics_accum_s -= h;
            let p = self.quad.state.pos_ned;
            let ground = terrain.ground_height_m(p.x, p.y);
            let target = self.control_target(h, ground);
            self.quad.step(h, &target, ground);
            self.update_landed();
            steps += 1;
            if steps > 1_000_000 {
                self.physics_accum_s = 0.0;
                break;
            }
        }
        if steps == 0 {
            self.update_landed();
        }
        self.emit_due_telemetry();
    }

    /// Physics only, with the motors commanded by an external flight controller (ArduPilot SITL
    /// through the JSON backend, [`crate::ardupilot`]): a step of `dt_s` (sub-stepped to at
    /// least [`PHYSICS_HZ`]) to sim time `now_s`, with this stack's wind (SIM_WIND_*). Its own
    /// modes, controllers and telemetry are not run; the external controller owns them.
    pub fn step_external(&mut self, motor_cmd: &[f64; 4], terrain: &impl Terrain, now_s: f64, dt_s: f64) {
        self.now_s = now_s;
        self.apply_sim_params();
        let p = self.quad.state.pos_ned;
        let ground = terrain.ground_height_m(p.x, p.y);
        self.quad.step_motors(dt_s, motor_cmd, ground);
    }

    fn apply_sim_params(&mut self) {
        let spd = self.params.get("SIM_WIND_SPD").unwrap_or(0.0) as f64;
        let dir = (self.params.get("SIM_WIND_DIR").unwrap_or(0.0) as f64).to_radians();
        // wind blows FROM `dir`, so the air moves towards dir + 180 deg
        self.quad.wind_ned_mps = Vector3::new(-spd * dir.cos(), -spd * dir.sin(), 0.0);
        let angle_max_cd = self.params.get("ANGLE_MAX").unwrap_or(3000.0) as f64;
        self.quad.params.control.angle_max_rad = (angle_max_cd / 100.0).to_radians();
    }

    fn update_landed(&mut self) {
        if self.quad.state.landed {
            if self.landed_since_s.is_none() {
                self.landed_since_s = Some(self.now_s);
            }
        } else {
            self.landed_since_s = None;
        }
        if !self.armed {
            return;
        }
        // LAND: disarm once the land detector agrees.
        if self.mode == mode::LAND && self.land_complete() {
            self.disarm(true);
            return;
        }
        // Auto-disarm after DISARM_DELAY on the ground with no climb demanded.
        let delay = self.params.get("DISARM_DELAY").unwrap_or(10.0) as f64;
        let wants_up = match self.mode {
            mode::GUIDED | mode::GUIDED_NOGPS => self.guided_positive(),
            _ => false,
        };
        if !self.land_complete() || wants_up || delay <= 0.0 {
            self.auto_disarm_begin_s = self.now_s;
        } else if self.now_s - self.auto_disarm_begin_s >= delay {
            self.disarm(true);
        }
    }

    fn guided_positive(&self) -> bool {
        match self.guided.vertical {
            GuidedVertical::Climb(c) => c > 0.0,
            GuidedVertical::Thrust(t) => t > 0.0,
        }
    }

    fn control_target(&mut self, h: f64, ground_height_m: f64) -> AttitudeTarget {
        if !self.armed {
            return AttitudeTarget::level(self.hold_yaw_rad, VerticalCommand::Off);
        }
        let landed = self.quad.state.landed;
        let yaw_now = self.quad.state.euler_rad().2;
        match self.mode {
            mode::GUIDED | mode::GUIDED_NOGPS => {
                let timeout = self.params.get("GUID_TIMEOUT").unwrap_or(3.0) as f64;
                if !self.guided_timed_out && self.now_s - self.guided.update_time_s > timeout {
                    // ArduCopter: level, zero rates, climb rate 0, keep the yaw target.
                    let yaw = self.guided.q.map(|q| q.euler_angles().2).unwrap_or(yaw_now);
                    self.guided.q = Some(UnitQuaternion::from_euler_angles(0.0, 0.0, yaw));
                    self.guided.ang_vel_body_rads = Vector3::zeros();
                    self.guided.vertical = GuidedVertical::Climb(0.0);
                    self.guided_timed_out = true;
                    log::info!(
                        "guided target timed out after {timeout} s: level, holding altitude"
                    );
                }
                if landed && !self.guided_positive() {
                    return AttitudeTarget::level(yaw_now, VerticalCommand::GroundIdle);
                }
                let vertical = match self.guided.vertical {
                    GuidedVertical::Climb(c) => VerticalCommand::ClimbRate { climb_mps: c },
                    GuidedVertical::Thrust(t) => VerticalCommand::Thrust { thrust: t },
                };
                let w = self.guided.ang_vel_body_rads;
                match self.guided.q {
                    Some(q) => {
                        // The body-rate fields advance the target between messages.
                        let q = if w.norm() > 0.0 {
                            q * UnitQuaternion::from_scaled_axis(w * h)
                        } else {
                            q
                        };
                        let q = UnitQuaternion::new_normalize(q.into_inner());
                        self.guided.q = Some(q);
                        let (r, p, y) = q.euler_angles();
                        AttitudeTarget {
                            roll_rad: r,
                            pitch_rad: p,
                            yaw_rad: y,
                            yaw_rate_rads: w.z,
                            body_rates_rads: None,
                            vertical,
                        }
                    }
                    None => AttitudeTarget {
                        roll_rad: 0.0,
                        pitch_rad: 0.0,
                        yaw_rad: yaw_now,
                        yaw_rate_rads: 0.0,
                        body_rates_rads: Some(w),
                        vertical,
                    },
                }
            }
            mode::LAND => {
                if landed {
                    return AttitudeTarget::level(yaw_now, VerticalCommand::GroundIdle);
                }
                // ArduCopter uses its rangefinder height here when it has one.
                let height = self.quad.state.height_above_m(ground_height_m);
                let low_alt_m = self.params.get("LAND_ALT_LOW").unwrap_or(1000.0) as f64 / 100.0;
                let speed_cms = if height > low_alt_m {
                    let high = self.params.get("LAND_SPEED_HIGH").unwrap_or(0.0) as f64;
                    if high > 0.0 {
                        high
                    } else {
                        self.params.get("WPNAV_SPEED_DN").unwrap_or(150.0) as f64
                    }
                } else {
                    self.params.get("LAND_SPEED").unwrap_or(50.0) as f64
                };
                AttitudeTarget::level(
                    self.hold_yaw_rad,
                    VerticalCommand::ClimbRate {
                        climb_mps: -speed_cms / 100.0,
                    },
                )
            }
            mode::ALT_HOLD => {
                if landed {
                    self.hold_yaw_rad = yaw_now;
                    return AttitudeTarget::level(yaw_now, VerticalCommand::GroundIdle);
                }
                AttitudeTarget::level(
                    self.hold_yaw_rad,
                    VerticalCommand::ClimbRate { climb_mps: 0.0 },
                )
            }
            _ => {
                // STABILIZE with the (absent) throttle stick at minimum.
                if landed {
                    self.hold_yaw_rad = yaw_now;
                    return AttitudeTarget::level(yaw_now, VerticalCommand::GroundIdle);
                }
                AttitudeTarget::level(self.hold_yaw_rad, VerticalCommand::Thrust { thrust: 0.0 })
            }
        }
    }

    // ----------------------------------------------------------------------------- output

    /// Queues the heartbeat and the requested telemetry streams that are due at the stack's
    /// current time (called by [`Self::step`]; the SITL server calls it while the lockstep
    /// start hold keeps the clock at 0).
    pub fn emit_due_telemetry(&mut self) {
        let now = self.now_s;
        if !self.streams.contains_key(&0) && now >= self.next_heartbeat_s {
            let m = self.heartbeat();
            self.outgoing.push(m);
            self.next_heartbeat_s = if now - self.next_heartbeat_s > 1.0 {
                now + 1.0
            } else {
                self.next_heartbeat_s + 1.0
            };
        }
        let due: Vec<u32> = self
            .streams
            .iter()
            .filter(|(_, s)| now >= s.next_due_s)
            .map(|(&id, _)| id)
            .collect();
        for id in due {
            if let Some(m) = self.telemetry_message(id) {
                self.outgoing.push(m);
            }
            if let Some(s) = self.streams.get_mut(&id) {
                s.next_due_s = if now - s.next_due_s > s.interval_s {
                    now + s.interval_s
                } else {
                    s.next_due_s + s.interval_s
                };
            }
        }
    }

    fn queue_param_value(&mut self, index: usize) {
        if let Some(p) = self.params.by_index(index) {
            self.outgoing
                .push(MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
                    param_value: p.value,
                    param_count: self.params.len() as u16,
                    param_index: index as u16,
                    param_id: p.name.into(),
                    param_type: p.ptype,
                }));
        }
    }

    /// HEARTBEAT as ArduCopter fills it.
    pub fn heartbeat(&self) -> MavMessage {
        let mut base = MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED
            | MavModeFlag::MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if self.mode == mode::GUIDED {
            base |= MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED;
        }
        if self.armed {
            base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        let system_status = if self.failsafe {
            MavState::MAV_STATE_CRITICAL
        } else if self.armed {
            MavState::MAV_STATE_ACTIVE
        } else {
            MavState::MAV_STATE_STANDBY
        };
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: self.mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: base,
            system_status,
            mavlink_version: 3,
        })
    }

    fn gauss(&mut self) -> f64 {
        let u1: f64 = self.rng.random::<f64>().max(1e-300);
        let u2: f64 = self.rng.random::<f64>();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    /// Build a telemetry message by id (HEARTBEAT, SYS_STATUS, SYSTEM_TIME, ATTITUDE,
    /// LOCAL_POSITION_NED, GLOBAL_POSITION_INT, VFR_HUD) from the current state.
    pub fn telemetry_message(&mut self, id: u32) -> Option<MavMessage> {
        // SIM_GPS_DISABLE: no position estimate, so no LOCAL_POSITION_NED (as ArduCopter without
        // GPS); GLOBAL_POSITION_INT still carries the barometric relative_alt.
        if id == 32 && (self.params.get("SIM_GPS_DISABLE").unwrap_or(0.0) >= 1.0 || !self.estimate_ready()) {
            return None;
        }
        let s = self.quad.state;
        let t_ms = Self::time_boot_ms(self.now_s - self.boot_s);
        Some(match id {
            0 => self.heartbeat(),
            1 => {
                let sensors = MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_GYRO
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_ACCEL
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_MAG
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_GPS
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                    | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS;
                let mut enabled = sensors;
                if !self.armed {
                    enabled.remove(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS);
                }
                let throttle: f64 = self.quad.motor_commands().iter().sum::<f64>() / 4.0;
                let drop = self.params.get("SIM_LINK_DROP").unwrap_or(0.0) as f64;
                MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                    onboard_control_sensors_present: sensors,
                    onboard_control_sensors_enabled: enabled,
                    onboard_control_sensors_health: sensors,
                    load: 150,
                    voltage_battery: (RESTING_BATTERY_V * 1000.0 - 600.0 * throttle) as u16,
                    current_battery: (throttle * 2500.0) as i16,
                    drop_rate_comm: (drop * 10000.0) as u16,
                    errors_comm: 0,
                    errors_count1: 0,
                    errors_count2: 0,
                    errors_count3: 0,
                    errors_count4: 0,
                    battery_remaining: 100,
                })
            }
            2 => MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA {
                time_unix_usec: BOOT_UNIX_US + (self.now_s.max(0.0) * 1e6) as u64,
                time_boot_ms: t_ms,
            }),
            30 => {
                let (mut r, mut p, mut y) = s.euler_rad();
                let sigma = (self.params.get("SIM_ATT_NOISE").unwrap_or(0.0) as f64).to_radians();
                if sigma > 0.0 {
                    r += sigma * self.gauss();
                    p += sigma * self.gauss();
                    y += sigma * self.gauss();
                }
                let w = s.rates_body_rads;
                MavMessage::ATTITUDE(ATTITUDE_DATA {
                    time_boot_ms: t_ms,
                    roll: r as f32,
                    pitch: p as f32,
                    yaw: y as f32,
                    rollspeed: w.x as f32,
                    pitchspeed: w.y as f32,
                    yawspeed: w.z as f32,
                })
            }
            32 => MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                time_boot_ms: t_ms,
                x: s.pos_ned.x as f32,
                y: s.pos_ned.y as f32,
                z: s.pos_ned.z as f32,
                vx: s.vel_ned.x as f32,
                vy: s.vel_ned.y as f32,
                vz: s.vel_ned.z as f32,
            }),
            33 => {
                let lat0 = HOME_LAT_DEG.to_radians();
                let lat = HOME_LAT_DEG + (s.pos_ned.x / EARTH_RADIUS_M).to_degrees();
                let lon = HOME_LON_DEG + (s.pos_ned.y / (EARTH_RADIUS_M * lat0.cos())).to_degrees();
                let yaw_deg = s.euler_rad().2.to_degrees().rem_euclid(360.0);
                MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
                    time_boot_ms: t_ms,
                    lat: (lat * 1e7).round() as i32,
                    lon: (lon * 1e7).round() as i32,
                    alt: ((HOME_ALT_AMSL_M - s.pos_ned.z) * 1000.0).round() as i32,
                    relative_alt: ((self.home_ned.z - s.pos_ned.z) * 1000.0).round() as i32,
                    vx: (s.vel_ned.x * 100.0).round().clamp(-32768.0, 32767.0) as i16,
                    vy: (s.vel_ned.y * 100.0).round().clamp(-32768.0, 32767.0) as i16,
                    vz: (s.vel_ned.z * 100.0).round().clamp(-32768.0, 32767.0) as i16,
                    hdg: ((yaw_deg * 100.0).round() as u16) % 36000,
                })
            }
            74 => {
                let air = (s.vel_ned - self.quad.wind_ned_mps).norm();
                let throttle: f64 = self.quad.motor_commands().iter().sum::<f64>() / 4.0;
                MavMessage::VFR_HUD(VFR_HUD_DATA {
                    airspeed: air as f32,
                    groundspeed: s.vel_ned.xy().norm() as f32,
                    alt: (HOME_ALT_AMSL_M - s.pos_ned.z) as f32,
                    climb: (-s.vel_ned.z) as f32,
                    heading: (s.euler_rad().2.to_degrees().rem_euclid(360.0).round() as i16) % 360,
                    throttle: (throttle * 100.0).round() as u16,
                })
            }
            _ => return None,
        })
    }
}
