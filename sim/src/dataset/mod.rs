//! The demonstration dataset writer, in the GRIL reference layout (docs/architecture.md,
//! "Demonstrations"):
//!
//! ```text
//! <out>/manifest.json                         dataset id (content hash), episode list
//! <out>/<task>_l<start>/fly<n>/rgb/rgb_<i>.png 224 x 224 RGB frames at 15 Hz
//! <out>/<task>_l<start>/fly<n>/log.csv         one row per frame (columns: LOG_COLUMNS)
//! <out>/<task>_l<start>/fly<n>/meta.json       seeds, start, heading, world, settings, outcome
//! <out>/<task>_l<start>/fly<n>/trajectory.csv  10 Hz trajectory with the truck's position
//! <out>/failed/<task>_l<start>/fly<n>/...      episodes the expert failed (same layout)
//! ```
//!
//! `fly<n>` numbers the episodes of one start point in dataset order. Output is byte-for-byte
//! deterministic for a seed: episodes run in parallel with their own seeds, every file is a pure
//! function of its episode, PNG encoding is deterministic, and the manifest lists episodes in order.
//! The dataset id is the SHA-256 over the sorted list of `<relative path>\0<sha256 of file>\n`
//! lines of every file except `manifest.json`.

pub mod clearance;
pub mod shadow;
pub mod view;

pub use view::{demos_view, read_log, LogRow, ViewOptions};

use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Instant;

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::episode::{Episode, EpisodeConfig};
use crate::expert::route::RouteMap;
use crate::expert::run::{fly_expert, FrameRecord};
use crate::expert::{ExpertPilot, ExpertSettings};
use crate::render::{CameraConfig, Renderer};
use crate::world::{Outcome, StartPoint, Task, World};

/// The reference columns first, then ours. `rgb_addr` is relative to the episode directory;
/// `act_*` is the stick command applied at the frame; gaze (-1, -1) marks an invalid sample.
pub const LOG_COLUMNS: [&str; 29] = [
    "rgb_addr",
    "gaze_x",
    "gaze_y",
    "act_roll",
    "act_pitch",
    "act_yaw",
    "act_throttle",
    "t_s",
    "x",
    "y",
    "z",
    "yaw",
    "target_visible",
    "roll",
    "pitch",
    "vx",
    "vy",
    "vz",
    "agl_m",
    "truck_x",
    "truck_y",
    "truck_z",
    "truck_img_x",
    "truck_img_y",
    "phase",
    "gaze_pattern",
    "in_saccade",
    "intent_yaw",
    "truck_dist_m",
];

/// Name of the failed-episode folder.
pub const FAILED_DIR: &str = "failed";

/// Which start points the episodes use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StartSet {
    /// The 24 training starts (the paper's demonstrations).
    Train,
    /// The 10 evaluation starts.
    Eval,
    /// The extra training-region starts (`World::extra_starts`): on-policy collection from more
    /// start geometries.
    Extra,
    /// The held-out training-region starts (`World::holdout_starts`): judging a choice made with
    /// the extra starts.
    Holdout,
}

impl StartSet {
    /// The set's start points in `world`.
    pub fn starts<'w>(&self, world: &'w World) -> &'w [StartPoint] {
        match self {
            StartSet::Train => world.train_starts(),
            StartSet::Eval => world.eval_starts(),
            StartSet::Extra => world.extra_starts(),
            StartSet::Holdout => world.holdout_starts(),
        }
    }

    /// The reference of start `i` of this set.
    pub fn start_ref(&self, i: usize) -> crate::server::StartRef {
        use crate::server::StartRef;
        match self {
            StartSet::Train => StartRef::Train(i),
            StartSet::Eval => StartRef::Eval(i),
            StartSet::Extra => StartRef::Extra(i),
            StartSet::Holdout => StartRef::Holdout(i),
        }
    }
}

impl std::str::FromStr for StartSet {
    type Err = DatasetError;
    fn from_str(s: &str) -> Result<Self, DatasetError> {
        match s.trim().to_ascii_lowercase().as_str() {
            "train" => Ok(StartSet::Train),
            "eval" => Ok(StartSet::Eval),
            "extra" => Ok(StartSet::Extra),
            "holdout" => Ok(StartSet::Holdout),
            _ => Err(DatasetError::Options(format!(
                "unknown start set {s:?} (expected train, eval, extra or holdout)"
            ))),
        }
    }
}

