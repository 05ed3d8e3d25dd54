//! Closed-loop evaluation (feature `sitl`): every model x task x start x rollout is flown in
//! lockstep SITL through the same code path as `fly` (MAVLink over TCP, MJPEG over HTTP, on
//! ephemeral loopback ports), and the results are written as the paper's Table 1.
//!
//! [`fly_episode`] is the one place that binds an [`EpisodeServer`], points a pilot config at
//! it and flies it; `gril-pilot sitl` and [`run_eval`] both use it.
//!
//! Determinism: the world (seed), starts and headings are fixed and physics, rendering and the
//! policy are deterministic, and lockstep is too: the world's clock stays at 0 until the pilot
//! has armed and answered (the server's start hold), the world then waits at each frame's
//! capture time for its answer, the link's wall-clock repeats are filtered, and the pilot ticks
//! on frames only. A rollout is therefore reproducible bit for bit unless a lockstep guard trips
//! (an answer that took longer than the guard, counted per rollout in `results.csv`). The
//! rollouts of one start differ by their seeded wind.
//!
pub mod ardupilot;
pub mod expert;
pub mod report;
pub mod shard;
pub mod stats;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use gril_sim::episode::TrajectorySample;
use gril_sim::server::{
    EpisodeReport, EpisodeServer, ServeError, ServeOptions, ServedEpisode, Snapshot, StartRef, Wind,
};
use gril_sim::dataset::shadow::{write_collection_manifest, FrameSource, SearchRule, ShadowEpisode, ShadowOptions};
pub use gril_sim::dataset::StartSet;
use gril_sim::expert::route::RouteMap;
use gril_sim::expert::{DisturbanceConfig, ExpertSettings};
use gril_sim::render::{CameraConfig, Renderer};
use gril_sim::server::ShadowServe;
use gril_sim::world::{Task, World};

use crate::clock::SimClock;
use crate::config::{CameraSource, PilotConfig};
use crate::pilot::{self, ClockChoice, FlightSummary, FlyOptions, PilotError};
use crate::policy::{sha256_hex, PolicyPrototype};

pub use stats::{classify, mean_se, rate_stats, time_to_reach_s, RateStats, RolloutOutcome};

