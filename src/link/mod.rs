//! MAVLink 2 link to the flight controller (ArduCopter semantics).
//!
//! [`Link::start`] opens the transport ([`LinkUrl`]: serial, TCP, UDP in/out) through the mavlink
//! crate and runs two threads:
//! - **reader**: receives every frame, drops those not from the configured FC sysid/compid
//!   (counted), survives garbage and parse errors (counted, logged at debug), reconnects a dropped
//!   TCP connection with backoff, keeps the [`Telemetry`] snapshot current and optionally feeds a
//!   lockstep clock with every FC `time_boot_ms`;
//! - **sender**: HEARTBEAT (ONBOARD_CONTROLLER, compid 191) at `heartbeat_rate_hz` and
//!   SET_ATTITUDE_TARGET carrying the latest posted [`LinkSetpoint`] at `setpoint_rate_hz`, plus
//!   immediately whenever a new setpoint is posted (so lockstep SITL is never throttled by the
//!   period). [`Link::stop_setpoints`] is a one-way latch: once it returns, no setpoint leaves.
//!
//! Handshake helpers ([`Link::wait_heartbeat`], [`Link::request_telemetry`], [`Link::read_param`],
//! [`Link::set_mode`], [`Link::arm`], [`Link::land`]) block with timeouts, retry, and check
//! COMMAND_ACK. Outgoing frames are always MAVLink 2, serialized into one reused buffer; every
//! frame sent or received can be copied to a [`PacketSink`] (the flight log's `.tlog`).

pub mod signing;
mod telemetry;
mod url;

#[cfg(test)]
mod tests;

#[cfg(all(test, feature = "sitl"))]
mod sim_tests;

pub use signing::{SigningKey, SigningKeyError};
pub use telemetry::*;
pub use url::*;

use signing::{Signer, Verdict, Verifier};

use std::net::{TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega as apm;
use mavlink::error::MessageReadError;
use mavlink::types::CharArray;
use mavlink::{
    Connectable, MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavConnection, MavHeader, MavlinkVersion,
    Message,
};

pub use apm::MavMessage;

/// Component id of an onboard computer (MAV_COMP_ID_ONBOARD_COMPUTER).
pub const ONBOARD_COMPID: u8 = 191;

/// MAVLink message ids the pilot requests.
pub mod msg_id {
    /// SYS_STATUS.
    pub const SYS_STATUS: u32 = 1;
    /// ATTITUDE.
    pub const ATTITUDE: u32 = 30;
    /// LOCAL_POSITION_NED.
    pub const LOCAL_POSITION_NED: u32 = 32;
    /// GLOBAL_POSITION_INT.
    pub const GLOBAL_POSITION_INT: u32 = 33;
    /// SET_ATTITUDE_TARGET.
    pub const SET_ATTITUDE_TARGET: u32 = 82;
}

/// ArduCopter flight modes (HEARTBEAT custom_mode).
pub mod copter_mode {
    /// STABILIZE (a pilot flying by hand).
    pub const STABILIZE: u32 = 0;
    /// GUIDED.
    pub const GUIDED: u32 = 4;
    /// LAND.
    pub const LAND: u32 = 9;
    /// GUIDED_NOGPS (attitude targets without a position estimate).
    pub const GUIDED_NOGPS: u32 = 20;
}

/// MAV_CMD numbers used by the helpers.
pub mod cmd {
    /// MAV_CMD_DO_SET_MODE.
    pub const DO_SET_MODE: u32 = 176;
    /// MAV_CMD_COMPONENT_ARM_DISARM.
    pub const COMPONENT_ARM_DISARM: u32 = 400;
    /// MAV_CMD_SET_MESSAGE_INTERVAL.
    pub const SET_MESSAGE_INTERVAL: u32 = 511;
}

/// One attitude setpoint as it goes on the wire (SET_ATTITUDE_TARGET).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkSetpoint {
    /// Attitude quaternion body->NED, order w, x, y, z.
    pub q: [f32; 4],
    /// Body yaw rate.
    pub body_yaw_rate_rads: f32,
    /// Thrust field (ArduPilot GUIDED_NOGPS: climb-rate command in [0, 1], 0.5 holds altitude).
    pub thrust: f32,
    /// ATTITUDE_TARGET_TYPEMASK bits (0 for ArduPilot, 3 for PX4 profile).
    pub type_mask: u8,
    /// Time stamp (FC time base in lockstep: the answered frame's capture time).
    pub time_boot_ms: u32,
}

/// Direction of a packet handed to a [`PacketSink`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PacketDirection {
    /// Written by this link.
    Sent,
    /// Received from the transport (any sender, before sysid filtering).
    Received,
}

/// Receives a copy of every MAVLink frame sent and received, as raw wire bytes (for a `.tlog`).
/// Called from the link's threads with a lock held: keep it short and do not block.
pub trait PacketSink: Send {
    /// `mono_s`: link-monotonic time ([`Link::mono_s`]); `bytes`: the complete frame.
    fn on_packet(&mut self, direction: PacketDirection, mono_s: f64, bytes: &[u8]);
}

/// Lockstep time callback: called by the reader with each FC `time_boot_ms`
/// (ATTITUDE, LOCAL_POSITION_NED, SYSTEM_TIME), in arrival order.
pub type TimeCallback = Box<dyn FnMut(u32) + Send>;

/// STATUSTEXT severity (MAV_SEVERITY).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Severity {
    /// System is unusable.
    Emergency,
    /// Action must be taken immediately.
    Alert,
    /// Critical condition.
    Critical,
    /// Error condition.
    Error,
    /// Warning condition.
    Warning,
    /// Normal but significant.
    Notice,
    /// Informational.
    Info,
    /// Debug.
    Debug,
}

impl Severity {
    fn to_mav(self) -> apm::MavSeverity {
        use apm::MavSeverity as S;
        match self {
            Severity::Emergency => S::MAV_SEVERITY_EMERGENCY,
            Severity::Alert => S::MAV_SEVERITY_ALERT,
            Severity::Critical => S::MAV_SEVERITY_CRITICAL,
            Severity::Error => S::MAV_SEVERITY_ERROR,
            Severity::Warning => S::MAV_SEVERITY_WARNING,
            Severity::Notice => S::MAV_SEVERITY_NOTICE,
            Severity::Info => S::MAV_SEVERITY_INFO,
            Severity::Debug => S::MAV_SEVERITY_DEBUG,
        }
    }
}

/// Link settings. `Default` gives the ArduPilot defaults (FC 1/1, compid 191, 1 Hz heartbeat,
/// 50 Hz setpoints).
pub struct LinkOptions {
    /// Flight controller system id, 1..=255 (default 1); 0 = the sender of the first autopilot
    /// HEARTBEAT (one whose `autopilot` is not MAV_AUTOPILOT_INVALID), then locked.
    pub fc_sysid: u8,
    /// Flight controller component id, 1..=255 (default 1, MAV_COMP_ID_AUTOPILOT1); 0 = taken
    /// from the first autopilot HEARTBEAT (with `fc_sysid`, or alone).
    pub fc_compid: u8,
    /// Our system id; `None` = the FC's (the onboard convention).
    pub own_sysid: Option<u8>,
    /// Our component id (default 191, onboard computer).
    pub own_compid: u8,
    /// HEARTBEAT rate, (0, 10] Hz (default 1).
    pub heartbeat_rate_hz: f64,
    /// SET_ATTITUDE_TARGET repeat rate, (0, 500] Hz (default 50).
    pub setpoint_rate_hz: f64,
    /// Rate requested for ATTITUDE and LOCAL_POSITION_NED by [`Link::request_telemetry`],
    /// (0, 500] Hz (default 50).
    pub telemetry_rate_hz: f64,
    /// Rate requested for SYS_STATUS by [`Link::request_telemetry`], (0, 50] Hz (default 2).
    pub sys_status_rate_hz: f64,
    /// FC heartbeat older than this counts as lost ([`Link::fc_alive`]), (0, 60] s (default 3).
    pub fc_heartbeat_timeout_s: f64,
    /// The latest setpoint is repeated only while younger than this, so a stalled pilot loop lets
    /// the FC's own guided timeout take over, (0, 60] s (default 1).
    pub setpoint_max_age_s: f64,
    /// How long [`Link::start`] keeps trying to open a TCP connection, [0, 600] s (default 10).
    pub connect_timeout_s: f64,
    /// Per-attempt COMMAND_ACK / PARAM_VALUE wait, (0, 30] s (default 1).
    pub command_timeout_s: f64,
    /// Extra attempts after the first for commands and parameter reads, 0..=10 (default 3).
    pub command_retries: u32,
    /// How long a mode or arm change may take to show in the FC heartbeat after its ACK,
    /// (0, 60] s (default 3).
    pub confirm_timeout_s: f64,
    /// Also request GLOBAL_POSITION_INT at `telemetry_rate_hz` (a height source without GPS:
    /// its `relative_alt`). Default false.
    pub global_position: bool,
    /// Optional lockstep clock feed (see [`TimeCallback`]).
    pub on_time_boot_ms: Option<TimeCallback>,
    /// When set (the pilot's stop request), [`Link::start`] stops retrying a refused TCP
    /// connection and returns [`LinkError::Aborted`].
    pub abort: Option<Arc<AtomicBool>>,
    /// MAVLink 2 signing: sign every frame sent, and with `require_signed` ignore every frame
    /// received that is unsigned, badly signed or replayed. `None`: no signing.
    pub signing: Option<SigningOptions>,
    /// Attention telemetry ([`Link::post_attention`]) rate, [0, 50] Hz; 0 = off (default).
    pub attention_rate_hz: f64,
}

