//! Telemetry received from the flight controller, and link counters. All `Copy`, so a snapshot
//! never allocates.

/// Maximum STATUSTEXT length in bytes (MAVLink field size).
pub const STATUSTEXT_MAX_LEN: usize = 50;

/// Connection state of the link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LinkState {
    /// Opened, nothing received from the flight controller yet.
    #[default]
    Connecting,
    /// Transport open and at least one message from the flight controller received.
    Connected,
    /// TCP connection lost; trying to reconnect (with backoff). `attempts` so far.
    Reconnecting {
        /// Reconnect attempts since the connection dropped.
        attempts: u32,
    },
    /// The link was shut down.
    Closed,
}

/// Latest ATTITUDE (ZYX Euler, radians, FRD body rates).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AttitudeSample {
    /// Flight-controller time of the sample.
    pub time_boot_ms: u32,
    /// Roll angle, right wing down positive.
    pub roll_rad: f32,
    /// Pitch angle, nose up positive.
    pub pitch_rad: f32,
    /// Yaw angle, clockwise from north.
    pub yaw_rad: f32,
    /// Body roll rate.
    pub rollspeed_rads: f32,
    /// Body pitch rate.
    pub pitchspeed_rads: f32,
    /// Body yaw rate.
    pub yawspeed_rads: f32,
    /// Link-monotonic time of arrival ([`super::Link::mono_s`]).
    pub rx_mono_s: f64,
}

/// Latest LOCAL_POSITION_NED.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LocalPositionSample {
    /// Flight-controller time of the sample.
    pub time_boot_ms: u32,
    /// North position.
    pub x_m: f32,
    /// East position.
    pub y_m: f32,
    /// Down position (negative above the origin).
    pub z_m: f32,
    /// North velocity.
    pub vx_mps: f32,
    /// East velocity.
    pub vy_mps: f32,
    /// Down velocity.
    pub vz_mps: f32,
    /// Link-monotonic time of arrival.
    pub rx_mono_s: f64,
}

/// Latest GLOBAL_POSITION_INT's height fields: ArduPilot fills `relative_alt` from its EKF's
/// height (barometer-led) also without GPS, when it sends no LOCAL_POSITION_NED.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct GlobalPositionSample {
    /// Flight-controller time of the sample.
    pub time_boot_ms: u32,
    /// Height above home (the take-off point), m, up positive.
    pub relative_alt_m: f32,
    /// Down velocity, m/s.
    pub vz_mps: f32,
    /// Link-monotonic time of arrival.
    pub rx_mono_s: f64,
}

/// Battery fields of the latest SYS_STATUS.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BatterySample {
    /// Battery voltage; `None` when the FC reports it unknown (UINT16_MAX).
    pub voltage_v: Option<f32>,
    /// Battery current; `None` when unknown (-1).
    pub current_a: Option<f32>,
    /// Remaining capacity 0..=100; `None` when unknown (-1).
    pub remaining_pct: Option<u8>,
    /// Link-monotonic time of arrival.
    pub rx_mono_s: f64,
}

/// One STATUSTEXT, stored inline (no heap).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StatusText {
    /// MAV_SEVERITY (0 emergency .. 7 debug).
    pub severity: u8,
    bytes: [u8; STATUSTEXT_MAX_LEN],
    len: u8,
    /// Arrival order among all STATUSTEXTs (1, 2, ...).
    pub seq: u64,
}

impl StatusText {
    /// Builds from the NUL-padded wire field.
    pub fn from_wire(severity: u8, field: &[u8], seq: u64) -> Self {
        let mut bytes = [0u8; STATUSTEXT_MAX_LEN];
        let n = field
            .iter()
            .position(|&b| b == 0)
            .unwrap_or(field.len())
            .min(STATUSTEXT_MAX_LEN);
        bytes[..n].copy_from_slice(&field[..n]);
        StatusText {
            severity,
            bytes,
            len: n as u8,
            seq,
        }
    }