/// Errors of the evaluation harness.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// The episode server could not start.
    #[error("SITL world: {0}")]
    Serve(#[from] ServeError),
    /// The pilot failed.
    #[error(transparent)]
    Pilot(#[from] PilotError),
    /// The world thread panicked.
    #[error("the SITL world thread panicked")]
    WorldPanicked,
    /// A thread could not be started.
    #[error("cannot start a thread: {0}")]
    Thread(std::io::Error),
    /// Reading or writing a file.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// Writing a figure.
    #[error("{path}: {source}")]
    Image {
        path: PathBuf,
        source: image::ImageError,
    },
    /// Bad options.
    #[error("{0}")]
    BadOptions(String),
    /// Stopped by request before all rollouts were flown.
    #[error("evaluation stopped after {done} of {total} rollouts")]
    Stopped { done: usize, total: usize },
}

pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> EvalError + '_ {
    move |source| EvalError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Binds an episode server for `serve` (addresses forced to ephemeral loopback ports), points
/// a copy of `cfg` (link, camera) at it, runs the world in a thread and [`pilot::fly`] in this
/// one, and returns both results. `fly.mission_done` is set when the episode ends; the world is
/// stopped when the pilot returns. Lockstep uses a [`SimClock`], real time the monotonic clock.
pub fn fly_episode(
    cfg: &PilotConfig,
    world: Arc<World>,
    mut serve: ServeOptions,
    mut fly: FlyOptions,
) -> Result<(Result<FlightSummary, PilotError>, ServedEpisode), EvalError> {
    serve.mavlink_addr = "127.0.0.1:0".into();
    serve.camera_addr = "127.0.0.1:0".into();
    let lockstep = serve.lockstep;
    let server = EpisodeServer::bind(world, serve)?;
    let mut cfg = cfg.clone();
    cfg.link.url = format!("tcp:{}", server.mavlink_addr());
    cfg.camera.source = CameraSource::Mjpeg;
    cfg.camera.url = format!("http://{}/stream", server.camera_addr());
    log::debug!(
        "SITL episode: MAVLink {} camera {}",
        cfg.link.url,
        cfg.camera.url
    );

    let sim_stop = Arc::new(AtomicBool::new(false));
    let (done2, stop2) = (Arc::clone(&fly.mission_done), Arc::clone(&sim_stop));
    let gone2 = Arc::clone(&fly.fc_gone);
    let sim = std::thread::Builder::new()
        .name("sitl-world".into())
        .spawn(move || {
            let served = server.run(&stop2);
            // The simulated FC has closed its link: the pilot need not wait out the heartbeat
            // timeout to know it (stored before `mission_done`, so a tick that sees the end of
            // the mission sees this too).
            gone2.store(true, Ordering::SeqCst);
            done2.store(true, Ordering::SeqCst);
            served
        })
        .map_err(EvalError::Thread)?;
    fly.clock = if lockstep {
        ClockChoice::Lockstep(Arc::new(SimClock::new()))
    } else {
        ClockChoice::Monotonic
    };
    let flown = pilot::fly(&cfg, fly);
    // The pilot is done (or never started): end the episode if it is still running.
    sim_stop.store(true, Ordering::SeqCst);
    let served = sim.join().map_err(|_| EvalError::WorldPanicked)?;
    Ok((flown, served))
}

/// A model under evaluation.
#[derive(Debug, Clone)]
pub struct ModelEntry {
    /// The ONNX file.
    pub path: PathBuf,
    /// Its sha256 (verified against the file and, through the pilot, at every load).
    pub sha256: String,
    /// `gril.method` from its metadata.
    pub method: String,
    /// `gril.quantization`.
    pub quantization: String,
    /// Row label in the table: the method, plus the file stem when two models share a method.
    pub label: String,
    /// The built-in expert demonstrator (no file): flown in process, the table's ceiling.
    pub expert: bool,
    /// The model has a `gaze` output.
    pub has_gaze: bool,
    /// The model as [`ModelEntry::load`] loaded it (single-threaded inference only): the
    /// evaluation flies every rollout on this plan instead of loading the file again.
    pub prototype: Option<PolicyPrototype>,
}

impl ModelEntry {
    /// Loads and contract-checks `path` with the hash from `sha256` or from its folder's
    /// MODELS.md (as `fly` does), and reads its method.
    pub fn load(
        cfg: &PilotConfig,
        path: &Path,
        sha256: Option<&str>,
    ) -> Result<ModelEntry, EvalError> {
        let policy = pilot::load_policy(&cfg.model, Some(path), sha256)?;
        let bytes = std::fs::read(path).map_err(io_err(path))?;
        let md = policy.metadata();
        Ok(ModelEntry {
            path: path.to_path_buf(),
            sha256: sha256_hex(&bytes),
            method: md.method.as_str().to_string(),
            quantization: md.quantization.as_str().to_string(),
            label: md.method.as_str().to_string(),
            expert: false,
            has_gaze: policy.has_gaze(),
            prototype: (cfg.model.threads <= 1).then(|| policy.prototype()),
        })
    }

    /// Like [`ModelEntry::load`] without building the model ([`crate::policy::Policy::inspect`]:
    /// hash and contract only, no prototype): for the models a campaign's shard does not fly,
    /// and for planning and assembly.
    pub fn inspect(cfg: &PilotConfig, path: &Path, sha256: Option<&str>) -> Result<ModelEntry, EvalError> {
        let (sha, md, has_gaze) = pilot::inspect_policy(&cfg.model, Some(path), sha256)?;
        Ok(ModelEntry {
            path: path.to_path_buf(),
            sha256: sha,
            method: md.method.as_str().to_string(),
            quantization: md.quantization.as_str().to_string(),
            label: md.method.as_str().to_string(),
            expert: false,
            has_gaze,
            prototype: None,
        })
    }

    /// The built-in expert (the demonstrator that recorded the training data).
    pub fn expert() -> ModelEntry {
        ModelEntry {
            path: PathBuf::from("expert"),
            sha256: "-".into(),
            method: "expert".into(),
            quantization: "-".into(),
            label: "expert".into(),
            expert: true,
            has_gaze: false,
            prototype: None,
        }
    }

    /// The file stem (`gril_int8`).
    pub fn stem(&self) -> String {
        self.path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    }
}

/// Gives models that share a method distinct labels (`gril (gril_int8)`).
pub fn disambiguate_labels(models: &mut [ModelEntry]) {
    let methods: Vec<String> = models.iter().map(|m| m.method.clone()).collect();
    for m in models.iter_mut() {
        let dup = methods.iter().filter(|x| **x == m.method).count() > 1;
        m.label = if dup {
            format!("{} ({})", m.method, m.stem())
        } else {
            m.method.clone()
        };
    }
    // The same file (stem) given twice: number the repeats.
    let labels: Vec<String> = models.iter().map(|m| m.label.clone()).collect();
    for (i, m) in models.iter_mut().enumerate() {
        if labels.iter().filter(|x| **x == m.label).count() > 1 {
            m.label = format!("{} #{}", m.label, i + 1);
        }
    }
}

/// File-name stem of a rollout's outputs: `m<model>_<stem>_<task>_s<start>_r<rollout>`.
pub fn rollout_file_stem(o: &EvalOptions, spec: &RolloutSpec) -> String {
    let m = &o.models[spec.model];
    format!(
        "m{}_{}_{}_s{}_r{}",
        spec.model,
        m.stem(),
        spec.task,
        spec.start,
        spec.rollout
    )
}

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// Models (with verified hashes and labels).
    pub models: Vec<ModelEntry>,
    /// Tasks.
    pub tasks: Vec<Task>,
    /// Which starts of `start_set` are flown (the first N, or a list).
    pub starts: Starts,
    /// Which start points: the evaluation starts (Table 1) or the training starts (every
    /// learning choice is judged on these; the evaluation starts are for the final table only).
    pub start_set: StartSet,
    /// Headings: `None`, each start's own seeded heading (Table 1); `Some(seed)`, a heading
    /// uniform in [0, 2 pi) drawn per (seed, world seed, task, start, rollout).
    pub heading_seed: Option<u64>,
    /// On-policy collection (DAgger): every rollout's frames are written with the shadow
    /// expert's labels (see [`CollectOptions`]).
    pub collect: Option<CollectOptions>,
    /// Rollouts per start.
    pub rollouts: usize,
    /// World seed (7 is canonical).
    pub world_seed: u64,
    /// Parallel rollouts (each is a world thread plus a pilot).
    pub jobs: usize,
    /// Episode time limit, s (default 60, the paper's).
    pub max_time_s: f64,
    /// Start whose rollouts are drawn in `trajectories_<task>.png`.
    pub plot_start: usize,
    /// Report folder.
    pub out_dir: PathBuf,
    /// The command line, recorded in `config.json`.
    pub command: Vec<String>,
    /// The pilot config file it was read from, recorded in `config.json`.
    pub config_path: PathBuf,
    /// Print a progress line on stderr.
    pub progress: bool,
    /// Largest steady wind of a rollout, m/s (0: calm). Each rollout of a start flies in its own
    /// seeded wind (speed uniform in [0, max], direction uniform), the same for every model.
    pub wind_max_mps: f64,
    /// Draw gaze strips (`gaze_<model>.png`) for the models that predict gaze.
    pub gaze_strips: bool,
    /// For the rollouts from `plot_start` of models that predict gaze: keep the frames served
    /// at these times after take-off command, s, and draw the predicted gaze on them
    /// (`gaze_rollouts/`). Empty: none.
    pub rollout_gaze_times_s: Vec<f64>,
    /// Diagnostic: start every rollout facing the truck (its position at t = 0) instead of at
    /// the start's seeded heading, so the search phase is skipped and only the approach is
    /// measured. Off for Table 1.
    pub face_truck: bool,
    /// The flight stack: `None`, gril-sim's own (lockstep); `Some`, real ArduCopter SITL through
    /// the JSON backend (real time: the rollouts are not bit-reproducible, and the expert and
    /// on-policy collection are not available there).
    pub ardupilot: Option<ardupilot::ArduPilotStack>,
    /// The simulated camera the pilot flies from (`sitl.camera_px` of the config, or
    /// `--camera-px`): 112 x 112 by default (224 x 224 in the reports before 2026-12-25);
    /// on-policy collection records its frames.
    pub camera: CameraConfig,
}