impl std::fmt::Display for StartSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            StartSet::Train => "train",
            StartSet::Eval => "eval",
            StartSet::Extra => "extra",
            StartSet::Holdout => "holdout",
        })
    }
}

/// Errors of the dataset writer and reader.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// Bad options.
    #[error("demos: {0}")]
    Options(String),
    /// File system error.
    #[error("demos: {path}: {source}")]
    Io {
        /// Path involved.
        path: PathBuf,
        /// Cause.
        #[source]
        source: std::io::Error,
    },
    /// Image encoding or decoding error.
    #[error("demos: {path}: {source}")]
    Image {
        /// Path involved.
        path: PathBuf,
        /// Cause.
        #[source]
        source: image::ImageError,
    },
    /// JSON error.
    #[error("demos: {path}: {source}")]
    Json {
        /// Path involved.
        path: PathBuf,
        /// Cause.
        #[source]
        source: serde_json::Error,
    },
    /// The episode keeps the served frames, and the camera served none for this one.
    #[error("{path}: the camera served no JPEG for this frame (its encoding failed)")]
    NotServed {
        /// The frame's path.
        path: PathBuf,
    },
    /// A malformed log file.
    #[error("demos: {path}: line {line}: {msg}")]
    Log {
        /// Path of the log.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        msg: String,
    },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Options of [`write_demos`].
#[derive(Clone, Debug)]
pub struct DemosOptions {
    /// Task flown (the paper's demonstrations: stationary).
    pub task: Task,
    /// Start point set.
    pub starts: StartSet,
    /// Number of episodes (the paper: 90).
    pub episodes: usize,
    /// Dataset seed: picks starts, headings and per-episode seeds.
    pub seed: u64,
    /// World seed (the SITL world; default 0, as `config/sitl.toml`).
    pub world_seed: u64,
    /// Output directory: must not exist or be empty (or hold a previous dataset with `overwrite`).
    pub out_dir: PathBuf,
    /// Camera (default 224 x 224, 90 deg).
    pub camera: CameraConfig,
    /// Worker threads for parallel episodes (0 = all cores).
    pub threads: usize,
    /// Expert and gaze settings.
    pub settings: ExpertSettings,
    /// Episode rules.
    pub episode: EpisodeConfig,
    /// Replace an existing dataset (a directory with a `manifest.json`) at `out_dir`.
    pub overwrite: bool,
    /// Print one progress line per finished episode on stderr.
    pub progress: bool,
}

impl Default for DemosOptions {
    fn default() -> Self {
        DemosOptions {
            task: Task::Stationary,
            starts: StartSet::Train,
            episodes: 90,
            seed: 0,
            world_seed: 0,
            out_dir: PathBuf::from("demos"),
            camera: CameraConfig::default(),
            threads: 0,
            settings: ExpertSettings::default(),
            episode: EpisodeConfig::default(),
            overwrite: false,
            progress: true,
        }
    }
}

/// One episode in the manifest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ManifestEpisode {
    /// Position in the dataset (0-based).
    pub index: usize,
    /// Directory relative to the dataset root.
    pub dir: String,
    /// Start point index within its set.
    pub start: usize,
    /// Initial heading, rad.
    pub heading_rad: f64,
    /// Episode seed.
    pub seed: u64,
    /// Outcome (`reached`, `collision:tree`, `timeout`, ...).
    pub outcome: String,
    /// Whether the expert reached the truck.
    pub success: bool,
    /// Frames (rows of log.csv).
    pub frames: usize,
    /// Frames with exactly zero yaw stick.
    pub zero_yaw_frames: usize,
    /// Episode duration, s.
    pub duration_s: f64,
}

