//! `gril-sim clearance`: the expert's look-ahead clearances for every frame of a dataset, written
//! beside each episode's `log.csv` as `clearance.csv` (one row per log row, same order).
//!
//! The clearances are privileged state (free distance along each probe direction, from the
//! world's obstacles at the vehicle's height, [`clearance_fan`]): a training-only auxiliary
//! target (a 1-D depth profile) and a per-frame "near a tree" measure for weighting. They are
//! computed after the fact from the logged pose (`x`, `y`, `z` NED and `yaw`), so every dataset
//! ever collected in a world can be given them without flying again. The onboard model contract
//! does not change.
//!
//! `clearance.csv` columns: `clear_m_<deg>` for each probe, `<deg>` the direction relative to the
//! heading in whole degrees (+ = right), from `-fan_half_deg` to `+fan_half_deg` in
//! `fan_step_deg` steps (defaults -90..90 by 5: 37 columns). Each value is in metres, capped at
//! `fan_range_m` (20 m). A row whose pose does not parse is written as `nan` in every column.

use std::fs;
use std::path::{Path, PathBuf};

use nalgebra::Vector3;

use super::{io_err, DatasetError};
use crate::expert::brain::fan_from_obstacles;
use crate::expert::perception::{clearance_fan, PerceptionConfig};
use crate::world::World;

/// Name of the file written beside each `log.csv`.
pub const CLEARANCE_FILE: &str = "clearance.csv";

/// What one `clearance` run did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ClearanceSummary {
    /// Episodes (log.csv files) processed.
    pub episodes: usize,
    /// Rows written.
    pub rows: usize,
    /// Rows whose pose did not parse (written as NaN).
    pub bad_rows: usize,
    /// Episodes skipped because `clearance.csv` was already newer than `log.csv`.
    pub up_to_date: usize,
}

/// The header of `clearance.csv` for a perception config.
pub fn clearance_header(cfg: &PerceptionConfig) -> Vec<String> {
    fan_from_obstacles(&[], cfg.fan_half_deg, cfg.fan_step_deg, cfg.fan_range_m, cfg.inflate_m)
        .iter()
        .map(|r| format!("clear_m_{}", r.rel_rad.to_degrees().round() as i64))
        .collect()
}