/// On-policy collection with the shadow expert ([`gril_sim::dataset::shadow`]).
#[derive(Debug, Clone)]
pub struct CollectOptions {
    /// Dataset root: `<task>_l<start>/fly<n>/` per rollout, and `manifest.json`. Must not hold
    /// a dataset already.
    pub out_dir: PathBuf,
    /// Probability that a frame's executed command is the expert's, [0, 1].
    pub beta: f64,
    /// The expert flies whenever an obstacle surface is closer than this, m (0: never).
    pub takeover_clearance_m: f64,
    /// Frames of this many seconds before a collision are dropped, s.
    pub drop_before_collision_s: f64,
    /// How the shadow expert labels the search (the demonstrations' human search, or a steady
    /// turn that follows the pilot's own turn memory).
    pub search_rule: SearchRule,
    /// The shadow expert's settings ([`shadow_settings`], or those with overrides from
    /// [`shadow_settings_with`]); recorded in every episode's `meta.json`.
    pub settings: ExpertSettings,
    /// Which image of each frame the episodes keep: the render (PNG, the default) or the
    /// camera's JPEG as the pilot received it.
    pub frames: FrameSource,
    /// Recorded in every `meta.json` and the manifest (round, what produced the data).
    pub meta: serde_json::Value,
}

impl EvalOptions {
    /// The start reference of start index `i` in the chosen set.
    pub fn start_ref(&self, i: usize) -> StartRef {
        self.start_set.start_ref(i)
    }

    /// How many starts the chosen set has.
    pub fn set_size(&self, world: &World) -> usize {
        self.start_set.starts(world).len()
    }

    /// The start indices flown, ascending.
    pub fn start_list(&self) -> Vec<usize> {
        self.starts.list()
    }
}

/// The starts of a set that an evaluation flies.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Starts {
    /// Starts `0..N` (`--starts N`: at most the set's size, 10 eval, 24 train, 48 extra, 24
    /// holdout).
    First(usize),
    /// Only these starts (`--start-indices`: ascending, no repeats, each below the set's size).
    /// A start keeps its own index, so its heading and winds are those of a full run.
    Only(Vec<usize>),
}

impl Starts {
    /// How many starts are flown.
    pub fn count(&self) -> usize {
        match self {
            Starts::First(n) => *n,
            Starts::Only(v) => v.len(),
        }
    }

    /// The start indices flown, ascending.
    pub fn list(&self) -> Vec<usize> {
        match self {
            Starts::First(n) => (0..*n).collect(),
            Starts::Only(v) => v.clone(),
        }
    }

    /// The list of a subset run (`None` for the first N: the records of full runs do not name
    /// their starts, so their hashes and dataset ids stay as they were).
    pub fn only(&self) -> Option<&[usize]> {
        match self {
            Starts::First(_) => None,
            Starts::Only(v) => Some(v),
        }
    }

    /// Checks the starts against a set of `n_set` starts.
    fn check(&self, n_set: usize, set: StartSet) -> Result<(), String> {
        match self {
            Starts::First(n) if !(1..=n_set).contains(n) => Err(format!("starts {n}: must be in 1..={n_set} ({set} starts)")),
            Starts::Only(v) if v.is_empty() || v.windows(2).any(|w| w[1] <= w[0]) || v.iter().any(|&i| i >= n_set) => Err(format!(
                "start indices {v:?}: must be ascending, without repeats, each in 0..{n_set} ({set} starts)"
            )),
            _ => Ok(()),
        }
    }
}

/// Initial heading of a rollout (rad, 0 = north, clockwise): the start's seeded heading, a
/// seeded uniform one with `o.heading_seed`, or with `o.face_truck` the bearing from the start
/// to the truck at t = 0.
pub fn start_heading_rad(world: &World, o: &EvalOptions, spec: &RolloutSpec) -> Result<f64, EvalError> {
    let sp = o.start_ref(spec.start).resolve(world)?;
    if o.face_truck {
        let c = world.truck_pose(spec.task, 0.0).center_ned;
        return Ok(bearing_rad(sp.north_m, sp.east_m, c.x, c.y));
    }
    Ok(match o.heading_seed {
        None => sp.heading_rad,
        Some(seed) => {
            let h = mix(&[seed, o.world_seed, spec.task as u64, spec.start as u64, spec.rollout as u64, 0x4EAD]);
            std::f64::consts::TAU * ((h >> 11) as f64 / (1u64 << 53) as f64)
        }
    })
}