/// The dataset manifest (`manifest.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Layout version.
    pub format: String,
    /// Content hash (see the module docs).
    pub dataset_id: String,
    /// Task.
    pub task: Task,
    /// Start set.
    pub starts: StartSet,
    /// Dataset seed.
    pub seed: u64,
    /// World seed.
    pub world_seed: u64,
    /// Camera.
    pub camera: CameraConfig,
    /// Log columns.
    pub columns: Vec<String>,
    /// Episodes in order, failed ones included (`success: false`, under `failed/`).
    pub episodes: Vec<ManifestEpisode>,
    /// Episodes the expert completed.
    pub succeeded: usize,
    /// Episodes the expert failed.
    pub failed: usize,
    /// Frames in successful episodes.
    pub frames: usize,
    /// Files hashed.
    pub files: usize,
    /// Bytes of all hashed files.
    pub bytes: u64,
}

/// What [`write_demos`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct DemosSummary {
    /// Dataset id (content hash, hex).
    pub dataset_id: String,
    /// Episodes written.
    pub episodes: usize,
    /// Successful episodes.
    pub succeeded: usize,
    /// Failed episodes (kept under `failed/`).
    pub failed: usize,
    /// Frames in successful episodes.
    pub frames: usize,
    /// Frames in all episodes.
    pub frames_all: usize,
    /// Share of frames (all episodes) with exactly zero yaw stick.
    pub zero_yaw_share: f64,
    /// Bytes written (hashed files).
    pub bytes: u64,
    /// Wall time, s.
    pub elapsed_s: f64,
    /// The manifest path.
    pub manifest: PathBuf,
}

/// Per-episode metadata (`meta.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeMeta {
    /// Dataset seed.
    pub dataset_seed: u64,
    /// Position in the dataset.
    pub index: usize,
    /// Episode seed (expert hand, search, gaze).
    pub seed: u64,
    /// Task.
    pub task: Task,
    /// Start set.
    pub start_set: StartSet,
    /// Start point.
    pub start: StartPoint,
    /// Initial heading, rad.
    pub heading_rad: f64,
    /// World seed.
    pub world_seed: u64,
    /// Camera.
    pub camera: CameraConfig,
    /// Frame rate, Hz.
    pub camera_hz: f64,
    /// Expert, hand, mapping, gaze, perception and route settings.
    pub expert: ExpertSettings,
    /// Episode rules.
    pub episode: EpisodeConfig,
    /// Outcome.
    pub outcome: String,
    /// Reached the truck.
    pub success: bool,
    /// Frames.
    pub frames: usize,
    /// Duration, s.
    pub duration_s: f64,
    /// Frames with zero yaw stick.
    pub zero_yaw_frames: usize,
    /// Frames with the truck visible.
    pub visible_frames: usize,
    /// Horizontal path length, m.
    pub path_length_m: f64,
    /// Closest approach to the truck's centre, m.
    pub min_truck_dist_m: f64,
}

#[derive(Clone, Copy, Debug)]
struct Plan {
    index: usize,
    start: StartPoint,
    heading_rad: f64,
    seed: u64,
    fly_n: usize,
}

struct Written {
    entry: ManifestEpisode,
    /// (path relative to the root, sha256 hex, bytes)
    files: Vec<(String, String, u64)>,
}

fn plans(opts: &DemosOptions, starts: &[StartPoint]) -> Vec<Plan> {
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let mut per_start = vec![0usize; starts.len()];
    (0..opts.episodes)
        .map(|index| {
            let k = rng.random_range(0..starts.len());
            let heading_rad = rng.random::<f64>() * std::f64::consts::TAU;
            let seed = rng.random::<u64>();
            let fly_n = per_start[k];
            per_start[k] += 1;
            Plan {
                index,
                start: starts[k],
                heading_rad,
                seed,
                fly_n,
            }
        })
        .collect()
}

fn task_name(task: Task) -> &'static str {
    match task {
        Task::Stationary => "stationary",
        Task::Moving => "moving",
    }
}

fn prepare_out_dir(opts: &DemosOptions) -> Result<(), DatasetError> {
    let out = &opts.out_dir;
    if out.exists() {
        let mut entries = fs::read_dir(out).map_err(io_err(out))?;
        if entries.next().is_some() {
            if opts.overwrite && out.join("manifest.json").is_file() {
                fs::remove_dir_all(out).map_err(io_err(out))?;
            } else if opts.overwrite {
                return Err(DatasetError::Options(format!(
                    "{} is not empty and holds no manifest.json: refusing to delete it",
                    out.display()
                )));
            } else {
                return Err(DatasetError::Options(format!(
                    "{} is not empty (use overwrite to replace a previous dataset)",
                    out.display()
                )));
            }
        }
    }
    fs::create_dir_all(out).map_err(io_err(out))
}

