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
    Link, LinkError, LinkOptions, LinkSetpoint, LinkStats, LinkUrl, PacketDirection, PacketSink,
    Severity, Telemetry,
};
use crate::policy::{Inference, Policy, PolicyError, PolicyOptions};

/// Longest time between two ticks without a frame, s (failsafe checks at >= 50 Hz).
pub const TICK_PERIOD_S: f64 = 0.02;
/// Normalized throttle of the take-off climb in climb-rate mode (0.6: 0.8 on the thrust field,
/// 60 % of WPNAV_SPEED_UP).
pub const TAKEOFF_CLIMB_THROTTLE: f64 = 0.6;
/// Arms, retrying a refusal (the FC's reason logged each time) every `retry_s` until `ready_s`
/// have passed or `stop` is set; a link failure (no ACK, lost link) is not retried.
fn arm_with_retries(link: &Link, ready_s: f64, retry_s: f64, stop: &AtomicBool) -> Result<(), LinkError> {
    let t0 = Instant::now();
    let mut attempt = 1u32;
    loop {
        match link.arm() {
            Ok(()) => return Ok(()),
            Err(e @ (LinkError::CommandRejected { .. } | LinkError::ArmNotConfirmed { .. }))
                if t0.elapsed().as_secs_f64() + retry_s < ready_s && !stop.load(Ordering::SeqCst) =>
            {
                log::warn!("auto_arm: attempt {attempt} refused: {e}; retrying in {retry_s} s");
                attempt += 1;
                std::thread::sleep(Duration::from_secs_f64(retry_s));
            }
            Err(e) => return Err(e),
        }
    }
}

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
    /// Set to stop the pilot (SIGINT/SIGTERM): it lands if commanding and returns.
    pub stop: Arc<AtomicBool>,
    /// Fly this model instead of `model.path`.
    pub model_path: Option<PathBuf>,
    /// Expected sha256 of `model_path` (else looked up in the MODELS.md next to it).
    pub model_sha256: Option<String>,
    /// Flight-log file name prefix (`<prefix>_<UTC>.tlog`).
    pub log_prefix: String,
}

impl Default for FlyOptions {
    fn default() -> Self {
        FlyOptions {
            clock: ClockChoice::Monotonic,
            mission_done: Arc::new(AtomicBool::new(false)),
            stop: Arc::new(AtomicBool::new(false)),
            model_path: None,
            model_sha256: None,
            log_prefix: "flight".into(),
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

fn link_err(step: &'static str) -> impl FnOnce(LinkError) -> PilotError {
    move |source| PilotError::Link { step, source }
}

// ---------------------------------------------------------------------------------------------
// Model loading (shared with `gril-pilot check`)

/// Finds `file_name`'s sha256 in a model card (MODELS.md): the first 64-hex-digit word on a line
/// that names the file.
pub fn hash_from_model_card(card_text: &str, file_name: &str) -> Option<String> {
    card_text
        .lines()
        .filter(|l| l.contains(file_name))
        .find_map(|l| {
            l.split(|c: char| !c.is_ascii_hexdigit())
                .find(|w| w.len() == 64)
                .map(|w| w.to_ascii_lowercase())
        })
}

/// The model file and the hash it must have: `model.path` / `model.sha256`, or an override path
/// with an explicit hash or the one its folder's MODELS.md lists. `None` hash = unverified
/// (only with `model.allow_unverified`).
pub fn model_identity(
    cfg: &ModelConfig,
    path_override: Option<&Path>,
    sha256_override: Option<&str>,
) -> Result<(PathBuf, Option<String>), PilotError> {
    let Some(path) = path_override else {
        let hash = (!cfg.sha256.is_empty()).then(|| cfg.sha256_lower());
        return Ok((PathBuf::from(&cfg.path), hash));
    };
    if let Some(h) = sha256_override {
        return Ok((path.to_path_buf(), Some(h.to_ascii_lowercase())));
    }
    let card = path.parent().unwrap_or(Path::new(".")).join("MODELS.md");
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let found = std::fs::read_to_string(&card)
        .ok()
        .and_then(|text| hash_from_model_card(&text, &name));
    match found {
        Some(h) => Ok((path.to_path_buf(), Some(h))),
        None if cfg.allow_unverified => Ok((path.to_path_buf(), None)),
        None => Err(PilotError::ModelHashUnknown {
            path: path.to_path_buf(),
            card,
        }),
    }
}

/// Loads and contract-checks the model of `cfg` (or the override), verifying its hash.
pub fn load_policy(
    cfg: &ModelConfig,
    path_override: Option<&Path>,
    sha256_override: Option<&str>,
) -> Result<Policy, PilotError> {
    let (path, hash) = model_identity(cfg, path_override, sha256_override)?;
    if !path.exists() {
        return Err(PilotError::ModelMissing(path));
    }
    if hash.is_none() {
        log::warn!(
            "model {}: hash NOT verified (model.allow_unverified = true)",
            path.display()
        );
    }
    let policy = Policy::load(
        &path,
        PolicyOptions {
            expected_sha256: hash,
            expect_method: cfg.expect_method.clone(),
            threads: cfg.threads as usize,
            int8_rewrite: true,
        },
    )?;
    Ok(policy)
}

/// Opens the configured frame source, frames resized to `width x height` (the model input).
pub fn open_camera(
    cfg: &CameraConfig,
    width: u32,
    height: u32,
) -> Result<Box<dyn FrameSource>, CameraError> {
    match cfg.source {
        CameraSource::Mjpeg => {
            let timing = MjpegTiming {
                read_timeout_s: cfg.read_timeout_s.min(0.25),
                stall_timeout_s: cfg.read_timeout_s,
                ..MjpegTiming::default()
            };
            Ok(Box::new(MjpegSource::new(
                &cfg.url, cfg.width, cfg.height, width, height, timing,
            )?))
        }
        CameraSource::Replay => Ok(Box::new(ReplaySource::new(
            Path::new(&cfg.replay_dir),
            cfg.replay_fps,
            cfg.replay_loop,
            width,
            height,
        )?)),
        CameraSource::V4l2 => open_v4l2(cfg, width, height),
    }
}

#[cfg(feature = "v4l2")]
fn open_v4l2(
    cfg: &CameraConfig,
    width: u32,
    height: u32,
) -> Result<Box<dyn FrameSource>, CameraError> {
    use crate::camera::v4l2::{V4l2Format, V4l2Source};
    use crate::config::V4l2Format as Cfg;
    // "auto" asks for MJPEG first; the source accepts YUYV if the driver insists.
    let fmt = match cfg.v4l2_format {
        Cfg::Auto | Cfg::Mjpeg => V4l2Format::Mjpeg,
        Cfg::Yuyv => V4l2Format::Yuyv,
    };
    Ok(Box::new(V4l2Source::open(
        &cfg.device,
        cfg.width,
        cfg.height,
        cfg.fps,
        fmt,
        width,
        height,
    )?))
}

#[cfg(not(feature = "v4l2"))]
fn open_v4l2(
    _cfg: &CameraConfig,
    _width: u32,
    _height: u32,
) -> Result<Box<dyn FrameSource>, CameraError> {
    Err(CameraError::Config(
        "camera.source = \"v4l2\" needs a build with --features v4l2".into(),
    ))
}

// ---------------------------------------------------------------------------------------------
// Latency statistics (fixed memory, no allocation per sample)

const HIST_BINS: usize = 1024;
const HIST_BINS_PER_DECADE: f64 = 128.0;
/// Lowest bin edge, ms (1 µs).
const HIST_MIN_LOG10_MS: f64 = -3.0;

/// Log-spaced latency histogram: 1 µs .. 100 s in 1024 bins (1.8 % wide), exact count, mean and
/// max. Percentiles are bin centres (clamped to the exact max).
#[derive(Clone)]
pub struct LatencyHistogram {
    bins: Box<[u32; HIST_BINS]>,
    count: u64,
    sum_ms: f64,
    max_ms: f64,
}

impl fmt::Debug for LatencyHistogram {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "LatencyHistogram({:?})", self.stats())
    }
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl LatencyHistogram {
    /// An empty histogram (its one allocation).
    pub fn new() -> Self {
        LatencyHistogram {
            bins: Box::new([0; HIST_BINS]),
            count: 0,
            sum_ms: 0.0,
            max_ms: 0.0,
        }
    }

    /// Adds one sample in ms (non-finite or negative samples are ignored).
    pub fn record_ms(&mut self, ms: f64) {
        if !ms.is_finite() || ms < 0.0 {
            return;
        }
        let b = ((ms.max(1e-12).log10() - HIST_MIN_LOG10_MS) * HIST_BINS_PER_DECADE).floor();
        let b = if b.is_finite() {
            b.clamp(0.0, (HIST_BINS - 1) as f64) as usize
        } else {
            0
        };
        self.bins[b] = self.bins[b].saturating_add(1);
        self.count += 1;
        self.sum_ms += ms;
        self.max_ms = self.max_ms.max(ms);
    }

    /// The value below which a fraction `q` of the samples lie, ms (`None` when empty).
    pub fn quantile_ms(&self, q: f64) -> Option<f64> {
        if self.count == 0 {
            return None;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).max(1);
        let mut acc = 0u64;
        for (i, &n) in self.bins.iter().enumerate() {
            acc += u64::from(n);
            if acc >= rank {
                let centre =
                    10f64.powf((i as f64 + 0.5) / HIST_BINS_PER_DECADE + HIST_MIN_LOG10_MS);
                return Some(centre.min(self.max_ms));
            }
        }
        Some(self.max_ms)
    }

    /// Count, mean, p50, p90, p99, max.
    pub fn stats(&self) -> LatencyStats {
        LatencyStats {
            count: self.count,
            mean_ms: if self.count > 0 {
                self.sum_ms / self.count as f64
            } else {
                f64::NAN
            },
            p50_ms: self.quantile_ms(0.50).unwrap_or(f64::NAN),
            p90_ms: self.quantile_ms(0.90).unwrap_or(f64::NAN),
            p99_ms: self.quantile_ms(0.99).unwrap_or(f64::NAN),
            max_ms: if self.count > 0 {
                self.max_ms
            } else {
                f64::NAN
            },
        }
    }
}

/// Latency figures of one stage, ms (NaN when no samples).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatencyStats {
    /// Samples.
    pub count: u64,
    /// Mean.
    pub mean_ms: f64,
    /// Median (bin resolution 1.8 %).
    pub p50_ms: f64,
    /// 90th percentile.
    pub p90_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
    /// Largest sample (exact).
    pub max_ms: f64,
}

/// Latency per stage over a flight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StageSummary {
    /// `policy.infer` (wall time).
    pub infer: LatencyStats,
    /// Failsafe + mapping + safety gate + setpoint build (wall time).
    pub map: LatencyStats,
    /// Frame arrival on this computer to setpoint posted (wall time; includes inference).
    pub total: LatencyStats,
    /// Work per tick (everything but waiting for a frame), wall time.
    pub tick: LatencyStats,
}