/// Bearing from (north, east) `a` to `b`, rad in [0, 2 pi), 0 = north, clockwise from above.
pub fn bearing_rad(a_north_m: f64, a_east_m: f64, b_north_m: f64, b_east_m: f64) -> f64 {
    (b_east_m - a_east_m).atan2(b_north_m - a_north_m).rem_euclid(std::f64::consts::TAU)
}

/// A 64-bit mix of `parts` (splitmix64 over the sequence): seeds derived from rollout ids.
pub(crate) fn mix(parts: &[u64]) -> u64 {
    let mut h: u64 = 0x9E37_79B9_7F4A_7C15;
    for &p in parts {
        let mut z = h ^ p.wrapping_mul(0xD6E8_FEB8_6659_FD93);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        h = z ^ (z >> 31);
    }
    h
}

/// The wind of a rollout (`None` when `o.wind_max_mps` is 0): a function of the world seed,
/// task, start and rollout only, so every model (and the expert) meets the same conditions.
pub fn rollout_wind(o: &EvalOptions, spec: &RolloutSpec) -> Option<Wind> {
    if o.wind_max_mps <= 0.0 {
        return None;
    }
    let h = mix(&[o.world_seed, spec.task as u64, spec.start as u64, spec.rollout as u64]);
    let u1 = (h >> 11) as f64 / (1u64 << 53) as f64;
    let u2 = ((h.rotate_left(29)) >> 11) as f64 / (1u64 << 53) as f64;
    Some(Wind {
        speed_mps: o.wind_max_mps * u1,
        from_deg: 360.0 * u2,
    })
}

/// One rollout to fly.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RolloutSpec {
    /// Index into [`EvalOptions::models`].
    pub model: usize,
    /// Task.
    pub task: Task,
    /// Evaluation start index.
    pub start: usize,
    /// Rollout index at that start.
    pub rollout: usize,
}

/// Result of one rollout.
#[derive(Debug, Clone)]
pub struct RolloutResult {
    /// What was flown.
    pub spec: RolloutSpec,
    /// How it ended.
    pub outcome: RolloutOutcome,
    /// Initial heading, rad (the start's seeded heading).
    pub heading_rad: f64,
    /// Time from the pilot taking control to reaching the truck, s.
    pub time_to_reach_s: Option<f64>,
    /// Time from the pilot taking control to the outcome, s.
    pub flight_time_s: Option<f64>,
    /// Simulated episode time, s.
    pub duration_s: f64,
    /// Horizontal path length, m.
    pub path_length_m: f64,
    /// Minimum distance to the truck's centre, m.
    pub min_truck_distance_m: f64,
    /// Failsafe state transitions during the flight (kept + dropped).
    pub failsafe_transitions: u64,
    /// Final failsafe state and why the pilot loop ended.
    pub pilot_exit: String,
    /// Lockstep guard trips (wall-clock leaks into the rollout).
    pub guard_trips: u64,
    /// Frames served.
    pub frames: u64,
    /// Wall time of the rollout, s.
    pub wall_s: f64,
    /// Trajectory (10 Hz).
    pub trajectory: Vec<TrajectorySample>,
    /// The rollout's steady wind.
    pub wind: Option<Wind>,
    /// Frames kept for the report (see [`EvalOptions::rollout_gaze_times_s`]).
    pub snapshots: Vec<Snapshot>,
    /// The shadow-labelled episode written (with [`EvalOptions::collect`]).
    pub shadow: Option<ShadowEpisode>,
}

/// All rollouts, in a fixed order: model, task, start, rollout.
/// Rollouts flown at once when `--jobs` is not given: one more than the cores. A lockstep
/// rollout is a chain (render, encode, socket, decode, infer, socket, physics) whose two sides
/// wait on each other, so one rollout per core leaves the cores idle part of the time (on 2 cores
/// 82 % busy); one more fills the gaps. Measured on the 2-core AVX2 EPYC, 48 training-start
/// rollouts (reports/2026-12-22-weight-ema): 2 jobs 13.1x real time, 3 jobs 15.5x, 4 jobs 15.4x,
/// the same rows each time (a lockstep rollout does not depend on the host's speed).
pub fn default_jobs(cores: usize) -> usize {
    cores.max(1) + 1
}

pub fn rollout_plan(o: &EvalOptions) -> Vec<RolloutSpec> {
    let mut v = Vec::new();
    let starts = o.start_list();
    for model in 0..o.models.len() {
        for &task in &o.tasks {
            for &start in &starts {
                for rollout in 0..o.rollouts {
                    v.push(RolloutSpec {
                        model,
                        task,
                        start,
                        rollout,
                    });
                }
            }
        }
    }
    v
}

/// The shadow expert's settings: the demonstrations' expert at the served camera, without the
/// demonstrations' disturbances.
pub fn shadow_settings() -> ExpertSettings {
    let mut s = ExpertSettings::default().for_camera(&CameraConfig::default());
    s.disturbance = DisturbanceConfig::none();
    s
}