/// Writes `bytes` to `root/rel` and records its hash.
fn put(
    root: &Path,
    rel: &str,
    bytes: &[u8],
    files: &mut Vec<(String, String, u64)>,
) -> Result<(), DatasetError> {
    let path = root.join(rel);
    fs::write(&path, bytes).map_err(io_err(&path))?;
    files.push((
        rel.to_string(),
        hex(&Sha256::digest(bytes)),
        bytes.len() as u64,
    ));
    Ok(())
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// Deterministic PNG of an RGB buffer.
pub fn encode_png(rgb: &[u8], width: u32, height: u32) -> Result<Vec<u8>, image::ImageError> {
    let mut out = Vec::with_capacity(rgb.len() / 2);
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Adaptive)
        .write_image(rgb, width, height, ExtendedColorType::Rgb8)?;
    Ok(out)
}

fn f6(v: f64) -> String {
    if v.is_finite() {
        let s = format!("{v:.6}");
        if s == "-0.000000" {
            "0.000000".to_string()
        } else {
            s
        }
    } else {
        "nan".to_string()
    }
}

fn log_row(rec: &FrameRecord, rel_png: &str, truck: &nalgebra::Vector3<f64>) -> String {
    let s = rec.state;
    let tick = rec.tick;
    let (roll, pitch, yaw) = s.att.euler_angles();
    let p = &tick.percept.perception;
    let g = tick.gaze.xy;
    let gaze = |v: f64| {
        if tick.gaze.blink {
            "-1".to_string()
        } else {
            f6(v)
        }
    };
    let img = p.truck_image_xy.filter(|_| p.truck_visible);
    let cols: [String; 29] = [
        rel_png.to_string(),
        gaze(g[0]),
        gaze(g[1]),
        f6(tick.sticks.roll),
        f6(tick.sticks.pitch),
        f6(tick.sticks.yaw_rate),
        f6(tick.sticks.throttle),
        f6(rec.t_s),
        f6(s.pos_ned.x),
        f6(s.pos_ned.y),
        f6(s.pos_ned.z),
        f6(yaw),
        (p.truck_visible as u8).to_string(),
        f6(roll),
        f6(pitch),
        f6(s.vel_ned.x),
        f6(s.vel_ned.y),
        f6(s.vel_ned.z),
        f6(p.agl_m),
        f6(truck.x),
        f6(truck.y),
        f6(truck.z),
        img.map_or("-1".to_string(), |xy| f6(xy[0])),
        img.map_or("-1".to_string(), |xy| f6(xy[1])),
        tick.decision.phase.as_str().to_string(),
        if tick.gaze.blink {
            "blink".to_string()
        } else {
            tick.gaze.pattern.as_str().to_string()
        },
        (tick.gaze.in_saccade as u8).to_string(),
        f6(tick.decision.intent.yaw_rate),
        f6(p.truck_dist_m),
    ];
    let mut line = cols.join(",");
    line.push('\n');
    line
}

