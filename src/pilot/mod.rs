//! The onboard real-time loop: camera -> policy -> failsafe -> mapper -> safety gate -> link.
//!
//! [`fly`] runs one flight: it loads and verifies the model (refusing to fly on any contract or
//! hash error), opens the flight log, starts the camera capture and the MAVLink link, waits for
//! the flight controller, requests telemetry, reads `GUID_OPTIONS` to fix the thrust semantics,
//! and then either arms and takes off itself (`link.auto_arm`, SITL) or waits until a person has
//! put the vehicle in the commanded mode and armed it (a real deployment). From then on one tick
//! runs per camera frame, and at least every [`TICK_PERIOD_S`] without one, so the failsafe checks
//! run at >= 50 Hz whatever the camera does.
//!
//! The per-tick decisions live in [`TickCore`] (no IO, no allocation): failsafe step, mapping,
//! safety gate, yaw integration, take-off climb, LAND bookkeeping. [`fly`] is the IO shell around
//! it: frames, inference, telemetry, setpoints, STATUSTEXT, flight log, latency statistics.
//!
//! Behaviour decisions (what a drone engineer should expect):
//! - **Time.** Every time the failsafe sees comes from one clock: monotonic in flight, the
//!   simulator's time in lockstep ([`ClockChoice::Lockstep`], fed by telemetry `time_boot_ms` and
//!   advanced to each frame's capture time). A frame's age is `clock - capture time` in lockstep;
//!   in monotonic mode it is measured from the frame's *arrival* on this computer, because the
//!   camera's `X-Timestamp` is on the sender's clock. In lockstep the heartbeat age is measured in
//!   simulated time too (a slow host must not look like a dead link), with a wall-clock backstop
//!   ([`LOCKSTEP_WALL_SLACK_S`]) for a simulator that stopped altogether; the inference-overrun
//!   check is off in lockstep (the world waits for the pilot and models its compute latency; wall
//!   time would make runs depend on the host), while the latency is still measured and logged.
//!   In lockstep the loop ticks on frames only: a tick without a new frame runs only once the
//!   clock is [`LOCKSTEP_IDLE_TICK_S`] past the newest frame (frames are missing) or none has
//!   come for [`LOCKSTEP_IDLE_WALL_S`] of wall time. With the simulator's start hold and its
//!   filter of the link's repeats, a lockstep flight is then the same flight on every run, tick
//!   for tick (`hil_tests/sitl.rs` flies the shipped model twice and compares).
//! - **Setpoint stamps.** `time_boot_ms` of every setpoint is the capture time of the newest frame
//!   the pilot has seen (lockstep answers frame k with frame k's stamp; a stamp from the
//!   telemetry clock could "answer" frames the pilot never saw).
//! - **Policy setpoints** go out once per new inference (the link repeats the latest at
//!   `setpoint_rate_hz`); **level setpoints** (hold, link lost, take-off climb, LAND pending) go
//!   out every tick, so the slew limits walk the vehicle level even without frames.
//! - **LAND**: on the tick the failsafe enters LAND the loop first posts a level setpoint (the
//!   link keeps repeating it), then commands LAND; only once the FC confirms LAND does it latch the
//!   setpoint stream off. An unconfirmed LAND keeps level setpoints flowing and is retried every
//!   [`LAND_RETRY_S`].
//! - **Someone else's mode change or disarm** latches the setpoint stream off in the same tick
//!   and the pilot never commands again; it keeps logging until the vehicle is disarmed.
//! - **Take-off** (auto_arm only): level attitude, climb at [`TAKEOFF_CLIMB_THROTTLE`] through the
//!   safety gate until the height above take-off reaches `link.takeoff_alt_m`, then the policy is
//!   engaged. A take-off that does not reach the height within [`takeoff_timeout_s`] lands.
//! - **Operator engage** (no auto_arm): the pilot sends nothing until the FC reports the commanded
//!   mode *and* armed; arming or mode changes before that are the operator's business.
//! - **Stop request** (SIGINT/SIGTERM): if the pilot is commanding, it commands LAND (the FC
//!   lands on its own from there), latches the setpoint stream off and returns.
//! - **Exit** when landed and disarmed after LAND (state DONE), when the operator has taken over
//!   and disarmed, on a stop request, or when the FC link has been gone for
//!   `failsafe.fc_heartbeat_timeout_s` after the mission ended.
//! - **No panics, no per-tick allocation** in the loop: inference errors count as non-finite
//!   outputs (the failsafe holds), link and log errors are counted and logged (rate-limited).

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use crate::camera::mjpeg::{MjpegSource, MjpegTiming};
use crate::camera::replay::ReplaySource;
use crate::camera::{mono_now_s, spawn_capture, CameraError, CameraStats, Frame, FrameSource};
use crate::clock::{Clock, MonotonicClock, SimClock};
use crate::config::{
    CameraConfig, CameraSource, ConfigError, HeightSource, ModelConfig, PilotConfig, Profile,
};
use crate::control::{
    resolve_hover_thrust, resolve_vertical, throttle_to_thrust, to_setpoint, Action, AltitudeInfo, AttitudeCommand,
    GateReport, Mapper, MappingError, SafetyGate, SafetyLimits, Setpoint, VerticalMode,
    YawIntegrator,
};
use crate::failsafe::{Command, Failsafe, FailsafeDecision, FailsafeInputs, State, Transition};
use crate::flightlog::{FlightLog, FlightLogError, LoggedSetpoint, StageLatencies, TickRecord};
use crate::link::{
    AttentionSample, Link, LinkError, LinkOptions, LinkSetpoint, LinkStats, LinkUrl, PacketDirection, PacketSink,
    Severity, SigningOptions, Telemetry,
};
use crate::policy::{Inference, Policy, PolicyError, PolicyOptions, PolicyPrototype};