/// Every episode directory (one holding a `log.csv`) under `root`, sorted.
pub fn episode_dirs(root: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        if dir.join("log.csv").is_file() {
            out.push(dir.clone());
        }
        for e in fs::read_dir(&dir).map_err(io_err(&dir))? {
            let e = e.map_err(io_err(&dir))?;
            let p = e.path();
            // Frame folders hold thousands of PNGs and never an episode: do not descend.
            if p.is_dir() && p.file_name().is_some_and(|n| n != "rgb") {
                stack.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// The clearance rows for one `log.csv` text: one `Vec` per data row (NaN where the pose does
/// not parse).
pub fn clearance_rows(world: &World, cfg: &PerceptionConfig, log_csv: &str, path: &Path) -> Result<Vec<Vec<f64>>, DatasetError> {
    let mut lines = log_csv.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').map(str::trim).collect();
    let col = |name: &str| {
        header.iter().position(|h| *h == name).ok_or_else(|| DatasetError::Log {
            path: path.to_path_buf(),
            line: 1,
            msg: format!("no `{name}` column (clearances need the pose: x, y, z, yaw)"),
        })
    };
    let (ix, iy, iz, iyaw) = (col("x")?, col("y")?, col("z")?, col("yaw")?);
    let width = clearance_header(cfg).len();
    let mut rows = Vec::new();
    for line in lines {
        if line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split(',').collect();
        let get = |i: usize| f.get(i).and_then(|v| v.trim().parse::<f64>().ok()).filter(|v| v.is_finite());
        match (get(ix), get(iy), get(iz), get(iyaw)) {
            (Some(x), Some(y), Some(z), Some(yaw)) => {
                rows.push(clearance_fan(world, cfg, &Vector3::new(x, y, z), yaw).iter().map(|r| r.clear_m).collect())
            }
            _ => rows.push(vec![f64::NAN; width]),
        }
    }
    Ok(rows)
}

/// Writes `clearance.csv` beside every `log.csv` under each root. With `force` false an episode
/// whose `clearance.csv` is newer than its `log.csv` is left as it is.
pub fn write_clearances(world: &World, cfg: &PerceptionConfig, roots: &[PathBuf], force: bool) -> Result<ClearanceSummary, DatasetError> {
    let header = clearance_header(cfg).join(",");
    let mut sum = ClearanceSummary::default();
    for root in roots {
        if !root.is_dir() {
            return Err(DatasetError::Options(format!("clearance: {} is not a directory", root.display())));
        }
        for dir in episode_dirs(root)? {
            let log_path = dir.join("log.csv");
            let out_path = dir.join(CLEARANCE_FILE);
            if !force && is_newer(&out_path, &log_path) {
                sum.up_to_date += 1;
                continue;
            }
            let text = fs::read_to_string(&log_path).map_err(io_err(&log_path))?;
            let rows = clearance_rows(world, cfg, &text, &log_path)?;
            let mut out = String::with_capacity(rows.len() * 200 + header.len() + 1);
            out.push_str(&header);
            out.push('\n');
            for r in &rows {
                if r.iter().any(|v| v.is_nan()) {
                    sum.bad_rows += 1;
                }
                let cells: Vec<String> = r.iter().map(|v| if v.is_nan() { "nan".into() } else { format!("{v:.3}") }).collect();
                out.push_str(&cells.join(","));
                out.push('\n');
            }
            // Written whole then renamed, so an interrupted run never leaves a short file.
            let tmp = dir.join(format!("{CLEARANCE_FILE}.tmp"));
            fs::write(&tmp, out).map_err(io_err(&tmp))?;
            fs::rename(&tmp, &out_path).map_err(io_err(&out_path))?;
            sum.episodes += 1;
            sum.rows += rows.len();
        }
    }
    Ok(sum)
}

fn is_newer(a: &Path, b: &Path) -> bool {
    match (fs::metadata(a).and_then(|m| m.modified()), fs::metadata(b).and_then(|m| m.modified())) {
        (Ok(ta), Ok(tb)) => ta >= tb,
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::expert::perception::perceive;
    use crate::render::{CameraConfig, Renderer};
    use crate::world::Task;
    use nalgebra::UnitQuaternion;
    use std::sync::Arc;

    #[test]
    fn the_fan_from_a_logged_pose_is_the_experts_fan() {
        let world = Arc::new(World::generate(7));
        let cfg = PerceptionConfig::default();
        let renderer = Renderer::new(world.clone(), CameraConfig::default());
        let mut checked_close = 0;
        for (i, t) in world.trees.iter().take(40).enumerate() {
            // 2.5 m beside a trunk at 3 m above its base, facing it from several headings.
            let yaw = i as f64 * 0.7;
            let pos = Vector3::new(t.north_m - 2.5 * yaw.cos(), t.east_m - 2.5 * yaw.sin(), -(t.base_height_m + 3.0));
            let att = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
            let p = perceive(&world, &renderer, &cfg, Task::Stationary, 0.0, &pos, &Vector3::zeros(), &att, false);
            let fan = clearance_fan(&world, &cfg, &pos, yaw);
            assert_eq!(fan.len(), p.perception.fan.len());
            for (a, b) in fan.iter().zip(&p.perception.fan) {
                assert_eq!(a.rel_rad, b.rel_rad);
                assert!((a.clear_m - b.clear_m).abs() < 1e-9, "tree {i}: {} vs {}", a.clear_m, b.clear_m);
            }
            if fan[fan.len() / 2].clear_m < 3.0 {
                checked_close += 1;
            }
        }
        assert!(checked_close > 10, "the poses must face nearby trunks ({checked_close})");
    }

    #[test]
    fn rows_follow_the_log_and_a_bad_pose_is_nan() {
        let world = World::generate(7);
        let cfg = PerceptionConfig::default();
        let t = &world.trees[0];
        let log = format!(
            "rgb_addr,x,y,z,yaw\nrgb/0.png,{},{},{},0\nrgb/1.png,{},{},oops,0\n\nrgb/2.png,0,0,-50,1\n",
            t.north_m - 3.0,
            t.east_m,
            -(t.base_height_m + 2.0),
            t.north_m,
            t.east_m
        );
        let rows = clearance_rows(&world, &cfg, &log, Path::new("log.csv")).unwrap();
        assert_eq!(rows.len(), 3);
        assert_eq!(rows[0].len(), clearance_header(&cfg).len());
        assert!(rows[0][rows[0].len() / 2] < 3.0, "facing the trunk 3 m away: {:?}", rows[0]);
        assert!(rows[1].iter().all(|v| v.is_nan()));
        let header = clearance_header(&cfg);
        assert_eq!(header.first().map(String::as_str), Some("clear_m_-90"));
        assert_eq!(header[18], "clear_m_0");
        assert_eq!(header.last().map(String::as_str), Some("clear_m_90"));
        let err = clearance_rows(&world, &cfg, "rgb_addr,x,y\n", Path::new("log.csv")).unwrap_err();
        assert!(err.to_string().contains("`z`"), "{err}");
    }
}
