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
use crate::dataset::shadow::{ShadowEpisode, ShadowOptions, ShadowRecorder};
use crate::expert::route::RouteMap;
use crate::vehicle::PHYSICS_HZ;
use crate::world::{StartPoint, Task, World};

/// Which start point an episode uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StartRef {
    /// One of the 24 training starts.
    Train(usize),
    /// One of the 10 evaluation starts.
    Eval(usize),
}

impl std::str::FromStr for StartRef {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (kind, n) = s
            .split_once(':')
            .ok_or_else(|| format!("start '{s}': expected train:N or eval:N"))?;
        let n: usize = n.parse().map_err(|_| format!("start '{s}': '{n}' is not an index"))?;
        match kind {
            "train" => Ok(StartRef::Train(n)),
            "eval" => Ok(StartRef::Eval(n)),
            _ => Err(format!("start '{s}': expected train:N or eval:N")),
        }
    }
}

impl std::fmt::Display for StartRef {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StartRef::Train(n) => write!(f, "train:{n}"),
            StartRef::Eval(n) => write!(f, "eval:{n}"),
        }
    }
}

impl StartRef {
    /// Looks the start point up in `world`.
    pub fn resolve(&self, world: &World) -> Result<StartPoint, ServeError> {
        let (list, n) = match *self {
            StartRef::Train(n) => (world.train_starts(), n),
            StartRef::Eval(n) => (world.eval_starts(), n),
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
        }
    }
}