// ---------------------------------------------------------------------------------------------
// The per-tick core (pure: no IO, no allocation)

/// Start-up phase of the [`TickCore`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Phase {
    /// Waiting for a person to select the commanded mode and arm (nothing is sent).
    WaitOperator,
    /// Climbing to the take-off height (level setpoints with a climb), since `started_s`.
    Takeoff {
        /// Clock time the climb started.
        started_s: f64,
    },
    /// The failsafe machine decides (policy, level, land, stop).
    Engaged,
}

/// Notable events of a tick, besides failsafe transitions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CoreEvent {
    /// Take-off height reached (height above take-off, m): the policy engages.
    TakeoffComplete {
        /// Height reached.
        height_m: f64,
    },
    /// Take-off height not reached in time: LAND.
    TakeoffTimeout {
        /// Height at the timeout (NaN if unknown).
        height_m: f64,
    },
    /// The FC reports the commanded mode and armed: the policy engages.
    OperatorEngaged,
}

/// This tick's model output, if an inference finished this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickInference {
    /// Raw action (NaN when the inference failed).
    pub action: [f32; 4],
    /// Gaze, if the model has one.
    pub gaze: Option<[f32; 2]>,
    /// Every output finite (false when the inference failed).
    pub finite: bool,
    /// Duration for the overrun check, s (`None` = not checked, e.g. lockstep).
    pub duration_s: Option<f64>,
}

impl TickInference {
    /// From a successful inference.
    pub fn from_inference(inf: &Inference, duration_s: Option<f64>) -> TickInference {
        TickInference {
            action: inf.action,
            gaze: inf.gaze,
            finite: inf.is_finite(),
            duration_s,
        }
    }

    /// A failed inference: counts as a non-finite output.
    pub fn failed(duration_s: Option<f64>) -> TickInference {
        TickInference {
            action: [f32::NAN; 4],
            gaze: None,
            finite: false,
            duration_s,
        }
    }
}

/// Everything one tick needs to decide (all measured by the caller on the loop's clock).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickInputs {
    /// Clock now, s.
    pub now_s: f64,
    /// Age of the newest frame, s (`None` = no frame yet).
    pub frame_age_s: Option<f64>,
    /// Inference that finished this tick.
    pub inference: Option<TickInference>,
    /// Age of the newest FC heartbeat, s (infinite before the first).
    pub fc_heartbeat_age_s: f64,
    /// FC custom_mode (`None` before the first heartbeat).
    pub fc_mode: Option<u32>,
    /// FC armed.
    pub armed: bool,
    /// Measured yaw, rad (ATTITUDE), if known.
    pub yaw_rad: Option<f64>,
    /// Height above take-off and its age.
    pub altitude: AltitudeInfo,
    /// The mission is over.
    pub mission_done: bool,
    /// `time_boot_ms` for a setpoint sent this tick (newest frame's capture time).
    pub stamp_ms: u32,
}

/// What the loop must do after a tick.
#[derive(Debug, Clone, PartialEq)]
pub struct TickOutput {
    /// The failsafe's decision (state, command, transition).
    pub decision: FailsafeDecision,
    /// What the loop actually does this tick (Level during take-off or while LAND is pending).
    pub effective: Command,
    /// Setpoint to post, with the gated command and yaw target it came from.
    pub setpoint: Option<(Setpoint, LoggedSetpoint)>,
    /// Safety-gate report of that setpoint (clean when none).
    pub gate: GateReport,
    /// Command LAND now (then report with [`TickCore::land_result`]).
    pub land: bool,
    /// Latch the setpoint stream off (no setpoint ever again).
    pub stop_setpoints: bool,
    /// Take-off / engage event.
    pub event: Option<CoreEvent>,
}

/// Per-tick decision logic of the loop: failsafe, take-off, mapping, safety gate, yaw target,
/// LAND bookkeeping. Pure and allocation-free; [`fly`] feeds it and carries out its output.
#[derive(Debug, Clone)]
pub struct TickCore {
    profile: Profile,
    commanded_mode: u32,
    takeoff_alt_m: f64,
    takeoff_timeout_s: f64,
    takeoff_throttle: f64,
    mapper: Mapper,
    gate: SafetyGate,
    yaw: YawIntegrator,
    failsafe: Failsafe,
    phase: Phase,
    output_finite: bool,
    last_gate_s: Option<f64>,
    commanding: bool,
    abort_land: bool,
    land_pending: bool,
    last_land_try_s: Option<f64>,
    engaged_at_s: Option<f64>,
}