/// [`shadow_settings`] with `overrides` applied: each `(key, value)` sets one numeric field,
/// named by its path in the settings' JSON form (`expert.cruise_speed_mps`,
/// `perception.inflate_m`, ...; the names of `meta.json`'s `expert` record). An unknown key,
/// a field that is not a number, or a value the settings do not accept is refused by name.
pub fn shadow_settings_with(overrides: &[(String, f64)]) -> Result<ExpertSettings, EvalError> {
    let base = shadow_settings();
    if overrides.is_empty() {
        return Ok(base);
    }
    let bad = |k: &str, why: String| EvalError::BadOptions(format!("shadow expert setting {k:?}: {why}"));
    let mut v = serde_json::to_value(&base).map_err(|e| bad("", e.to_string()))?;
    for (key, value) in overrides {
        if !value.is_finite() {
            return Err(bad(key, format!("{value} is not a finite number")));
        }
        let ptr = format!("/{}", key.replace('.', "/"));
        let slot = v.pointer_mut(&ptr).ok_or_else(|| bad(key, "no such setting".into()))?;
        if !slot.is_number() {
            return Err(bad(key, format!("not a number setting (it is {slot})")));
        }
        *slot = serde_json::json!(value);
    }
    serde_json::from_value(v).map_err(|e| bad(&overrides[0].0, e.to_string()))
}

/// Flies one rollout.
pub fn fly_rollout(
    p: &PreparedEval,
    o: &EvalOptions,
    spec: &RolloutSpec,
    stop: &Arc<AtomicBool>,
) -> Result<RolloutResult, EvalError> {
    let (cfg, world, route) = (&p.cfg, &p.world, p.route.as_ref());
    let preloaded = p.protos.get(spec.model).and_then(Option::as_ref);
    let m = &o.models[spec.model];
    let wind = rollout_wind(o, spec);
    if m.expert {
        if let Some(stack) = &o.ardupilot {
            return fly_expert_ardupilot_rollout(world, o, spec, stack, stop, wind);
        }
        return fly_expert_rollout(world, o, spec, wind);
    }
    let start = o.start_ref(spec.start);
    let heading = start_heading_rad(world, o, spec)?;
    if let Some(stack) = &o.ardupilot {
        return fly_ardupilot_rollout(cfg, world, o, spec, stack, stop, heading, wind);
    }
    let shadow = match (&o.collect, route) {
        (Some(c), Some(route)) => {
            let n = spec.model * o.rollouts + spec.rollout;
            Some(ShadowServe {
                opts: ShadowOptions {
                    dir: c.out_dir.join(format!("{}_l{}/fly{n}", spec.task, spec.start)),
                    settings: c.settings.clone(),
                    seed: expert::expert_seed(o.world_seed, spec.task, spec.start, spec.rollout)
                        ^ o.heading_seed.unwrap_or(0),
                    beta: c.beta,
                    takeover_clearance_m: c.takeover_clearance_m,
                    drop_before_collision_s: c.drop_before_collision_s,
                    // The pilot's own take-off is never taken over.
                    mix_after_agl_m: (cfg.link.takeoff_alt_m - 0.3).max(0.0),
                    search_rule: c.search_rule,
                    frames: c.frames,
                    meta: serde_json::json!({
                        "model": m.path.display().to_string(), "model_sha256": m.sha256,
                        "start_set": o.start_set, "rollout": spec.rollout, "heading_seed": o.heading_seed,
                        "world_seed": o.world_seed, "info": c.meta,
                    }),
                },
                route: Arc::clone(route),
            })
        }
        _ => None,
    };
    let mut serve = ServeOptions {
        task: spec.task,
        start,
        heading_rad: Some(heading),
        lockstep: true,
        wind,
        shadow,
        snapshot_times_s: if spec.start == o.plot_start && m.has_gaze {
            o.rollout_gaze_times_s.clone()
        } else {
            Vec::new()
        },
        renderer: p.renderer.clone(),
        ..ServeOptions::default()
    };
    if let Some(s) = &cfg.sitl {
        serve.compute_latency_s = s.compute_latency_s;
    }
    serve.camera = o.camera.clone();
    serve.episode.max_time_s = o.max_time_s;
    let fly = FlyOptions {
        clock: ClockChoice::Monotonic, // replaced by fly_episode (lockstep)
        mission_done: Arc::new(AtomicBool::new(false)),
        fc_gone: Arc::new(AtomicBool::new(false)),
        stop: Arc::clone(stop),
        model_path: Some(m.path.clone()),
        model_sha256: Some(m.sha256.clone()),
        log_prefix: rollout_file_stem(o, spec),
        preloaded: preloaded.cloned(),
    };
    let (flown, served) = fly_episode(cfg, Arc::clone(world), serve, fly)?;
    let r = &served.report;
    let shadow = match &served.shadow {
        Some(Ok(e)) => Some(e.clone()),
        Some(Err(e)) => return Err(EvalError::BadOptions(format!("on-policy collection: {e}"))),
        None => None,
    };
    let (outcome, transitions, exit) = pilot_outcome(&flown, r);
    Ok(RolloutResult {
        failsafe_transitions: transitions,
        pilot_exit: exit,
        guard_trips: served.stats.guard_trips,
        frames: served.stats.frames,
        wall_s: served.stats.wall_s,
        snapshots: served.snapshots.clone(),
        shadow,
        ..RolloutResult::from_report(spec, outcome, r, wind)
    })
}