/// Longest time between two ticks without a frame, s (failsafe checks at >= 50 Hz).
pub const TICK_PERIOD_S: f64 = 0.02;
/// Normalized throttle of the take-off climb in climb-rate mode (0.6: 0.8 on the thrust field,
/// 60 % of WPNAV_SPEED_UP).
pub const TAKEOFF_CLIMB_THROTTLE: f64 = 0.6;

/// Normalized throttle of the take-off climb in raw-thrust mode (a little above hover).
pub const TAKEOFF_THRUST_THROTTLE: f64 = 0.15;
/// Retry period of an unconfirmed LAND command, s (clock time).
pub const LAND_RETRY_S: f64 = 1.0;
/// Lockstep: the wall-clock heartbeat age minus this counts too, so a simulator that stopped
/// sending anything (its clock frozen) still reads as a lost link, s.
pub const LOCKSTEP_WALL_SLACK_S: f64 = 8.0;
/// Lockstep: a tick without a new frame runs only once the clock is this far past the newest
/// frame's capture time (frames are missing: a stopped camera, a stalled server), s (sim).
/// Otherwise ticks come from frames only, so what the pilot sends, and at which simulated time,
/// does not depend on the host's speed. Above the 15 Hz SITL camera's 66.7 ms frame period, below
/// the default stale-frame limit (0.3 s).
pub const LOCKSTEP_IDLE_TICK_S: f64 = 0.2;
/// Lockstep: ... or once no frame has arrived for this long, s (wall; a simulator that stopped).
pub const LOCKSTEP_IDLE_WALL_S: f64 = 1.0;
/// Lockstep: how long a new frame waits for the telemetry up to its capture time (the
/// simulator's SYSTEM_TIME stamped with the capture time, sent just before the frame), s (wall).
/// The frame and the telemetry come over two sockets; without the wait, a busy host could run
/// the tick on older telemetry (a body-velocity context, the height), and the flight would
/// depend on the host's speed. After [`LOCKSTEP_SYNC_MAX_MISSES`] waits in a row that time out
/// (a simulator that sends no such marker), the wait is switched off for the flight.
pub const LOCKSTEP_SYNC_WAIT_S: f64 = 1.0;
/// Lockstep: consecutive timed-out telemetry waits that switch the wait off.
pub const LOCKSTEP_SYNC_MAX_MISSES: u32 = 3;
/// How long the start-up waits for the first ATTITUDE after requesting telemetry, s (wall).
pub const TELEMETRY_WAIT_S: f64 = 5.0;
/// Transitions kept in the [`FlightSummary`] (more are counted, not kept).
pub const MAX_TRANSITIONS: usize = 256;

/// Take-off time limit for a take-off height, s: 15 s plus 2 s per metre.
pub fn takeoff_timeout_s(takeoff_alt_m: f64) -> f64 {
    15.0 + 2.0 * takeoff_alt_m.max(0.0)
}

// ---------------------------------------------------------------------------------------------
// Options, errors

