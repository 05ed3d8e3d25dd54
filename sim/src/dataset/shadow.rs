//! On-policy labels (DAgger, Ross et al. 2011): while a learned pilot flies an episode, the
//! expert flies in shadow on the true vehicle state and labels every frame the pilot was served
//! with the sticks and gaze it would have given there. The episode is written in the reference
//! dataset layout (`rgb/rgb_<i>.png`, `log.csv` with [`LOG_COLUMNS`] plus `executed`,
//! `meta.json`), so the training pipeline reads it like a demonstration. With
//! [`FrameSource::Served`] each frame is the camera's JPEG as the pilot received it,
//! `rgb/rgb_<i>.jpg`, byte for byte, instead of the render before the camera's coding.
//!
//! Mixing: at each frame the expert's own command is executed instead of the pilot's with
//! probability `beta`, and always while an obstacle is closer than `takeover_clearance_m` (an
//! expert takeover near trees, as in Loquercio et al. 2021): the episode then goes on into
//! states a crash would have cut off. The labels are the expert's in every case; the `executed`
//! column says whose command flew. The frames of the last `drop_before_collision_s` before a
//! collision are dropped (from there a crash could no longer be avoided: no label is right).
//!
//! The expert in shadow has no disturbances (its executed command, when it flies, is its own)
//! and reads the same privileged state it reads in the demonstrations; it starts from whatever
//! state the pilot put the vehicle in, which its rules handle (tests: `shadow_labels_*`).

use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mavlink::dialects::ardupilotmega::MavMessage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{encode_png, io_err, log_row, put, DatasetError, LOG_COLUMNS};
use crate::expert::route::RouteMap;
use crate::expert::run::FrameRecord;
use crate::expert::{DisturbanceConfig, ExpertPilot, ExpertSettings, VehicleView, CAMERA_HZ};
use crate::fc::{FlightStack, COMPONENT_ID};
use crate::render::Renderer;
use crate::vehicle::VehicleState;
use crate::world::{Outcome, Task, World};

/// Mixing and output of one shadow-labelled episode.
#[derive(Clone, Debug)]
pub struct ShadowOptions {
    /// Episode directory to create (its parent is created; the directory must not exist).
    pub dir: PathBuf,
    /// Expert settings (disturbances are switched off here).
    pub settings: ExpertSettings,
    /// Expert seed (hand tremor, search, gaze) and mixing draws.
    pub seed: u64,
    /// Probability that a frame's executed command is the expert's, [0, 1].
    pub beta: f64,
    /// The expert flies whenever an obstacle surface is closer than this, m (0: never).
    pub takeover_clearance_m: f64,
    /// On a collision, drop the frames of this many seconds before it, s.
    pub drop_before_collision_s: f64,
    /// Mixing starts once the vehicle has first been this high above the ground, m: the pilot's
    /// own take-off (to its `takeoff_alt_m`, before the policy engages) is never taken over.
    pub mix_after_agl_m: f64,
    /// How the shadow expert labels the search (truck out of view).
    pub search_rule: SearchRule,
    /// Which image of each frame the episode keeps.
    pub frames: FrameSource,
    /// Extra metadata written under `meta.json`'s `"collection"` (model, round, mixing).
    pub meta: serde_json::Value,
}

/// Which image of a frame an on-policy episode keeps.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameSource {
    /// The rendered frame before the camera's JPEG coding, lossless (`rgb_<i>.png`), as the
    /// demonstrations keep theirs.
    #[default]
    Render,
    /// The camera's JPEG as served (`rgb_<i>.jpg`): byte for byte what the pilot decoded.
    Served,
}

/// One served frame: the render and the camera's JPEG of it.
#[derive(Clone, Copy, Debug)]
pub struct FrameImage<'a> {
    /// RGB8, `width * height * 3` bytes.
    pub rgb: &'a [u8],
    /// The JPEG the camera served (empty if it served none).
    pub jpeg: &'a [u8],
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
}