#[allow(clippy::too_many_arguments)]
fn fly_and_write(
    opts: &DemosOptions,
    world: &Arc<World>,
    renderer: &Renderer,
    route: &Arc<RouteMap>,
    plan: &Plan,
    staging: &Path,
) -> Result<Written, DatasetError> {
    let task = opts.task;
    let mut episode = Episode::new(
        world.clone(),
        task,
        &plan.start,
        plan.heading_rad,
        opts.episode.clone(),
    );
    let mut pilot =
        ExpertPilot::new(opts.settings.clone(), plan.seed).with_route_map(route.clone());
    let dir = staging.join(format!("ep{:05}", plan.index));
    if dir.exists() {
        fs::remove_dir_all(&dir).map_err(io_err(&dir))?;
    }
    let rgb_dir = dir.join("rgb");
    fs::create_dir_all(&rgb_dir).map_err(io_err(&rgb_dir))?;
    let (w, h) = (opts.camera.width_px, opts.camera.height_px);
    let mut buf = vec![0u8; opts.camera.frame_len()];
    let mut log = String::with_capacity(1 << 16);
    log.push_str(&LOG_COLUMNS.join(","));
    log.push('\n');
    let mut frame_files: Vec<(String, String, u64)> = Vec::new();
    let run = fly_expert(
        &mut episode,
        &mut pilot,
        renderer,
        |rec: &FrameRecord| -> Result<(), DatasetError> {
            let s = rec.state;
            renderer.render(&s.pos_ned, &s.att, task, rec.t_s, &mut buf);
            let rel = format!("rgb/rgb_{}.png", rec.index);
            let png = encode_png(&buf, w, h).map_err(|source| DatasetError::Image {
                path: dir.join(&rel),
                source,
            })?;
            put(&dir, &rel, &png, &mut frame_files)?;
            let truck = world.truck_pose(task, rec.t_s).center_ned;
            log.push_str(&log_row(rec, &rel, &truck));
            Ok(())
        },
    )?;

    let success = run.outcome == Outcome::Reached;
    let mut files = frame_files;
    put(&dir, "log.csv", log.as_bytes(), &mut files)?;
    let mut traj = String::from("t_s,x,y,z,yaw,truck_x,truck_y,truck_z\n");
    for s in &run.trajectory {
        traj.push_str(&format!(
            "{},{},{},{},{},{},{},{}\n",
            f6(s.t_s),
            f6(s.pos_ned[0]),
            f6(s.pos_ned[1]),
            f6(s.pos_ned[2]),
            f6(s.yaw_rad),
            f6(s.truck_ned[0]),
            f6(s.truck_ned[1]),
            f6(s.truck_ned[2])
        ));
    }
    put(&dir, "trajectory.csv", traj.as_bytes(), &mut files)?;
    let meta = EpisodeMeta {
        dataset_seed: opts.seed,
        index: plan.index,
        seed: plan.seed,
        task,
        start_set: opts.starts,
        start: plan.start,
        heading_rad: plan.heading_rad,
        world_seed: opts.world_seed,
        camera: opts.camera.clone(),
        camera_hz: crate::expert::CAMERA_HZ,
        expert: opts.settings.clone(),
        episode: opts.episode.clone(),
        outcome: run.outcome.to_string(),
        success,
        frames: run.frames,
        duration_s: run.t_s,
        zero_yaw_frames: run.zero_yaw_frames,
        visible_frames: run.visible_frames,
        path_length_m: run.path_length_m,
        min_truck_dist_m: run.min_truck_dist_m,
    };
    let meta_path = dir.join("meta.json");
    let mut meta_json = serde_json::to_vec_pretty(&meta).map_err(|source| DatasetError::Json {
        path: meta_path.clone(),
        source,
    })?;
    meta_json.push(b'\n');
    put(&dir, "meta.json", &meta_json, &mut files)?;

    // Move into place.
    let rel_dir = format!(
        "{}_l{}/fly{}",
        task_name(task),
        plan.start.index,
        plan.fly_n
    );
    let rel_dir = if success {
        rel_dir
    } else {
        format!("{FAILED_DIR}/{rel_dir}")
    };
    let final_dir = opts.out_dir.join(&rel_dir);
    if let Some(parent) = final_dir.parent() {
        fs::create_dir_all(parent).map_err(io_err(parent))?;
    }
    fs::rename(&dir, &final_dir).map_err(io_err(&final_dir))?;
    let files = files
        .into_iter()
        .map(|(rel, hash, n)| (format!("{rel_dir}/{rel}"), hash, n))
        .collect();
    Ok(Written {
        entry: ManifestEpisode {
            index: plan.index,
            dir: rel_dir,
            start: plan.start.index,
            heading_rad: plan.heading_rad,
            seed: plan.seed,
            outcome: run.outcome.to_string(),
            success,
            frames: run.frames,
            zero_yaw_frames: run.zero_yaw_frames,
            duration_s: run.t_s,
        },
        files,
    })
}

/// The dataset id over `(relative path, sha256 hex)` pairs: SHA-256 of the sorted
/// `<path>\0<hash>\n` lines.
pub fn dataset_id(files: &[(String, String, u64)]) -> String {
    let mut sorted: Vec<&(String, String, u64)> = files.iter().collect();
    sorted.sort_by(|a, b| a.0.as_bytes().cmp(b.0.as_bytes()));
    let mut h = Sha256::new();
    for (rel, hash, _) in sorted {
        h.update(rel.as_bytes());
        h.update([0u8]);
        h.update(hash.as_bytes());
        h.update(b"\n");
    }
    hex(&h.finalize())
}