/// Which clock the loop runs on.
#[derive(Debug, Clone)]
pub enum ClockChoice {
    /// Wall-time monotonic clock (a real flight, or free-running SITL).
    Monotonic,
    /// Lockstep SITL: the simulator's time, advanced by telemetry `time_boot_ms` and frame
    /// capture stamps.
    Lockstep(Arc<SimClock>),
}

/// How [`fly`] runs.
#[derive(Debug, Clone)]
pub struct FlyOptions {
    /// Clock of the loop.
    pub clock: ClockChoice,
    /// Set when the mission is over (e.g. the SITL episode ended): the pilot lands.
    pub mission_done: Arc<AtomicBool>,
    /// Set by a harness that knows the flight controller has shut down (the SITL episode's
    /// server has ended and closed its link): the link counts as gone at once instead of after
    /// `failsafe.fc_heartbeat_timeout_s` without heartbeats (a real vehicle never sets it).
    pub fc_gone: Arc<AtomicBool>,
    /// Set to stop the pilot (SIGINT/SIGTERM): it lands if commanding and returns.
    pub stop: Arc<AtomicBool>,
    /// Fly this model instead of `model.path`.
    pub model_path: Option<PathBuf>,
    /// Expected sha256 of `model_path` (else looked up in the MODELS.md next to it).
    pub model_sha256: Option<String>,
    /// Flight-log file name prefix (`<prefix>_<UTC>.tlog`).
    pub log_prefix: String,
    /// A model already loaded and verified (an evaluation's, reused over its rollouts): flown
    /// instead of loading the file again when it is the same file with the same hash.
    pub preloaded: Option<PolicyPrototype>,
}

impl Default for FlyOptions {
    fn default() -> Self {
        FlyOptions {
            clock: ClockChoice::Monotonic,
            mission_done: Arc::new(AtomicBool::new(false)),
            fc_gone: Arc::new(AtomicBool::new(false)),
            stop: Arc::new(AtomicBool::new(false)),
            model_path: None,
            model_sha256: None,
            log_prefix: "flight".into(),
            preloaded: None,
        }
    }
}

