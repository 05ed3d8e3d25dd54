//! The SITL episode server: one episode of the world served over real sockets, MAVLink on TCP
//! (like ArduPilot SITL's SERIAL0) and the forward camera as MJPEG over HTTP.
//!
//! Time runs in one of two modes:
//! - **real time** (optionally sped up): physics steps are paced against the wall clock;
//! - **lockstep** (docs/architecture.md "Time and lockstep"): once the vehicle is armed in a guided
//!   mode and a camera client is connected, the world does not advance past
//!   `t_k + compute_latency_s` until the SET_ATTITUDE_TARGET answering frame `k` (its
//!   `time_boot_ms` is frame k's capture time) has arrived; that setpoint takes effect at
//!   `t_k + compute_latency_s`, modelling the onboard computer's latency. A wall-clock guard
//!   lets time go on if no answer comes (a pilot in failsafe, a stopped camera client), so the
//!   simulation never deadlocks. Before that, the **start hold**: the world's clock stays at 0
//!   (no physics step) while the client connects, sets the mode and arms. The flight stack still
//!   answers every message at t = 0, sends heartbeats on the wall clock, and the camera serves
//!   the frame at t = 0. The hold ends once the vehicle is commanded, a camera client is
//!   connected and a SET_ATTITUDE_TARGET has come while commanded; so however long the client
//!   took, the flight starts from the same state at t = 0, and a lockstep episode is a function
//!   of the seeds and of what the client answers, not of the host's speed. Frame k is published
//!   only after the telemetry up to its capture time has been sent, and the world waits at the
//!   frame's capture time, so the client answers it knowing exactly the telemetry up to then.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::MavHeader;

use crate::camera_server::{CameraServer, EncodedFrame, JpegEncoder};
use crate::episode::{Episode, EpisodeConfig, TrajectorySample};
use crate::fc::mode;
use crate::world::Outcome;
use crate::fc::{FcServer, FlightStack};
use crate::render::{CameraConfig, Renderer};
use crate::dataset::shadow::{FrameImage, ShadowEpisode, ShadowOptions, ShadowRecorder};
use crate::expert::route::RouteMap;
use crate::vehicle::PHYSICS_HZ;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use crate::world::{StartPoint, Task, World};

/// Which start point an episode uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StartRef {
    /// One of the 24 training starts.
    Train(usize),
    /// One of the 10 evaluation starts.
    Eval(usize),
    /// One of the extra training-region starts (`World::extra_starts`).
    Extra(usize),
    /// One of the held-out training-region starts (`World::holdout_starts`).
    Holdout(usize),
}

impl std::str::FromStr for StartRef {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (kind, n) = s
            .split_once(':')
            .ok_or_else(|| format!("start '{s}': expected train:N, eval:N, extra:N or holdout:N"))?;
        let n: usize = n.parse().map_err(|_| format!("start '{s}': '{n}' is not an index"))?;
        match kind {
            "train" => Ok(StartRef::Train(n)),
            "eval" => Ok(StartRef::Eval(n)),
            "extra" => Ok(StartRef::Extra(n)),
            "holdout" => Ok(StartRef::Holdout(n)),
            _ => Err(format!("start '{s}': expected train:N, eval:N, extra:N or holdout:N")),
        }
    }
}

impl std::fmt::Display for StartRef {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StartRef::Train(n) => write!(f, "train:{n}"),
            StartRef::Eval(n) => write!(f, "eval:{n}"),
            StartRef::Extra(n) => write!(f, "extra:{n}"),
            StartRef::Holdout(n) => write!(f, "holdout:{n}"),
        }
    }
}

impl StartRef {
    /// The start's index within its set.
    pub fn index(&self) -> usize {
        match *self {
            StartRef::Train(n) | StartRef::Eval(n) | StartRef::Extra(n) | StartRef::Holdout(n) => n,
        }
    }

    /// Looks the start point up in `world`.
    pub fn resolve(&self, world: &World) -> Result<StartPoint, ServeError> {
        let (list, n) = match *self {
            StartRef::Train(n) => (world.train_starts(), n),
            StartRef::Eval(n) => (world.eval_starts(), n),
            StartRef::Extra(n) => (world.extra_starts(), n),
            StartRef::Holdout(n) => (world.holdout_starts(), n),
        };
        list.get(n).cloned().ok_or(ServeError::NoSuchStart { start: *self, count: list.len() })
    }
}

