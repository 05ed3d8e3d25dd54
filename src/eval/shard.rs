//! One evaluation plan split over processes or machines (a campaign): `gril-pilot eval
//! --rollout-index I,J` flies only those rollouts of the plan and writes one record per rollout
//! (`rollouts/<stem>.json`, with its kept frames as `rollouts/<stem>.snap<k>.png`) instead of the
//! report; `gril-pilot eval --assemble` reads the records of the whole plan back and writes the
//! report folder with the same code as a local run ([`super::finish_eval`]), so `results.csv`,
//! `table.md` and the figures do not depend on where the rollouts were flown.
//!
//! A record carries the campaign's key ([`campaign_key`]: a hash of everything that decides a
//! rollout's flight: the config file's bytes, the models and their hashes, seeds, starts, wind,
//! limits, the collection's settings), its plan index and its spec. Assembly refuses a record
//! whose key or spec is not this plan's, and names the rollouts that have no record, so records
//! from another campaign or a partial campaign never reach a table.
//!
//! This module owns the record format; it never flies (the flying is [`super::fly_plan`]).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use gril_sim::dataset::shadow::ShadowEpisode;
use gril_sim::episode::TrajectorySample;
use gril_sim::server::{Snapshot, Wind};

use super::{io_err, rollout_file_stem, EvalError, EvalOptions, RolloutOutcome, RolloutResult, RolloutSpec};

/// `format` of a rollout record.
pub const RECORD_FORMAT: &str = "gril-rollout/1";

/// The folder of the records inside a report folder.
pub const RECORDS_DIR: &str = "rollouts";

/// A kept frame's place in a record (the pixels are the PNG next to it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SnapshotRef {
    /// Episode time, s.
    pub t_s: f64,
    /// Time since the vehicle was first commanded, s.
    pub since_command_s: f64,
    /// The PNG file, relative to the records folder.
    pub png: String,
}

/// One flown rollout as a file: everything [`RolloutResult`] holds, the frames as PNG files.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutRecord {
    /// [`RECORD_FORMAT`].
    pub format: String,
    /// [`campaign_key`] of the plan that flew it.
    pub key: String,
    /// Index in [`super::rollout_plan`].
    pub index: usize,
    /// [`rollout_file_stem`].
    pub stem: String,
    /// Spec: model index, its sha256, task, start, rollout.
    pub model: usize,
    pub model_sha256: String,
    pub task: String,
    pub start: usize,
    pub rollout: usize,
    /// [`RolloutOutcome::as_str`] and its text (what was hit, or the error).
    pub outcome: String,
    pub outcome_detail: String,
    pub heading_rad: f64,
    pub time_to_reach_s: Option<f64>,
    pub flight_time_s: Option<f64>,
    pub duration_s: f64,
    pub path_length_m: f64,
    /// `None` when not finite (never near the truck's track).
    pub min_truck_distance_m: Option<f64>,
    pub failsafe_transitions: u64,
    pub pilot_exit: String,
    pub guard_trips: u64,
    pub frames: u64,
    pub wall_s: f64,
    /// (speed m/s, from deg).
    pub wind: Option<(f64, f64)>,
    pub trajectory: Vec<TrajectorySample>,
    pub snapshots: Vec<SnapshotRef>,
    /// The shadow-labelled episode; its `dir` relative to the collection's root.
    pub shadow: Option<ShadowEpisode>,
}

/// The hash that identifies a plan: every option that decides how a rollout flies (and which
/// rollouts there are), with the bytes of the pilot config file. Not in it: the report folder,
/// `jobs`, progress and the command line.
pub fn campaign_key(o: &EvalOptions, config_bytes: &[u8]) -> String {
    let collect = o.collect.as_ref().map(|c| {
        let mut k = serde_json::json!({
            "beta": c.beta, "takeover_clearance_m": c.takeover_clearance_m,
            "drop_before_collision_s": c.drop_before_collision_s, "search_rule": c.search_rule,
            "settings": c.settings, "meta": c.meta,
        });
        // Only when not the default: the keys of render-frame campaigns stay as they were.
        if c.frames != gril_sim::dataset::shadow::FrameSource::Render {
            k["frames"] = serde_json::json!(c.frames);
        }
        k
    });
    let mut what = serde_json::json!({
        "format": RECORD_FORMAT,
        "config_sha256": super::sha256_hex(config_bytes),
        "models": o.models.iter().map(|m| serde_json::json!([m.path.display().to_string(), m.sha256, m.label, m.expert])).collect::<Vec<_>>(),
        "tasks": o.tasks.iter().map(|t| t.to_string()).collect::<Vec<_>>(),
        "starts": o.starts.count(), "start_set": o.start_set, "heading_seed": o.heading_seed,
        "rollouts": o.rollouts, "world_seed": o.world_seed, "max_time_s": o.max_time_s,
        "plot_start": o.plot_start, "wind_max_mps": o.wind_max_mps,
        "rollout_gaze_times_s": o.rollout_gaze_times_s, "face_truck": o.face_truck,
        "fc": o.ardupilot.as_ref().map(|a| serde_json::json!({"params": a.params})),
        "collect": collect,
    });
    // Only a subset plan names its starts (the records of full plans keep their hash).
    if let Some(v) = o.starts.only() {
        what["start_indices"] = serde_json::json!(v);
    }
    let mut h = Sha256::new();
    h.update(what.to_string().as_bytes());
    format!("{:x}", h.finalize())
}