/// One frame's policy outputs for the attention telemetry ([`Link::post_attention`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttentionSample {
    /// The FC time of the frame's tick, ms (NAMED_VALUE_FLOAT's `time_boot_ms`).
    pub time_boot_ms: u32,
    /// Predicted gaze, normalised image coordinates (x right, y down, 0..1), if the model has
    /// a gaze head.
    pub gaze: Option<[f32; 2]>,
    /// The policy's raw action: roll, pitch, yaw rate, throttle (model units, before mapping
    /// and the safety gate).
    pub action: [f32; 4],
}

/// NAMED_VALUE_FLOAT names of the attention telemetry, in send order: gaze x, gaze y (only
/// with a gaze head), then the raw action.
pub const ATTENTION_NAMES: [&str; 6] = ["GAZE_X", "GAZE_Y", "ACT_ROLL", "ACT_PITCH", "ACT_YAW", "ACT_THR"];

/// MAVLink 2 signing settings (see [`signing`]).
#[derive(Debug, Clone)]
pub struct SigningOptions {
    /// The secret key shared with the flight controller.
    pub key: SigningKey,
    /// Our link id in the signature block, 0..=255.
    pub link_id: u8,
    /// Ignore (count, never act on) frames that are not validly signed and new.
    pub require_signed: bool,
}

/// How often the link logs a summary of the frames it rejected for their signature, s.
pub const REJECT_REPORT_PERIOD_S: f64 = 5.0;

impl Default for LinkOptions {
    fn default() -> Self {
        LinkOptions {
            fc_sysid: 1,
            fc_compid: 1,
            own_sysid: None,
            own_compid: ONBOARD_COMPID,
            heartbeat_rate_hz: 1.0,
            setpoint_rate_hz: 50.0,
            telemetry_rate_hz: 50.0,
            sys_status_rate_hz: 2.0,
            fc_heartbeat_timeout_s: 3.0,
            setpoint_max_age_s: 1.0,
            connect_timeout_s: 10.0,
            command_timeout_s: 1.0,
            command_retries: 3,
            confirm_timeout_s: 3.0,
            global_position: false,
            on_time_boot_ms: None,
            abort: None,
            signing: None,
            attention_rate_hz: 0.0,
        }
    }
}

impl std::fmt::Debug for LinkOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LinkOptions")
            .field("fc_sysid", &self.fc_sysid)
            .field("fc_compid", &self.fc_compid)
            .field("own_sysid", &self.own_sysid)
            .field("own_compid", &self.own_compid)
            .field("heartbeat_rate_hz", &self.heartbeat_rate_hz)
            .field("setpoint_rate_hz", &self.setpoint_rate_hz)
            .field("telemetry_rate_hz", &self.telemetry_rate_hz)
            .field("sys_status_rate_hz", &self.sys_status_rate_hz)
            .field("fc_heartbeat_timeout_s", &self.fc_heartbeat_timeout_s)
            .field("setpoint_max_age_s", &self.setpoint_max_age_s)
            .field("connect_timeout_s", &self.connect_timeout_s)
            .field("command_timeout_s", &self.command_timeout_s)
            .field("command_retries", &self.command_retries)
            .field("confirm_timeout_s", &self.confirm_timeout_s)
            .field("on_time_boot_ms", &self.on_time_boot_ms.is_some())
            .field("signing", &self.signing)
            .finish()
    }
}

impl LinkOptions {
    /// Checks every field against its documented range; the error names the field.
    pub fn validate(&self) -> Result<(), LinkError> {
        fn range(
            name: &'static str,
            v: f64,
            lo: f64,
            lo_incl: bool,
            hi: f64,
        ) -> Result<(), LinkError> {
            let ok = v.is_finite() && (if lo_incl { v >= lo } else { v > lo }) && v <= hi;
            if ok {
                Ok(())
            } else {
                let l = if lo_incl { "[" } else { "(" };
                Err(LinkError::BadOption {
                    name,
                    reason: format!("{v} not in {l}{lo}, {hi}]"),
                })
            }
        }
        if self.own_sysid == Some(0) {
            return Err(LinkError::BadOption {
                name: "own_sysid",
                reason: "0 is broadcast".into(),
            });
        }
        if self.own_compid == 0 {
            return Err(LinkError::BadOption {
                name: "own_compid",
                reason: "0 is broadcast".into(),
            });
        }
        range(
            "heartbeat_rate_hz",
            self.heartbeat_rate_hz,
            0.0,
            false,
            10.0,
        )?;
        range("setpoint_rate_hz", self.setpoint_rate_hz, 0.0, false, 500.0)?;
        range("attention_rate_hz", self.attention_rate_hz, 0.0, true, 50.0)?;
        range(
            "telemetry_rate_hz",
            self.telemetry_rate_hz,
            0.0,
            false,
            500.0,
        )?;
        range(
            "sys_status_rate_hz",
            self.sys_status_rate_hz,
            0.0,
            false,
            50.0,
        )?;
        range(
            "fc_heartbeat_timeout_s",
            self.fc_heartbeat_timeout_s,
            0.0,
            false,
            60.0,
        )?;
        range(
            "setpoint_max_age_s",
            self.setpoint_max_age_s,
            0.0,
            false,
            60.0,
        )?;
        range(
            "connect_timeout_s",
            self.connect_timeout_s,
            0.0,
            true,
            600.0,
        )?;
        range(
            "command_timeout_s",
            self.command_timeout_s,
            0.0,
            false,
            30.0,
        )?;
        range(
            "confirm_timeout_s",
            self.confirm_timeout_s,
            0.0,
            false,
            60.0,
        )?;
        if self.command_retries > 10 {
            return Err(LinkError::BadOption {
                name: "command_retries",
                reason: format!("{} not in 0..=10", self.command_retries),
            });
        }
        Ok(())
    }
}

/// Link failures.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The address did not parse.
    #[error(transparent)]
    Url(#[from] LinkUrlError),
    /// A [`LinkOptions`] field is out of range.
    #[error("link option {name}: {reason}")]
    BadOption {
        /// Field name.
        name: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// The transport could not be opened.
    #[error("cannot open link {url}: {source}")]
    Open {
        /// The address.
        url: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Opening was abandoned on a stop request.
    #[error("opening link {url} abandoned: stop requested")]
    Aborted {
        /// The address.
        url: String,
    },
    /// No FC heartbeat in time.
    #[error(
        "no HEARTBEAT from flight controller sysid {sysid} compid {compid} within {timeout_s} s"
    )]
    NoHeartbeat {
        /// Expected FC sysid.
        sysid: u8,
        /// Expected FC compid.
        compid: u8,
        /// How long we waited.
        timeout_s: f64,
    },
    /// A COMMAND_LONG was never acknowledged.
    #[error("MAV_CMD {command}: no COMMAND_ACK after {attempts} attempts")]
    NoAck {
        /// MAV_CMD.
        command: u32,
        /// Attempts made.
        attempts: u32,
    },
    /// The FC answered a command with something other than ACCEPTED.
    #[error("MAV_CMD {command} refused: {} ({result}){}", result_name(*.result), .statustext.as_deref().map(|t| format!(": {t}")).unwrap_or_default())]
    CommandRejected {
        /// MAV_CMD.
        command: u32,
        /// MAV_RESULT.
        result: u8,
        /// The FC's STATUSTEXT explaining it (e.g. "PreArm: ..."), if one came.
        statustext: Option<String>,
    },
    /// A parameter read got no PARAM_VALUE.
    #[error("parameter {name}: no PARAM_VALUE after {attempts} attempts")]
    NoParam {
        /// Parameter name.
        name: String,
        /// Attempts made.
        attempts: u32,
    },
    /// Parameter name empty, longer than 16 or not ASCII.
    #[error("bad parameter name {0:?} (1..=16 ASCII characters)")]
    BadParamName(String),
    /// A requested rate was negative or not finite.
    #[error("bad message rate {rate_hz} Hz for message {msg_id}")]
    BadRate {
        /// Message id.
        msg_id: u32,
        /// Requested rate.
        rate_hz: f64,
    },
    /// Mode accepted but the heartbeat never showed it.
    #[error("mode {expected} acknowledged but the FC heartbeat still shows mode {actual} after {timeout_s} s")]
    ModeNotConfirmed {
        /// Requested custom mode.
        expected: u32,
        /// Mode in the last heartbeat.
        actual: u32,
        /// How long we waited.
        timeout_s: f64,
    },
    /// Arm/disarm accepted but the heartbeat never showed it.
    #[error("{} acknowledged but the FC heartbeat does not show it after {timeout_s} s", if *.armed { "arm" } else { "disarm" })]
    ArmNotConfirmed {
        /// Requested state.
        armed: bool,
        /// How long we waited.
        timeout_s: f64,
    },
    /// Setpoints were stopped ([`Link::stop_setpoints`]); no further setpoint may be sent.
    #[error("setpoint stream is stopped (takeover latch); no setpoint may be sent")]
    SetpointsStopped,
    /// Writing to the transport failed.
    #[error("send failed: {0}")]
    Send(#[from] mavlink::error::MessageWriteError),
    /// No connection (TCP reconnecting, or no UDP peer has spoken yet).
    #[error("not connected")]
    NotConnected,
    /// The FC is armed (SETUP_SIGNING is refused in flight).
    #[error("the flight controller is armed: signing is set up on the ground, disarmed")]
    Armed,
    /// No heartbeat was accepted, and the signature check rejected what came: a wrong key, or
    /// a flight controller that does not sign.
    #[error("no validly signed heartbeat from the flight controller in {timeout_s} s: {reason}")]
    SignatureRejected {
        /// How long we waited.
        timeout_s: f64,
        /// What was rejected and what to do about it.
        reason: String,
    },
    /// The FC's ids are to be learned and no autopilot heartbeat has come yet.
    #[error("flight controller not identified yet (no autopilot HEARTBEAT received)")]
    FcUnknown,
}

/// Name of a MAV_RESULT value.
pub fn result_name(result: u8) -> &'static str {
    match result {
        0 => "ACCEPTED",
        1 => "TEMPORARILY_REJECTED",
        2 => "DENIED",
        3 => "UNSUPPORTED",
        4 => "FAILED",
        5 => "IN_PROGRESS",
        6 => "CANCELLED",
        _ => "UNKNOWN",
    }
}