/// Errors of the episode server.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("start {start} does not exist (this world has {count} of that kind)")]
    NoSuchStart { start: StartRef, count: usize },
    #[error("cannot bind {what} on {addr}: {source}")]
    Bind { what: &'static str, addr: String, source: std::io::Error },
    #[error("compute_latency_s = {0}: must be in [0, 1)")]
    BadLatency(f64),
    #[error("flight-stack parameter {name} = {value}: {source}")]
    BadParam { name: String, value: f32, source: crate::fc::ParamError },
    #[error("fault {0}: needs the real-time clock (not --lockstep)")]
    FaultNeedsRealtime(&'static str),
    #[error("fault {what} = {value}: must be in {range}")]
    BadFault { what: &'static str, value: f64, range: &'static str },
}

/// Options of one served episode.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Stationary or moving truck.
    pub task: Task,
    /// Start point.
    pub start: StartRef,
    /// Initial heading override, radians (default: the start's seeded heading).
    pub heading_rad: Option<f64>,
    /// MAVLink TCP address (ArduPilot SITL: 5760). Port 0 picks a free port.
    pub mavlink_addr: String,
    /// MJPEG HTTP address. Port 0 picks a free port.
    pub camera_addr: String,
    /// Camera frame rate, Hz (default 15).
    pub camera_hz: f64,
    /// Camera geometry.
    pub camera: CameraConfig,
    /// JPEG quality of served frames, 1-100.
    pub jpeg_quality: u8,
    /// Lockstep (true) or real time (false).
    pub lockstep: bool,
    /// Modelled onboard compute latency in lockstep, seconds (default 0.05).
    pub compute_latency_s: f64,
    /// Real-time speed-up factor (1 = real time). Ignored in lockstep while gated.
    pub speedup: f64,
    /// Lockstep wall-clock guard: time goes on after this long without an answer, seconds.
    pub lockstep_guard_s: f64,
    /// Lockstep start hold: the clock is released after this many wall seconds even if the
    /// vehicle has not been commanded (an operator who never arms, a client that only
    /// watches), and the world runs on in real time until it is.
    pub lockstep_hold_s: f64,
    /// Episode rules.
    pub episode: EpisodeConfig,
    /// Keep the sockets open this long (wall seconds) after the outcome, so the client sees it.
    pub linger_s: f64,
    /// Give up when no MAVLink client has connected within this many wall seconds.
    pub client_wait_s: f64,
    /// Injected faults (tests of the onboard pilot's failsafes).
    pub faults: Faults,
    /// Steady wind for the episode (the flight stack's SIM_WIND_SPD / SIM_WIND_DIR), if any.
    pub wind: Option<Wind>,
    /// On-policy labels: the expert flies in shadow, labels every frame served after the
    /// vehicle is first commanded and, per its mixing, flies some of them itself
    /// ([`crate::dataset::shadow`]). `None` (default): nothing is recorded.
    pub shadow: Option<ShadowServe>,
    /// Flight-stack parameters set before the episode starts (like ArduPilot SITL's
    /// `--defaults` file), in order; an unknown name is refused at bind.
    pub params: Vec<(String, f32)>,
    /// Keep the served frame (before JPEG) at these times after the vehicle is first commanded,
    /// s, ascending (for reports; default none).
    pub snapshot_times_s: Vec<f64>,
    /// A MAVLink 2 signing key the flight stack already holds (as if set by SETUP_SIGNING
    /// before): frames sent are signed, frames received must be (default none).
    pub signing_key: Option<[u8; 32]>,
    /// A renderer already built for this episode's world and camera, shared with other
    /// episodes (an evaluation's rollouts): building one (the ground shadow map and texture)
    /// costs about 70 ms of CPU, as much as 25 frames. It renders the same frames as a new one;
    /// one for another world or camera is not used, and `None` (default) builds one.
    pub renderer: Option<Arc<Renderer>>,
}

/// The pilot's last setpoint as the server saw it: its stamp (lockstep repeat filter) and a yaw
/// rate the shadow expert has not been told of yet.
#[derive(Clone, Copy, Debug, Default)]
struct LastSetpoint {
    ms: Option<u32>,
    unseen_yaw_rate_rads: Option<f64>,
}

/// The shadow expert of a served episode: its options and the world's route map (shared
/// between episodes; build it once with [`crate::expert::ExpertPilot::route_map`]).
#[derive(Clone)]
pub struct ShadowServe {
    /// Mixing and output.
    pub opts: ShadowOptions,
    /// Route map for the expert.
    pub route: Arc<RouteMap>,
}

impl std::fmt::Debug for ShadowServe {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShadowServe").field("opts", &self.opts).finish_non_exhaustive()
    }
}

/// A served camera frame kept for a report (see [`ServeOptions::snapshot_times_s`]).
#[derive(Debug, Clone)]
pub struct Snapshot {
    /// Episode time, s.
    pub t_s: f64,
    /// Time since the vehicle was first commanded, s.
    pub since_command_s: f64,
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// RGB8 pixels.
    pub rgb: Vec<u8>,
}

/// A steady horizontal wind.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wind {
    /// Speed, m/s (0 to 30, the flight stack's SIM_WIND_SPD range).
    pub speed_mps: f64,
    /// Direction the wind blows from, degrees (0 = from north, 90 = from east).
    pub from_deg: f64,
}

impl Wind {
    /// Sets the wind on `ep`'s flight stack (as a GCS would through PARAM_SET).
    pub fn apply(&self, ep: &mut Episode) {
        let fc = ep.flight_stack_mut();
        // Both parameters exist in every flight stack and take any value in range (clamped).
        let _ = fc.set_param("SIM_WIND_SPD", self.speed_mps as f32);
        let _ = fc.set_param("SIM_WIND_DIR", self.from_deg.rem_euclid(360.0) as f32);
    }
}

/// Faults the server can inject, timed from the moment the vehicle is first commanded (armed
/// in a guided mode). These exercise the companion computer's failsafes over real sockets.
#[derive(Debug, Clone, Default)]
pub struct Faults {
    /// Stop publishing camera frames this long after commanding starts, s.
    pub camera_stop_s: Option<f64>,
    /// Cut the MAVLink link (nothing in, nothing out) this long after commanding starts, s.
    pub link_cut_s: Option<f64>,
    /// Inject this many garbage bytes into the MAVLink stream at every camera frame.
    pub garbage_bytes_per_frame: usize,
    /// The camera's clock runs back [`CAMERA_CLOCK_BACK_S`] this long after commanding starts
    /// (a camera restart), and on from there. Real time only.
    pub camera_clock_back_s: Option<f64>,
    /// The camera server sends every multipart part twice (same sequence number and stamp: a
    /// camera or proxy that resends).
    pub camera_repeat_parts: bool,
    /// Every MAVLink message, both ways, is delivered this much later, s (a slow radio). Real
    /// time only.
    pub link_delay_s: f64,
    /// Every MAVLink message, both ways, is lost with this probability (seeded by the world
    /// seed and the start). Real time only.
    pub link_loss: f64,
    /// The flight controller loses power this long after commanding starts (motors off, no
    /// messages), and boots again [`FC_REBOOT_S`] later: disarmed, STABILIZE, `time_boot_ms`
    /// from 0. Real time only.
    pub fc_reboot_s: Option<f64>,
}

/// How far the camera's clock runs back with [`Faults::camera_clock_back_s`], s.
pub const CAMERA_CLOCK_BACK_S: f64 = 5.0;
/// How long the flight controller is silent with [`Faults::fc_reboot_s`], s (ArduCopter on a
/// flight controller boots in about that).
pub const FC_REBOOT_S: f64 = 3.0;