/// Why the pilot did not fly (or stopped before taking control).
#[derive(Debug, thiserror::Error)]
pub enum PilotError {
    /// The configuration is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The model file does not exist.
    #[error("model {} is missing: refusing to fly (train and export it, or point model.path / --model at a model)", .0.display())]
    ModelMissing(PathBuf),
    /// The model path exists as a name but cannot be opened (a symlink loop or a dangling
    /// link, no permission, not a file).
    #[error("model {} cannot be opened: {reason}: refusing to fly", path.display())]
    ModelUnreadable {
        /// The model path.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The model's hash is not known for an overridden model path.
    #[error("no sha256 known for model {}: give it explicitly or list it in {} (refusing an unverified model)", path.display(), card.display())]
    ModelHashUnknown {
        /// The model.
        path: PathBuf,
        /// Where the hash was looked for.
        card: PathBuf,
    },
    /// The model was refused (contract, hash, tract).
    #[error("model refused")]
    Model(#[from] PolicyError),
    /// The flight log could not be opened or written.
    #[error(transparent)]
    FlightLog(#[from] FlightLogError),
    /// The camera could not be opened.
    #[error("camera: {0}")]
    Camera(String),
    /// A link step failed.
    #[error("link ({step})")]
    Link {
        /// What the pilot was doing.
        step: &'static str,
        /// The link's error.
        source: LinkError,
    },
    /// The thrust semantics could not be decided.
    #[error(transparent)]
    Vertical(#[from] MappingError),
    /// A start-up precondition failed.
    #[error("start-up: {0}")]
    Startup(String),
    /// A stop was requested before the pilot took control.
    #[error("stop requested during start-up ({0}); nothing was commanded")]
    Interrupted(&'static str),
}

pub(crate) fn link_err(step: &'static str) -> impl FnOnce(LinkError) -> PilotError {
    move |source| PilotError::Link { step, source }
}

/// Lockstep: whether a tick without a new frame is skipped, given the clock's distance past the
/// newest frame's capture (s, sim) and the wall time since that frame arrived (s).
pub fn lockstep_idle_tick_skipped(since_capture_s: f64, since_rx_wall_s: f64) -> bool {
    // NaN (no frame time yet) runs the tick.
    since_capture_s < LOCKSTEP_IDLE_TICK_S && since_rx_wall_s < LOCKSTEP_IDLE_WALL_S
}

pub(crate) fn stamp_ms(t_s: f64) -> u32 {
    if t_s.is_finite() && t_s >= 0.0 {
        (t_s * 1000.0).round().min(f64::from(u32::MAX)) as u32
    } else {
        0
    }
}

pub(crate) fn stopped(opts: &FlyOptions) -> bool {
    opts.stop.load(Ordering::Relaxed)
}

mod flight;
pub mod frame_gate;
mod latency;
mod load;
mod summary;
mod tick;

pub use flight::fly;
pub use latency::*;
pub use load::*;
pub use summary::*;
pub use tick::*;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::failsafe::Reason;

    const GUIDED_NOGPS: u32 = 20;

    #[test]
    fn lockstep_ticks_without_a_frame_only_when_frames_are_missing() {
        // Between two frames of the 15 Hz SITL camera: skipped.
        assert!(lockstep_idle_tick_skipped(0.0, 0.0));
        assert!(lockstep_idle_tick_skipped(0.0667, 0.01));
        // The clock has run on without frames (a stopped camera): tick, so staleness is seen.
        assert!(!lockstep_idle_tick_skipped(LOCKSTEP_IDLE_TICK_S, 0.01));
        assert!(!lockstep_idle_tick_skipped(0.31, 0.01));
        // The simulator stopped altogether (clock frozen): the wall clock lets the loop tick.
        assert!(!lockstep_idle_tick_skipped(0.0, LOCKSTEP_IDLE_WALL_S));
        // No frame time yet: tick.
        assert!(!lockstep_idle_tick_skipped(f64::NAN, 0.0));
        assert!(!lockstep_idle_tick_skipped(0.0, f64::NAN));
        // Below the default stale-frame limit, so a stopped camera is still caught in time.
        assert!(LOCKSTEP_IDLE_TICK_S < crate::config::FailsafeConfig::default().stale_frame_s);
    }

    fn cfg() -> PilotConfig {
        let mut c = PilotConfig::default();
        c.model.sha256 = "0".repeat(64);
        c.link.takeoff_alt_m = 3.0;
        c
    }

    fn inputs(t: f64) -> TickInputs {
        TickInputs {
            now_s: t,
            frame_age_s: Some(0.05),
            inference: Some(TickInference {
                action: [0.5, 0.2, 0.1, 0.0],
                gaze: Some([0.5, 0.5]),
                finite: true,
                duration_s: Some(0.02),
            }),
            fc_link_age_s: 0.1,
            fc_mode: Some(GUIDED_NOGPS),
            armed: true,
            yaw_rad: Some(1.0),
            altitude: AltitudeInfo::new(5.0, 0.05),
            mission_done: false,
            stamp_ms: (t * 1000.0) as u32,
        }
    }

    fn core() -> TickCore {
        TickCore::new(&cfg(), VerticalMode::ClimbRate).unwrap()
    }

    #[test]
    fn operator_mode_sends_nothing_until_mode_and_armed() {
        let mut c = core();
        // Operator armed in STABILIZE, then disarmed: not our business, no override.
        for (k, (mode, armed)) in [(0, true), (0, false), (5, true)].into_iter().enumerate() {
            let mut i = inputs(k as f64 * 0.1);
            i.fc_mode = Some(mode);
            i.armed = armed;
            let o = c.tick(&i);
            assert_eq!(o.decision.state, State::Startup);
            assert!(o.setpoint.is_none() && !o.stop_setpoints && !o.land);
        }
        let o = c.tick(&inputs(1.0));
        assert_eq!(o.decision.state, State::Nominal);
        assert_eq!(o.event, Some(CoreEvent::OperatorEngaged));
        let (sp, logged) = o.setpoint.expect("policy setpoint");
        assert!(sp.q.iter().all(|v| v.is_finite()));
        // First setpoint slews from level (dt 0): level, yaw target anchored at measured yaw.
        assert!((logged.yaw_rad - 1.0).abs() < 1e-9);
        assert_eq!(sp.time_boot_ms, 1000);
    }

    /// Issue 16 (no-GPS probe on ArduCopter): before the FC has confirmed the pilot's own arm,
    /// the FC reverting the mode after a refused arm is part of the arming sequence (the retry
    /// sets it again), not a takeover; once armed, a mode change is one.
    #[test]
    fn a_mode_reverted_by_the_fc_before_the_first_arm_is_not_a_takeover() {
        let mut c = core();
        c.begin_takeoff(0.0);
        for (k, (mode, armed)) in [(GUIDED_NOGPS, false), (0, false), (GUIDED_NOGPS, false), (0, false)].into_iter().enumerate() {
            let mut i = inputs(k as f64 * 0.1);
            i.fc_mode = Some(mode);
            i.armed = armed;
            i.altitude = AltitudeInfo::new(0.0, 0.05);
            let o = c.tick(&i);
            assert_eq!(o.decision.state, State::Startup, "tick {k}: mode {mode}");
            assert!(!o.stop_setpoints, "the take-off setpoints keep coming for the retry");
        }
        c.armed_at(0.5);
        let mut i = inputs(0.6);
        i.altitude = AltitudeInfo::new(0.5, 0.05);
        assert_eq!(c.tick(&i).decision.state, State::Startup);
        i.now_s = 0.7;
        i.fc_mode = Some(2);
        let o = c.tick(&i);
        assert!(matches!(o.decision.state, State::PilotOverride { .. }), "{:?}", o.decision.state);
    }

    #[test]
    fn takeoff_climbs_then_engages() {
        let mut c = core();
        c.begin_takeoff(0.0);
        c.armed_at(0.0);
        let mut i = inputs(0.0);
        i.altitude = AltitudeInfo::new(0.0, 0.05);
        let o = c.tick(&i);
        assert_eq!(o.decision.state, State::Startup);
        assert_eq!(o.effective, Command::Level);
        let (sp, _) = o.setpoint.expect("climb setpoint");
        // Level attitude, yaw target = measured yaw, climbing (thrust above hold 0.5 once slewed).
        let (r, p, y) = crate::control::mapping::euler_from_quaternion(sp.q.map(f64::from));
        assert!(r.abs() < 1e-6 && p.abs() < 1e-6 && (y - 1.0).abs() < 1e-6);
        let mut last = None;
        for k in 1..40 {
            let mut i = inputs(k as f64 * 0.05);
            i.altitude = AltitudeInfo::new(k as f64 * 0.05, 0.05);
            last = Some(c.tick(&i));
        }
        let o = last.unwrap();
        assert_eq!(o.decision.state, State::Startup);
        assert!(o.setpoint.unwrap().0.thrust > 0.55, "{:?}", o.setpoint);
        let mut i = inputs(2.0);
        i.altitude = AltitudeInfo::new(3.1, 0.05);
        let o = c.tick(&i);
        assert_eq!(o.decision.state, State::Nominal);
        assert!(matches!(o.event, Some(CoreEvent::TakeoffComplete { .. })));
        assert_eq!(c.phase(), Phase::Engaged);
        assert_eq!(c.engaged_at_s(), Some(2.0));
    }

    #[test]
    fn takeoff_timeout_lands_and_retries_until_confirmed() {
        let mut c = core();
        c.begin_takeoff(0.0);
        c.armed_at(0.0);
        let limit = takeoff_timeout_s(3.0);
        let mut i = inputs(limit + 0.01);
        i.altitude = AltitudeInfo::new(0.5, 0.05);
        let o = c.tick(&i);
        assert!(matches!(o.event, Some(CoreEvent::TakeoffTimeout { .. })));
        assert!(matches!(o.decision.state, State::Land { .. }));
        assert!(o.land && o.setpoint.is_some() && !o.stop_setpoints);
        c.land_result(i.now_s, false);
        // Not confirmed: level keeps going, retry after LAND_RETRY_S only.
        i.now_s += 0.5;
        let o = c.tick(&i);
        assert!(!o.land && o.setpoint.is_some());
        i.now_s += LAND_RETRY_S;
        let o = c.tick(&i);
        assert!(o.land);
        c.land_result(i.now_s, true);
        i.now_s += 0.02;
        let o = c.tick(&i);
        assert!(o.stop_setpoints && o.setpoint.is_none());
        assert_eq!(o.effective, Command::Stop);
        // Disarmed on the ground: DONE.
        i.armed = false;
        i.fc_mode = Some(9);
        let o = c.tick(&i);
        assert_eq!(o.decision.state, State::Done);
    }

    #[test]
    fn nan_output_holds_level_through_the_gate() {
        let mut c = core();
        c.tick(&inputs(0.0));
        assert_eq!(c.state(), State::Nominal);
        let mut i = inputs(0.1);
        i.inference = Some(TickInference::failed(Some(0.01)));
        let o = c.tick(&i);
        assert!(matches!(
            o.decision.state,
            State::Hold {
                reason: Reason::NonFiniteOutput,
                ..
            }
        ));
        assert_eq!(o.effective, Command::Level);
        let (sp, _) = o.setpoint.unwrap();
        assert!(sp.q.iter().all(|v| v.is_finite()) && sp.thrust.is_finite());
        // No new inference next tick: the NaN persists (still holding, level every tick).
        let mut i = inputs(0.12);
        i.inference = None;
        let o = c.tick(&i);
        assert_eq!(o.effective, Command::Level);
        assert!(o.setpoint.is_some());
    }

    #[test]
    fn mode_change_by_other_latches_stop_at_once() {
        let mut c = core();
        c.tick(&inputs(0.0));
        let mut i = inputs(0.1);
        i.fc_mode = Some(5);
        let o = c.tick(&i);
        assert!(matches!(o.decision.state, State::PilotOverride { .. }));
        assert!(o.stop_setpoints && o.setpoint.is_none() && !o.land);
        // Back in our mode later: still nothing, ever.
        let o = c.tick(&inputs(0.2));
        assert!(o.stop_setpoints && o.setpoint.is_none());
        assert!(!c.commanding());
    }

    #[test]
    fn policy_posts_only_on_new_inference_and_stamps_frame_time() {
        let mut c = core();
        c.tick(&inputs(0.0));
        let mut i = inputs(0.02);
        i.inference = None;
        i.stamp_ms = 0;
        let o = c.tick(&i);
        assert_eq!(o.effective, Command::Policy);
        assert!(o.setpoint.is_none());
        let mut i = inputs(0.066);
        i.stamp_ms = 66;
        let o = c.tick(&i);
        assert_eq!(o.setpoint.unwrap().0.time_boot_ms, 66);
    }

    #[test]
    fn mission_end_lands() {
        let mut c = core();
        c.tick(&inputs(0.0));
        let mut i = inputs(1.0);
        i.mission_done = true;
        let o = c.tick(&i);
        assert!(matches!(
            o.decision.state,
            State::Land {
                reason: Reason::MissionEnd
            }
        ));
        assert!(o.land);
    }

    #[test]
    fn histogram_percentiles() {
        let mut h = LatencyHistogram::new();
        assert!(h.stats().p50_ms.is_nan());
        for k in 1..=1000 {
            h.record_ms(k as f64 * 0.01);
        }
        h.record_ms(f64::NAN);
        let s = h.stats();
        assert_eq!(s.count, 1000);
        assert!((s.p50_ms - 5.0).abs() / 5.0 < 0.02, "{s:?}");
        assert!((s.p99_ms - 9.9).abs() / 9.9 < 0.02, "{s:?}");
        assert_eq!(s.max_ms, 10.0);
        assert!((s.mean_ms - 5.005).abs() < 1e-9);
        for q in [0.1, 0.5, 0.9, 0.99] {
            let exact = (q * 1000.0_f64).ceil() * 0.01;
            let got = h.quantile_ms(q).unwrap();
            assert!((got - exact).abs() / exact < 0.01, "q {q}: {got} vs {exact}");
        }
    }

    #[test]
    fn histogram_out_of_range_samples_keep_exact_mean_and_max() {
        let mut h = LatencyHistogram::new();
        h.record_ms(0.0001); // below 1 µs
        h.record_ms(250_000.0); // above 100 s
        h.record_ms(-1.0); // ignored
        h.record_ms(f64::INFINITY); // ignored
        let s = h.stats();
        assert_eq!(s.count, 2);
        assert_eq!(s.max_ms, 250_000.0);
        assert!((s.mean_ms - 125_000.00005).abs() < 1e-6);
        assert!(s.p50_ms < 0.002, "{s:?}");
        // The top sample is tracked as 100 s in the percentiles.
        assert!((s.p99_ms - 100_000.0).abs() / 100_000.0 < 0.01, "{s:?}");
    }

    #[test]
    fn model_card_lookup() {
        let card = "| file | sha256 |\n|---|---|\n| gril_int8.onnx | ABCDEF0123456789abcdef0123456789abcdef0123456789abcdef0123456789 |\n| bc_int8.onnx | 1111111111111111111111111111111111111111111111111111111111111111 |";
        assert_eq!(
            hash_from_model_card(card, "gril_int8.onnx").as_deref(),
            Some("abcdef0123456789abcdef0123456789abcdef0123456789abcdef0123456789")
        );
        assert_eq!(
            hash_from_model_card(card, "bc_int8.onnx").as_deref(),
            Some("1111111111111111111111111111111111111111111111111111111111111111")
        );
        assert_eq!(hash_from_model_card(card, "agil_int8.onnx"), None);
    }
}