type Conn = mavlink::Connection<MavMessage>;

/// Small fixed ring of recent events (no heap).
#[derive(Clone, Copy)]
struct Ring<T: Copy, const N: usize> {
    items: [Option<T>; N],
    next: usize,
}

impl<T: Copy, const N: usize> Ring<T, N> {
    const fn new() -> Self {
        Ring {
            items: [None; N],
            next: 0,
        }
    }
    fn push(&mut self, t: T) {
        self.items[self.next] = Some(t);
        self.next = (self.next + 1) % N;
    }
    /// Newest first.
    fn iter_newest(&self) -> impl Iterator<Item = &T> {
        (0..N).filter_map(move |i| self.items[(self.next + N - 1 - i) % N].as_ref())
    }
}

struct RxState {
    tel: Telemetry,
    acks: Ring<CommandAck, 16>,
    params: Ring<ParamValue, 16>,
    texts: Ring<StatusText, 8>,
    ack_seq: u64,
    param_seq: u64,
    text_seq: u64,
}

struct Slot {
    latest: Option<LinkSetpoint>,
    posted_seq: u64,
    posted_at: Option<Instant>,
    /// Latest attention sample not yet sent (newest wins).
    attention: Option<AttentionSample>,
}

struct TxState {
    seq: u8,
    raw: MAVLinkMessageRaw,
    signer: Option<Signer>,
}

#[derive(Default)]
struct Counters {
    sent: AtomicU64,
    send_errors: AtomicU64,
    send_skipped: AtomicU64,
    heartbeats_sent: AtomicU64,
    setpoints_sent: AtomicU64,
    attention_sent: AtomicU64,
    setpoints_posted: AtomicU64,
    received: AtomicU64,
    dropped_foreign: AtomicU64,
    garbage: AtomicU64,
    read_errors: AtomicU64,
    reconnects: AtomicU64,
    signed_ok: AtomicU64,
    unsigned: AtomicU64,
    bad_signature: AtomicU64,
    replayed: AtomicU64,
}

/// The reader's signature check and its rate-limited report of what it rejected.
struct RxSigning {
    verifier: Verifier,
    require_signed: bool,
    /// Rejections since the last report: unsigned, bad signature, replayed.
    pending: [u64; 3],
    /// The first rejected frame since the last report: (sysid, compid, msgid).
    first: Option<(u8, u8, u32)>,
    last_report_s: f64,
}

/// Bit set in [`Inner::fc_ids`] once the flight controller's ids are known.
const FC_KNOWN: u32 = 1 << 16;

struct Inner {
    url: LinkUrl,
    /// The configured FC ids (0 = learn from the first autopilot heartbeat).
    fc_sysid_cfg: u8,
    fc_compid_cfg: u8,
    /// The FC's ids once known: [`FC_KNOWN`] | sysid << 8 | compid; 0 until then.
    fc_ids: AtomicU32,
    /// Our configured system id (`None`: the FC's).
    own_sysid_cfg: Option<u8>,
    own_compid: u8,
    heartbeat_period: Duration,
    setpoint_period: Duration,
    /// `None`: attention telemetry off.
    attention_period: Option<Duration>,
    telemetry_rate_hz: f64,
    sys_status_rate_hz: f64,
    fc_heartbeat_timeout_s: f64,
    setpoint_max_age: Duration,
    command_timeout: Duration,
    command_retries: u32,
    confirm_timeout: Duration,
    global_position: bool,
    start: Instant,
    conn: Mutex<Option<Arc<Conn>>>,
    rx: Mutex<RxState>,
    rx_cv: Condvar,
    slot: Mutex<Slot>,
    slot_cv: Condvar,
    /// Held while a setpoint is written; `stop_setpoints` takes it to make the latch exact.
    setpoint_gate: Mutex<()>,
    stopped: AtomicBool,
    /// Takeover latch in the reader: the mode the pilot commands in, plus one (0 = off). An FC
    /// heartbeat in another mode, or disarmed, stops the setpoint stream right there, before
    /// the pilot loop's next tick.
    takeover_mode: AtomicU64,
    shutdown: AtomicBool,
    tx: Mutex<TxState>,
    sink: Mutex<Option<Box<dyn PacketSink>>>,
    counters: Counters,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic in another holder must not take the link down with it.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Running MAVLink link. Dropping it stops the threads (no further frames are sent).
pub struct Link {
    inner: Arc<Inner>,
    sender: Option<JoinHandle<()>>,
    reader: Option<JoinHandle<()>>,
}

const TCP_READ_TIMEOUT: Duration = Duration::from_millis(100);
const TCP_WRITE_TIMEOUT: Duration = Duration::from_millis(500);
const UDP_READ_TIMEOUT: Duration = Duration::from_millis(100);
const SERIAL_READ_TIMEOUT: Duration = Duration::from_millis(100);
const RECONNECT_BACKOFF_MIN: Duration = Duration::from_millis(100);
const RECONNECT_BACKOFF_MAX: Duration = Duration::from_secs(2);

fn open_tcp(host: &str, port: u16, timeout: Duration) -> std::io::Result<Conn> {
    let addr = (host.trim_start_matches('[').trim_end_matches(']'), port)
        .to_socket_addrs()?
        .next()
        .ok_or_else(|| std::io::Error::other(format!("{host}: no address")))?;
    let stream = TcpStream::connect_timeout(&addr, timeout.max(Duration::from_millis(10)))?;
    // Small frames at 50 Hz: no Nagle delay. The read timeout lets the reader notice shutdown.
    stream.set_nodelay(true)?;
    stream.set_read_timeout(Some(TCP_READ_TIMEOUT))?;
    // A peer that stops reading must not wedge the sender (and shutdown) forever.
    stream.set_write_timeout(Some(TCP_WRITE_TIMEOUT))?;
    mavlink::TcpConfig::from_stream(stream)?.connect::<MavMessage>()
}

fn open_conn(url: &LinkUrl, tcp_timeout: Duration) -> std::io::Result<Conn> {
    let mut conn = match url {
        LinkUrl::Tcp { host, port } => open_tcp(host, *port, tcp_timeout)?,
        LinkUrl::Serial { path, baud } => mavlink::SerialConfig::new(path.clone(), *baud)
            .timeout(SERIAL_READ_TIMEOUT)
            .connect::<MavMessage>()?,
        LinkUrl::UdpIn { bind, port } => {
            mavlink::UdpConfig::new(format!("{bind}:{port}"), mavlink::UdpMode::Udpin)
                .read_timeout(UDP_READ_TIMEOUT)
                .connect::<MavMessage>()?
        }
        LinkUrl::UdpOut { host, port } => {
            mavlink::UdpConfig::new(format!("{host}:{port}"), mavlink::UdpMode::Udpout)
                .read_timeout(UDP_READ_TIMEOUT)
                .connect::<MavMessage>()?
        }
    };
    // We only ever write MAVLink 2 (our own serializer); accept 1 or 2 from the FC.
    conn.set_protocol_version(MavlinkVersion::V2);
    conn.set_allow_recv_any_version(true);
    Ok(conn)
}

impl Link {
    /// Opens `url` and starts the reader and sender threads. TCP is retried with backoff for up
    /// to `connect_timeout_s`. Nothing is commanded until [`Link::post_setpoint`].
    pub fn start(
        url: &LinkUrl,
        mut opts: LinkOptions,
        sink: Option<Box<dyn PacketSink>>,
    ) -> Result<Link, LinkError> {
        opts.validate()?;
        let deadline = Instant::now() + Duration::from_secs_f64(opts.connect_timeout_s);
        let mut backoff = RECONNECT_BACKOFF_MIN;
        let aborted = |o: &LinkOptions| o.abort.as_ref().is_some_and(|a| a.load(Ordering::SeqCst));
        let conn = loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match open_conn(url, left.min(Duration::from_secs(2))) {
                Ok(c) => break c,
                Err(e) if url.is_tcp() && Instant::now() + backoff < deadline => {
                    log::info!("link {url}: {e}; retrying in {:?}", backoff);
                    // Sleep in short steps so that a stop request is seen.
                    let wake = Instant::now() + backoff;
                    while Instant::now() < wake {
                        if aborted(&opts) {
                            return Err(LinkError::Aborted { url: url.to_string() });
                        }
                        std::thread::sleep(wake.saturating_duration_since(Instant::now()).min(Duration::from_millis(50)));
                    }
                    backoff = (backoff * 2).min(RECONNECT_BACKOFF_MAX);
                }
                Err(e) => {
                    return Err(LinkError::Open {
                        url: url.to_string(),
                        source: e,
                    })
                }
            }
        };
        let (inner, rx_signing) = Inner::new(url, &opts, Some(conn), sink);
        let inner = Arc::new(inner);
        let time_cb = opts.on_time_boot_ms.take();
        let r = Arc::clone(&inner);
        let reader = std::thread::Builder::new()
            .name("mav-reader".into())
            .spawn(move || reader_loop(&r, time_cb, rx_signing))
            .map_err(|e| LinkError::Open {
                url: url.to_string(),
                source: e,
            })?;
        let s = Arc::clone(&inner);
        let sender = std::thread::Builder::new()
            .name("mav-sender".into())
            .spawn(move || sender_loop(&s))
            .map_err(|e| LinkError::Open {
                url: url.to_string(),
                source: e,
            })?;
        let id = |v: u8| if v == 0 { "auto".to_string() } else { v.to_string() };
        log::info!(
            "link {url} open: FC {}/{}, we are {}/{}{}",
            id(inner.fc_sysid_cfg),
            id(inner.fc_compid_cfg),
            inner.own_sysid_cfg.map_or_else(|| "the FC's".to_string(), |v| v.to_string()),
            inner.own_compid,
            match &opts.signing {
                None => String::new(),
                Some(s) => format!(
                    "; MAVLink 2 signing on (link id {}, {})",
                    s.link_id,
                    if s.require_signed { "unsigned frames ignored" } else { "unsigned frames accepted" }
                ),
            }
        );
        Ok(Link {
            inner,
            sender: Some(sender),
            reader: Some(reader),
        })
    }