/// The shadow expert's search rule.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "rule")]
pub enum SearchRule {
    /// The demonstrations' search: sweeps and pauses of random length, the short way round to
    /// the truck (a direction the image does not show).
    #[default]
    Human,
    /// A search the student can reproduce: a steady turn (the middle of the expert's search
    /// yaw range) in the direction of the pilot's own turn memory, the sign of its last yaw
    /// command beyond `threshold` (as its `turn_memory` context input, src/policy/context.rs),
    /// the short way while it has none. `full_scale_dps`: the yaw rate of a yaw action of 1
    /// (the pilot's `mapping.max_yaw_rate_dps`), to read the action back from its setpoints.
    /// With `detour`, the memory also picks the side of a detour around what blocks the way to
    /// the truck ([`crate::expert::brain::Brain::set_detour_memory`]): a trunk straight ahead is
    /// passed on the side the pilot last turned to, not on the side of the expert's own earlier
    /// choice, which no frame shows.
    TurnMemory {
        threshold: f64,
        full_scale_dps: f64,
        #[serde(default)]
        detour: bool,
    },
}

/// The turn memory after a yaw action `yaw` (normalized, +-1 full scale): its sign when beyond
/// `threshold`, else unchanged; a non-finite action leaves it unchanged (as the pilot's does).
pub fn update_turn_memory(memory: f64, yaw: f64, threshold: f64) -> f64 {
    if yaw.is_finite() && yaw.abs() > threshold {
        yaw.signum()
    } else {
        memory
    }
}

/// What a shadow-labelled episode wrote.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShadowEpisode {
    /// The episode directory.
    pub dir: PathBuf,
    /// Frames written (rows of log.csv).
    pub frames: usize,
    /// Of those, frames whose executed command was the expert's.
    pub expert_frames: usize,
    /// Frames dropped before a collision.
    pub dropped_frames: usize,
    /// Outcome of the episode (`reached`, `collision:tree`, `timeout`).
    pub outcome: String,
    /// `(path relative to dir, sha256 hex, bytes)` of every file written.
    pub files: Vec<(String, String, u64)>,
}

/// Labels the frames of one episode (see the module docs).
pub struct ShadowRecorder {
    opts: ShadowOptions,
    pilot: ExpertPilot,
    rng: ChaCha8Rng,
    /// (capture time, log row, png relative path, executed by the expert)
    rows: Vec<(f64, String, String, bool)>,
    files: Vec<(String, String, u64)>,
    rgb_dir: PathBuf,
    mixing: bool,
    /// The pilot's turn memory as the expert reconstructs it from the pilot's setpoints.
    turn_memory: f64,
}

/// Minimum distance to an obstacle's surface in `p`, m (infinite when none is near).
fn nearest_obstacle_m(p: &crate::expert::Perception) -> f64 {
    p.obstacles.iter().map(|o| o.dist_m).fold(f64::INFINITY, f64::min)
}

impl ShadowRecorder {
    /// A recorder writing into `opts.dir`; `route` is the world's route map at the settings'
    /// cruise height (build it once per world with [`ExpertPilot::route_map`]).
    pub fn new(opts: ShadowOptions, route: Arc<RouteMap>) -> Result<ShadowRecorder, DatasetError> {
        if !(0.0..=1.0).contains(&opts.beta) {
            return Err(DatasetError::Options(format!("beta {} not in [0, 1]", opts.beta)));
        }
        if !(opts.takeover_clearance_m.is_finite() && opts.takeover_clearance_m >= 0.0) {
            return Err(DatasetError::Options(format!(
                "takeover_clearance_m {} must be finite and >= 0",
                opts.takeover_clearance_m
            )));
        }
        if let SearchRule::TurnMemory { threshold, full_scale_dps, .. } = opts.search_rule {
            if !((0.0..1.0).contains(&threshold) && full_scale_dps.is_finite() && full_scale_dps > 0.0) {
                return Err(DatasetError::Options(format!(
                    "turn-memory search rule: threshold {threshold} must be in [0, 1), full scale {full_scale_dps} deg/s > 0"
                )));
            }
        }
        if opts.dir.exists() {
            return Err(DatasetError::Options(format!("{} exists already", opts.dir.display())));
        }
        let rgb_dir = opts.dir.join("rgb");
        fs::create_dir_all(&rgb_dir).map_err(io_err(&rgb_dir))?;
        let mut settings = opts.settings.clone();
        settings.disturbance = DisturbanceConfig::none();
        let pilot = ExpertPilot::new(settings, opts.seed).with_route_map(route);
        let rng = ChaCha8Rng::seed_from_u64(opts.seed ^ 0x5ad0_3e11_0000_0001);
        Ok(ShadowRecorder { opts, pilot, rng, rows: Vec::new(), files: Vec::new(), rgb_dir, mixing: false, turn_memory: 0.0 })
    }

    /// The recorder's options.
    pub fn options(&self) -> &ShadowOptions {
        &self.opts
    }