/// Records expert demonstrations: `episodes` episodes from random starts of the chosen set with
/// random headings, in parallel over `threads`, into `out_dir` (see the module docs for the
/// layout). Failed episodes go under `failed/` and are marked in the manifest.
pub fn write_demos(opts: &DemosOptions) -> Result<DemosSummary, DatasetError> {
    if opts.episodes == 0 {
        return Err(DatasetError::Options("episodes must be at least 1".into()));
    }
    if let Err(e) = opts.camera.validate() {
        return Err(DatasetError::Options(e.to_string()));
    }
    let t0 = Instant::now();
    prepare_out_dir(opts)?;
    let world = Arc::new(World::generate(opts.world_seed));
    let starts: Vec<StartPoint> = opts.starts.starts(&world).to_vec();
    if starts.is_empty() {
        return Err(DatasetError::Options(
            "the world has no start points in that set".into(),
        ));
    }
    let opts = &DemosOptions {
        settings: opts.settings.for_camera(&opts.camera),
        ..opts.clone()
    };
    let renderer = Renderer::new(world.clone(), opts.camera.clone());
    let route = Arc::new(ExpertPilot::route_map(&world, &opts.settings));
    let plans = plans(opts, &starts);
    let staging = opts.out_dir.join(".staging");
    fs::create_dir_all(&staging).map_err(io_err(&staging))?;

    let threads = if opts.threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        opts.threads
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| DatasetError::Options(format!("thread pool: {e}")))?;
    let done = AtomicUsize::new(0);
    let n = plans.len();
    let results: Vec<Result<Written, DatasetError>> = pool.install(|| {
        plans
            .par_iter()
            .map(|plan| {
                let te = Instant::now();
                let r = fly_and_write(opts, &world, &renderer, &route, plan, &staging);
                let k = done.fetch_add(1, Ordering::SeqCst) + 1;
                if opts.progress {
                    match &r {
                        Ok(w) => eprintln!(
                            "[{k}/{n}] {}: {} at {:.1} s, {} frames ({:.1} s wall)",
                            w.entry.dir,
                            w.entry.outcome,
                            w.entry.duration_s,
                            w.entry.frames,
                            te.elapsed().as_secs_f64()
                        ),
                        Err(e) => eprintln!("[{k}/{n}] episode {}: error: {e}", plan.index),
                    }
                }
                r
            })
            .collect()
    });
    let mut written = Vec::with_capacity(results.len());
    for r in results {
        written.push(r?);
    }
    fs::remove_dir_all(&staging).map_err(io_err(&staging))?;

    let all_files: Vec<(String, String, u64)> = written
        .iter()
        .flat_map(|w| w.files.iter().cloned())
        .collect();
    let id = dataset_id(&all_files);
    let bytes: u64 = all_files.iter().map(|f| f.2).sum();
    let episodes: Vec<ManifestEpisode> = written.into_iter().map(|w| w.entry).collect();
    let succeeded = episodes.iter().filter(|e| e.success).count();
    let frames: usize = episodes
        .iter()
        .filter(|e| e.success)
        .map(|e| e.frames)
        .sum();
    let frames_all: usize = episodes.iter().map(|e| e.frames).sum();
    let zero: usize = episodes.iter().map(|e| e.zero_yaw_frames).sum();
    let manifest = Manifest {
        format: "gril-demos/1".into(),
        dataset_id: id.clone(),
        task: opts.task,
        starts: opts.starts,
        seed: opts.seed,
        world_seed: opts.world_seed,
        camera: opts.camera.clone(),
        columns: LOG_COLUMNS.iter().map(|s| s.to_string()).collect(),
        succeeded,
        failed: episodes.len() - succeeded,
        frames,
        files: all_files.len(),
        bytes,
        episodes,
    };
    let mpath = opts.out_dir.join("manifest.json");
    let mut mj = serde_json::to_vec_pretty(&manifest).map_err(|source| DatasetError::Json {
        path: mpath.clone(),
        source,
    })?;
    mj.push(b'\n');
    let f = fs::File::create(&mpath).map_err(io_err(&mpath))?;
    let mut wtr = BufWriter::new(f);
    wtr.write_all(&mj).map_err(io_err(&mpath))?;
    wtr.flush().map_err(io_err(&mpath))?;
    let summary = DemosSummary {
        dataset_id: id,
        episodes: manifest.episodes.len(),
        succeeded,
        failed: manifest.failed,
        frames,
        frames_all,
        zero_yaw_share: if frames_all > 0 {
            zero as f64 / frames_all as f64
        } else {
            0.0
        },
        bytes,
        elapsed_s: t0.elapsed().as_secs_f64(),
        manifest: mpath,
    };
    if opts.progress {
        eprintln!(
            "demos: {} episodes ({} reached, {} failed), {} frames, zero-yaw share {:.3}, {:.1} MB, {:.1} s; dataset id {}",
            summary.episodes,
            summary.succeeded,
            summary.failed,
            summary.frames,
            summary.zero_yaw_share,
            summary.bytes as f64 / 1e6,
            summary.elapsed_s,
            summary.dataset_id
        );
    }
    Ok(summary)
}