/// A bound (not yet running) episode server: the sockets exist, so a client can be started.
pub struct EpisodeServer {
    opts: ServeOptions,
    world: Arc<World>,
    renderer: Renderer,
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
    pub fn bind(world: Arc<World>, opts: ServeOptions) -> Result<EpisodeServer, ServeError> {
        if !(0.0..1.0).contains(&opts.compute_latency_s) {
            return Err(ServeError::BadLatency(opts.compute_latency_s));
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
        let camera = CameraServer::bind(&opts.camera_addr).map_err(|source| ServeError::Bind {
            what: "camera",
            addr: opts.camera_addr.clone(),
            source,
        })?;
        let renderer = Renderer::new(world.clone(), opts.camera.clone());
        Ok(EpisodeServer { opts, world, renderer, fc, camera, start })
    }

    /// The MAVLink address clients connect to.
    pub fn mavlink_addr(&self) -> std::net::SocketAddr {
        self.fc.local_addr()
    }

    /// The camera server address (`http://ADDR/stream`).
    pub fn camera_addr(&self) -> std::net::SocketAddr {
        self.camera.local_addr()
    }

    /// Runs the episode to its outcome (plus `linger_s`), or until `stop` is set.
    pub fn run(self, stop: &AtomicBool) -> ServedEpisode {
        let o = &self.opts;
        let heading = o.heading_rad.unwrap_or(self.start.heading_rad);
        let mut ep = Episode::new(self.world.clone(), o.task, &self.start, heading, o.episode.clone());
        if let Some(w) = &o.wind {
            w.apply(&mut ep);
        }
        for (name, value) in &o.params {
            // Names were checked at bind.
            let _ = ep.flight_stack_mut().set_param(name, *value);
        }
        let dt_s = 1.0 / PHYSICS_HZ as f64;
        let frame_period_s = 1.0 / o.camera_hz.max(0.1);
        let (w, h) = (o.camera.width_px, o.camera.height_px);
        let mut rgb = vec![0u8; (w * h * 3) as usize];
        let encoder = JpegEncoder::new(o.jpeg_quality);
        let mut stats = ServeStats::default();
        let wall0 = Instant::now();
        let mut shadow_error: Option<String> = None;

        // In lockstep, time starts with the first MAVLink client, so that an episode does not
        // depend on how long the client took to start. In real time the clock runs from boot,
        // as in ArduPilot SITL.
        while o.lockstep && self.fc.client_count() == 0 && !stop.load(Ordering::Relaxed) {
            if wall0.elapsed().as_secs_f64() > o.client_wait_s {
                log::warn!("no MAVLink client within {} s", o.client_wait_s);
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }

        let mut shadow = match &o.shadow {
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
        // Capture times (ms) of the frames whose executed command is the shadow expert's: the
        // pilot's answers to them are dropped (after the lockstep bookkeeping).
        let mut expert_frames: VecDeque<u32> = VecDeque::new();
        let mut next_frame_s = 0.0;
        let mut seq: u64 = 0;
        // Capture times (ms) of published frames still waiting for their answer (lockstep).
        let mut pending: VecDeque<u32> = VecDeque::new();
        // Setpoints held back until `apply_at_s` (compute latency).
        let mut held: VecDeque<(f64, MavHeader, MavMessage)> = VecDeque::new();
        let mut pace_wall0 = Instant::now();
        let mut pace_sim0 = ep.t_s();
        let mut was_gated = false;
        let mut commanded_at_s: Option<f64> = None;
        let mut snapshots: Vec<Snapshot> = Vec::new();
        let mut answering = false;
        // Stamp of the last setpoint handed on (lockstep repeat filter).
        let mut last_sp = LastSetpoint::default();
        // Lockstep start hold (module doc): the clock stays at 0 until the flight starts.
        let mut hold = o.lockstep;
        let hold_wall0 = Instant::now();
        let mut hold_heartbeat: Option<Instant> = None;
        if hold {
            self.serve_frame(&ep, 0.0, &mut rgb, &encoder, &mut seq, &mut stats, &mut pending, false);
            next_frame_s = frame_period_s;
        }

        loop {
            if stop.load(Ordering::Relaxed) {
                break;
            }
            let now_s = ep.t_s();
            let since_cmd = commanded_at_s.map(|t0| now_s - t0);
            let link_cut = matches!((o.faults.link_cut_s, since_cmd), (Some(c), Some(s)) if s >= c);
            let camera_stopped = matches!((o.faults.camera_stop_s, since_cmd), (Some(c), Some(s)) if s >= c);
            // While the world waits for answers, a setpoint with the stamp of the last one is
            // the client link's repeat (it streams the latest at a wall-clock rate): dropped, so
            // that where repeats land in simulated time (each one resets the flight stack's
            // attitude target, which the body rates advance between messages) does not depend
            // on the host's speed. One setpoint per frame then reaches the flight stack, as the
            // expert's do in the demonstrations.
            // Lockstep waits for answers while the client answers, sees frames and has a link.
            let waits = |answering: bool| o.lockstep && answering && !link_cut && !camera_stopped && self.camera.stream_clients() > 0;
            let dedupe = !hold && waits(answering);
            // 1. Incoming MAVLink (a cut link loses everything).
            while let Some((hdr, msg)) = self.fc.try_recv() {
                self.route(&mut ep, &mut held, &mut pending, &mut stats, &mut answering, link_cut, dedupe, &mut last_sp, &mut expert_frames, hdr, msg, now_s);
            }
            if hold {
                if !commanded(&ep) {
                    answering = false;
                }
                if answering && self.camera.stream_clients() > 0 {
                    hold = false;
                    log::debug!("lockstep: start hold released after {:.2} wall s", hold_wall0.elapsed().as_secs_f64());
                } else if hold_wall0.elapsed().as_secs_f64() > o.lockstep_hold_s {
                    hold = false;
                    log::warn!(
                        "lockstep: vehicle not commanded within {} wall s; the clock runs on in real time until it is",
                        o.lockstep_hold_s
                    );
                } else {
                    // Heartbeats on the wall clock (the FC's own are due on its frozen clock),
                    // anything the messages asked for, then wait for the next message.
                    if hold_heartbeat.is_none_or(|t| t.elapsed() >= Duration::from_millis(500)) {
                        hold_heartbeat = Some(Instant::now());
                        let hb = ep.flight_stack().heartbeat();
                        self.fc.send(&hb);
                    }
                    ep.flight_stack_mut().emit_due_telemetry();
                    for msg in ep.drain_outgoing() {
                        self.fc.send(&msg);
                    }
                    if let Some((hdr, msg)) = self.fc.recv_timeout(Duration::from_millis(5)) {
                        self.route(&mut ep, &mut held, &mut pending, &mut stats, &mut answering, false, false, &mut last_sp, &mut expert_frames, hdr, msg, now_s);
                    }
                    pace_wall0 = Instant::now();
                    continue;
                }
            }
            // 2. Release held setpoints whose time has come.
            while held.front().is_some_and(|(at, _, _)| *at <= now_s + 1e-9) {
                if let Some((_, hdr, msg)) = held.pop_front() {
                    ep.handle(&hdr, &msg);
                }
            }
            // 3. Lockstep gate: active while the vehicle is commanded, a camera client is
            // connected and that client has started answering frames.
            if !commanded(&ep) {
                answering = false;
            }
            let gated = waits(answering);
            if gated {
                if let Some(&frame_ms) = pending.front() {
                    // Wait at the frame's capture time: the answer is held until the compute
                    // latency has passed, and the client has seen no telemetry after the frame.
                    let gate_s = frame_ms as f64 / 1000.0;
                    if now_s + dt_s > gate_s + 1e-9 {
                        let wait0 = Instant::now();
                        let mut answered = false;
                        while wait0.elapsed().as_secs_f64() < o.lockstep_guard_s && !stop.load(Ordering::Relaxed) {
                            if let Some((hdr, msg)) = self.fc.recv_timeout(Duration::from_millis(20)) {
                                self.route(&mut ep, &mut held, &mut pending, &mut stats, &mut answering, link_cut, dedupe, &mut last_sp, &mut expert_frames, hdr, msg, now_s);
                                if pending.front() != Some(&frame_ms) {
                                    answered = true;
                                    break;
                                }
                            }
                        }
                        if !answered {
                            stats.guard_trips += 1;
                            log::debug!("lockstep guard: no answer to frame at {frame_ms} ms");
                            pending.pop_front();
                        }
                        continue;
                    }
                }
            } else {
                pending.clear();
                // 4. Real-time pacing (re-anchored whenever the gate opens or closes).
                if was_gated {
                    pace_wall0 = Instant::now();
                    pace_sim0 = now_s;
                }
                let target_sim = pace_sim0 + pace_wall0.elapsed().as_secs_f64() * o.speedup.max(1e-3);
                if now_s > target_sim {
                    let ahead_s = (now_s - target_sim) / o.speedup.max(1e-3);
                    if let Some((hdr, msg)) = self.fc.recv_timeout(Duration::from_secs_f64(ahead_s.min(0.01))) {
                        self.route(&mut ep, &mut held, &mut pending, &mut stats, &mut answering, link_cut, dedupe, &mut last_sp, &mut expert_frames, hdr, msg, now_s);
                    }
                    was_gated = false;
                    continue;
                }
            }
            was_gated = gated;

            // 5. Physics.
            if commanded_at_s.is_none() && commanded(&ep) {
                commanded_at_s = Some(now_s);
            }
            ep.step_physics();
            let t_s = ep.t_s();

            // 6. Outgoing, before the frame: the client knows the telemetry up to a frame's
            // capture time when it gets the frame.
            for msg in ep.drain_outgoing() {
                if !link_cut {
                    self.fc.send(&msg);
                }
            }

            // 7. Camera.
            if t_s + 1e-9 >= next_frame_s && camera_stopped {
                next_frame_s += frame_period_s;
            } else if t_s + 1e-9 >= next_frame_s {
                if o.faults.garbage_bytes_per_frame > 0 && !link_cut {
                    let g: Vec<u8> = (0..o.faults.garbage_bytes_per_frame)
                        .map(|i| (seq.wrapping_mul(2654435761).wrapping_add(i as u64 * 40503) >> 7) as u8)
                        .collect();
                    self.fc.send_raw(&g);
                }
                let lockstep_pending = o.lockstep && answering;
                // Time since the first command, when a snapshot is due at this frame.
                let snapshot_since_s = match (commanded_at_s, o.snapshot_times_s.get(snapshots.len())) {
                    (Some(c), Some(&due)) if t_s - c + 1e-9 >= due => Some(t_s - c),
                    _ => None,
                };
                if o.lockstep && !link_cut {
                    // Frame marker: SYSTEM_TIME stamped with the frame's capture time, after the
                    // telemetry up to it. A lockstep client that has read it has all of that
                    // telemetry, whatever its two sockets' timing (the pilot waits for it).
                    if let Some(m) = ep.flight_stack_mut().telemetry_message(2) {
                        self.fc.send(&m);
                    }
                }
                self.serve_frame(&ep, t_s, &mut rgb, &encoder, &mut seq, &mut stats, &mut pending, lockstep_pending);
                if let (Some(rec), Some(_)) = (shadow.as_mut(), commanded_at_s) {
                    // The pilot's answer to the last frame (its turn memory, for the search rule).
                    if let Some(y) = last_sp.unseen_yaw_rate_rads.take() {
                        rec.on_pilot_yaw_rate(y);
                    }
                    let sysid = ep.flight_stack().sysid();
                    match rec.on_frame(&self.world, &self.renderer, o.task, t_s, ep.state(), &rgb, w, h, sysid) {
                        Ok(Some(msg)) => {
                            // Applied when the pilot's answer would have been.
                            let t_ms = FlightStack::time_boot_ms(t_s);
                            let at_s = if o.lockstep { t_ms as f64 / 1000.0 + o.compute_latency_s } else { t_s };
                            let hdr = MavHeader { system_id: 255, component_id: 190, sequence: 0 };
                            held.push_back((at_s, hdr, msg));
                            expert_frames.push_back(t_ms);
                        }
                        Ok(None) => {}
                        Err(e) => {
                            log::error!("shadow expert: {e}; recording stopped");
                            shadow_error = Some(e.to_string());
                            shadow = None;
                        }
                    }
                }
                if let Some(since_command_s) = snapshot_since_s {
                    snapshots.push(Snapshot { t_s, since_command_s, width: w, height: h, rgb: rgb.clone() });
                }
                next_frame_s += frame_period_s;
            }

            // 8. Outcome: the episode's time stops there.
            if ep.outcome().is_some() {
                break;
            }
        }
        // Keep the sockets open for `linger_s` of wall time so the client sees the final
        // STATUSTEXT (and may still command, e.g. LAND, which the frozen world ignores).
        let linger0 = Instant::now();
        while ep.outcome().is_some() && linger0.elapsed().as_secs_f64() < o.linger_s && !stop.load(Ordering::Relaxed) {
            for msg in ep.drain_outgoing() {
                self.fc.send(&msg);
            }
            if let Some((hdr, msg)) = self.fc.recv_timeout(Duration::from_millis(10)) {
                ep.handle(&hdr, &msg);
            }
        }
        for msg in ep.drain_outgoing() {
            self.fc.send(&msg);
        }
        stats.wall_s = wall0.elapsed().as_secs_f64();
        stats.sim_s = ep.t_s();
        let report = EpisodeReport::from_episode(&ep, o.start, commanded_at_s);
        let shadow = match (shadow, shadow_error) {
            (_, Some(e)) => Some(Err(e)),
            (Some(rec), None) => {
                let meta = serde_json::json!({
                    "task": o.task, "start_ref": o.start.to_string(), "heading_rad": report.heading_rad,
                    "wind": o.wind.map(|w| serde_json::json!({"speed_mps": w.speed_mps, "from_deg": w.from_deg})),
                    "path_length_m": report.path_length_m, "min_truck_dist_m": report.min_truck_distance_m,
                });
                Some(rec.finish(ep.outcome(), ep.t_s(), meta).map_err(|e| e.to_string()))
            }
            (None, None) => None,
        };
        ServedEpisode { report, stats, snapshots, shadow }
    }

    /// Renders the camera at `t_s` into `rgb`, JPEG-encodes and publishes it (stamped with its
    /// capture time in whole ms); `lockstep_pending`: the world waits for its answer.
    #[allow(clippy::too_many_arguments)]
    fn serve_frame(
        &self,
        ep: &Episode,
        t_s: f64,
        rgb: &mut [u8],
        encoder: &JpegEncoder,
        seq: &mut u64,
        stats: &mut ServeStats,
        pending: &mut VecDeque<u32>,
        lockstep_pending: bool,
    ) {
        let (w, h) = (self.opts.camera.width_px, self.opts.camera.height_px);
        let st = ep.state();
        self.renderer.render(&st.pos_ned, &st.att, self.opts.task, t_s, rgb);
        let mut jpeg = Vec::with_capacity(24 * 1024);
        if let Err(e) = encoder.encode(rgb, w, h, &mut jpeg) {
            log::error!("JPEG encode failed: {e}");
            return;
        }
        let t_ms = FlightStack::time_boot_ms(t_s);
        self.camera.publish(EncodedFrame { seq: *seq, t_s: t_ms as f64 / 1000.0, jpeg });
        *seq += 1;
        stats.frames += 1;
        if lockstep_pending && self.camera.stream_clients() > 0 {
            pending.push_back(t_ms);
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn route(
        &self,
        ep: &mut Episode,
        held: &mut VecDeque<(f64, MavHeader, MavMessage)>,
        pending: &mut VecDeque<u32>,
        stats: &mut ServeStats,
        answering: &mut bool,
        link_cut: bool,
        dedupe: bool,
        last_sp: &mut LastSetpoint,
        expert_frames: &mut VecDeque<u32>,
        hdr: MavHeader,
        msg: MavMessage,
        now_s: f64,
    ) {
        if link_cut {
            return;
        }
        if let MavMessage::SET_ATTITUDE_TARGET(sp) = &msg {
            let answered_ms = sp.time_boot_ms;
            if dedupe && last_sp.ms == Some(answered_ms) {
                stats.repeats_dropped += 1;
                return;
            }
            last_sp.ms = Some(answered_ms);
            last_sp.unseen_yaw_rate_rads = Some(f64::from(sp.body_yaw_rate));
            if commanded(ep) {
                *answering = true;
            }
            // Everything captured at or before this time is answered.
            while pending.front().is_some_and(|&f| f <= answered_ms) {
                pending.pop_front();
            }
            // The shadow expert flies this frame: the pilot's answer is not applied.
            while expert_frames.front().is_some_and(|&f| f < answered_ms) {
                expert_frames.pop_front();
            }
            if expert_frames.front() == Some(&answered_ms) {
                stats.expert_setpoints += 1;
                return;
            }
            if self.opts.lockstep {
                let apply_at_s = answered_ms as f64 / 1000.0 + self.opts.compute_latency_s;
                // A stamp from the future (a client on another clock) is applied at once.
                if apply_at_s > now_s + 1e-9 && apply_at_s < now_s + 1.0 {
                    stats.held_setpoints += 1;
                    held.push_back((apply_at_s, hdr, msg));
                    return;
                }
            }
        }
        ep.handle(&hdr, &msg);
    }
}