impl TickCore {
    /// A core in [`Phase::WaitOperator`] for a validated config and the resolved thrust
    /// semantics.
    pub fn new(cfg: &PilotConfig, vertical: VerticalMode) -> Result<TickCore, PilotError> {
        let commanded_mode = cfg.commanded_mode().ok_or_else(|| {
            PilotError::Startup(format!(
                "link.mode {:?} has no mode number for profile {}",
                cfg.link.mode,
                cfg.mapping.profile.as_str()
            ))
        })?;
        Ok(TickCore {
            profile: cfg.mapping.profile,
            commanded_mode,
            takeoff_alt_m: cfg.link.takeoff_alt_m,
            takeoff_timeout_s: takeoff_timeout_s(cfg.link.takeoff_alt_m),
            takeoff_throttle: match vertical {
                VerticalMode::ClimbRate => TAKEOFF_CLIMB_THROTTLE,
                VerticalMode::Thrust => TAKEOFF_THRUST_THROTTLE,
            },
            mapper: Mapper::new(&cfg.mapping, vertical),
            gate: SafetyGate::new(SafetyLimits::from_config(cfg)),
            yaw: YawIntegrator::new(),
            failsafe: Failsafe::new(&cfg.failsafe),
            phase: Phase::WaitOperator,
            output_finite: true,
            last_gate_s: None,
            commanding: false,
            abort_land: false,
            land_pending: false,
            last_land_try_s: None,
            engaged_at_s: None,
        })
    }

    /// The vehicle is armed in the commanded mode by the pilot: climb from now.
    pub fn begin_takeoff(&mut self, now_s: f64) {
        self.phase = Phase::Takeoff { started_s: now_s };
    }

    /// The flight controller has confirmed arming (perhaps after refusals and retries): the
    /// take-off's time limit counts from now.
    pub fn armed_at(&mut self, now_s: f64) {
        if let Phase::Takeoff { .. } = self.phase {
            self.phase = Phase::Takeoff { started_s: now_s };
        }
    }

    /// Current phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Failsafe state.
    pub fn state(&self) -> State {
        self.failsafe.state()
    }

    /// The custom mode the pilot commands in.
    pub fn commanded_mode(&self) -> u32 {
        self.commanded_mode
    }

    /// Clock time the policy engaged.
    pub fn engaged_at_s(&self) -> Option<f64> {
        self.engaged_at_s
    }

    /// Whether LAND was decided but not yet confirmed by the FC.
    pub fn land_pending(&self) -> bool {
        self.land_pending
    }

    /// Whether the pilot is commanding (posting setpoints) as of the last tick.
    pub fn commanding(&self) -> bool {
        self.commanding
    }

    /// Reports the outcome of a LAND command issued for [`TickOutput::land`].
    pub fn land_result(&mut self, now_s: f64, confirmed: bool) {
        self.last_land_try_s = Some(now_s);
        if confirmed {
            self.land_pending = false;
        }
    }

    /// Forces a LAND at the next tick (e.g. a stop request while commanding).
    pub fn request_land(&mut self) {
        self.abort_land = true;
    }

    fn gated(
        &mut self,
        cmd: &AttitudeCommand,
        i: &TickInputs,
    ) -> ((Setpoint, LoggedSetpoint), GateReport) {
        if !self.commanding {
            // Commanding (re)starts: slew from level, yaw target from the measured yaw.
            self.gate.reset();
            self.last_gate_s = None;
            if let Some(y) = i.yaw_rad {
                self.yaw.anchor(y);
            }
        } else if !self.yaw.is_anchored() {
            if let Some(y) = i.yaw_rad {
                self.yaw.anchor(y);
            }
        }
        let dt = match self.last_gate_s {
            Some(t) => i.now_s - t,
            None => 0.0,
        };
        self.last_gate_s = Some(i.now_s);
        let (out, report) = self.gate.apply(cmd, &i.altitude, dt);
        let yaw_target = self
            .yaw
            .step(out.yaw_rate_rads, SafetyGate::effective_dt(dt));
        let sp = to_setpoint(&out, yaw_target, self.profile, i.stamp_ms);
        ((sp, LoggedSetpoint::from_command(&out, yaw_target)), report)
    }

    /// One tick.
    pub fn tick(&mut self, i: &TickInputs) -> TickOutput {
        if let Some(inf) = &i.inference {
            self.output_finite = inf.finite;
        }
        let mut event = None;
        // What the failsafe sees of the vehicle: before an operator engages, nothing (their
        // arming and mode changes are theirs).
        let fc_engaged = i.armed && i.fc_mode == Some(self.commanded_mode);
        let (engage, masked) = match self.phase {
            Phase::WaitOperator => (fc_engaged, !fc_engaged),
            Phase::Takeoff { started_s } => {
                let h = i.altitude.height_m;
                let reached =
                    i.altitude.age_s.is_finite() && h.is_finite() && h >= self.takeoff_alt_m;
                // The climb's time limit runs once the FC has armed (arming may be refused and
                // retried first; see `armed_at`).
                if !reached
                    && !self.abort_land
                    && i.armed
                    && self.failsafe.state() == State::Startup
                    && !(i.now_s - started_s < self.takeoff_timeout_s)
                {
                    self.abort_land = true;
                    event = Some(CoreEvent::TakeoffTimeout { height_m: h });
                }
                (reached, false)
            }
            Phase::Engaged => (true, false),
        };
        let inputs = FailsafeInputs {
            now_s: i.now_s,
            engage: engage && !self.abort_land,
            frame_age_s: i.frame_age_s,
            inference_s: i.inference.and_then(|x| x.duration_s),
            output_finite: self.output_finite,
            fc_heartbeat_age_s: i.fc_heartbeat_age_s,
            fc_mode: if masked { None } else { i.fc_mode },
            commanded_mode: Some(self.commanded_mode),
            armed: !masked && i.armed,
            mission_elapsed_s: self.engaged_at_s.map_or(0.0, |t| i.now_s - t),
            mission_done: i.mission_done || self.abort_land,
        };
        let decision = self.failsafe.step(&inputs);
        if let Some(t) = &decision.transition {
            if t.to == State::Nominal && self.engaged_at_s.is_none() {
                self.engaged_at_s = Some(i.now_s);
                event = match self.phase {
                    Phase::Takeoff { .. } => Some(CoreEvent::TakeoffComplete {
                        height_m: i.altitude.height_m,
                    }),
                    _ => Some(CoreEvent::OperatorEngaged),
                };
            }
            if matches!(t.to, State::Land { .. }) {
                self.land_pending = true;
                self.last_land_try_s = None;
            }
        }
        if decision.state != State::Startup {
            self.phase = Phase::Engaged;
        }

        let mut out = TickOutput {
            decision,
            effective: Command::Stop,
            setpoint: None,
            gate: GateReport::default(),
            land: false,
            stop_setpoints: false,
            event,
        };
        let state = out.decision.state;
        let command = out.decision.command;
        match (state, command) {
            (State::Startup, _) => {
                if let Phase::Takeoff { .. } = self.phase {
                    let climb = AttitudeCommand {
                        thrust: throttle_to_thrust(
                            self.mapper.vertical(),
                            self.mapper.hover_thrust(),
                            self.takeoff_throttle,
                        ),
                        ..self.mapper.level()
                    };
                    let (sp, g) = self.gated(&climb, i);
                    out.setpoint = Some(sp);
                    out.gate = g;
                    out.effective = Command::Level;
                }
            }
            (_, Command::Policy) => {
                out.effective = Command::Policy;
                if let Some(inf) = i.inference.filter(|x| x.finite) {
                    let cmd = self.mapper.map(&Action::from_array(inf.action));
                    let (sp, g) = self.gated(&cmd, i);
                    out.setpoint = Some(sp);
                    out.gate = g;
                }
            }
            (_, Command::Level) => {
                out.effective = Command::Level;
                let (sp, g) = self.gated(&self.mapper.level(), i);
                out.setpoint = Some(sp);
                out.gate = g;
            }
            (State::Land { .. }, _) if self.land_pending => {
                // LAND decided, not confirmed: hold level meanwhile, (re)try at LAND_RETRY_S.
                out.effective = Command::Level;
                let (sp, g) = self.gated(&self.mapper.level(), i);
                out.setpoint = Some(sp);
                out.gate = g;
                out.land = match self.last_land_try_s {
                    None => true,
                    Some(t) => !(i.now_s - t < LAND_RETRY_S),
                };
                if out.land {
                    out.effective = Command::Land;
                }
            }
            (State::Land { .. } | State::PilotOverride { .. } | State::Done, _) => {
                out.effective = Command::Stop;
                out.stop_setpoints = true;
            }
            (_, Command::Land | Command::Stop) => {
                out.effective = Command::Stop;
            }
        }
        self.commanding = out.setpoint.is_some() || (self.commanding && !out.stop_setpoints);
        if out.stop_setpoints {
            self.commanding = false;
        }
        out
    }
}