    /// A setpoint the pilot sent (whether it flew or the expert's did): with the turn-memory
    /// search rule its yaw rate updates the pilot's turn memory as the pilot's own does.
    pub fn on_pilot_yaw_rate(&mut self, yaw_rate_rads: f64) {
        if let SearchRule::TurnMemory { threshold, full_scale_dps, .. } = self.opts.search_rule {
            self.turn_memory = update_turn_memory(self.turn_memory, yaw_rate_rads.to_degrees() / full_scale_dps, threshold);
        }
    }

    /// One served frame at capture time `t_s` (rendered into `rgb`, `w` x `h`) in `state`:
    /// labels and writes it, and returns the expert's SET_ATTITUDE_TARGET when the expert's
    /// command is to fly this frame instead of the pilot's (stamped with the frame's
    /// capture time, addressed to `sysid`).
    #[allow(clippy::too_many_arguments)]
    pub fn on_frame(
        &mut self,
        world: &World,
        renderer: &Renderer,
        task: Task,
        t_s: f64,
        state: &VehicleState,
        frame: &FrameImage<'_>,
        sysid: u8,
    ) -> Result<Option<MavMessage>, DatasetError> {
        let view = VehicleView { pos_ned: state.pos_ned, vel_ned: state.vel_ned, att: state.att, landed: state.landed };
        if let SearchRule::TurnMemory { detour, .. } = self.opts.search_rule {
            self.pilot.set_turn_memory(Some(self.turn_memory));
            self.pilot.set_detour_memory(detour.then_some(self.turn_memory));
        }
        let tick = self.pilot.tick(world, renderer, task, t_s, &view);
        let near = nearest_obstacle_m(&tick.percept.perception);
        let agl_m = -state.pos_ned.z - world.ground_height_m(state.pos_ned.x, state.pos_ned.y);
        self.mixing |= agl_m >= self.opts.mix_after_agl_m;
        let draw: f64 = self.rng.random();
        // A takeover clearance of 0 means never: `near` (a surface distance) is negative inside
        // an obstacle's radius, e.g. under a canopy, and `near < 0` must not hand the frame over.
        let takeover = self.opts.takeover_clearance_m > 0.0 && near < self.opts.takeover_clearance_m;
        let expert = self.mixing && (draw < self.opts.beta || takeover);
        let index = self.rows.len();
        let rel = match self.opts.frames {
            FrameSource::Render => {
                let rel = format!("rgb/rgb_{index}.png");
                let png = encode_png(frame.rgb, frame.width, frame.height)
                    .map_err(|source| DatasetError::Image { path: self.opts.dir.join(&rel), source })?;
                put(&self.opts.dir, &rel, &png, &mut self.files)?;
                rel
            }
            FrameSource::Served => {
                let rel = format!("rgb/rgb_{index}.jpg");
                if frame.jpeg.is_empty() {
                    return Err(DatasetError::NotServed { path: self.opts.dir.join(&rel) });
                }
                put(&self.opts.dir, &rel, frame.jpeg, &mut self.files)?;
                rel
            }
        };
        let truck = world.truck_pose(task, t_s).center_ned;
        let rec = FrameRecord { index, t_s, tick: &tick, state };
        let mut row = log_row(&rec, &rel, &truck);
        row.pop(); // '\n'
        row.push_str(if expert { ",expert\n" } else { ",policy\n" });
        self.rows.push((t_s, row, rel, expert));
        Ok(expert.then(|| tick.setpoint.to_mavlink(FlightStack::time_boot_ms(t_s), sysid, COMPONENT_ID)))
    }