impl Faults {
    /// Whether a fault needs the real-time clock (it changes time stamps or delivery times,
    /// which lockstep's frame-by-frame exchange is built on).
    pub fn need_realtime(&self) -> Option<&'static str> {
        if self.camera_clock_back_s.is_some() {
            Some("camera clock back")
        } else if self.link_delay_s > 0.0 {
            Some("link delay")
        } else if self.link_loss > 0.0 {
            Some("link loss")
        } else if self.fc_reboot_s.is_some() {
            Some("flight-controller reboot")
        } else {
            None
        }
    }
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self {
            task: Task::Stationary,
            start: StartRef::Eval(0),
            heading_rad: None,
            mavlink_addr: "127.0.0.1:5760".into(),
            camera_addr: "127.0.0.1:5600".into(),
            camera_hz: 15.0,
            camera: CameraConfig::default(),
            jpeg_quality: 90,
            lockstep: false,
            compute_latency_s: 0.05,
            speedup: 1.0,
            lockstep_guard_s: 2.0,
            lockstep_hold_s: 30.0,
            episode: EpisodeConfig::default(),
            linger_s: 0.5,
            client_wait_s: 120.0,
            faults: Faults::default(),
            wind: None,
            params: Vec::new(),
            shadow: None,
            snapshot_times_s: Vec::new(),
            signing_key: None,
            renderer: None,
        }
    }
}

/// A bound (not yet running) episode server: the sockets exist, so a client can be started.
pub struct EpisodeServer {
    opts: ServeOptions,
    world: Arc<World>,
    renderer: Arc<Renderer>,
    fc: FcServer,
    camera: CameraServer,
    start: StartPoint,
}

/// Counters of one served episode.
#[derive(Debug, Clone, Default)]
pub struct ServeStats {
    /// Frames rendered and published.
    pub frames: u64,
    /// Lockstep waits that ended by the wall-clock guard instead of an answer.
    pub guard_trips: u64,
    /// Setpoints held back to model compute latency.
    pub held_setpoints: u64,
    /// Lockstep: repeated setpoints (the stamp of the previous one) dropped while gated.
    pub repeats_dropped: u64,
    /// Pilot setpoints not applied because the shadow expert flew that frame.
    pub expert_setpoints: u64,
    /// Frames the flight stack ignored because signing was on and they were not validly signed.
    pub signing_rejects: u64,
    /// MAVLink messages lost by [`Faults::link_loss`] (to the client / from it).
    pub link_lost_out: u64,
    pub link_lost_in: u64,
    /// [`Faults::fc_reboot_s`]: when the flight controller booted again (sim s), and what the
    /// client sent it from then on: setpoints, arm/disarm commands, mode changes (DO_SET_MODE or
    /// SET_MODE).
    pub rebooted_at_s: Option<f64>,
    pub after_reboot_setpoints: u64,
    pub after_reboot_arm_commands: u64,
    pub after_reboot_mode_commands: u64,
    /// Wall seconds the episode took.
    pub wall_s: f64,
    /// Simulated seconds.
    pub sim_s: f64,
}

/// Outcome and metrics of one episode (what an evaluation records per rollout).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct EpisodeReport {
    /// Task flown.
    pub task: String,
    /// Start point (`eval:N` / `train:N`).
    pub start: String,
    /// Initial heading, rad.
    pub heading_rad: f64,
    /// `reached`, `collision` or `timeout`; `none` when the server stopped first.
    pub outcome: String,
    /// What was hit, for a collision (`ground`, `tree`, `rock`, `truck`).
    pub hit: Option<String>,
    /// Simulated time at the outcome (or when stopped), s.
    pub duration_s: f64,
    /// Time from the first commanded setpoint (arming in a guided mode) to the outcome, s.
    pub flight_time_s: Option<f64>,
    /// Horizontal path length, m.
    pub path_length_m: f64,
    /// Minimum 3-D distance from the vehicle to the truck's centre, m.
    pub min_truck_distance_m: f64,
    /// Trajectory samples (10 Hz).
    pub trajectory: Vec<TrajectorySample>,
}

impl EpisodeReport {
    /// The report of `ep` (flight time counted from `commanded_at_s`, when it was commanded).
    pub fn from_episode(ep: &Episode, start: StartRef, commanded_at_s: Option<f64>) -> EpisodeReport {
        let (outcome, hit) = match ep.outcome() {
            Some(Outcome::Reached) => ("reached", None),
            Some(Outcome::Collision(k)) => ("collision", Some(k.to_string())),
            Some(Outcome::Timeout) => ("timeout", None),
            None => ("none", None),
        };
        let end_s = ep.trajectory().last().map_or(ep.t_s(), |s| s.t_s);
        EpisodeReport {
            task: ep.task().to_string(),
            start: start.to_string(),
            heading_rad: ep.heading_rad(),
            outcome: outcome.to_string(),
            hit,
            duration_s: end_s,
            flight_time_s: commanded_at_s.map(|t| end_s - t),
            path_length_m: ep.path_length_m(),
            min_truck_distance_m: ep.min_truck_dist_m(),
            trajectory: ep.trajectory().to_vec(),
        }
    }

    /// The outcome word (`reached`, `collision: tree`, `timeout`).
    pub fn outcome_name(&self) -> String {
        match &self.hit {
            Some(h) => format!("{}: {h}", self.outcome),
            None => self.outcome.clone(),
        }
    }
}

/// True when the vehicle is armed in a guided mode: a companion computer is commanding it.
fn commanded(ep: &Episode) -> bool {
    let fc = ep.flight_stack();
    fc.armed() && (fc.mode() == mode::GUIDED || fc.mode() == mode::GUIDED_NOGPS)
}

/// Result of one served episode.
#[derive(Debug, Clone)]
pub struct ServedEpisode {
    /// Outcome, trajectory and metrics.
    pub report: EpisodeReport,
    /// Server counters.
    pub stats: ServeStats,
    /// Frames kept at [`ServeOptions::snapshot_times_s`] (those the episode lived to).
    pub snapshots: Vec<Snapshot>,
    /// The shadow-labelled episode written (with [`ServeOptions::shadow`]), or why not.
    pub shadow: Option<Result<ShadowEpisode, String>>,
}