// ---------------------------------------------------------------------------------------------
// Flight summary

/// Why [`fly`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExitReason {
    /// LAND completed and the vehicle disarmed (or the mission ended on the ground): DONE.
    Done,
    /// Someone else took over and the vehicle is disarmed.
    OverrideDisarmed,
    /// Stop requested (SIGINT/SIGTERM).
    StopRequested,
    /// The FC link was gone after the mission ended.
    LinkGoneAfterMission,
}

impl ExitReason {
    /// Short description.
    pub fn as_str(self) -> &'static str {
        match self {
            ExitReason::Done => "done (landed and disarmed, or mission over on the ground)",
            ExitReason::OverrideDisarmed => "pilot took over and disarmed",
            ExitReason::StopRequested => "stop requested",
            ExitReason::LinkGoneAfterMission => "flight-controller link gone after mission end",
        }
    }
}

/// What happened in one [`fly`].
#[derive(Debug, Clone)]
pub struct FlightSummary {
    /// Why the loop ended.
    pub exit: ExitReason,
    /// Final failsafe state.
    pub final_state: State,
    /// Loop ticks.
    pub ticks: u64,
    /// New frames processed.
    pub frames: u64,
    /// Frames received again with the same sequence number and stamp (ignored).
    pub duplicate_frames: u64,
    /// Inferences run.
    pub inferences: u64,
    /// Inferences that failed (counted as non-finite outputs).
    pub inference_errors: u64,
    /// Setpoints posted to the link.
    pub setpoints_posted: u64,
    /// Setpoints the link refused (stopped stream).
    pub post_errors: u64,
    /// STATUSTEXTs that could not be sent.
    pub statustext_errors: u64,
    /// LAND commands sent (attempts) and whether one was confirmed.
    pub land_attempts: u32,
    /// Whether the FC confirmed LAND.
    pub land_confirmed: bool,
    /// Flight-log write errors.
    pub log_errors: u64,
    /// Failsafe transitions, in order (at most [`MAX_TRANSITIONS`]).
    pub transitions: Vec<Transition>,
    /// Transitions beyond [`MAX_TRANSITIONS`], not kept.
    pub transitions_dropped: u64,
    /// Clock time the policy engaged, s.
    pub engaged_at_s: Option<f64>,
    /// Clock time the loop ended, s.
    pub end_s: f64,
    /// Thrust semantics flown.
    pub vertical: VerticalMode,
    /// GUID_OPTIONS read from the FC.
    pub guid_options: Option<u32>,
    /// Hover thrust the mapping and the gate used (raw-thrust mode: the FC's MOT_THST_HOVER).
    pub hover_thrust: f64,
    /// Where the height above take-off came from (`safety.height_source`).
    pub height_source: HeightSource,
    /// Model file flown and its sha256.
    pub model: PathBuf,
    /// sha256 of the model.
    pub model_sha256: String,
    /// The `.tlog`.
    pub tlog_path: PathBuf,
    /// The tick CSV.
    pub ticks_path: Option<PathBuf>,
    /// Per-stage latency.
    pub latency: StageSummary,
    /// Camera counters.
    pub camera: CameraStats,
    /// Link counters.
    pub link: LinkStats,
}

fn write_stats(f: &mut fmt::Formatter<'_>, name: &str, s: &LatencyStats) -> fmt::Result {
    writeln!(
        f,
        "  {:<10} {:>7} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3}",
        name, s.count, s.mean_ms, s.p50_ms, s.p90_ms, s.p99_ms, s.max_ms
    )
}

impl fmt::Display for FlightSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "gril-pilot flight summary")?;
        writeln!(f, "  exit       {}", self.exit.as_str())?;
        writeln!(f, "  state      {}", self.final_state.name())?;
        writeln!(
            f,
            "  model      {} (sha256 {})",
            self.model.display(),
            self.model_sha256
        )?;
        writeln!(
            f,
            "  thrust     {} (GUID_OPTIONS {}{})",
            self.vertical.as_str(),
            self.guid_options
                .map_or("not read".to_string(), |v| v.to_string()),
            match self.vertical {
                VerticalMode::Thrust => format!(", hover thrust {:.3}", self.hover_thrust),
                VerticalMode::ClimbRate => String::new(),
            }
        )?;
        writeln!(f, "  height     {}", self.height_source.as_str())?;
        match self.engaged_at_s {
            Some(t) => writeln!(
                f,
                "  engaged    at {:.2} s, loop ended at {:.2} s",
                t, self.end_s
            )?,
            None => writeln!(f, "  engaged    never (loop ended at {:.2} s)", self.end_s)?,
        }
        writeln!(
            f,
            "  ticks      {} ticks, {} frames ({} duplicates ignored), {} inferences ({} failed), {} setpoints posted ({} refused)",
            self.ticks,
            self.frames,
            self.duplicate_frames,
            self.inferences,
            self.inference_errors,
            self.setpoints_posted,
            self.post_errors
        )?;
        writeln!(
            f,
            "  camera     {} received, {} superseded, {} decode errors, {} stream errors{}",
            self.camera.frames_received,
            self.camera.frames_superseded,
            self.camera.decode_errors,
            self.camera.stream_errors,
            if self.camera.ended { ", ended" } else { "" }
        )?;
        writeln!(
            f,
            "  link       {} sent ({} setpoints, {} errors), {} received, {} foreign dropped, {} garbage, {} reconnects",
            self.link.sent,
            self.link.setpoints_sent,
            self.link.send_errors,
            self.link.received,
            self.link.dropped_foreign,
            self.link.garbage,
            self.link.reconnects
        )?;
        if self.land_attempts > 0 {
            writeln!(
                f,
                "  land       {} attempt(s), {}",
                self.land_attempts,
                if self.land_confirmed {
                    "confirmed"
                } else {
                    "NOT confirmed"
                }
            )?;
        }
        if self.log_errors > 0 || self.statustext_errors > 0 {
            writeln!(
                f,
                "  errors     {} flight-log, {} STATUSTEXT",
                self.log_errors, self.statustext_errors
            )?;
        }
        writeln!(
            f,
            "  transitions ({}):",
            self.transitions.len() as u64 + self.transitions_dropped
        )?;
        for t in &self.transitions {
            writeln!(
                f,
                "    {:>9.3} s  {:<14} -> {:<14} {}",
                t.t_s,
                t.from.name(),
                t.to.name(),
                t.text.as_str()
            )?;
        }
        if self.transitions_dropped > 0 {
            writeln!(f, "    ... {} more", self.transitions_dropped)?;
        }
        writeln!(
            f,
            "  {:<10} {:>7} {:>9} {:>9} {:>9} {:>9} {:>9}",
            "stage [ms]", "n", "mean", "p50", "p90", "p99", "max"
        )?;
        write_stats(f, "infer", &self.latency.infer)?;
        write_stats(f, "map+gate", &self.latency.map)?;
        write_stats(f, "frame->sp", &self.latency.total)?;
        write_stats(f, "tick work", &self.latency.tick)?;
        write!(f, "  flight log {}", self.tlog_path.display())?;
        if let Some(p) = &self.ticks_path {
            write!(f, "\n  tick log   {}", p.display())?;
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// The IO shell

/// Adapts the link's packet copies to the shared flight log's `.tlog`.
struct TlogSink {
    log: Arc<Mutex<FlightLog>>,
    errors: u64,
}

fn lock_log(log: &Mutex<FlightLog>) -> MutexGuard<'_, FlightLog> {
    log.lock().unwrap_or_else(|e| e.into_inner())
}