/// One rollout on real ArduCopter SITL ([`ardupilot::fly_episode_ardupilot`]): the same start,
/// heading and wind as on the built-in stack, in real time.
#[allow(clippy::too_many_arguments)]
fn fly_ardupilot_rollout(
    cfg: &PilotConfig,
    world: &Arc<World>,
    o: &EvalOptions,
    spec: &RolloutSpec,
    stack: &ardupilot::ArduPilotStack,
    stop: &Arc<AtomicBool>,
    heading: f64,
    wind: Option<Wind>,
) -> Result<RolloutResult, EvalError> {
    let m = &o.models[spec.model];
    let mut backend = gril_sim::ardupilot::JsonBackendOptions {
        task: spec.task,
        start: o.start_ref(spec.start),
        heading_rad: Some(heading),
        wind,
        camera: o.camera.clone(),
        ..Default::default()
    };
    backend.episode.max_time_s = o.max_time_s;
    let fly = FlyOptions {
        clock: ClockChoice::Monotonic,
        mission_done: Arc::new(AtomicBool::new(false)),
        fc_gone: Arc::new(AtomicBool::new(false)),
        stop: Arc::clone(stop),
        model_path: Some(m.path.clone()),
        model_sha256: Some(m.sha256.clone()),
        log_prefix: rollout_file_stem(o, spec),
        preloaded: None,
    };
    let (flown, ep) = ardupilot::fly_episode_ardupilot(cfg, Arc::clone(world), backend, stack, fly)?;
    let r = &ep.served.report;
    let (outcome, transitions, exit) = pilot_outcome(&flown, r);
    Ok(RolloutResult {
        failsafe_transitions: transitions,
        pilot_exit: exit,
        guard_trips: 0,
        frames: ep.served.stats.frames,
        wall_s: ep.served.stats.wall_s,
        ..RolloutResult::from_report(spec, outcome, r, wind)
    })
}

impl RolloutResult {
    /// The episode report's part of a result (`outcome` as classified by the caller, who fills
    /// in the pilot's and the server's figures).
    fn from_report(
        spec: &RolloutSpec,
        outcome: RolloutOutcome,
        r: &EpisodeReport,
        wind: Option<Wind>,
    ) -> RolloutResult {
        RolloutResult {
            spec: spec.clone(),
            time_to_reach_s: if outcome.is_reached() {
                r.flight_time_s
            } else {
                None
            },
            outcome,
            heading_rad: r.heading_rad,
            flight_time_s: r.flight_time_s,
            duration_s: r.duration_s,
            path_length_m: r.path_length_m,
            min_truck_distance_m: r.min_truck_distance_m,
            failsafe_transitions: 0,
            pilot_exit: String::new(),
            guard_trips: 0,
            frames: 0,
            wall_s: 0.0,
            trajectory: r.trajectory.clone(),
            wind,
            snapshots: Vec::new(),
            shadow: None,
        }
    }
}

/// A rollout's outcome from the episode report and the pilot's result: (outcome, failsafe
/// transitions, the pilot's exit line).
fn pilot_outcome(flown: &Result<FlightSummary, PilotError>, r: &EpisodeReport) -> (RolloutOutcome, u64, String) {
    match flown {
        Ok(s) => (
            classify(r),
            s.transitions.len() as u64 + s.transitions_dropped,
            format!("{} ({:?})", s.exit.as_str(), s.final_state),
        ),
        Err(e) => {
            let text = error_chain(e);
            (RolloutOutcome::Error(text.clone()), 0, format!("error: {text}"))
        }
    }
}

/// `e` and its sources, joined by ": " (what failed and why, for results.csv).
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}

/// Flies the built-in expert for one rollout (in process, same flight stack and wind).
fn fly_expert_rollout(
    world: &Arc<World>,
    o: &EvalOptions,
    spec: &RolloutSpec,
    wind: Option<Wind>,
) -> Result<RolloutResult, EvalError> {
    let t0 = std::time::Instant::now();
    let seed = expert::expert_seed(o.world_seed, spec.task, spec.start, spec.rollout);
    let mut frames = 0u64;
    let r = expert::fly_expert_episode(
        world,
        spec.task,
        o.start_ref(spec.start),
        start_heading_rad(world, o, spec)?,
        seed,
        wind,
        o.max_time_s,
        |_, _| frames += 1,
    )?;
    Ok(RolloutResult {
        pilot_exit: format!("expert (seed {seed})"),
        frames,
        wall_s: t0.elapsed().as_secs_f64(),
        ..RolloutResult::from_report(spec, classify(&r), &r, wind)
    })
}

/// The expert's rollout on real ArduCopter SITL (real time; same start, heading, wind and
/// expert seed as on the built-in stack).
fn fly_expert_ardupilot_rollout(
    world: &Arc<World>,
    o: &EvalOptions,
    spec: &RolloutSpec,
    stack: &ardupilot::ArduPilotStack,
    stop: &Arc<AtomicBool>,
    wind: Option<Wind>,
) -> Result<RolloutResult, EvalError> {
    let seed = expert::expert_seed(o.world_seed, spec.task, spec.start, spec.rollout);
    let mut backend = gril_sim::ardupilot::JsonBackendOptions {
        task: spec.task,
        start: o.start_ref(spec.start),
        heading_rad: Some(start_heading_rad(world, o, spec)?),
        wind,
        ..Default::default()
    };
    backend.episode.max_time_s = o.max_time_s;
    let ep = ardupilot::fly_expert_ardupilot(Arc::clone(world), backend, stack, seed, stop)?;
    let r = &ep.served.report;
    Ok(RolloutResult {
        pilot_exit: format!("expert (seed {seed}) on ArduCopter SITL"),
        frames: ep.served.stats.frames,
        wall_s: ep.served.stats.wall_s,
        ..RolloutResult::from_report(spec, classify(r), r, wind)
    })
}

/// What every rollout of a plan shares, made once: the world, the route map of the shadow
/// expert (with collection), the pilot config with its log folder in the report folder, and each
/// learned model loaded and verified.
pub struct PreparedEval {
    /// The world of `o.world_seed`.
    pub world: Arc<World>,
    route: Option<Arc<RouteMap>>,
    cfg: PilotConfig,
    protos: Vec<Option<PolicyPrototype>>,
    /// The camera renderer every built-in-stack rollout shares (built once: it renders the
    /// same frames as one built per rollout).
    renderer: Option<Arc<Renderer>>,
}