impl EpisodeServer {
    /// Binds the MAVLink and camera sockets for one episode in `world`.
    pub fn bind(world: Arc<World>, mut opts: ServeOptions) -> Result<EpisodeServer, ServeError> {
        if !(0.0..1.0).contains(&opts.compute_latency_s) {
            return Err(ServeError::BadLatency(opts.compute_latency_s));
        }
        let f = &opts.faults;
        if !(0.0..=5.0).contains(&f.link_delay_s) {
            return Err(ServeError::BadFault { what: "link delay (s)", value: f.link_delay_s, range: "[0, 5]" });
        }
        if !(0.0..1.0).contains(&f.link_loss) {
            return Err(ServeError::BadFault { what: "link loss", value: f.link_loss, range: "[0, 1)" });
        }
        if let (true, Some(what)) = (opts.lockstep, f.need_realtime()) {
            return Err(ServeError::FaultNeedsRealtime(what));
        }
        let start = opts.start.resolve(&world)?;
        let mut table = crate::fc::ParamTable::default();
        for (name, value) in &opts.params {
            table.set(name, *value).map_err(|source| ServeError::BadParam {
                name: name.clone(),
                value: *value,
                source,
            })?;
        }
        let fc = FcServer::bind(&opts.mavlink_addr).map_err(|e| ServeError::Bind {
            what: "MAVLink",
            addr: opts.mavlink_addr.clone(),
            source: std::io::Error::other(e.to_string()),
        })?;
        if opts.signing_key.is_some() {
            fc.set_signing_key(opts.signing_key);
        }
        let camera = CameraServer::bind(&opts.camera_addr).map_err(|source| ServeError::Bind {
            what: "camera",
            addr: opts.camera_addr.clone(),
            source,
        })?;
        camera.set_repeat_parts(opts.faults.camera_repeat_parts);
        let renderer = match opts.renderer.take() {
            Some(r) if Arc::ptr_eq(r.world(), &world) && *r.camera() == opts.camera.sanitized() => r,
            _ => Arc::new(Renderer::new(world.clone(), opts.camera.clone())),
        };
        Ok(EpisodeServer { opts, world, renderer, fc, camera, start })
    }

    /// The renderer of this episode's camera (the one given in [`ServeOptions::renderer`] when
    /// it was built for this world and camera).
    pub fn renderer(&self) -> &Arc<Renderer> {
        &self.renderer
    }

    /// The MAVLink address clients connect to.
    pub fn mavlink_addr(&self) -> std::net::SocketAddr {
        self.fc.local_addr()
    }

    /// The camera server address (`http://ADDR/stream`).
    pub fn camera_addr(&self) -> std::net::SocketAddr {
        self.camera.local_addr()
    }

    /// Runs the episode to its outcome (plus `linger_s`), or until `stop` is set: set-up
    /// ([`EpisodeRun::start`]: the episode, the wait for a client, the shadow expert, the lockstep
    /// start hold), then one physics step per pass of [`EpisodeRun::step`], the linger, the report.
    pub fn run(self, stop: &AtomicBool) -> ServedEpisode {
        // Lockstep: a frame interval's telemetry goes out as one write at the frame marker
        // (and before every wait), the same bytes in the same order (`FcServer::set_coalescing`).
        self.fc.set_coalescing(self.opts.lockstep);
        let mut run = EpisodeRun::start(self, stop);
        while !stop.load(Ordering::Relaxed) {
            if run.step(stop) == Step::Ended {
                break;
            }
        }
        run.linger(stop);
        run.srv.fc.set_coalescing(false);
        run.finish()
    }
}

/// What one pass of [`EpisodeRun::step`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Step {
    /// Time did not move (start hold, a lockstep wait, real-time pacing).
    Waited,
    /// One physics step (and a frame when one was due).
    Stepped,
    /// The episode has its outcome: its time stops there.
    Ended,
}

/// The faults active at one moment (from [`FaultOptions`], timed from the first command).
#[derive(Clone, Copy, Debug)]
struct ActiveFaults {
    link_cut: bool,
    camera_stopped: bool,
    camera_clock_back: bool,
    /// The flight controller is powered off (rebooting).
    fc_off: bool,
}

/// One served episode in progress: the server, the episode, and the state of its lockstep
/// exchange, pacing, camera and shadow expert.
struct EpisodeRun {
    srv: EpisodeServer,
    ep: Episode,
    dt_s: f64,
    frame_period_s: f64,
    rgb: Vec<u8>,
    /// The last served frame's JPEG, kept while a shadow expert records (else empty).
    served: Vec<u8>,
    encoder: JpegEncoder,
    stats: ServeStats,
    wall0: Instant,
    shadow: Option<ShadowRecorder>,
    shadow_error: Option<String>,
    /// Capture times (ms) of the frames whose executed command is the shadow expert's: the
    /// pilot's answers to them are dropped (after the lockstep bookkeeping).
    expert_frames: VecDeque<u32>,
    next_frame_s: f64,
    seq: u64,
    /// Capture times (ms) of published frames still waiting for their answer (lockstep).
    pending: VecDeque<u32>,
    /// Setpoints held back until `apply_at_s` (compute latency).
    held: VecDeque<(f64, MavHeader, MavMessage)>,
    pace_wall0: Instant,
    pace_sim0: f64,
    was_gated: bool,
    commanded_at_s: Option<f64>,
    snapshots: Vec<Snapshot>,
    answering: bool,
    /// The last setpoint handed on (lockstep repeat filter, the pilot's yaw for the shadow).
    last_sp: LastSetpoint,
    /// Lockstep start hold (module doc): the clock stays at 0 until the flight starts.
    hold: bool,
    hold_wall0: Instant,
    hold_heartbeat: Option<Instant>,
    /// Wall time of the last frame marker sent during the start hold.
    hold_marker: Option<Instant>,
    /// Link delay ([`Faults::link_delay_s`]): messages to the client and from it, with the
    /// sim time they are due.
    delayed_out: VecDeque<(f64, MavMessage)>,
    delayed_in: VecDeque<(f64, MavHeader, MavMessage)>,
    /// Link loss draws ([`Faults::link_loss`]).
    fault_rng: ChaCha8Rng,
    /// [`Faults::fc_reboot_s`]: when the flight controller lost power (wall clock).
    fc_off_since: Option<Instant>,
}