    /// Seconds since the link started (the time base of [`Telemetry`]'s `*_mono_s` fields).
    pub fn mono_s(&self) -> f64 {
        self.inner.mono_s()
    }

    /// The address this link was opened with.
    pub fn url(&self) -> &LinkUrl {
        &self.inner.url
    }

    /// Our (sysid, compid) on the wire (sysid 0 while it is to be the FC's and the FC is not
    /// identified yet).
    pub fn own_ids(&self) -> (u8, u8) {
        (self.inner.own_sysid().unwrap_or(0), self.inner.own_compid)
    }

    /// The flight controller's (sysid, compid): configured, or learned from its first autopilot
    /// heartbeat; `None` until then.
    pub fn fc_ids(&self) -> Option<(u8, u8)> {
        self.inner.fc()
    }

    /// Copy of the latest telemetry.
    pub fn telemetry(&self) -> Telemetry {
        lock(&self.inner.rx).tel
    }

    /// Current connection state.
    pub fn state(&self) -> LinkState {
        lock(&self.inner.rx).tel.state
    }

    /// Copy of the counters.
    pub fn stats(&self) -> LinkStats {
        let c = &self.inner.counters;
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        LinkStats {
            sent: g(&c.sent),
            send_errors: g(&c.send_errors),
            send_skipped: g(&c.send_skipped),
            heartbeats_sent: g(&c.heartbeats_sent),
            setpoints_sent: g(&c.setpoints_sent),
            attention_sent: g(&c.attention_sent),
            setpoints_posted: g(&c.setpoints_posted),
            received: g(&c.received),
            dropped_foreign: g(&c.dropped_foreign),
            garbage: g(&c.garbage),
            read_errors: g(&c.read_errors),
            reconnects: g(&c.reconnects),
            signed_ok: g(&c.signed_ok),
            unsigned: g(&c.unsigned),
            bad_signature: g(&c.bad_signature),
            replayed: g(&c.replayed),
        }
    }

    /// True while the newest frame from the FC (any message, once a heartbeat came) is younger
    /// than `fc_heartbeat_timeout_s`: the failsafe's definition of a live link.
    pub fn fc_alive(&self) -> bool {
        self.telemetry().fc_frame_age_s(self.mono_s()) < self.inner.fc_heartbeat_timeout_s
    }

    /// Posts the setpoint to stream: sent at once and then repeated at `setpoint_rate_hz` until
    /// replaced (or older than `setpoint_max_age_s`). Never blocks on I/O.
    /// Errors with [`LinkError::SetpointsStopped`] after [`Link::stop_setpoints`].
    pub fn post_setpoint(&self, sp: LinkSetpoint) -> Result<(), LinkError> {
        if self.inner.stopped.load(Ordering::SeqCst) {
            return Err(LinkError::SetpointsStopped);
        }
        let mut slot = lock(&self.inner.slot);
        slot.latest = Some(sp);
        slot.posted_seq += 1;
        slot.posted_at = Some(Instant::now());
        drop(slot);
        self.inner
            .counters
            .setpoints_posted
            .fetch_add(1, Ordering::Relaxed);
        self.inner.slot_cv.notify_one();
        Ok(())
    }

    /// Posts one frame's policy outputs for the attention telemetry: the sender thread sends the
    /// newest sample as NAMED_VALUE_FLOATs ([`ATTENTION_NAMES`]) at most at
    /// `attention_rate_hz`; samples in between are dropped (newest wins). Never blocks on I/O;
    /// a no-op when the rate is 0.
    pub fn post_attention(&self, sample: AttentionSample) {
        if self.inner.attention_period.is_none() {
            return;
        }
        lock(&self.inner.slot).attention = Some(sample);
        self.inner.slot_cv.notify_one();
    }

    /// One-way latch (pilot takeover): once this returns, no SET_ATTITUDE_TARGET leaves this link
    /// again, ever. Heartbeats and commands (e.g. LAND, STATUSTEXT) still go out.
    pub fn stop_setpoints(&self) {
        self.inner.stop_setpoints("by the pilot");
    }

    /// Arms the reader's takeover latch for `commanded_mode` (call once the pilot is engaged,
    /// the FC armed in that mode): from then on the first FC heartbeat in any other mode, or
    /// disarmed, stops the setpoint stream in the reader thread itself ([`Link::stop_setpoints`]
    /// semantics), so not even the setpoint the loop is about to post goes out.
    pub fn arm_takeover_latch(&self, commanded_mode: u32) {
        self.inner.takeover_mode.store(u64::from(commanded_mode) + 1, Ordering::SeqCst);
    }

    /// Disarms the takeover latch: before the pilot itself changes the mode (LAND).
    pub fn disarm_takeover_latch(&self) {
        self.inner.takeover_mode.store(0, Ordering::SeqCst);
    }

    /// Whether [`Link::stop_setpoints`] has been called.
    pub fn setpoints_stopped(&self) -> bool {
        self.inner.stopped.load(Ordering::SeqCst)
    }

    /// Waits for an FC heartbeat: returns at once if one arrived within the last second,
    /// otherwise waits for the next one.
    pub fn wait_heartbeat(&self, timeout: Duration) -> Result<Telemetry, LinkError> {
        let deadline = Instant::now() + timeout;
        let now_s = self.mono_s();
        let got = self.inner.wait_for(deadline, |rx| {
            let fresh = rx.tel.fc_heartbeat_mono_s.is_some_and(|t| now_s - t <= 1.0);
            fresh.then_some(rx.tel)
        });
        got.ok_or(LinkError::NoHeartbeat {
            sysid: self.inner.fc_sysid_cfg,
            compid: self.inner.fc_compid_cfg,
            timeout_s: timeout.as_secs_f64(),
        })
    }

    /// Why nothing from the FC was accepted, if the signature check is the reason: frames with
    /// a bad signature (the FC holds another key) or unsigned ones (the FC does not sign).
    /// `None` when signing is off or rejected nothing.
    pub fn signing_diagnosis(&self) -> Option<String> {
        let c = &self.inner.counters;
        let (bad, unsigned, replayed) = (
            c.bad_signature.load(Ordering::Relaxed),
            c.unsigned.load(Ordering::Relaxed),
            c.replayed.load(Ordering::Relaxed),
        );
        if bad > 0 {
            Some(format!(
                "{bad} frames had a bad signature: the flight controller holds another key \
                 (give it this one with `gril-pilot signing setup`, or fix link.signing_key_file)"
            ))
        } else if unsigned > 0 {
            Some(format!(
                "{unsigned} frames were unsigned: the flight controller does not sign \
                 (run `gril-pilot signing setup` once, disarmed, or set link.require_signed = false)"
            ))
        } else if replayed > 0 {
            Some(format!("{replayed} frames were replays (timestamps not newer than ones seen before)"))
        } else {
            None
        }
    }

    /// Waits until a SYSTEM_TIME stamped `time_boot_ms` or later has been read: the lockstep
    /// simulator's frame marker, which it sends after every telemetry message up to the frame's
    /// capture time, so all of those are then in [`Link::telemetry`]; `false` on `timeout`.
    /// (Any message stamped that late is not enough: the ATTITUDE of the frame's own physics
    /// step comes before its LOCAL_POSITION_NED, and a reader woken between the two would give
    /// the frame the previous velocity.)
    pub fn wait_frame_marker(&self, time_boot_ms: u32, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        self.inner
            .wait_for(deadline, |rx| rx.tel.last_marker_boot_ms.is_some_and(|t| t >= time_boot_ms).then_some(()))
            .is_some()
    }