fn record_path(o: &EvalOptions, spec: &RolloutSpec) -> PathBuf {
    o.out_dir.join(RECORDS_DIR).join(format!("{}.json", rollout_file_stem(o, spec)))
}

fn json_err(path: &Path, e: impl std::fmt::Display) -> EvalError {
    EvalError::BadOptions(format!("{}: {e}", path.display()))
}

/// Writes `r` (plan index `index`) as `rollouts/<stem>.json` and its kept frames as PNGs under
/// `o.out_dir`. The JSON is written last, through a temporary name, so a record that exists is
/// whole.
pub fn write_record(o: &EvalOptions, key: &str, index: usize, r: &RolloutResult) -> Result<PathBuf, EvalError> {
    let dir = o.out_dir.join(RECORDS_DIR);
    std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
    let stem = rollout_file_stem(o, &r.spec);
    let mut snapshots = Vec::with_capacity(r.snapshots.len());
    for (k, s) in r.snapshots.iter().enumerate() {
        let png = format!("{stem}.snap{k}.png");
        let p = dir.join(&png);
        let img = image::RgbImage::from_raw(s.width, s.height, s.rgb.clone())
            .ok_or_else(|| json_err(&p, format!("snapshot {}x{} with {} bytes", s.width, s.height, s.rgb.len())))?;
        img.save(&p).map_err(|source| EvalError::Image { path: p.clone(), source })?;
        snapshots.push(SnapshotRef { t_s: s.t_s, since_command_s: s.since_command_s, png });
    }
    let shadow = match (&r.shadow, &o.collect) {
        (Some(e), Some(c)) => {
            let rel = e.dir.strip_prefix(&c.out_dir).map_err(|_| {
                json_err(&e.dir, format!("not inside the collection {}", c.out_dir.display()))
            })?;
            Some(ShadowEpisode { dir: rel.to_path_buf(), ..e.clone() })
        }
        _ => None,
    };
    let (outcome_detail, min_truck) = (
        match &r.outcome {
            RolloutOutcome::Collision(s) | RolloutOutcome::Error(s) => s.clone(),
            _ => String::new(),
        },
        r.min_truck_distance_m.is_finite().then_some(r.min_truck_distance_m),
    );
    let rec = RolloutRecord {
        format: RECORD_FORMAT.into(),
        key: key.into(),
        index,
        stem: stem.clone(),
        model: r.spec.model,
        model_sha256: o.models[r.spec.model].sha256.clone(),
        task: r.spec.task.to_string(),
        start: r.spec.start,
        rollout: r.spec.rollout,
        outcome: r.outcome.as_str().into(),
        outcome_detail,
        heading_rad: r.heading_rad,
        time_to_reach_s: r.time_to_reach_s,
        flight_time_s: r.flight_time_s,
        duration_s: r.duration_s,
        path_length_m: r.path_length_m,
        min_truck_distance_m: min_truck,
        failsafe_transitions: r.failsafe_transitions,
        pilot_exit: r.pilot_exit.clone(),
        guard_trips: r.guard_trips,
        frames: r.frames,
        wall_s: r.wall_s,
        wind: r.wind.map(|w| (w.speed_mps, w.from_deg)),
        trajectory: r.trajectory.clone(),
        snapshots,
        shadow,
    };
    let p = record_path(o, &r.spec);
    let tmp = p.with_extension("json.part");
    let mut bytes = serde_json::to_vec(&rec).map_err(|e| json_err(&p, e))?;
    bytes.push(b'\n');
    std::fs::write(&tmp, bytes).map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, &p).map_err(io_err(&p))?;
    Ok(p)
}