    /// Ends the episode with `outcome` at `end_s`: drops the frames just before a collision,
    /// writes `log.csv` and `meta.json` (with `episode_meta` merged in), returns the summary.
    pub fn finish(
        mut self,
        outcome: Option<Outcome>,
        end_s: f64,
        episode_meta: serde_json::Value,
    ) -> Result<ShadowEpisode, DatasetError> {
        let collision = matches!(outcome, Some(Outcome::Collision(_)));
        let keep_until = if collision { end_s - self.opts.drop_before_collision_s } else { f64::INFINITY };
        let mut dropped = 0usize;
        let mut kept: Vec<(f64, String, String, bool)> = Vec::with_capacity(self.rows.len());
        for r in self.rows.drain(..) {
            if r.0 < keep_until {
                kept.push(r);
            } else {
                dropped += 1;
                let p = self.opts.dir.join(&r.2);
                fs::remove_file(&p).map_err(io_err(&p))?;
                self.files.retain(|f| f.0 != r.2);
            }
        }
        let mut log = String::with_capacity(256 * (kept.len() + 1));
        log.push_str(&LOG_COLUMNS.join(","));
        log.push_str(",executed\n");
        for r in &kept {
            log.push_str(&r.1);
        }
        let dir = self.opts.dir.clone();
        put(&dir, "log.csv", log.as_bytes(), &mut self.files)?;
        let expert_frames = kept.iter().filter(|r| r.3).count();
        let outcome_s = outcome.map_or("stopped".to_string(), |o| o.to_string());
        let mut meta = serde_json::json!({
            "on_policy": true,
            "labels": "shadow expert",
            "outcome": outcome_s,
            // The labels are the expert's whatever the flight's outcome: the episode is usable.
            "success": outcome == Some(Outcome::Reached),
            "frames": kept.len(),
            "expert_frames": expert_frames,
            "dropped_before_collision": dropped,
            "duration_s": end_s,
            "camera_hz": CAMERA_HZ,
            "expert_seed": self.opts.seed,
            "collection": {
                "beta": self.opts.beta,
                "takeover_clearance_m": self.opts.takeover_clearance_m,
                "drop_before_collision_s": self.opts.drop_before_collision_s,
                "mix_after_agl_m": self.opts.mix_after_agl_m,
                "extra": self.opts.meta,
            },
            "expert": self.opts.settings,
        });
        // Recorded when not the default, so that a render-frame episode's files (and the
        // dataset id over them) stay what they were before the choice existed.
        if self.opts.frames != FrameSource::Render {
            meta["collection"]["frames"] = serde_json::json!(self.opts.frames);
        }
        if let (Some(m), serde_json::Value::Object(extra)) = (meta.as_object_mut(), episode_meta) {
            for (k, v) in extra {
                m.insert(k, v);
            }
        }
        let meta_path = dir.join("meta.json");
        let mut bytes = serde_json::to_vec_pretty(&meta).map_err(|source| DatasetError::Json { path: meta_path, source })?;
        bytes.push(b'\n');
        put(&dir, "meta.json", &bytes, &mut self.files)?;
        let _ = &self.rgb_dir;
        Ok(ShadowEpisode {
            dir,
            frames: kept.len(),
            expert_frames,
            dropped_frames: dropped,
            outcome: outcome_s,
            files: self.files,
        })
    }
}

/// Writes `manifest.json` for the episodes under `root` (each `dir` inside `root`): the dataset
/// id over every file (as [`super::dataset_id`]), the episodes with their outcomes, and
/// `collection` (what flew, how it was mixed). Returns the dataset id.
pub fn write_collection_manifest(
    root: &Path,
    episodes: &[ShadowEpisode],
    collection: serde_json::Value,
) -> Result<String, DatasetError> {
    let mut all = Vec::new();
    let mut list = Vec::new();
    for e in episodes {
        let rel_dir = e.dir.strip_prefix(root).map_err(|_| {
            DatasetError::Options(format!("{} is not inside {}", e.dir.display(), root.display()))
        })?;
        let rel_dir = rel_dir.to_string_lossy().replace('\\', "/");
        for (rel, hash, n) in &e.files {
            all.push((format!("{rel_dir}/{rel}"), hash.clone(), *n));
        }
        list.push(serde_json::json!({
            "dir": rel_dir, "frames": e.frames, "expert_frames": e.expert_frames,
            "dropped_frames": e.dropped_frames, "outcome": e.outcome,
        }));
    }
    let id = super::dataset_id(&all);
    let frames: usize = episodes.iter().map(|e| e.frames).sum();
    let manifest = serde_json::json!({
        "format": "gril-onpolicy/1",
        "dataset_id": id,
        "sha256": id,
        "columns": LOG_COLUMNS.iter().map(|s| s.to_string()).chain(["executed".to_string()]).collect::<Vec<_>>(),
        "episodes": list,
        "frames": frames,
        "files": all.len(),
        "bytes": all.iter().map(|f| f.2).sum::<u64>(),
        "collection": collection,
    });
    let p = root.join("manifest.json");
    let mut bytes = serde_json::to_vec_pretty(&manifest).map_err(|source| DatasetError::Json { path: p.clone(), source })?;
    bytes.push(b'\n');
    fs::write(&p, bytes).map_err(io_err(&p))?;
    Ok(id)
}