    /// MAV_CMD_SET_MESSAGE_INTERVAL for `msg_id` at `rate_hz` (0 disables the stream), checking
    /// the ACK, with retries.
    pub fn request_message_interval(&self, msg_id: u32, rate_hz: f64) -> Result<(), LinkError> {
        if !rate_hz.is_finite() || rate_hz < 0.0 {
            return Err(LinkError::BadRate { msg_id, rate_hz });
        }
        let interval_us = if rate_hz == 0.0 {
            -1.0
        } else {
            (1e6 / rate_hz) as f32
        };
        self.command_long(
            apm::MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            [msg_id as f32, interval_us, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
    }

    /// Requests ATTITUDE and LOCAL_POSITION_NED at `telemetry_rate_hz` and SYS_STATUS at
    /// `sys_status_rate_hz`.
    pub fn request_telemetry(&self) -> Result<(), LinkError> {
        self.request_message_interval(msg_id::ATTITUDE, self.inner.telemetry_rate_hz)?;
        if self.inner.global_position {
            self.request_message_interval(msg_id::GLOBAL_POSITION_INT, self.inner.telemetry_rate_hz)?;
        }
        self.request_message_interval(msg_id::LOCAL_POSITION_NED, self.inner.telemetry_rate_hz)?;
        self.request_message_interval(msg_id::SYS_STATUS, self.inner.sys_status_rate_hz)
    }

    /// Reads one parameter by name (PARAM_REQUEST_READ -> PARAM_VALUE), with retries.
    pub fn read_param(&self, name: &str) -> Result<ParamValue, LinkError> {
        if name.is_empty() || name.len() > 16 || !name.is_ascii() {
            return Err(LinkError::BadParamName(name.to_string()));
        }
        let mut id = [0u8; 16];
        id[..name.len()].copy_from_slice(name.as_bytes());
        let attempts = self.inner.command_retries + 1;
        for attempt in 0..attempts {
            let seq0 = lock(&self.inner.rx).param_seq;
            let (target_system, target_component) = self.inner.fc().ok_or(LinkError::FcUnknown)?;
            let msg = MavMessage::PARAM_REQUEST_READ(apm::PARAM_REQUEST_READ_DATA {
                param_index: -1,
                target_system,
                target_component,
                param_id: CharArray::new(id),
                ..apm::PARAM_REQUEST_READ_DATA::DEFAULT
            });
            self.inner.send(&msg)?;
            let deadline = Instant::now() + self.inner.command_timeout;
            if let Some(p) = self.inner.wait_for(deadline, |rx| {
                rx.params
                    .iter_newest()
                    .find(|p| p.seq > seq0 && p.name() == name)
                    .copied()
            }) {
                return Ok(p);
            }
            log::debug!("read_param {name}: attempt {} timed out", attempt + 1);
        }
        Err(LinkError::NoParam {
            name: name.to_string(),
            attempts,
        })
    }

    /// Sets an ArduCopter flight mode (DO_SET_MODE, custom mode) and waits until the FC heartbeat
    /// shows it.
    pub fn set_mode(&self, custom_mode: u32) -> Result<(), LinkError> {
        let flag = apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as f32;
        self.command_long(
            apm::MavCmd::MAV_CMD_DO_SET_MODE,
            [flag, custom_mode as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
        )?;
        let deadline = Instant::now() + self.inner.confirm_timeout;
        match self.inner.wait_for(deadline, |rx| {
            (rx.tel.custom_mode == custom_mode).then_some(())
        }) {
            Some(()) => Ok(()),
            None => Err(LinkError::ModeNotConfirmed {
                expected: custom_mode,
                actual: self.telemetry().custom_mode,
                timeout_s: self.inner.confirm_timeout.as_secs_f64(),
            }),
        }
    }

    /// Switches to LAND (mode 9).
    pub fn land(&self) -> Result<(), LinkError> {
        self.set_mode(copter_mode::LAND)
    }

    /// Arms (COMPONENT_ARM_DISARM 1) and waits for an armed heartbeat. A refusal is
    /// [`LinkError::CommandRejected`] with the FC's STATUSTEXT reason when it sent one.
    pub fn arm(&self) -> Result<(), LinkError> {
        self.arm_disarm(true)
    }

    /// Disarms (COMPONENT_ARM_DISARM 0) and waits for a disarmed heartbeat.
    pub fn disarm(&self) -> Result<(), LinkError> {
        self.arm_disarm(false)
    }

    fn arm_disarm(&self, arm: bool) -> Result<(), LinkError> {
        self.command_long(
            apm::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [if arm { 1.0 } else { 0.0 }, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        )?;
        let deadline = Instant::now() + self.inner.confirm_timeout;
        match self
            .inner
            .wait_for(deadline, |rx| (rx.tel.armed == arm).then_some(()))
        {
            Some(()) => Ok(()),
            None => Err(LinkError::ArmNotConfirmed {
                armed: arm,
                timeout_s: self.inner.confirm_timeout.as_secs_f64(),
            }),
        }
    }

    /// Sends a STATUSTEXT from our component; text longer than 50 bytes is cut at a character
    /// boundary.
    pub fn send_statustext(&self, severity: Severity, text: &str) -> Result<(), LinkError> {
        self.inner.send_statustext_msg(severity, text)
    }

    /// Gives the flight controller a MAVLink 2 signing key (SETUP_SIGNING, initial timestamp
    /// now). MAVLink defines no acknowledgement: the FC signs its frames from then on, which a
    /// link opened with the same key sees ([`LinkStats::signed_ok`]). ArduPilot refuses while
    /// armed, and so does this (the FC's heartbeat says armed: [`LinkError::Armed`]).
    pub fn setup_signing(&self, key: &SigningKey) -> Result<(), LinkError> {
        let (target_system, target_component) = self.inner.fc().ok_or(LinkError::FcUnknown)?;
        if self.telemetry().armed {
            return Err(LinkError::Armed);
        }
        let msg = MavMessage::SETUP_SIGNING(apm::SETUP_SIGNING_DATA {
            initial_timestamp: signing::now_timestamp(),
            target_system,
            target_component,
            secret_key: key.0,
        });
        // Sent a few times: nothing acknowledges it, and a serial link may drop a frame.
        for _ in 0..3 {
            self.inner.send(&msg)?;
            std::thread::sleep(Duration::from_millis(50));
        }
        Ok(())
    }

    /// Sends any message from our sysid/compid (for commands the helpers do not cover).
    pub fn send_message(&self, msg: &MavMessage) -> Result<(), LinkError> {
        self.inner.send(msg)
    }

    /// COMMAND_LONG with ACK check and retries (confirmation counts up per retry).
    /// IN_PROGRESS extends the wait by one timeout per report.
    pub fn command_long(&self, command: apm::MavCmd, params: [f32; 7]) -> Result<(), LinkError> {
        let cmd_id = command as u32;
        let attempts = self.inner.command_retries + 1;
        for attempt in 0..attempts {
            let (ack0, text0) = {
                let rx = lock(&self.inner.rx);
                (rx.ack_seq, rx.text_seq)
            };
            let (target_system, target_component) = self.inner.fc().ok_or(LinkError::FcUnknown)?;
            let msg = MavMessage::COMMAND_LONG(apm::COMMAND_LONG_DATA {
                param1: params[0],
                param2: params[1],
                param3: params[2],
                param4: params[3],
                param5: params[4],
                param6: params[5],
                param7: params[6],
                command,
                target_system,
                target_component,
                confirmation: attempt.min(255) as u8,
                ..apm::COMMAND_LONG_DATA::DEFAULT
            });
            self.inner.send(&msg)?;
            let mut seen = ack0;
            let mut deadline = Instant::now() + self.inner.command_timeout;
            loop {
                let ack = self.inner.wait_for(deadline, |rx| {
                    rx.acks
                        .iter_newest()
                        .find(|a| a.seq > seen && a.command == cmd_id)
                        .copied()
                });
                let Some(ack) = ack else { break };
                seen = ack.seq;
                match ack.result {
                    0 => return Ok(()),
                    5 => deadline = Instant::now() + self.inner.command_timeout,
                    result => {
                        // ArduPilot sends the reason as STATUSTEXT just before the ACK; allow a
                        // little time for one that arrives after it.
                        let wait = Instant::now() + Duration::from_millis(200);
                        let text = self
                            .inner
                            .wait_for(wait, |rx| {
                                rx.texts.iter_newest().find(|t| t.seq > text0).copied()
                            })
                            .map(|t| t.text().to_string());
                        return Err(LinkError::CommandRejected {
                            command: cmd_id,
                            result,
                            statustext: text,
                        });
                    }
                }
            }
            log::debug!("MAV_CMD {cmd_id}: attempt {} got no ACK", attempt + 1);
        }
        Err(LinkError::NoAck {
            command: cmd_id,
            attempts,
        })
    }

    /// Stops the threads and closes the transport. Also done on drop.
    pub fn close(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.inner.shutdown.store(true, Ordering::SeqCst);
        self.inner.slot_cv.notify_all();
        self.inner.rx_cv.notify_all();
        if let Some(h) = self.sender.take() {
            let _ = h.join();
        }
        if let Some(h) = self.reader.take() {
            // Serial reads only return with data; do not hang on a silent port.
            if matches!(self.inner.url, LinkUrl::Serial { .. }) {
                drop(h);
            } else {
                let _ = h.join();
            }
        }
        lock(&self.inner.rx).tel.state = LinkState::Closed;
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.shutdown();
    }
}

impl Inner {
    /// The one-way latch ([`Link::stop_setpoints`]); `why` goes to the log.
    fn stop_setpoints(&self, why: &str) {
        // Taking the gate waits for a setpoint write in progress; afterwards the sender sees the
        // latch before any further write.
        let _gate = lock(&self.setpoint_gate);
        let was = self.stopped.swap(true, Ordering::SeqCst);
        lock(&self.slot).latest = None;
        if !was {
            log::warn!("link: setpoint stream stopped (latched {why})");
        }
    }

    fn mono_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    /// Waits on the rx condvar until `f` yields a value or the deadline passes.
    fn wait_for<T>(
        &self,
        deadline: Instant,
        mut f: impl FnMut(&RxState) -> Option<T>,
    ) -> Option<T> {
        let mut rx = lock(&self.rx);
        loop {
            if let Some(t) = f(&rx) {
                return Some(t);
            }
            let now = Instant::now();
            if now >= deadline || self.shutdown.load(Ordering::SeqCst) {
                return None;
            }
            rx = match self.rx_cv.wait_timeout(rx, deadline - now) {
                Ok((g, _)) => g,
                Err(e) => e.into_inner().0,
            };
        }
    }

    /// The FC's (sysid, compid) once known.
    fn fc(&self) -> Option<(u8, u8)> {
        let v = self.fc_ids.load(Ordering::SeqCst);
        (v & FC_KNOWN != 0).then_some(((v >> 8) as u8, v as u8))
    }

    /// Our system id: configured, or the FC's once known.
    fn own_sysid(&self) -> Option<u8> {
        self.own_sysid_cfg.or_else(|| self.fc().map(|f| f.0))
    }

    fn current_conn(&self) -> Option<Arc<Conn>> {
        lock(&self.conn).clone()
    }

    /// Serializes `msg` as MAVLink 2 from our ids into the reused buffer, writes it and copies it
    /// to the sink. Sequence numbers follow write order (one tx lock).
    fn send(&self, msg: &MavMessage) -> Result<(), LinkError> {
        let c = &self.counters;
        let Some(conn) = self.current_conn() else {
            c.send_skipped.fetch_add(1, Ordering::Relaxed);
            return Err(LinkError::NotConnected);
        };
        let Some(own_sysid) = self.own_sysid() else {
            c.send_skipped.fetch_add(1, Ordering::Relaxed);
            return Err(LinkError::FcUnknown);
        };
        let mut tx = lock(&self.tx);
        let header = MavHeader {
            system_id: u32::from(own_sysid),
            component_id: self.own_compid,
            sequence: tx.seq,
        };
        let TxState { seq, raw, signer } = &mut *tx;
        if let MAVLinkMessageRaw::V2(r) = raw {
            match signer {
                Some(sg) => sg.serialize_signed(r, header, msg, signing::now_timestamp()),
                None => r.serialize_message(header, msg),
            }
        }
        match conn.send_raw(raw) {
            Ok(0) => {
                c.send_skipped.fetch_add(1, Ordering::Relaxed);
                Err(LinkError::NotConnected)
            }
            Ok(_) => {
                *seq = seq.wrapping_add(1);
                c.sent.fetch_add(1, Ordering::Relaxed);
                if let Some(sink) = lock(&self.sink).as_mut() {
                    if let MAVLinkMessageRaw::V2(r) = raw {
                        sink.on_packet(PacketDirection::Sent, self.mono_s(), r.raw_bytes());
                    }
                }
                Ok(())
            }
            Err(e) => {
                c.send_errors.fetch_add(1, Ordering::Relaxed);
                log::debug!("link send {}: {e}", msg.message_name());
                Err(LinkError::Send(e))
            }
        }
    }

    fn heartbeat_msg(&self) -> MavMessage {
        MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: apm::MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: apm::MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: apm::MavModeFlag::empty(),
            system_status: apm::MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
            ..apm::HEARTBEAT_DATA::DEFAULT
        })
    }

    fn setpoint_msg(&self, sp: &LinkSetpoint) -> MavMessage {
        let (target_system, target_component) = self.fc().unwrap_or((0, 0));
        MavMessage::SET_ATTITUDE_TARGET(apm::SET_ATTITUDE_TARGET_DATA {
            time_boot_ms: sp.time_boot_ms,
            q: sp.q,
            body_roll_rate: 0.0,
            body_pitch_rate: 0.0,
            body_yaw_rate: sp.body_yaw_rate_rads,
            thrust: sp.thrust,
            target_system,
            target_component,
            type_mask: apm::AttitudeTargetTypemask::from_bits_truncate(sp.type_mask),
            ..apm::SET_ATTITUDE_TARGET_DATA::DEFAULT
        })
    }

    /// Writes a setpoint unless the latch is set; the gate makes the check and the write atomic
    /// with respect to `stop_setpoints`.
    fn send_setpoint(&self, sp: &LinkSetpoint) {
        let _gate = lock(&self.setpoint_gate);
        if self.stopped.load(Ordering::SeqCst) || self.fc().is_none() {
            return;
        }
        let msg = self.setpoint_msg(sp);
        if self.send(&msg).is_ok() {
            self.counters.setpoints_sent.fetch_add(1, Ordering::Relaxed);
        }
    }

    fn set_state(&self, state: LinkState) {
        lock(&self.rx).tel.state = state;
        self.rx_cv.notify_all();
    }

    /// Checks a frame's signature (when signing is on); `false`: it is to be ignored. Counts
    /// every verdict and reports rejections at most every [`REJECT_REPORT_PERIOD_S`].
    fn check_signature(&self, raw: &MAVLinkMessageRaw, signing: &mut RxSigning) -> bool {
        let verdict = match raw {
            MAVLinkMessageRaw::V1(_) => Verdict::Unsigned,
            MAVLinkMessageRaw::V2(r) => signing.verifier.check(r, signing::now_timestamp()),
        };
        let c = &self.counters;
        let slot = match verdict {
            Verdict::Valid => {
                c.signed_ok.fetch_add(1, Ordering::Relaxed);
                return true;
            }
            Verdict::Unsigned => {
                c.unsigned.fetch_add(1, Ordering::Relaxed);
                0
            }
            Verdict::BadSignature => {
                c.bad_signature.fetch_add(1, Ordering::Relaxed);
                1
            }
            Verdict::Replayed => {
                c.replayed.fetch_add(1, Ordering::Relaxed);
                2
            }
        };
        if !signing.require_signed {
            return true;
        }
        signing.pending[slot] += 1;
        signing.first.get_or_insert((raw.system_id() as u8, raw.component_id(), raw.message_id()));
        false
    }

    /// Logs (and tells the ground station, by STATUSTEXT) what the signature check rejected
    /// since the last report, at most every [`REJECT_REPORT_PERIOD_S`].
    fn report_rejections(&self, signing: &mut RxSigning, now_s: f64) {
        let [u, b, r] = signing.pending;
        if u + b + r == 0 || now_s - signing.last_report_s < REJECT_REPORT_PERIOD_S {
            return;
        }
        let (sys, comp, msg) = signing.first.unwrap_or_default();
        log::warn!(
            "link: ignored {u} unsigned, {b} badly signed and {r} replayed frames since the last report \
             (the first from sysid {sys} compid {comp}, message {msg})"
        );
        let mut text = heapless::String::<STATUSTEXT_MAX_LEN>::new();
        let _ = std::fmt::Write::write_fmt(&mut text, format_args!("GRIL ignored {u} unsigned {b} badsig {r} replay"));
        let _ = self.send_statustext_msg(Severity::Warning, &text);
        signing.pending = [0; 3];
        signing.first = None;
        signing.last_report_s = now_s;
    }

    /// Handles one CRC-valid frame.
    fn on_frame(&self, raw: &MAVLinkMessageRaw, time_cb: &mut Option<TimeCallback>, signing: Option<&mut RxSigning>) {
        let now_s = self.mono_s();
        let trusted = match signing {
            Some(sg) => {
                let ok = self.check_signature(raw, sg);
                self.report_rejections(sg, now_s);
                ok
            }
            None => true,
        };
        // The takeover latch acts on the FC's heartbeat before anything else, the flight log
        // included: a setpoint being written holds the gate, so in the log every setpoint sent
        // comes before the heartbeat that latched, and none after it.
        let latch = self.takeover_mode.load(Ordering::SeqCst);
        let from_fc = raw.system_id() <= 255 && self.fc() == Some((raw.system_id() as u8, raw.component_id()));
        if trusted && latch != 0 && raw.message_id() == 0 && from_fc {
            if let Ok(MavMessage::HEARTBEAT(h)) = MavMessage::parse(raw.version(), 0, raw.payload()) {
                let armed = h.base_mode.contains(apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                if u64::from(h.custom_mode) + 1 != latch || !armed {
                    self.stop_setpoints("in the reader: the FC left the commanded mode or disarmed");
                }
            }
        }
        if let Some(sink) = lock(&self.sink).as_mut() {
            let bytes = match raw {
                MAVLinkMessageRaw::V1(r) => r.raw_bytes(),
                MAVLinkMessageRaw::V2(r) => r.raw_bytes(),
            };
            sink.on_packet(PacketDirection::Received, now_s, bytes);
        }
        if !trusted {
            return;
        }
        let c = &self.counters;
        if self.fc().is_none() && raw.message_id() == 0 {
            self.maybe_lock_fc(raw);
        }
        // The ids may have been learned from this very frame (re-read, not `from_fc`).
        if !(raw.system_id() <= 255 && self.fc() == Some((raw.system_id() as u8, raw.component_id()))) {
            c.dropped_foreign.fetch_add(1, Ordering::Relaxed);
            return;
        }
        let msg = match MavMessage::parse(raw.version(), raw.message_id(), raw.payload()) {
            Ok(m) => m,
            Err(e) => {
                c.garbage.fetch_add(1, Ordering::Relaxed);
                log::debug!("link: undecodable frame id {}: {e}", raw.message_id());
                return;
            }
        };
        c.received.fetch_add(1, Ordering::Relaxed);
        let mut boot_ms = None;
        {
            let mut rx = lock(&self.rx);
            let rx = &mut *rx;
            let tel = &mut rx.tel;
            tel.last_rx_mono_s = Some(now_s);
            if matches!(
                tel.state,
                LinkState::Connecting | LinkState::Reconnecting { .. }
            ) {
                tel.state = LinkState::Connected;
            }
            match &msg {
                MavMessage::HEARTBEAT(h) => {
                    tel.fc_heartbeat_mono_s = Some(now_s);
                    tel.fc_heartbeat_boot_ms = tel.last_time_boot_ms;
                    tel.fc_heartbeats += 1;
                    tel.custom_mode = h.custom_mode;
                    tel.base_mode = h.base_mode.bits();
                    tel.armed = h
                        .base_mode
                        .contains(apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                    tel.system_status = h.system_status as u8;
                    tel.mav_type = h.mavtype as u8;
                    tel.autopilot = h.autopilot as u8;
                }
                MavMessage::ATTITUDE(a) => {
                    boot_ms = Some(a.time_boot_ms);
                    tel.attitude = Some(AttitudeSample {
                        time_boot_ms: a.time_boot_ms,
                        roll_rad: a.roll,
                        pitch_rad: a.pitch,
                        yaw_rad: a.yaw,
                        rollspeed_rads: a.rollspeed,
                        pitchspeed_rads: a.pitchspeed,
                        yawspeed_rads: a.yawspeed,
                        rx_mono_s: now_s,
                    });
                }
                MavMessage::GLOBAL_POSITION_INT(g) => {
                    boot_ms = Some(g.time_boot_ms);
                    tel.global_position = Some(GlobalPositionSample {
                        time_boot_ms: g.time_boot_ms,
                        relative_alt_m: g.relative_alt as f32 * 1e-3,
                        vz_mps: f32::from(g.vz) * 1e-2,
                        rx_mono_s: now_s,
                    });
                }
                MavMessage::LOCAL_POSITION_NED(p) => {
                    boot_ms = Some(p.time_boot_ms);
                    tel.local_position = Some(LocalPositionSample {
                        time_boot_ms: p.time_boot_ms,
                        x_m: p.x,
                        y_m: p.y,
                        z_m: p.z,
                        vx_mps: p.vx,
                        vy_mps: p.vy,
                        vz_mps: p.vz,
                        rx_mono_s: now_s,
                    });
                }
                MavMessage::SYSTEM_TIME(t) => {
                    boot_ms = Some(t.time_boot_ms);
                    tel.last_marker_boot_ms = Some(tel.last_marker_boot_ms.map_or(t.time_boot_ms, |l| l.max(t.time_boot_ms)));
                }
                MavMessage::SYS_STATUS(s) => {
                    tel.battery = Some(BatterySample {
                        voltage_v: (s.voltage_battery != u16::MAX)
                            .then(|| f32::from(s.voltage_battery) * 1e-3),
                        current_a: (s.current_battery >= 0)
                            .then(|| f32::from(s.current_battery) * 1e-2),
                        remaining_pct: u8::try_from(s.battery_remaining).ok(),
                        rx_mono_s: now_s,
                    });
                }
                MavMessage::STATUSTEXT(t) => {
                    rx.text_seq += 1;
                    let st = StatusText::from_wire(t.severity as u8, &t.text[..], rx.text_seq);
                    log::info!("FC: {}", st.text());
                    rx.texts.push(st);
                    tel.last_statustext = Some(st);
                }
                MavMessage::COMMAND_ACK(a) => {
                    rx.ack_seq += 1;
                    let ack = CommandAck {
                        command: a.command as u32,
                        result: a.result as u8,
                        seq: rx.ack_seq,
                    };
                    rx.acks.push(ack);
                    tel.last_ack = Some(ack);
                }
                MavMessage::PARAM_VALUE(p) => {
                    rx.param_seq += 1;
                    let mut id = [0u8; 16];
                    id.copy_from_slice(&p.param_id[..16]);
                    let pv = ParamValue::new(
                        id,
                        p.param_value,
                        p.param_type as u8,
                        p.param_index,
                        p.param_count,
                        rx.param_seq,
                    );
                    rx.params.push(pv);
                    tel.last_param = Some(pv);
                }
                _ => {}
            }
            if let Some(t) = boot_ms {
                tel.last_time_boot_ms = Some(tel.last_time_boot_ms.map_or(t, |l| l.max(t)));
            }
        }
        self.rx_cv.notify_all();
        if let (Some(t), Some(cb)) = (boot_ms, time_cb.as_mut()) {
            cb(t);
        }
    }
}

impl Inner {
    /// The link's shared state for `opts` (validated) on `conn` (`None`: not connected, as the
    /// fuzzing harness uses it), and the reader's signature check.
    fn new(url: &LinkUrl, opts: &LinkOptions, conn: Option<Conn>, sink: Option<Box<dyn PacketSink>>) -> (Inner, Option<RxSigning>) {
        let fc_ids = if opts.fc_sysid != 0 && opts.fc_compid != 0 {
            FC_KNOWN | u32::from(opts.fc_sysid) << 8 | u32::from(opts.fc_compid)
        } else {
            0
        };
        let signer = opts.signing.as_ref().map(|s| Signer::new(s.key.clone(), s.link_id));
        let rx_signing = opts.signing.as_ref().map(|s| RxSigning {
            verifier: Verifier::new(s.key.clone()),
            require_signed: s.require_signed,
            pending: [0; 3],
            first: None,
            last_report_s: 0.0,
        });
        let inner = Inner {
            url: url.clone(),
            fc_sysid_cfg: opts.fc_sysid,
            fc_compid_cfg: opts.fc_compid,
            fc_ids: AtomicU32::new(fc_ids),
            own_sysid_cfg: opts.own_sysid,
            own_compid: opts.own_compid,
            heartbeat_period: Duration::from_secs_f64(1.0 / opts.heartbeat_rate_hz),
            setpoint_period: Duration::from_secs_f64(1.0 / opts.setpoint_rate_hz),
            attention_period: (opts.attention_rate_hz > 0.0).then(|| Duration::from_secs_f64(1.0 / opts.attention_rate_hz)),
            telemetry_rate_hz: opts.telemetry_rate_hz,
            sys_status_rate_hz: opts.sys_status_rate_hz,
            fc_heartbeat_timeout_s: opts.fc_heartbeat_timeout_s,
            setpoint_max_age: Duration::from_secs_f64(opts.setpoint_max_age_s),
            command_timeout: Duration::from_secs_f64(opts.command_timeout_s),
            command_retries: opts.command_retries,
            confirm_timeout: Duration::from_secs_f64(opts.confirm_timeout_s),
            global_position: opts.global_position,
            start: Instant::now(),
            conn: Mutex::new(conn.map(Arc::new)),
            rx: Mutex::new(RxState {
                tel: Telemetry::default(),
                acks: Ring::new(),
                params: Ring::new(),
                texts: Ring::new(),
                ack_seq: 0,
                param_seq: 0,
                text_seq: 0,
            }),
            rx_cv: Condvar::new(),
            slot: Mutex::new(Slot {
                latest: None,
                posted_seq: 0,
                posted_at: None,
                attention: None,
            }),
            slot_cv: Condvar::new(),
            setpoint_gate: Mutex::new(()),
            stopped: AtomicBool::new(false),
            takeover_mode: AtomicU64::new(0),
            shutdown: AtomicBool::new(false),
            tx: Mutex::new(TxState {
                seq: 0,
                raw: MAVLinkMessageRaw::V2(MAVLinkV2MessageRaw::new()),
                signer,
            }),
            sink: Mutex::new(sink),
            counters: Counters::default(),
        };
        (inner, rx_signing)
    }
}

impl Inner {
    /// Learns the FC's ids from an autopilot HEARTBEAT (one that names an autopilot, from the
    /// configured sysid / compid where one is configured), once.
    fn maybe_lock_fc(&self, raw: &MAVLinkMessageRaw) {
        let (sys, comp) = (raw.system_id(), raw.component_id());
        if sys == 0 || sys > 255 || comp == 0 {
            return;
        }
        let sys = sys as u8;
        if (self.fc_sysid_cfg != 0 && self.fc_sysid_cfg != sys) || (self.fc_compid_cfg != 0 && self.fc_compid_cfg != comp) {
            return;
        }
        let Ok(MavMessage::HEARTBEAT(h)) = MavMessage::parse(raw.version(), 0, raw.payload()) else {
            return;
        };
        if h.autopilot == apm::MavAutopilot::MAV_AUTOPILOT_INVALID
            || matches!(h.mavtype, apm::MavType::MAV_TYPE_GCS | apm::MavType::MAV_TYPE_ONBOARD_CONTROLLER)
        {
            return;
        }
        let ids = FC_KNOWN | u32::from(sys) << 8 | u32::from(comp);
        if self.fc_ids.compare_exchange(0, ids, Ordering::SeqCst, Ordering::SeqCst).is_ok() {
            log::info!(
                "link {}: flight controller is sysid {sys} compid {comp} ({:?}); locked, other systems ignored",
                self.url,
                h.autopilot
            );
        }
    }

    /// A STATUSTEXT from our component (see [`Link::send_statustext`]).
    fn send_statustext_msg(&self, severity: Severity, text: &str) -> Result<(), LinkError> {
        let mut n = text.len().min(STATUSTEXT_MAX_LEN);
        while !text.is_char_boundary(n) {
            n -= 1;
        }
        let mut buf = [0u8; STATUSTEXT_MAX_LEN];
        buf[..n].copy_from_slice(&text.as_bytes()[..n]);
        let msg = MavMessage::STATUSTEXT(apm::STATUSTEXT_DATA {
            severity: severity.to_mav(),
            text: CharArray::new(buf),
            ..apm::STATUSTEXT_DATA::DEFAULT
        });
        self.send(&msg)
    }
}

fn is_disconnect(e: &std::io::Error) -> bool {
    use std::io::ErrorKind as K;
    matches!(
        e.kind(),
        K::UnexpectedEof
            | K::ConnectionReset
            | K::ConnectionAborted
            | K::BrokenPipe
            | K::NotConnected
    )
}

fn reader_loop(inner: &Inner, mut time_cb: Option<TimeCallback>, mut signing: Option<RxSigning>) {
    let c = &inner.counters;
    while !inner.shutdown.load(Ordering::SeqCst) {
        let Some(conn) = inner.current_conn() else {
            reconnect(inner);
            continue;
        };
        match conn.recv_raw() {
            Ok(raw) => inner.on_frame(&raw, &mut time_cb, signing.as_mut()),
            Err(MessageReadError::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(MessageReadError::Io(e)) if inner.url.is_tcp() && is_disconnect(&e) => {
                log::warn!("link {}: connection lost ({e}); reconnecting", inner.url);
                *lock(&inner.conn) = None;
                inner.set_state(LinkState::Reconnecting { attempts: 0 });
            }
            Err(MessageReadError::Io(e)) => {
                c.read_errors.fetch_add(1, Ordering::Relaxed);
                log::debug!("link {}: read error: {e}", inner.url);
                // Do not spin on a persistent error.
                std::thread::sleep(Duration::from_millis(10));
            }
            Err(MessageReadError::Parse(e)) => {
                c.garbage.fetch_add(1, Ordering::Relaxed);
                log::debug!("link {}: parse error: {e}", inner.url);
            }
        }
    }
}

/// TCP only: re-opens the connection with exponential backoff until it works or shutdown.
fn reconnect(inner: &Inner) {
    let mut backoff = RECONNECT_BACKOFF_MIN;
    let mut attempts = 0u32;
    while !inner.shutdown.load(Ordering::SeqCst) {
        attempts += 1;
        inner.set_state(LinkState::Reconnecting { attempts });
        match open_conn(&inner.url, Duration::from_secs(1)) {
            Ok(conn) => {
                *lock(&inner.conn) = Some(Arc::new(conn));
                inner.counters.reconnects.fetch_add(1, Ordering::Relaxed);
                log::info!("link {}: reconnected after {attempts} attempts", inner.url);
                return;
            }
            Err(e) => {
                log::debug!("link {}: reconnect attempt {attempts}: {e}", inner.url);
                // Sleep in small steps so shutdown stays prompt.
                let until = Instant::now() + backoff;
                while Instant::now() < until && !inner.shutdown.load(Ordering::SeqCst) {
                    std::thread::sleep(Duration::from_millis(20));
                }
                backoff = (backoff * 2).min(RECONNECT_BACKOFF_MAX);
            }
        }
    }
}

/// The NAMED_VALUE_FLOATs of one attention sample, in [`ATTENTION_NAMES`] order (no gaze
/// values without a gaze head).
pub fn attention_messages(sample: &AttentionSample) -> impl Iterator<Item = MavMessage> + '_ {
    let gaze = sample.gaze.map_or([None, None], |g| [Some(g[0]), Some(g[1])]);
    let values = [gaze[0], gaze[1], Some(sample.action[0]), Some(sample.action[1]), Some(sample.action[2]), Some(sample.action[3])];
    ATTENTION_NAMES.iter().zip(values).filter_map(move |(name, v)| {
        let mut id = [0u8; 10];
        id[..name.len()].copy_from_slice(name.as_bytes());
        v.map(|value| {
            MavMessage::NAMED_VALUE_FLOAT(apm::NAMED_VALUE_FLOAT_DATA {
                time_boot_ms: sample.time_boot_ms,
                value,
                name: CharArray::new(id),
            })
        })
    })
}

fn sender_loop(inner: &Inner) {
    let hb_msg = inner.heartbeat_msg();
    let mut next_hb = Instant::now();
    let mut next_sp = Instant::now() + inner.setpoint_period;
    let mut next_att = Instant::now();
    let mut sent_seq = 0u64;
    loop {
        if inner.shutdown.load(Ordering::SeqCst) {
            return;
        }
        let now = Instant::now();
        if let Some(period) = inner.attention_period {
            if now >= next_att {
                let sample = lock(&inner.slot).attention.take();
                if let Some(sample) = sample {
                    for msg in attention_messages(&sample) {
                        if inner.send(&msg).is_ok() {
                            inner.counters.attention_sent.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    next_att = now + period;
                }
            }
        }
        if now >= next_hb {
            if inner.send(&hb_msg).is_ok() {
                inner
                    .counters
                    .heartbeats_sent
                    .fetch_add(1, Ordering::Relaxed);
            }
            next_hb += inner.heartbeat_period;
            if next_hb <= now {
                next_hb = now + inner.heartbeat_period;
            }
        }
        let slot = lock(&inner.slot);
        let fresh = slot.posted_seq != sent_seq;
        let young = slot
            .posted_at
            .is_some_and(|t| now.duration_since(t) <= inner.setpoint_max_age);
        let due = now >= next_sp;
        if let (Some(sp), true) = (slot.latest, fresh || (due && young)) {
            sent_seq = slot.posted_seq;
            drop(slot);
            inner.send_setpoint(&sp);
            if fresh {
                // A new setpoint restarts the period, so the stream never bursts.
                next_sp = now + inner.setpoint_period;
            } else {
                next_sp += inner.setpoint_period;
                if next_sp <= now {
                    next_sp = now + inner.setpoint_period;
                }
            }
            continue;
        }
        sent_seq = slot.posted_seq;
        if due {
            next_sp = now + inner.setpoint_period;
        }
        let mut wake = next_hb.min(next_sp);
        let attention_due = inner.attention_period.is_some() && slot.attention.is_some();
        if attention_due {
            wake = wake.min(next_att);
        }
        let wait = wake.saturating_duration_since(Instant::now());
        let att_on = inner.attention_period.is_some();
        let _unused = inner.slot_cv.wait_timeout_while(slot, wait, |s| {
            s.posted_seq == sent_seq
                && !(att_on && !attention_due && s.attention.is_some())
                && !inner.shutdown.load(Ordering::SeqCst)
        });
    }
}

/// Fuzzing entry points (`fuzz/`): the pilot's receive path without threads or sockets.
#[doc(hidden)]
pub mod fuzzing {
    use super::*;

    /// The reader's side of a link: frames found in a byte stream (the mavlink crate's framing,
    /// MAVLink 1 and 2, as the connection reads them) go through the same `on_frame` as on a
    /// real link: signature check, takeover latch, FC-id lock, source filter, telemetry.
    pub struct RxHarness {
        inner: Inner,
        signing: Option<RxSigning>,
        time_cb: Option<TimeCallback>,
    }

    impl RxHarness {
        /// With `key`: signing on (`require_signed` as given). `auto_ids`: FC ids learned from
        /// the first autopilot heartbeat (else 1/1). `engaged_mode`: the takeover latch armed
        /// for that mode.
        pub fn new(key: Option<[u8; 32]>, require_signed: bool, auto_ids: bool, engaged_mode: Option<u32>) -> RxHarness {
            let url = LinkUrl::Tcp { host: "fuzz".into(), port: 1 };
            let opts = LinkOptions {
                fc_sysid: if auto_ids { 0 } else { 1 },
                fc_compid: if auto_ids { 0 } else { 1 },
                signing: key.map(|k| SigningOptions { key: SigningKey(k), link_id: 0, require_signed }),
                attention_rate_hz: 5.0,
                ..LinkOptions::default()
            };
            let (inner, signing) = Inner::new(&url, &opts, None, None);
            if let Some(m) = engaged_mode {
                inner.takeover_mode.store(u64::from(m) + 1, Ordering::SeqCst);
            }
            let time_cb: Option<TimeCallback> = Some(Box::new(|_ms| {}));
            RxHarness { inner, signing, time_cb }
        }

        /// Feeds a byte stream; returns the frames handled.
        pub fn feed(&mut self, bytes: &[u8]) -> usize {
            let mut reader = mavlink::MavlinkReader::new(bytes);
            let mut n = 0;
            loop {
                match reader.read_any_raw_message::<MavMessage>() {
                    Ok(raw) => {
                        self.inner.on_frame(&raw, &mut self.time_cb, self.signing.as_mut());
                        n += 1;
                    }
                    Err(MessageReadError::Io(_)) => return n,
                    Err(_) => {}
                }
            }
        }

        /// The telemetry so far.
        pub fn telemetry(&self) -> Telemetry {
            lock(&self.inner.rx).tel
        }

        /// Whether the takeover latch stopped the setpoint stream.
        pub fn stopped(&self) -> bool {
            self.inner.stopped.load(Ordering::SeqCst)
        }

        /// The FC's ids, once known.
        pub fn fc_ids(&self) -> Option<(u8, u8)> {
            self.inner.fc()
        }
    }
}