    /// The text; invalid UTF-8 is cut at the first bad byte.
    pub fn text(&self) -> &str {
        let b = &self.bytes[..self.len as usize];
        match std::str::from_utf8(b) {
            Ok(s) => s,
            Err(e) => std::str::from_utf8(&b[..e.valid_up_to()]).unwrap_or(""),
        }
    }
}

/// One COMMAND_ACK.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CommandAck {
    /// MAV_CMD acknowledged.
    pub command: u32,
    /// MAV_RESULT (0 accepted, 1 temporarily rejected, 2 denied, 3 unsupported, 4 failed,
    /// 5 in progress, 6 cancelled).
    pub result: u8,
    /// Arrival order among all COMMAND_ACKs (1, 2, ...).
    pub seq: u64,
}

/// One PARAM_VALUE. ArduPilot sends integer parameters as their value cast to float.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamValue {
    id: [u8; 16],
    /// The value as sent.
    pub value: f32,
    /// MAV_PARAM_TYPE (6 = INT32, 9 = REAL32, ...).
    pub param_type: u8,
    /// Parameter index on the FC.
    pub index: u16,
    /// Number of parameters on the FC.
    pub count: u16,
    /// Arrival order among all PARAM_VALUEs (1, 2, ...).
    pub seq: u64,
}

impl ParamValue {
    /// Builds from the NUL-padded wire field.
    pub fn new(id: [u8; 16], value: f32, param_type: u8, index: u16, count: u16, seq: u64) -> Self {
        ParamValue {
            id,
            value,
            param_type,
            index,
            count,
            seq,
        }
    }
    /// Parameter name (up to 16 ASCII characters).
    pub fn name(&self) -> &str {
        let n = self.id.iter().position(|&b| b == 0).unwrap_or(16);
        std::str::from_utf8(&self.id[..n]).unwrap_or("")
    }
    /// Value as an integer (ArduPilot float-cast semantics); `None` if not finite or out of range.
    pub fn as_i64(&self) -> Option<i64> {
        let v = self.value.round();
        (v.is_finite() && v.abs() <= 2f32.powi(31)).then_some(v as i64)
    }
}

/// Snapshot of everything the link knows about the flight controller.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Telemetry {
    /// Link-monotonic time of the last FC HEARTBEAT; `None` before the first.
    pub fc_heartbeat_mono_s: Option<f64>,
    /// Latest FC `time_boot_ms` known when that heartbeat arrived (for lockstep staleness checks).
    pub fc_heartbeat_boot_ms: Option<u32>,
    /// FC heartbeats received.
    pub fc_heartbeats: u64,
    /// HEARTBEAT custom_mode (ArduCopter: 0 STABILIZE, 4 GUIDED, 9 LAND, 20 GUIDED_NOGPS).
    pub custom_mode: u32,
    /// HEARTBEAT base_mode bits.
    pub base_mode: u8,
    /// base_mode has MAV_MODE_FLAG_SAFETY_ARMED.
    pub armed: bool,
    /// HEARTBEAT system_status (MAV_STATE: 3 standby, 4 active, ...).
    pub system_status: u8,
    /// HEARTBEAT type (MAV_TYPE, 2 = quadrotor).
    pub mav_type: u8,
    /// HEARTBEAT autopilot (MAV_AUTOPILOT, 3 = ArduPilot).
    pub autopilot: u8,
    /// Latest ATTITUDE.
    pub attitude: Option<AttitudeSample>,
    /// Latest LOCAL_POSITION_NED.
    pub local_position: Option<LocalPositionSample>,
    /// Latest GLOBAL_POSITION_INT height (requested with a height source other than
    /// LOCAL_POSITION_NED).
    pub global_position: Option<GlobalPositionSample>,
    /// Latest SYS_STATUS battery fields.
    pub battery: Option<BatterySample>,
    /// Latest STATUSTEXT from the FC.
    pub last_statustext: Option<StatusText>,
    /// Latest COMMAND_ACK from the FC.
    pub last_ack: Option<CommandAck>,
    /// Latest PARAM_VALUE from the FC.
    pub last_param: Option<ParamValue>,
    /// Largest `time_boot_ms` seen in any FC message.
    pub last_time_boot_ms: Option<u32>,
    /// Largest `time_boot_ms` of a SYSTEM_TIME: the lockstep simulator's frame marker, sent
    /// after all the telemetry up to a frame's capture time (see [`crate::link::Link::wait_frame_marker`]).
    pub last_marker_boot_ms: Option<u32>,
    /// Link-monotonic time of the last message of any kind from the FC.
    pub last_rx_mono_s: Option<f64>,
    /// Connection state.
    pub state: LinkState,
}