impl PacketSink for TlogSink {
    fn on_packet(&mut self, _direction: PacketDirection, _mono_s: f64, bytes: &[u8]) {
        if let Err(e) = lock_log(&self.log).log_raw(bytes) {
            self.errors += 1;
            if self.errors == 1 || self.errors % 1000 == 0 {
                log::warn!("tlog: {e} ({} errors)", self.errors);
            }
        }
    }
}

/// Rate-limited warning: at most one per second of wall time.
struct Throttle {
    last: Option<Instant>,
    suppressed: u64,
}

impl Throttle {
    fn new() -> Self {
        Throttle {
            last: None,
            suppressed: 0,
        }
    }
    fn ready(&mut self) -> Option<u64> {
        let now = Instant::now();
        if self
            .last
            .is_none_or(|t| now.duration_since(t) >= Duration::from_secs(1))
        {
            self.last = Some(now);
            let s = self.suppressed;
            self.suppressed = 0;
            Some(s)
        } else {
            self.suppressed += 1;
            None
        }
    }
}

fn severity_of(mav: u8) -> Severity {
    match mav {
        0 => Severity::Emergency,
        1 => Severity::Alert,
        2 => Severity::Critical,
        3 => Severity::Error,
        4 => Severity::Warning,
        5 => Severity::Notice,
        6 => Severity::Info,
        _ => Severity::Debug,
    }
}

/// The loop's clock and the ages it derives from telemetry.
struct Timebase {
    clock: Arc<dyn Clock>,
    lockstep: bool,
}

impl Timebase {
    fn now_s(&self) -> f64 {
        self.clock.now_s()
    }

    fn heartbeat_age_s(&self, tel: &Telemetry, link_mono_s: f64) -> f64 {
        let wall = tel.heartbeat_age_s(link_mono_s);
        if !self.lockstep {
            return wall;
        }
        let sim = match tel.fc_heartbeat_boot_ms {
            Some(ms) => (self.now_s() - f64::from(ms) * 1e-3).max(0.0),
            None => wall,
        };
        sim.max(wall - LOCKSTEP_WALL_SLACK_S)
    }

    /// Age of a sample stamped `time_boot_ms` that arrived at `rx_mono_s`.
    fn sample_age_s(&self, time_boot_ms: u32, rx_mono_s: f64, link_mono_s: f64) -> f64 {
        if self.lockstep {
            (self.now_s() - f64::from(time_boot_ms) * 1e-3).max(0.0)
        } else {
            (link_mono_s - rx_mono_s).max(0.0)
        }
    }

    /// The FC's horizontal velocity estimate (LOCAL_POSITION_NED vx, vy, m/s) and the heading
    /// (ATTITUDE yaw) for a `body_velocity` context; `None` when either is missing or older than
    /// `stale_s`.
    fn velocity(&self, tel: &Telemetry, link_mono_s: f64, stale_s: f64) -> Option<(f32, f32, f32)> {
        let lp = tel.local_position?;
        let att = tel.attitude?;
        let fresh = |boot_ms, rx| self.sample_age_s(boot_ms, rx, link_mono_s) <= stale_s;
        (fresh(lp.time_boot_ms, lp.rx_mono_s) && fresh(att.time_boot_ms, att.rx_mono_s))
            .then_some((lp.vx_mps, lp.vy_mps, att.yaw_rad))
    }

    /// The height above take-off from `source` (see [`HeightSource`]); `stale_s` decides when
    /// `auto` falls back from LOCAL_POSITION_NED to GLOBAL_POSITION_INT.relative_alt.
    fn altitude(&self, tel: &Telemetry, link_mono_s: f64, source: HeightSource, stale_s: f64) -> AltitudeInfo {
        let local = tel.local_position.map(|lp| {
            AltitudeInfo::new(-f64::from(lp.z_m), self.sample_age_s(lp.time_boot_ms, lp.rx_mono_s, link_mono_s))
                .with_climb(-f64::from(lp.vz_mps))
        });
        let global = tel.global_position.map(|g| {
            AltitudeInfo::new(f64::from(g.relative_alt_m), self.sample_age_s(g.time_boot_ms, g.rx_mono_s, link_mono_s))
                .with_climb(-f64::from(g.vz_mps))
        });
        let pick = match source {
            HeightSource::LocalPosition => local,
            HeightSource::RelativeAlt => global,
            HeightSource::Auto => match local {
                Some(l) if l.is_fresh(stale_s) => Some(l),
                _ => global.or(local),
            },
        };
        pick.unwrap_or_else(AltitudeInfo::unknown)
    }

    /// Age of the newest image: from its capture stamp in lockstep, from its first arrival here
    /// otherwise (the stamp is on the sender's clock).
    fn frame_age_s(&self, capture_s: f64, first_rx_mono_s: f64) -> f64 {
        if self.lockstep {
            (self.now_s() - capture_s).max(0.0)
        } else {
            (mono_now_s() - first_rx_mono_s).max(0.0)
        }
    }
}

/// Lockstep: whether a tick without a new frame is skipped, given the clock's distance past the
/// newest frame's capture (s, sim) and the wall time since that frame arrived (s).
pub fn lockstep_idle_tick_skipped(since_capture_s: f64, since_rx_wall_s: f64) -> bool {
    // NaN (no frame time yet) runs the tick.
    since_capture_s < LOCKSTEP_IDLE_TICK_S && since_rx_wall_s < LOCKSTEP_IDLE_WALL_S
}

fn stamp_ms(t_s: f64) -> u32 {
    if t_s.is_finite() && t_s >= 0.0 {
        (t_s * 1000.0).round().min(f64::from(u32::MAX)) as u32
    } else {
        0
    }
}

fn stopped(opts: &FlyOptions) -> bool {
    opts.stop.load(Ordering::Relaxed)
}