/// Reads a dataset's manifest.
pub fn read_manifest(root: &Path) -> Result<Manifest, DatasetError> {
    let p = root.join("manifest.json");
    let bytes = fs::read(&p).map_err(io_err(&p))?;
    serde_json::from_slice(&bytes).map_err(|source| DatasetError::Json { path: p, source })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dataset_id_is_order_independent_and_content_sensitive() {
        let a = vec![
            ("x/b".to_string(), "11".to_string(), 1),
            ("x/a".to_string(), "22".to_string(), 2),
        ];
        let mut b = a.clone();
        b.reverse();
        assert_eq!(dataset_id(&a), dataset_id(&b));
        let mut c = a.clone();
        c[0].1 = "12".into();
        assert_ne!(dataset_id(&a), dataset_id(&c));
        assert_eq!(dataset_id(&a).len(), 64);
    }

    #[test]
    fn numbers_are_fixed_point_without_negative_zero() {
        assert_eq!(f6(-0.0000001), "0.000000");
        assert_eq!(f6(1.5), "1.500000");
        assert_eq!(f6(-2.25), "-2.250000");
        assert_eq!(f6(f64::NAN), "nan");
    }

    #[test]
    fn plans_are_seeded_and_numbered_per_start() {
        let world = World::generate(0);
        let starts = world.train_starts().to_vec();
        let opts = DemosOptions {
            episodes: 90,
            seed: 5,
            ..Default::default()
        };
        let p = plans(&opts, &starts);
        let q = plans(&opts, &starts);
        assert_eq!(p.len(), 90);
        for (a, b) in p.iter().zip(&q) {
            assert_eq!(
                (a.start.index, a.seed, a.fly_n),
                (b.start.index, b.seed, b.fly_n)
            );
            assert!((0.0..std::f64::consts::TAU).contains(&a.heading_rad));
        }
        // fly<n> counts the episodes of each start in dataset order.
        for (i, a) in p.iter().enumerate() {
            let before = p[..i]
                .iter()
                .filter(|b| b.start.index == a.start.index)
                .count();
            assert_eq!(a.fly_n, before);
        }
        // 90 draws over 24 starts use most of them.
        let used: std::collections::BTreeSet<usize> = p.iter().map(|a| a.start.index).collect();
        assert!(used.len() > 18, "{}", used.len());
        let other = plans(&DemosOptions { seed: 6, ..opts }, &starts);
        assert!(p.iter().zip(&other).any(|(a, b)| a.seed != b.seed));
    }

    #[test]
    fn png_encoding_is_deterministic_and_lossless() {
        let rgb: Vec<u8> = (0..32 * 16 * 3).map(|i| (i * 7 % 251) as u8).collect();
        let a = encode_png(&rgb, 32, 16).unwrap();
        assert_eq!(a, encode_png(&rgb, 32, 16).unwrap());
        let back = image::load_from_memory(&a).unwrap().to_rgb8();
        assert_eq!(back.into_raw(), rgb);
    }
}