/// Checks `o` and makes what its rollouts share ([`PreparedEval`]) for flying the plan indices
/// `fly` (the models of those rollouts are loaded, when their entries do not hold them yet).
/// `None` (assembly of a campaign's records): no model is loaded and no route map built.
pub fn prepare_eval(cfg: &PilotConfig, o: &EvalOptions, fly: Option<&[usize]>) -> Result<PreparedEval, EvalError> {
    if o.models.is_empty() || o.tasks.is_empty() {
        return Err(EvalError::BadOptions(
            "nothing to evaluate: no models or no tasks".into(),
        ));
    }
    let world = Arc::new(World::generate(o.world_seed));
    let n_set = o.set_size(&world);
    o.starts.check(n_set, o.start_set).map_err(EvalError::BadOptions)?;
    if o.rollouts == 0 || o.jobs == 0 {
        return Err(EvalError::BadOptions(format!(
            "rollouts {} and jobs {}: must be >= 1",
            o.rollouts, o.jobs
        )));
    }
    let route = match &o.collect {
        Some(c) => {
            if o.models.iter().any(|m| m.expert) {
                return Err(EvalError::BadOptions("on-policy collection flies learned models only (not --expert)".into()));
            }
            if c.out_dir.join("manifest.json").exists() {
                return Err(EvalError::BadOptions(format!("{} holds a dataset already", c.out_dir.display())));
            }
            std::fs::create_dir_all(&c.out_dir).map_err(io_err(&c.out_dir))?;
            fly.map(|_| Arc::new(gril_sim::expert::ExpertPilot::route_map(&world, &c.settings)))
        }
        None => None,
    };
    if !(o.max_time_s.is_finite() && o.max_time_s > 0.0 && o.max_time_s <= 600.0) {
        return Err(EvalError::BadOptions(format!(
            "max time {} s: must be in (0, 600]",
            o.max_time_s
        )));
    }
    if !o.start_list().contains(&o.plot_start) {
        return Err(EvalError::BadOptions(format!(
            "plot start {} is not among the starts flown {:?}",
            o.plot_start,
            o.start_list()
        )));
    }
    std::fs::create_dir_all(&o.out_dir).map_err(io_err(&o.out_dir))?;
    let mut cfg = cfg.clone();
    cfg.log.dir = o.out_dir.join("flightlogs").to_string_lossy().into_owned();
    // Each learned model is loaded, verified and optimized once (by ModelEntry::load, or here);
    // every rollout flies a fresh state on that plan (bit for bit a new load). A model that
    // fails to load here is loaded by each rollout again, which then reports the error as before.
    let plan = rollout_plan(o);
    let flown = |model: usize| fly.is_some_and(|ix| ix.iter().any(|&i| plan.get(i).is_some_and(|s| s.model == model)));
    let protos: Vec<Option<PolicyPrototype>> = o
        .models
        .iter()
        .enumerate()
        .map(|(k, m)| {
            if !(flown(k) && !m.expert && cfg.model.threads <= 1) {
                return None;
            }
            m.prototype.clone().or_else(|| {
                pilot::load_policy(&cfg.model, Some(&m.path), Some(&m.sha256)).ok().map(|p| p.prototype())
            })
        })
        .collect();
    let renderer = (o.ardupilot.is_none() && (0..o.models.len()).any(|k| flown(k) && !o.models[k].expert))
        .then(|| Arc::new(Renderer::new(Arc::clone(&world), o.camera.clone())));
    Ok(PreparedEval { world, route, cfg, protos, renderer })
}

/// Flies the rollouts of the plan ([`rollout_plan`]) whose indices are in `indices` over
/// `o.jobs` worker threads, with a progress line each; results in the order of `indices`.
pub fn fly_plan(
    p: &PreparedEval,
    o: &EvalOptions,
    indices: &[usize],
    stop: &Arc<AtomicBool>,
) -> Result<Vec<RolloutResult>, EvalError> {
    let plan = rollout_plan(o);
    if let Some(&bad) = indices.iter().find(|&&i| i >= plan.len()) {
        return Err(EvalError::BadOptions(format!("rollout index {bad}: the plan has {} rollouts (0..{})", plan.len(), plan.len())));
    }
    let total = indices.len();
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<RolloutResult, EvalError>>>> =
        Mutex::new((0..total).map(|_| None).collect());
    let t0 = std::time::Instant::now();
    std::thread::scope(|scope| {
        for _ in 0..o.jobs.min(total) {
            scope.spawn(|| loop {
                if stop.load(Ordering::SeqCst) {
                    return;
                }
                let i = next.fetch_add(1, Ordering::SeqCst);
                let Some(spec) = indices.get(i).map(|&k| &plan[k]) else { return };
                let r = fly_rollout(p, o, spec, stop);
                let k = done.fetch_add(1, Ordering::SeqCst) + 1;
                if o.progress {
                    let what = match &r {
                        Ok(x) => x.outcome.as_str().to_string(),
                        Err(e) => format!("failed: {e}"),
                    };
                    eprintln!(
                        "[{k:>4}/{total}] {:>5.0} s  {} {} {} #{}: {}",
                        t0.elapsed().as_secs_f64(),
                        o.models[spec.model].label,
                        spec.task,
                        o.start_ref(spec.start),
                        spec.rollout,
                        what
                    );
                }
                if let Ok(mut g) = results.lock() {
                    g[i] = Some(r);
                }
            });
        }
    });
    let results = results.into_inner().unwrap_or_else(|p| p.into_inner());
    let mut out = Vec::with_capacity(total);
    for r in results {
        match r {
            Some(r) => out.push(r?),
            None => {
                return Err(EvalError::Stopped {
                    done: done.load(Ordering::SeqCst),
                    total,
                })
            }
        }
    }
    Ok(out)
}