/// Flies one flight with `cfg` (see the module docs for the sequence and behaviour).
pub fn fly(cfg: &PilotConfig, opts: FlyOptions) -> Result<FlightSummary, PilotError> {
    cfg.validate()?;
    // 1. Model: refuse to fly on any contract or hash error.
    let mut policy = load_policy(
        &cfg.model,
        opts.model_path.as_deref(),
        opts.model_sha256.as_deref(),
    )?;
    let (in_h, in_w) = policy.input_hw();
    // A body-velocity context model gets the FC's velocity before each inference.
    let feeds_velocity = policy
        .context_spec()
        .is_some_and(|c| c.kind.needs_velocity());
    log::info!(
        "model {} ({} {}, input {}x{}, context {}, sha256 {}) loaded in {:.0} ms",
        policy.path().display(),
        policy.method().as_str(),
        policy.quantization().as_str(),
        in_w,
        in_h,
        policy
            .context_spec()
            .map_or_else(|| "none".to_string(), |c| c.to_string()),
        policy.sha256(),
        policy.load_time_s() * 1e3
    );

    // 2. Flight log (shared with the link's packet sink).
    let flog = FlightLog::create_with(&cfg.log.dir, &opts.log_prefix, cfg.log.tick_records)?;
    let tlog_path = flog.tlog_path().to_path_buf();
    let ticks_path = flog.ticks_path().map(Path::to_path_buf);
    log::info!("flight log {}", tlog_path.display());
    let flog = Arc::new(Mutex::new(flog));

    // 3. Camera.
    let source =
        open_camera(&cfg.camera, in_w, in_h).map_err(|e| PilotError::Camera(e.to_string()))?;
    let capture =
        spawn_capture(source, in_w, in_h).map_err(|e| PilotError::Camera(e.to_string()))?;
    log::info!("camera {} started", capture.name());
    let latest = capture.latest().clone();

    // 4. Clock and link.
    let (timebase, time_cb): (Timebase, Option<crate::link::TimeCallback>) = match &opts.clock {
        ClockChoice::Monotonic => (
            Timebase {
                clock: Arc::new(MonotonicClock::new()),
                lockstep: false,
            },
            None,
        ),
        ClockChoice::Lockstep(sim) => {
            let feed = Arc::clone(sim);
            (
                Timebase {
                    clock: Arc::clone(sim) as Arc<dyn Clock>,
                    lockstep: true,
                },
                Some(Box::new(move |ms: u32| feed.advance_to_ms(ms)) as crate::link::TimeCallback),
            )
        }
    };
    let url =
        LinkUrl::parse(&cfg.link.url).map_err(|e| link_err("parse link.url")(LinkError::Url(e)))?;
    let link_opts = LinkOptions {
        fc_sysid: cfg.link.fc_sysid,
        fc_compid: cfg.link.fc_compid,
        own_compid: cfg.link.own_compid,
        setpoint_rate_hz: cfg.link.setpoint_rate_hz,
        telemetry_rate_hz: cfg.link.telemetry_rate_hz,
        fc_heartbeat_timeout_s: cfg.failsafe.fc_heartbeat_timeout_s,
        connect_timeout_s: cfg.link.connect_timeout_s,
        command_timeout_s: cfg.link.command_ack_timeout_s,
        command_retries: cfg.link.command_retries,
        global_position: cfg.safety.height_source != HeightSource::LocalPosition,
        on_time_boot_ms: time_cb,
        ..LinkOptions::default()
    };
    let sink = TlogSink {
        log: Arc::clone(&flog),
        errors: 0,
    };
    let link = Link::start(&url, link_opts, Some(Box::new(sink))).map_err(link_err("open"))?;

    // 5. Handshake.
    if stopped(&opts) {
        return Err(PilotError::Interrupted("after opening the link"));
    }
    let tel = link
        .wait_heartbeat(Duration::from_secs_f64(cfg.link.connect_timeout_s))
        .map_err(link_err("wait for FC heartbeat"))?;
    log::info!(
        "FC heartbeat: type {} autopilot {} mode {} {}",
        tel.mav_type,
        tel.autopilot,
        tel.custom_mode,
        if tel.armed { "ARMED" } else { "disarmed" }
    );
    link.request_telemetry()
        .map_err(link_err("request telemetry"))?;
    let guid_options = match cfg.mapping.profile {
        Profile::Ardupilot => match link.read_param("GUID_OPTIONS") {
            Ok(p) => p.as_i64().and_then(|v| u32::try_from(v).ok()),
            Err(e) => {
                log::warn!("GUID_OPTIONS: {e}");
                None
            }
        },
        Profile::Px4 => None,
    };
    let vertical = resolve_vertical(&cfg.mapping, guid_options)?;
    // Raw thrust on ArduPilot: "hold" is the vehicle's own hover thrust, never the config's.
    let fc_hover = match (cfg.mapping.profile, vertical) {
        (Profile::Ardupilot, VerticalMode::Thrust) => link
            .read_param("MOT_THST_HOVER")
            .map_err(|e| e.to_string())
            .map(|p| f64::from(p.value)),
        _ => Err("not read".to_string()),
    };
    let hover_thrust = resolve_hover_thrust(
        &cfg.mapping,
        vertical,
        fc_hover,
        (cfg.safety.thrust_min, cfg.safety.thrust_max),
    )?;
    log::info!(
        "thrust field = {} (GUID_OPTIONS {:?}, mapping.vertical {:?}, hover thrust {hover_thrust:.3}); height from {}",
        vertical.as_str(),
        guid_options,
        cfg.mapping.vertical,
        cfg.safety.height_source.as_str(),
    );
    let flown_cfg;
    let cfg = if hover_thrust == cfg.mapping.hover_thrust {
        cfg
    } else {
        let mut c = cfg.clone();
        c.mapping.hover_thrust = hover_thrust;
        flown_cfg = c;
        &flown_cfg
    };
    let t0 = Instant::now();
    while link.telemetry().attitude.is_none() {
        if t0.elapsed().as_secs_f64() > TELEMETRY_WAIT_S {
            return Err(PilotError::Startup(format!(
                "no ATTITUDE from the FC within {TELEMETRY_WAIT_S} s of requesting it"
            )));
        }
        if stopped(&opts) {
            return Err(PilotError::Interrupted("waiting for telemetry"));
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let mut core = TickCore::new(cfg, vertical)?;
    let commanded_mode = core.commanded_mode();

    if cfg.link.auto_arm {
        // Readiness: a flight controller just booted (ArduCopter: EKF, GPS) sends no height for
        // tens of seconds; wait for it up to ready_timeout_s, saying so every 5 s.
        let ready0 = Instant::now();
        let mut said = 0u64;
        let source = cfg.safety.height_source;
        let wanted = match source {
            HeightSource::LocalPosition => "LOCAL_POSITION_NED",
            HeightSource::RelativeAlt => "GLOBAL_POSITION_INT",
            HeightSource::Auto => "LOCAL_POSITION_NED or GLOBAL_POSITION_INT",
        };
        let has_height = |t: &Telemetry| match source {
            HeightSource::LocalPosition => t.local_position.is_some(),
            HeightSource::RelativeAlt => t.global_position.is_some(),
            HeightSource::Auto => t.local_position.is_some() || t.global_position.is_some(),
        };
        while !has_height(&link.telemetry()) {
            let waited = ready0.elapsed().as_secs_f64();
            if waited > cfg.link.ready_timeout_s {
                return Err(PilotError::Startup(format!(
                    "auto_arm take-off needs the height above take-off (safety.height_source = {}: {wanted}), none within link.ready_timeout_s = {} s",
                    source.as_str(),
                    cfg.link.ready_timeout_s
                )));
            }
            if waited as u64 / 5 > said {
                said = waited as u64 / 5;
                log::info!("auto_arm: waiting for the FC's {wanted} ({waited:.0} s of {} s)", cfg.link.ready_timeout_s);
            }
            if stopped(&opts) {
                return Err(PilotError::Interrupted("waiting for the FC to be ready"));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        if stopped(&opts) {
            return Err(PilotError::Interrupted("before setting the mode"));
        }
        log::info!(
            "auto_arm: setting mode {} ({commanded_mode})",
            cfg.link.mode
        );
        link.set_mode(commanded_mode)
            .map_err(link_err("set mode"))?;
        if stopped(&opts) {
            return Err(PilotError::Interrupted("before arming"));
        }
        // Arming runs on a helper thread while the loop already streams the (level, climbing)
        // take-off setpoints: a disarmed FC ignores them, and in lockstep the world only moves
        // on while frames are answered, so a blocking arm would stall its confirmation.
        log::info!(
            "auto_arm: arming, then taking off to {:.1} m",
            cfg.link.takeoff_alt_m
        );
        core.begin_takeoff(timebase.now_s());
    } else {
        log::info!(
            "waiting for the operator: select {} ({commanded_mode}) and arm; the pilot sends nothing until then",
            cfg.link.mode
        );
        let _ = link.send_statustext(Severity::Info, "GRIL: ready, waiting for mode + arm");
    }

    // 6. The loop.
    let mut frame = Frame::new(in_w, in_h);
    let mut have_frame = false;
    let mut transitions: Vec<Transition> = Vec::with_capacity(MAX_TRANSITIONS);
    let mut transitions_dropped = 0u64;
    let (mut h_infer, mut h_map, mut h_total, mut h_tick) = (
        LatencyHistogram::new(),
        LatencyHistogram::new(),
        LatencyHistogram::new(),
        LatencyHistogram::new(),
    );
    let mut n_ticks = 0u64;
    let mut n_frames = 0u64;
    let mut n_dup = 0u64;
    let (mut cur_seq, mut cur_capture_s, mut cur_rx_mono_s) = (0u64, f64::NAN, f64::NAN);
    let mut n_infer = 0u64;
    let mut n_infer_err = 0u64;
    let mut n_posted = 0u64;
    let mut n_post_err = 0u64;
    let mut n_status_err = 0u64;
    let mut n_log_err = 0u64;
    let mut land_attempts = 0u32;
    let mut land_confirmed = false;
    let (mut warn_infer, mut warn_log, mut warn_post) =
        (Throttle::new(), Throttle::new(), Throttle::new());
    let mut last_stamp_ms = 0u32;
    let mut override_seen = false;
    let tick_period = Duration::from_secs_f64(TICK_PERIOD_S);
    let mut deadline = Instant::now() + tick_period;
    let link_ref = &link;
    let land_mode = cfg.land_mode();

    // Blocking link commands (arm, LAND) run on scoped helper threads so the loop keeps ticking.
    let exit = std::thread::scope(|scope| -> Result<ExitReason, PilotError> {
        let mut arm_job = if cfg.link.auto_arm {
            let (ready_s, retry_s) = (cfg.link.ready_timeout_s, cfg.link.arm_retry_s);
            let stop_flag = Arc::clone(&opts.stop);
            Some(scope.spawn(move || arm_with_retries(link_ref, ready_s, retry_s, &stop_flag)))
        } else {
            None
        };
        let mut land_job: Option<std::thread::ScopedJoinHandle<'_, Result<(), LinkError>>> = None;
        loop {
            // Wait for the newest frame, at most until this tick's deadline.
            let now = Instant::now();
            let mut got = latest.wait_newer(&mut frame, deadline.saturating_duration_since(now));
            if !got {
                // An ended source returns at once: keep the tick rate, do not spin.
                let left = deadline.saturating_duration_since(Instant::now());
                if !left.is_zero() {
                    std::thread::sleep(left);
                }
            }
            let work0 = Instant::now();
            deadline = work0 + tick_period;
            if got && have_frame && frame.seq == cur_seq && frame.capture_time_s == cur_capture_s {
                // The same image again (e.g. a camera server resending its last frame to a
                // reconnecting client): not new, and it must not make a frozen camera look fresh.
                got = false;
                n_dup += 1;
            }
            if !got
                && timebase.lockstep
                && have_frame
                && lockstep_idle_tick_skipped(
                    timebase.now_s() - cur_capture_s,
                    mono_now_s() - cur_rx_mono_s,
                )
                && !stopped(&opts)
                && !opts.mission_done.load(Ordering::Relaxed)
            {
                // Lockstep: the next frame is on its way (module docs, "Time"); a tick now would
                // send a setpoint whose sim time depends on the host's speed.
                continue;
            }
            n_ticks += 1;
            if got {
                n_frames += 1;
                have_frame = true;
                cur_seq = frame.seq;
                cur_capture_s = frame.capture_time_s;
                cur_rx_mono_s = frame.received_mono_s;
                if timebase.lockstep {
                    if let ClockChoice::Lockstep(sim) = &opts.clock {
                        sim.advance_to_s(frame.capture_time_s);
                    }
                }
                last_stamp_ms = stamp_ms(frame.capture_time_s);
            }
            let now_s = timebase.now_s();
            let link_mono = link.mono_s();
            let tel = link.telemetry();
            if !have_frame {
                // Before any frame. Lockstep: 0 answers no frame (a telemetry stamp could answer
                // frames this pilot never saw). Otherwise the FC's own latest time.
                last_stamp_ms = if timebase.lockstep {
                    0
                } else {
                    tel.last_time_boot_ms.unwrap_or(0)
                };
            }

            // Inference on a new frame while the pilot may command.
            let mut inference = None;
            let mut infer_ms = None;
            let state_now = core.state();
            if got && !state_now.is_terminal() && !matches!(state_now, State::Land { .. }) {
                if core.engaged_at_s().is_none() {
                    // Until the policy engages nothing it outputs is flown: its context memory
                    // stays cleared, so the first flown action starts from memory 0, as the
                    // training episodes do at take-off.
                    policy.reset_context();
                }
                if feeds_velocity {
                    policy.set_velocity(timebase.velocity(&tel, link_mono, cfg.safety.alt_stale_s));
                }
                let t = Instant::now();
                let r = policy.infer(&frame.rgb);
                let dur_s = t.elapsed().as_secs_f64();
                n_infer += 1;
                h_infer.record_ms(dur_s * 1e3);
                infer_ms = Some(dur_s * 1e3);
                let checked = if timebase.lockstep { None } else { Some(dur_s) };
                inference = Some(match r {
                    Ok(inf) => TickInference::from_inference(&inf, checked),
                    Err(e) => {
                        n_infer_err += 1;
                        if let Some(s) = warn_infer.ready() {
                            log::warn!(
                                "inference failed ({n_infer_err} so far, {s} not shown): {e}"
                            );
                        }
                        TickInference::failed(checked)
                    }
                });
            }

            let map0 = Instant::now();
            let inputs = TickInputs {
                now_s,
                frame_age_s: have_frame.then(|| timebase.frame_age_s(cur_capture_s, cur_rx_mono_s)),
                inference,
                fc_heartbeat_age_s: timebase.heartbeat_age_s(&tel, link_mono),
                fc_mode: tel.fc_heartbeat_mono_s.map(|_| tel.custom_mode),
                armed: tel.armed,
                yaw_rad: tel.attitude.map(|a| f64::from(a.yaw_rad)),
                altitude: timebase.altitude(&tel, link_mono, cfg.safety.height_source, cfg.safety.alt_stale_s),
                mission_done: opts.mission_done.load(Ordering::Relaxed),
                stamp_ms: last_stamp_ms,
            };
            let out = core.tick(&inputs);
            let map_ms = map0.elapsed().as_secs_f64() * 1e3;

            // Carry it out: setpoint first (so LAND goes out with a level setpoint streaming).
            let mut posted = None;
            if let Some((sp, logged)) = out.setpoint {
                match link.post_setpoint(LinkSetpoint {
                    q: sp.q,
                    body_yaw_rate_rads: sp.body_yaw_rate_rads,
                    thrust: sp.thrust,
                    type_mask: sp.type_mask,
                    time_boot_ms: sp.time_boot_ms,
                }) {
                    Ok(()) => {
                        n_posted += 1;
                        posted = Some(logged);
                    }
                    Err(e) => {
                        n_post_err += 1;
                        if let Some(s) = warn_post.ready() {
                            log::warn!("setpoint not posted ({s} more not shown): {e}");
                        }
                    }
                }
            }
            let total_ms = (got && posted.is_some())
                .then(|| (mono_now_s() - frame.received_mono_s).max(0.0) * 1e3);
            if posted.is_some() {
                h_map.record_ms(map_ms);
            }
            if let Some(t) = total_ms {
                h_total.record_ms(t);
            }
            if let Some(t) = &out.decision.transition {
                log::warn!(
                    "failsafe {} -> {} ({}): {}",
                    t.from.name(),
                    t.to.name(),
                    t.reason.as_str(),
                    t.text.as_str()
                );
                if link
                    .send_statustext(severity_of(t.mav_severity()), t.text.as_str())
                    .is_err()
                {
                    n_status_err += 1;
                }
                if transitions.len() < MAX_TRANSITIONS {
                    transitions.push(t.clone());
                } else {
                    transitions_dropped += 1;
                }
            }
            if let Some(ev) = out.event {
                let text = match ev {
                    CoreEvent::TakeoffComplete { height_m } => {
                        log::info!("take-off complete at {height_m:.2} m: policy engaged");
                        "GRIL: take-off complete"
                    }
                    CoreEvent::TakeoffTimeout { height_m } => {
                        log::warn!(
                        "take-off did not reach {:.1} m within {:.0} s (height {height_m:.2} m): LAND",
                        cfg.link.takeoff_alt_m,
                        takeoff_timeout_s(cfg.link.takeoff_alt_m)
                    );
                        "GRIL: take-off timeout, LAND"
                    }
                    CoreEvent::OperatorEngaged => {
                        link.arm_takeover_latch(commanded_mode);
                        log::info!(
                            "operator selected {} and armed: policy engaged",
                            cfg.link.mode
                        );
                        "GRIL: operator engaged the pilot"
                    }
                };
                let sev = if matches!(ev, CoreEvent::TakeoffTimeout { .. }) {
                    Severity::Warning
                } else {
                    Severity::Info
                };
                if link.send_statustext(sev, text).is_err() {
                    n_status_err += 1;
                }
            }
            let link_gone =
                tel.heartbeat_age_s(link.mono_s()) > cfg.failsafe.fc_heartbeat_timeout_s;
            if out.land && link_gone {
                // A LAND command cannot get through a dead link; it goes out once heartbeats return
                // (LAND stays pending, level setpoints keep streaming).
                if let Some(s) = warn_post.ready() {
                    log::warn!(
                        "LAND pending: no FC heartbeat, cannot command it yet ({s} more not shown)"
                    );
                }
            } else if out.land && land_job.is_none() {
                land_attempts += 1;
                log::warn!("commanding LAND (attempt {land_attempts})");
                // Marks the attempt; the result comes from the helper thread.
                core.land_result(now_s, false);
                // The pilot's own mode change is no takeover.
                link.disarm_takeover_latch();
                land_job = Some(scope.spawn(move || link_ref.set_mode(land_mode)));
            }
            if land_job.as_ref().is_some_and(|j| j.is_finished()) {
                let ok = match land_job.take().map(|j| j.join()) {
                    Some(Ok(Ok(()))) => true,
                    Some(Ok(Err(e))) => {
                        log::warn!(
                            "LAND not confirmed: {e}; holding level, retrying in {LAND_RETRY_S} s"
                        );
                        false
                    }
                    _ => {
                        log::error!("LAND command thread failed; retrying in {LAND_RETRY_S} s");
                        false
                    }
                };
                if ok {
                    log::info!("LAND confirmed by the FC");
                }
                land_confirmed |= ok;
                core.land_result(timebase.now_s(), ok);
            }
            if arm_job.as_ref().is_some_and(|j| j.is_finished()) {
                match arm_job.take().map(|j| j.join()) {
                    Some(Ok(Ok(()))) => {
                        core.armed_at(timebase.now_s());
                        link.arm_takeover_latch(commanded_mode);
                        log::info!("auto_arm: armed; climbing");
                        if link
                            .send_statustext(Severity::Info, "GRIL: armed, taking off")
                            .is_err()
                        {
                            n_status_err += 1;
                        }
                    }
                    other => {
                        link.stop_setpoints();
                        if link.telemetry().armed {
                            let _ = link.disarm();
                        }
                        return Err(match other {
                            Some(Ok(Err(e))) => link_err("arm")(e),
                            _ => PilotError::Startup("the arming thread failed".into()),
                        });
                    }
                }
            }
            if out.stop_setpoints && !link.setpoints_stopped() {
                link.stop_setpoints();
            }

            // Flight log: one record per tick.
            let record = TickRecord {
                t_s: now_s,
                frame_seq: have_frame.then_some(cur_seq),
                frame_capture_s: have_frame.then_some(cur_capture_s),
                frame_age_s: inputs.frame_age_s,
                action: inference.map(|x| x.action),
                gaze: inference.and_then(|x| x.gaze),
                setpoint: posted,
                gate: out.gate,
                state: out.decision.state,
                command: out.effective,
                latency: StageLatencies {
                    decode_ms: None,
                    resize_ms: None,
                    infer_ms,
                    map_ms: Some(map_ms),
                    total_ms,
                },
            };
            if let Err(e) = lock_log(&flog).log_tick(&record) {
                n_log_err += 1;
                if let Some(s) = warn_log.ready() {
                    log::warn!("tick log ({s} more not shown): {e}");
                }
            }
            h_tick.record_ms(work0.elapsed().as_secs_f64() * 1e3);

            // Exit conditions.
            let state = core.state();
            if state == State::Done {
                return Ok(ExitReason::Done);
            }
            if let State::PilotOverride { .. } = state {
                if !override_seen {
                    override_seen = true;
                    log::warn!("pilot override: no further commands; logging until disarmed");
                }
                if !tel.armed && !link_gone {
                    return Ok(ExitReason::OverrideDisarmed);
                }
            }
            if inputs.mission_done && link_gone {
                return Ok(ExitReason::LinkGoneAfterMission);
            }
            if stopped(&opts) {
                if core.commanding() && tel.armed {
                    log::warn!("stop requested while commanding: LAND, then stop");
                    let _ = link.send_statustext(Severity::Warning, "GRIL: stop requested, LAND");
                    if land_job.is_none() {
                        land_attempts += 1;
                        link.disarm_takeover_latch();
                        match link.set_mode(land_mode) {
                            Ok(()) => land_confirmed = true,
                            Err(e) => log::error!("LAND on stop not confirmed: {e}"),
                        }
                    }
                }
                if !link.setpoints_stopped() {
                    link.stop_setpoints();
                }
                return Ok(ExitReason::StopRequested);
            }
        }
    })?;

    let end_s = timebase.now_s();
    let camera = latest.stats();
    capture.stop();
    let link_stats = link.stats();
    if let Err(e) = lock_log(&flog).flush() {
        log::warn!("flight log flush: {e}");
        n_log_err += 1;
    }
    link.close();
    Ok(FlightSummary {
        exit,
        final_state: core.state(),
        ticks: n_ticks,
        frames: n_frames,
        duplicate_frames: n_dup,
        inferences: n_infer,
        inference_errors: n_infer_err,
        setpoints_posted: n_posted,
        post_errors: n_post_err,
        statustext_errors: n_status_err,
        land_attempts,
        land_confirmed,
        log_errors: n_log_err,
        transitions,
        transitions_dropped,
        engaged_at_s: core.engaged_at_s(),
        end_s,
        vertical,
        guid_options,
        hover_thrust: cfg.mapping.hover_thrust,
        height_source: cfg.safety.height_source,
        model: policy.path().to_path_buf(),
        model_sha256: policy.sha256().to_string(),
        tlog_path,
        ticks_path,
        latency: StageSummary {
            infer: h_infer.stats(),
            map: h_map.stats(),
            total: h_total.stats(),
            tick: h_tick.stats(),
        },
        camera,
        link: link_stats,
    })
}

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
            fc_heartbeat_age_s: 0.1,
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

    #[test]
    fn takeoff_climbs_then_engages() {
        let mut c = core();
        c.begin_takeoff(0.0);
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