impl EpisodeRun {
    /// The episode (wind, parameters), the wait for the first MAVLink client (lockstep: time
    /// starts with it, so an episode does not depend on how long the client took to start; in
    /// real time the clock runs from boot, as in ArduPilot SITL), the shadow expert, and the
    /// first frame of the lockstep start hold.
    fn start(srv: EpisodeServer, stop: &AtomicBool) -> EpisodeRun {
        let o = &srv.opts;
        let heading = o.heading_rad.unwrap_or(srv.start.heading_rad);
        let mut ep = Episode::new(srv.world.clone(), o.task, &srv.start, heading, o.episode.clone());
        if let Some(w) = &o.wind {
            w.apply(&mut ep);
        }
        for (name, value) in &o.params {
            // Names were checked at bind.
            let _ = ep.flight_stack_mut().set_param(name, *value);
        }
        let (w, h) = (o.camera.width_px, o.camera.height_px);
        let wall0 = Instant::now();
        while o.lockstep && srv.fc.client_count() == 0 && !stop.load(Ordering::Relaxed) {
            if wall0.elapsed().as_secs_f64() > o.client_wait_s {
                log::warn!("no MAVLink client within {} s", o.client_wait_s);
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let mut shadow_error = None;
        let shadow = match &o.shadow {
            Some(sh) => match ShadowRecorder::new(sh.opts.clone(), Arc::clone(&sh.route)) {
                Ok(r) => Some(r),
                Err(e) => {
                    log::error!("shadow expert: {e}");
                    shadow_error = Some(e.to_string());
                    None
                }
            },
            None => None,
        };
        let mut run = EpisodeRun {
            dt_s: 1.0 / PHYSICS_HZ as f64,
            frame_period_s: 1.0 / o.camera_hz.max(0.1),
            rgb: vec![0u8; (w * h * 3) as usize],
            served: Vec::new(),
            encoder: JpegEncoder::new(o.jpeg_quality),
            stats: ServeStats::default(),
            wall0,
            shadow,
            shadow_error,
            expert_frames: VecDeque::new(),
            next_frame_s: 0.0,
            seq: 0,
            pending: VecDeque::new(),
            held: VecDeque::new(),
            pace_wall0: Instant::now(),
            pace_sim0: ep.t_s(),
            was_gated: false,
            commanded_at_s: None,
            snapshots: Vec::new(),
            answering: false,
            last_sp: LastSetpoint::default(),
            hold: o.lockstep,
            hold_wall0: Instant::now(),
            hold_heartbeat: None,
            hold_marker: None,
            delayed_out: VecDeque::new(),
            delayed_in: VecDeque::new(),
            fault_rng: ChaCha8Rng::seed_from_u64(0x11f2_5eed ^ o.start.to_string().bytes().fold(0u64, |h, b| h.wrapping_mul(31).wrapping_add(u64::from(b)))),
            fc_off_since: None,
            ep,
            srv,
        };
        if run.hold {
            run.serve_frame(0.0, false, false);
            run.next_frame_s = run.frame_period_s;
        }
        run
    }

    /// The faults in force at `now_s`.
    fn faults(&self, now_s: f64) -> ActiveFaults {
        let f = &self.srv.opts.faults;
        let since_cmd = self.commanded_at_s.map(|t0| now_s - t0);
        let after = |at: Option<f64>| matches!((at, since_cmd), (Some(c), Some(s)) if s >= c);
        let fc_off = after(f.fc_reboot_s) && self.stats.rebooted_at_s.is_none();
        ActiveFaults {
            // A powered-off flight controller neither sends nor receives.
            link_cut: after(f.link_cut_s) || fc_off,
            camera_stopped: after(f.camera_stop_s),
            camera_clock_back: after(f.camera_clock_back_s),
            fc_off,
        }
    }

    /// Whether the world waits for the client's answers: lockstep, while the client answers,
    /// sees frames and has a link.
    fn waits(&self, faults: ActiveFaults) -> bool {
        self.srv.opts.lockstep
            && self.answering
            && !faults.link_cut
            && !faults.camera_stopped
            && self.srv.camera.stream_clients() > 0
    }

    /// One pass: incoming MAVLink, the start hold, held setpoints, the lockstep gate or the
    /// real-time pacing, then physics, outgoing telemetry, the camera and the outcome.
    fn step(&mut self, stop: &AtomicBool) -> Step {
        let now_s = self.ep.t_s();
        let faults = self.faults(now_s);
        // While the world waits for answers, a setpoint with the stamp of the last one is the
        // client link's repeat (it streams the latest at a wall-clock rate): dropped, so that
        // where repeats land in simulated time (each one resets the flight stack's attitude
        // target, which the body rates advance between messages) does not depend on the host's
        // speed. One setpoint per frame then reaches the flight stack, as the expert's do in
        // the demonstrations.
        let dedupe = !self.hold && self.waits(faults);
        // 0. Flight-controller reboot (fault): power off, then boot again.
        self.reboot_fault(faults, now_s);
        // 1. Incoming MAVLink (a cut link loses everything; a slow or lossy one delays or loses
        // some).
        while let Some((hdr, msg)) = self.srv.fc.try_recv() {
            self.incoming(faults.link_cut, dedupe, hdr, msg, now_s);
        }
        while self.delayed_in.front().is_some_and(|(at, _, _)| *at <= now_s) {
            if let Some((_, hdr, msg)) = self.delayed_in.pop_front() {
                self.route(faults.link_cut, dedupe, hdr, msg, now_s);
            }
        }
        if self.hold && self.start_hold(now_s) {
            return Step::Waited;
        }
        // 2. Release held setpoints whose time has come.
        while self.held.front().is_some_and(|(at, _, _)| *at <= now_s + 1e-9) {
            if let Some((_, hdr, msg)) = self.held.pop_front() {
                self.deliver(&hdr, &msg);
            }
        }
        // 3. Lockstep gate: active while the vehicle is commanded, a camera client is
        // connected and that client has started answering frames.
        if !commanded(&self.ep) {
            self.answering = false;
        }
        let gated = self.waits(faults);
        if gated {
            if self.lockstep_gate(now_s, faults, dedupe, stop) {
                return Step::Waited;
            }
        } else {
            self.pending.clear();
            // 4. Real-time pacing.
            if self.pace(now_s, faults, dedupe) {
                return Step::Waited;
            }
        }
        self.was_gated = gated;
        // 5. Physics.
        if self.commanded_at_s.is_none() && commanded(&self.ep) {
            self.commanded_at_s = Some(now_s);
        }
        self.ep.step_physics();
        let t_s = self.ep.t_s();
        // 6. Outgoing, before the frame: the client knows the telemetry up to a frame's
        // capture time when it gets the frame.
        for msg in self.ep.drain_outgoing() {
            if !faults.link_cut {
                self.outgoing(msg, t_s);
            }
        }
        self.release_outgoing(t_s, faults.link_cut);
        // 7. Camera.
        if t_s + 1e-9 >= self.next_frame_s {
            if faults.camera_stopped {
                self.next_frame_s += self.frame_period_s;
            } else {
                self.camera_frame(t_s, faults);
            }
        }
        // Not gated, the world paces itself (or runs behind the wall clock): what this pass
        // sent goes out now, as without coalescing. Gated, it goes at the next frame marker.
        if !gated {
            self.srv.fc.flush();
        }
        // 8. Outcome: the episode's time stops there.
        if self.ep.outcome().is_some() {
            Step::Ended
        } else {
            Step::Stepped
        }
    }

    /// The lockstep start hold: the clock stays at 0 until the client commands and answers
    /// frames (or `lockstep_hold_s` of wall time have passed). Returns whether it still holds
    /// (time does not move this pass).
    fn start_hold(&mut self, now_s: f64) -> bool {
        let o = &self.srv.opts;
        if !commanded(&self.ep) {
            self.answering = false;
        }
        if self.answering && self.srv.camera.stream_clients() > 0 {
            self.hold = false;
            log::debug!("lockstep: start hold released after {:.2} wall s", self.hold_wall0.elapsed().as_secs_f64());
            return false;
        }
        if self.hold_wall0.elapsed().as_secs_f64() > o.lockstep_hold_s {
            self.hold = false;
            log::warn!(
                "lockstep: vehicle not commanded within {} wall s; the clock runs on in real time until it is",
                o.lockstep_hold_s
            );
            return false;
        }
        // Heartbeats on the wall clock (the FC's own are due on its frozen clock), anything
        // the messages asked for, then wait for the next message.
        if self.hold_heartbeat.is_none_or(|t| t.elapsed() >= Duration::from_millis(500)) {
            self.hold_heartbeat = Some(Instant::now());
            let hb = self.ep.flight_stack().heartbeat();
            self.srv.fc.send(&hb);
        }
        self.ep.flight_stack_mut().emit_due_telemetry();
        for msg in self.ep.drain_outgoing() {
            self.srv.fc.send(&msg);
        }
        // The hold frame's marker (its capture time is the frozen 0): everything up to it has
        // been sent; every 50 ms of wall time, for a client that connects or asks late.
        if o.lockstep && self.hold_marker.is_none_or(|t| t.elapsed() >= Duration::from_millis(50)) {
            self.hold_marker = Some(Instant::now());
            if let Some(m) = self.ep.flight_stack_mut().telemetry_message(2) {
                self.srv.fc.send(&m);
            }
        }
        if let Some((hdr, msg)) = self.srv.fc.recv_timeout(Duration::from_millis(5)) {
            self.route(false, false, hdr, msg, now_s);
        }
        self.pace_wall0 = Instant::now();
        true
    }

    /// The lockstep gate at the oldest unanswered frame's capture time: waits (up to
    /// `lockstep_guard_s` of wall time, then counts a guard trip) for its answer. Returns
    /// whether it waited (time does not move this pass).
    fn lockstep_gate(&mut self, now_s: f64, faults: ActiveFaults, dedupe: bool, stop: &AtomicBool) -> bool {
        let Some(&frame_ms) = self.pending.front() else {
            return false;
        };
        // Wait at the frame's capture time: the answer is held until the compute latency has
        // passed, and the client has seen no telemetry after the frame.
        let gate_s = frame_ms as f64 / 1000.0;
        if now_s + self.dt_s <= gate_s + 1e-9 {
            return false;
        }
        let wait0 = Instant::now();
        let mut answered = false;
        while wait0.elapsed().as_secs_f64() < self.srv.opts.lockstep_guard_s && !stop.load(Ordering::Relaxed) {
            if let Some((hdr, msg)) = self.srv.fc.recv_timeout(Duration::from_millis(20)) {
                self.route(faults.link_cut, dedupe, hdr, msg, now_s);
                if self.pending.front() != Some(&frame_ms) {
                    answered = true;
                    break;
                }
            }
        }
        // A stop while waiting is not a missing answer: the episode ends here, and counting it
        // would make the count depend on when the stop came.
        if !answered && !stop.load(Ordering::Relaxed) {
            self.stats.guard_trips += 1;
            log::debug!("lockstep guard: no answer to frame at {frame_ms} ms");
            self.pending.pop_front();
        }
        true
    }

    /// Real-time pacing at `speedup` (re-anchored whenever the gate opens or closes): ahead of
    /// the wall clock, it listens until time may move on. Returns whether it waited.
    fn pace(&mut self, now_s: f64, faults: ActiveFaults, dedupe: bool) -> bool {
        let speedup = self.srv.opts.speedup.max(1e-3);
        if self.was_gated {
            self.pace_wall0 = Instant::now();
            self.pace_sim0 = now_s;
        }
        let target_sim = self.pace_sim0 + self.pace_wall0.elapsed().as_secs_f64() * speedup;
        if now_s <= target_sim {
            return false;
        }
        let ahead_s = (now_s - target_sim) / speedup;
        if let Some((hdr, msg)) = self.srv.fc.recv_timeout(Duration::from_secs_f64(ahead_s.min(0.01))) {
            self.route(faults.link_cut, dedupe, hdr, msg, now_s);
        }
        self.was_gated = false;
        true
    }

    /// A frame is due at `t_s`: garbage bytes (fault), the lockstep frame marker, the frame
    /// itself, the shadow expert's label (and its command when it flies this frame), a snapshot.
    fn camera_frame(&mut self, t_s: f64, faults: ActiveFaults) {
        let o = &self.srv.opts;
        if o.faults.garbage_bytes_per_frame > 0 && !faults.link_cut {
            let seq = self.seq;
            let g: Vec<u8> = (0..o.faults.garbage_bytes_per_frame)
                .map(|i| (seq.wrapping_mul(2654435761).wrapping_add(i as u64 * 40503) >> 7) as u8)
                .collect();
            self.srv.fc.send_raw(&g);
        }
        let lockstep_pending = o.lockstep && self.answering;
        // Time since the first command, when a snapshot is due at this frame.
        let snapshot_since_s = match (self.commanded_at_s, o.snapshot_times_s.get(self.snapshots.len())) {
            (Some(c), Some(&due)) if t_s - c + 1e-9 >= due => Some(t_s - c),
            _ => None,
        };
        if o.lockstep && !faults.link_cut {
            // Frame marker: SYSTEM_TIME stamped with the frame's capture time, after the
            // telemetry up to it. A lockstep client that has read it has all of that telemetry,
            // whatever its two sockets' timing (the pilot waits for it).
            if let Some(m) = self.ep.flight_stack_mut().telemetry_message(2) {
                self.srv.fc.send(&m);
            }
        }
        // The interval's telemetry and the marker, one write, before the frame is encoded.
        self.srv.fc.flush();
        self.serve_frame(t_s, lockstep_pending, faults.camera_clock_back);
        self.shadow_label(t_s);
        if let Some(since_command_s) = snapshot_since_s {
            let (width, height) = (self.srv.opts.camera.width_px, self.srv.opts.camera.height_px);
            self.snapshots.push(Snapshot { t_s, since_command_s, width, height, rgb: self.rgb.clone() });
        }
        self.next_frame_s += self.frame_period_s;
    }

    /// The shadow expert labels the frame just served (from the first command on); when its
    /// command flies this frame, it is held to be applied when the pilot's answer would have been.
    fn shadow_label(&mut self, t_s: f64) {
        let (Some(rec), Some(_)) = (self.shadow.as_mut(), self.commanded_at_s) else {
            return;
        };
        let o = &self.srv.opts;
        // The pilot's answer to the last frame (its turn memory, for the search rule).
        if let Some(y) = self.last_sp.unseen_yaw_rate_rads.take() {
            rec.on_pilot_yaw_rate(y);
        }
        let sysid = self.ep.flight_stack().sysid();
        let frame = FrameImage { rgb: &self.rgb, jpeg: &self.served, width: o.camera.width_px, height: o.camera.height_px };
        match rec.on_frame(&self.srv.world, &self.srv.renderer, o.task, t_s, self.ep.state(), &frame, sysid) {
            Ok(Some(msg)) => {
                let t_ms = FlightStack::time_boot_ms(t_s);
                let at_s = if o.lockstep { t_ms as f64 / 1000.0 + o.compute_latency_s } else { t_s };
                let hdr = MavHeader { system_id: 255, component_id: 190, sequence: 0 };
                self.held.push_back((at_s, hdr, msg));
                self.expert_frames.push_back(t_ms);
            }
            Ok(None) => {}
            Err(e) => {
                log::error!("shadow expert: {e}; recording stopped");
                self.shadow_error = Some(e.to_string());
                self.shadow = None;
            }
        }
    }

    /// Keeps the sockets open for `linger_s` of wall time so the client sees the final
    /// STATUSTEXT (and may still command, e.g. LAND, which the frozen world ignores).
    fn linger(&mut self, stop: &AtomicBool) {
        let linger0 = Instant::now();
        let mut heartbeat_at: Option<Instant> = None;
        while self.ep.outcome().is_some()
            && linger0.elapsed().as_secs_f64() < self.srv.opts.linger_s
            && !stop.load(Ordering::Relaxed)
        {
            // The world has stopped; a flight controller rebooting (fault) still boots, and
            // then sends its heartbeat (1 Hz of wall time), as a real one on a crashed vehicle.
            let now_s = self.ep.t_s();
            let faults = self.faults(now_s);
            self.reboot_fault(faults, now_s);
            if self.stats.rebooted_at_s.is_some() && heartbeat_at.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
                heartbeat_at = Some(Instant::now());
                let hb = self.ep.flight_stack().heartbeat();
                self.srv.fc.send(&hb);
            }
            for msg in self.ep.drain_outgoing() {
                if !faults.fc_off {
                    self.srv.fc.send(&msg);
                }
            }
            if let Some((hdr, msg)) = self.srv.fc.recv_timeout(Duration::from_millis(10)) {
                if !faults.fc_off {
                    self.count_after_reboot(&msg);
                    self.deliver(&hdr, &msg);
                }
            }
        }
        for msg in self.ep.drain_outgoing() {
            self.srv.fc.send(&msg);
        }
    }

    /// The report, the counters, the snapshots and the shadow-labelled episode.
    fn finish(mut self) -> ServedEpisode {
        self.stats.wall_s = self.wall0.elapsed().as_secs_f64();
        self.stats.sim_s = self.ep.t_s();
        self.stats.signing_rejects = self.srv.fc.signing_rejects();
        let o = &self.srv.opts;
        let report = EpisodeReport::from_episode(&self.ep, o.start, self.commanded_at_s);
        let shadow = match (self.shadow, self.shadow_error) {
            (_, Some(e)) => Some(Err(e)),
            (Some(rec), None) => {
                let meta = serde_json::json!({
                    "task": o.task, "start_ref": o.start.to_string(), "heading_rad": report.heading_rad,
                    "wind": o.wind.map(|w| serde_json::json!({"speed_mps": w.speed_mps, "from_deg": w.from_deg})),
                    "path_length_m": report.path_length_m, "min_truck_dist_m": report.min_truck_distance_m,
                });
                Some(rec.finish(self.ep.outcome(), self.ep.t_s(), meta).map_err(|e| e.to_string()))
            }
            (None, None) => None,
        };
        ServedEpisode { report, stats: self.stats, snapshots: self.snapshots, shadow }
    }

    /// Renders the camera at `t_s` into the frame buffer, JPEG-encodes and publishes it
    /// (stamped with its capture time in whole ms); `lockstep_pending`: the world waits for its
    /// answer.
    fn serve_frame(&mut self, t_s: f64, lockstep_pending: bool, clock_back: bool) {
        let srv = &self.srv;
        let (w, h) = (srv.opts.camera.width_px, srv.opts.camera.height_px);
        let st = self.ep.state();
        srv.renderer.render(&st.pos_ned, &st.att, srv.opts.task, t_s, &mut self.rgb);
        let mut jpeg = Vec::with_capacity(24 * 1024);
        self.served.clear();
        if let Err(e) = self.encoder.encode(&self.rgb, w, h, &mut jpeg) {
            log::error!("JPEG encode failed: {e}");
            return;
        }
        if self.shadow.is_some() {
            // What the pilot will decode, for the shadow expert's episode.
            self.served.extend_from_slice(&jpeg);
        }
        let t_ms = FlightStack::time_boot_ms(t_s);
        // The camera's own clock: the flight stack's, or run back by the fault.
        let stamp_s = t_ms as f64 / 1000.0 - if clock_back { CAMERA_CLOCK_BACK_S } else { 0.0 };
        srv.camera.publish(EncodedFrame { seq: self.seq, t_s: stamp_s.max(0.0), jpeg });
        self.seq += 1;
        self.stats.frames += 1;
        if lockstep_pending && srv.camera.stream_clients() > 0 {
            self.pending.push_back(t_ms);
        }
    }

    /// Hands a message to the flight stack and applies a signing key it accepted
    /// (SETUP_SIGNING) to the transport.
    fn deliver(&mut self, hdr: &MavHeader, msg: &MavMessage) {
        self.ep.handle(hdr, msg);
        if let Some(key) = self.ep.flight_stack_mut().take_signing_key() {
            self.srv.fc.set_signing_key(Some(key));
        }
    }

    /// A message from the client, through the link's faults (loss, delay) to [`Self::route`].
    fn incoming(&mut self, link_cut: bool, dedupe: bool, hdr: MavHeader, msg: MavMessage, now_s: f64) {
        let f = &self.srv.opts.faults;
        if link_cut {
            return;
        }
        if f.link_loss > 0.0 && self.fault_rng.random::<f64>() < f.link_loss {
            self.stats.link_lost_in += 1;
            return;
        }
        if f.link_delay_s > 0.0 {
            self.delayed_in.push_back((now_s + f.link_delay_s, hdr, msg));
            return;
        }
        self.route(false, dedupe, hdr, msg, now_s);
    }

    /// A message to the client, through the link's faults (loss, delay).
    fn outgoing(&mut self, msg: MavMessage, now_s: f64) {
        let f = &self.srv.opts.faults;
        if f.link_loss > 0.0 && self.fault_rng.random::<f64>() < f.link_loss {
            self.stats.link_lost_out += 1;
            return;
        }
        if f.link_delay_s > 0.0 {
            self.delayed_out.push_back((now_s + f.link_delay_s, msg));
        } else {
            self.srv.fc.send(&msg);
        }
    }

    /// Sends the delayed messages to the client that are due at `now_s` (lost if the link is cut).
    fn release_outgoing(&mut self, now_s: f64, link_cut: bool) {
        while self.delayed_out.front().is_some_and(|(at, _)| *at <= now_s) {
            if let Some((_, msg)) = self.delayed_out.pop_front() {
                if !link_cut {
                    self.srv.fc.send(&msg);
                }
            }
        }
    }

    /// [`Faults::fc_reboot_s`]: powers the flight controller off when the fault begins and boots
    /// it [`FC_REBOOT_S`] (wall clock) later.
    fn reboot_fault(&mut self, faults: ActiveFaults, now_s: f64) {
        if !faults.fc_off {
            return;
        }
        match self.fc_off_since {
            None => {
                log::warn!("fault: flight controller powered off at t = {now_s:.2} s (motors stop)");
                self.ep.flight_stack_mut().power_off();
                self.fc_off_since = Some(Instant::now());
            }
            Some(t) if t.elapsed().as_secs_f64() >= FC_REBOOT_S => {
                log::warn!("fault: flight controller booted again at t = {now_s:.2} s (disarmed, STABILIZE)");
                self.ep.flight_stack_mut().reboot();
                self.stats.rebooted_at_s = Some(now_s);
            }
            Some(_) => {}
        }
    }

    /// Counts what the client sends a rebooted flight controller (see [`ServeStats`]).
    fn count_after_reboot(&mut self, msg: &MavMessage) {
        use mavlink::dialects::ardupilotmega::MavCmd;
        if self.stats.rebooted_at_s.is_none() {
            return;
        }
        match msg {
            MavMessage::SET_ATTITUDE_TARGET(_) => self.stats.after_reboot_setpoints += 1,
            #[allow(deprecated)] // the old SET_MODE: still a mode change if a client sends it
            MavMessage::SET_MODE(_) => self.stats.after_reboot_mode_commands += 1,
            MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                self.stats.after_reboot_arm_commands += 1
            }
            MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_DO_SET_MODE => {
                self.stats.after_reboot_mode_commands += 1
            }
            _ => {}
        }
    }