impl Telemetry {
    /// Seconds since the last FC heartbeat at link-monotonic time `now_mono_s`
    /// (infinite before the first one).
    pub fn heartbeat_age_s(&self, now_mono_s: f64) -> f64 {
        self.fc_heartbeat_mono_s
            .map_or(f64::INFINITY, |t| (now_mono_s - t).max(0.0))
    }

    /// Seconds since the last frame from the FC of any kind (heartbeat or telemetry) at
    /// link-monotonic time `now_mono_s`; infinite before the first heartbeat (until then the
    /// link is not up).
    pub fn fc_frame_age_s(&self, now_mono_s: f64) -> f64 {
        match (self.fc_heartbeat_mono_s, self.last_rx_mono_s) {
            (Some(_), Some(t)) => (now_mono_s - t).max(0.0),
            _ => f64::INFINITY,
        }
    }
}

/// Link counters (monotonically increasing).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LinkStats {
    /// Packets written to the transport.
    pub sent: u64,
    /// Writes that failed (transport error).
    pub send_errors: u64,
    /// Writes skipped: no connection (reconnecting) or no UDP peer known yet.
    pub send_skipped: u64,
    /// HEARTBEATs sent.
    pub heartbeats_sent: u64,
    /// SET_ATTITUDE_TARGETs sent.
    pub setpoints_sent: u64,
    /// Attention telemetry NAMED_VALUE_FLOATs sent.
    pub attention_sent: u64,
    /// Setpoints posted by the pilot loop.
    pub setpoints_posted: u64,
    /// Valid packets from the configured FC sysid/compid.
    pub received: u64,
    /// Valid packets from other systems/components, ignored.
    pub dropped_foreign: u64,
    /// CRC-valid frames that did not decode (bad enum value, unknown layout). Frames with a bad
    /// CRC or stray bytes are skipped by the mavlink crate's resynchronizing decoder and are not
    /// visible here.
    pub garbage: u64,
    /// Transport read errors other than timeouts.
    pub read_errors: u64,
    /// Successful TCP reconnects.
    pub reconnects: u64,
    /// With signing on: frames with a valid signature and a new timestamp.
    pub signed_ok: u64,
    /// With signing on: unsigned frames (MAVLink 1, or 2 without signature); ignored when
    /// `require_signed`.
    pub unsigned: u64,
    /// With signing on: frames whose signature does not match the key; ignored when
    /// `require_signed`.
    pub bad_signature: u64,
    /// With signing on: correctly signed frames with an old timestamp (replays); ignored when
    /// `require_signed`.
    pub replayed: u64,
}

#[cfg(test)]
mod tests {
    use super::Telemetry;

    #[test]
    fn the_link_age_counts_any_fc_frame_once_a_heartbeat_came() {
        let mut t = Telemetry::default();
        // Telemetry before any heartbeat: the link is not up.
        t.last_rx_mono_s = Some(1.0);
        assert_eq!(t.fc_frame_age_s(2.0), f64::INFINITY);
        t.fc_heartbeat_mono_s = Some(1.0);
        t.last_rx_mono_s = Some(2.5);
        // Heartbeat 3 s old, telemetry 0.5 s: the link is alive (a lost heartbeat on a lossy radio).
        assert_eq!(t.heartbeat_age_s(4.0), 3.0);
        assert_eq!(t.fc_frame_age_s(4.0), 1.5);
        assert_eq!(t.fc_frame_age_s(2.0), 0.0);
    }
}