fn outcome_of(rec: &RolloutRecord) -> Option<RolloutOutcome> {
    Some(match rec.outcome.as_str() {
        "reached" => RolloutOutcome::Reached,
        "collision" => RolloutOutcome::Collision(rec.outcome_detail.clone()),
        "timeout" => RolloutOutcome::Timeout,
        "aborted" => RolloutOutcome::Aborted,
        "error" => RolloutOutcome::Error(rec.outcome_detail.clone()),
        _ => return None,
    })
}

/// Reads the record of `spec` (plan index `index`) back into a [`RolloutResult`], checking
/// that it belongs to this plan (`key`, index and spec). `Ok(None)`: there is no record.
pub fn read_record(o: &EvalOptions, key: &str, index: usize, spec: &RolloutSpec) -> Result<Option<RolloutResult>, EvalError> {
    let p = record_path(o, spec);
    let bytes = match std::fs::read(&p) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(io_err(&p)(e)),
    };
    let rec: RolloutRecord = serde_json::from_slice(&bytes).map_err(|e| json_err(&p, e))?;
    if rec.format != RECORD_FORMAT {
        return Err(json_err(&p, format!("format {:?}, expected {RECORD_FORMAT:?}", rec.format)));
    }
    if rec.key != key {
        return Err(json_err(&p, format!("flown by another plan (key {}, this plan's {key}): other options, models or config", rec.key)));
    }
    let same = rec.index == index
        && rec.model == spec.model
        && rec.model_sha256 == o.models[spec.model].sha256
        && rec.task == spec.task.to_string()
        && rec.start == spec.start
        && rec.rollout == spec.rollout;
    if !same {
        return Err(json_err(&p, format!("its rollout (index {}, model {}, {} start {} rollout {}) is not this plan's #{index}", rec.index, rec.model, rec.task, rec.start, rec.rollout)));
    }
    let outcome = outcome_of(&rec).ok_or_else(|| json_err(&p, format!("unknown outcome {:?}", rec.outcome)))?;
    let dir = o.out_dir.join(RECORDS_DIR);
    let mut snapshots = Vec::with_capacity(rec.snapshots.len());
    for s in &rec.snapshots {
        let png = dir.join(&s.png);
        let img = image::open(&png).map_err(|source| EvalError::Image { path: png.clone(), source })?.to_rgb8();
        snapshots.push(Snapshot { t_s: s.t_s, since_command_s: s.since_command_s, width: img.width(), height: img.height(), rgb: img.into_raw() });
    }
    let shadow = match (rec.shadow, &o.collect) {
        (Some(e), Some(c)) => Some(ShadowEpisode { dir: c.out_dir.join(&e.dir), ..e }),
        (Some(_), None) => return Err(json_err(&p, "holds a collected episode but this plan collects nothing (--collect)")),
        (None, Some(_)) if !o.models[spec.model].expert => {
            return Err(json_err(&p, "holds no collected episode but this plan collects (--collect)"))
        }
        _ => None,
    };
    Ok(Some(RolloutResult {
        spec: spec.clone(),
        outcome,
        heading_rad: rec.heading_rad,
        time_to_reach_s: rec.time_to_reach_s,
        flight_time_s: rec.flight_time_s,
        duration_s: rec.duration_s,
        path_length_m: rec.path_length_m,
        min_truck_distance_m: rec.min_truck_distance_m.unwrap_or(f64::INFINITY),
        failsafe_transitions: rec.failsafe_transitions,
        pilot_exit: rec.pilot_exit,
        guard_trips: rec.guard_trips,
        frames: rec.frames,
        wall_s: rec.wall_s,
        trajectory: rec.trajectory,
        wind: rec.wind.map(|(speed_mps, from_deg)| Wind { speed_mps, from_deg }),
        snapshots,
        shadow,
    }))
}

/// Reads the records of the whole plan, in plan order. Rollouts without a record are named
/// (the first few, and how many) in the error.
pub fn read_plan(o: &EvalOptions, key: &str, plan: &[RolloutSpec]) -> Result<Vec<RolloutResult>, EvalError> {
    let mut out = Vec::with_capacity(plan.len());
    let mut missing = Vec::new();
    for (i, spec) in plan.iter().enumerate() {
        match read_record(o, key, i, spec)? {
            Some(r) => out.push(r),
            None => missing.push(format!("#{i} {}", rollout_file_stem(o, spec))),
        }
    }
    if !missing.is_empty() {
        return Err(EvalError::BadOptions(format!(
            "{} of {} rollouts have no record in {}: {}{}",
            missing.len(),
            plan.len(),
            o.out_dir.join(RECORDS_DIR).display(),
            missing.iter().take(5).cloned().collect::<Vec<_>>().join(", "),
            if missing.len() > 5 { ", ..." } else { "" }
        )));
    }
    Ok(out)
}