    /// A message from the client: a pilot's setpoint answers the frames up to its stamp
    /// (lockstep bookkeeping), is dropped as a repeat or where the shadow expert flies that
    /// frame, or is held for the compute latency; everything else goes to the flight stack.
    fn route(&mut self, link_cut: bool, dedupe: bool, hdr: MavHeader, msg: MavMessage, now_s: f64) {
        if link_cut {
            return;
        }
        self.count_after_reboot(&msg);
        if let MavMessage::SET_ATTITUDE_TARGET(sp) = &msg {
            let answered_ms = sp.time_boot_ms;
            if dedupe && self.last_sp.ms == Some(answered_ms) {
                self.stats.repeats_dropped += 1;
                return;
            }
            self.last_sp.ms = Some(answered_ms);
            self.last_sp.unseen_yaw_rate_rads = Some(f64::from(sp.body_yaw_rate));
            if commanded(&self.ep) {
                self.answering = true;
            }
            // Everything captured at or before this time is answered.
            while self.pending.front().is_some_and(|&f| f <= answered_ms) {
                self.pending.pop_front();
            }
            // The shadow expert flies this frame: the pilot's answer is not applied.
            while self.expert_frames.front().is_some_and(|&f| f < answered_ms) {
                self.expert_frames.pop_front();
            }
            if self.expert_frames.front() == Some(&answered_ms) {
                self.stats.expert_setpoints += 1;
                return;
            }
            let o = &self.srv.opts;
            if o.lockstep {
                let apply_at_s = answered_ms as f64 / 1000.0 + o.compute_latency_s;
                // A stamp from the future (a client on another clock) is applied at once.
                if apply_at_s > now_s + 1e-9 && apply_at_s < now_s + 1.0 {
                    self.stats.held_setpoints += 1;
                    self.held.push_back((apply_at_s, hdr, msg));
                    return;
                }
            }
        }
        self.deliver(&hdr, &msg);
    }
}