/// Writes what a whole plan's results make: the collection's manifest (with `o.collect`), the
/// gaze strips and rollout frames, and the report folder ([`report::write_report`]). `results`
/// in plan order, from [`fly_plan`] or a campaign's records ([`shard::read_plan`]).
pub fn finish_eval(world: &Arc<World>, o: &EvalOptions, out: &[RolloutResult]) -> Result<(), EvalError> {
    if let Some(c) = &o.collect {
        let eps: Vec<ShadowEpisode> = out.iter().filter_map(|r| r.shadow.clone()).collect();
        let mut collection = serde_json::json!({
            "command": o.command, "beta": c.beta, "takeover_clearance_m": c.takeover_clearance_m,
            "drop_before_collision_s": c.drop_before_collision_s, "search_rule": c.search_rule, "start_set": o.start_set,
            "starts": o.starts.count(), "rollouts": o.rollouts, "heading_seed": o.heading_seed,
            "world_seed": o.world_seed, "wind_max_mps": o.wind_max_mps,
            "models": o.models.iter().map(|m| serde_json::json!({"path": m.path.display().to_string(), "sha256": m.sha256})).collect::<Vec<_>>(),
            "info": c.meta,
        });
        if c.frames != FrameSource::Render {
            collection["frames"] = serde_json::json!(c.frames);
        }
        // Only a subset run says which starts (the collections of full runs keep their ids).
        if let Some(v) = o.starts.only() {
            collection["start_indices"] = serde_json::json!(v);
        }
        let id = write_collection_manifest(&c.out_dir, &eps, collection)
            .map_err(|e| EvalError::BadOptions(format!("on-policy collection: {e}")))?;
        let frames: usize = eps.iter().map(|e| e.frames).sum();
        let expert_frames: usize = eps.iter().map(|e| e.expert_frames).sum();
        if o.progress {
            eprintln!(
                "collected {} episodes, {frames} frames ({expert_frames} flown by the expert) -> {} (dataset id {id})",
                eps.len(),
                c.out_dir.display()
            );
        }
    }
    let mut strips = Vec::new();
    if o.gaze_strips && o.models.iter().any(|m| m.has_gaze) {
        let frames = expert::strip_frames(world, o.start_ref(o.plot_start), o.world_seed, 6)?;
        for p in expert::write_gaze_strips(&o.out_dir, &o.models, &frames)? {
            strips.push(p.strip_prefix(&o.out_dir).unwrap_or(&p).to_string_lossy().into_owned());
        }
    }
    for p in expert::write_rollout_gaze(&o.out_dir, o, out)? {
        strips.push(p.strip_prefix(&o.out_dir).unwrap_or(&p).to_string_lossy().into_owned());
    }
    report::write_report(world, o, out, &strips)
}

/// Flies every rollout of `o` over `o.jobs` worker threads (results in plan order) and writes
/// the report folder. `cfg` is the pilot config (its link/camera are replaced per rollout; its
/// log dir is moved into the report folder). Returns the results.
pub fn run_eval(
    cfg: &PilotConfig,
    o: &EvalOptions,
    stop: Arc<AtomicBool>,
) -> Result<Vec<RolloutResult>, EvalError> {
    let all: Vec<usize> = (0..rollout_plan(o).len()).collect();
    let p = prepare_eval(cfg, o, Some(&all))?;
    let out = fly_plan(&p, o, &all, &stop)?;
    finish_eval(&p.world, o, &out)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::bearing_rad;
    use std::f64::consts::{FRAC_PI_2, PI};

    #[test]
    fn default_jobs_is_one_more_than_the_cores() {
        assert_eq!(super::default_jobs(2), 3);
        assert_eq!(super::default_jobs(16), 17);
        assert_eq!(super::default_jobs(0), 2); // no core count known: as for one core
    }

    #[test]
    fn bearing_is_clockwise_from_north() {
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(bearing_rad(0.0, 0.0, 10.0, 0.0), 0.0));
        assert!(close(bearing_rad(0.0, 0.0, 0.0, 10.0), FRAC_PI_2));
        assert!(close(bearing_rad(5.0, 5.0, -5.0, 5.0), PI));
        assert!(close(bearing_rad(0.0, 0.0, 0.0, -3.0), 3.0 * FRAC_PI_2));
    }

    #[test]
    fn shadow_settings_overrides_set_the_named_field_and_refuse_the_rest() {
        use super::{shadow_settings, shadow_settings_with};
        assert_eq!(shadow_settings_with(&[]).unwrap(), shadow_settings());
        let s = shadow_settings_with(&[("expert.cruise_speed_mps".into(), 3.0), ("perception.inflate_m".into(), 1.1)])
            .unwrap();
        assert_eq!(s.expert.cruise_speed_mps, 3.0);
        assert_eq!(s.perception.inflate_m, 1.1);
        // Everything else is the default.
        let mut back = s.clone();
        back.expert.cruise_speed_mps = shadow_settings().expert.cruise_speed_mps;
        back.perception.inflate_m = shadow_settings().perception.inflate_m;
        assert_eq!(back, shadow_settings());
        for (k, v, why) in [
            ("expert.no_such_field", 1.0, "no such setting"),
            ("expert", 1.0, "not a number"),
            ("expert.cruise_speed_mps", f64::NAN, "finite"),
        ] {
            let e = shadow_settings_with(&[(k.into(), v)]).unwrap_err().to_string();
            assert!(e.contains(k) && e.contains(why), "{k}: {e}");
        }
    }
}
