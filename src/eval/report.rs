//! The report folder: `results.csv`, `table.md`, `trajectories_<task>.png`, `config.json`
//! and one trajectory CSV per rollout under `trajectories/`.

use std::fmt::Write as _;
use std::path::Path;

use gril_sim::world::{MapCanvas, Task, World};
use image::RgbImage;

use super::stats::rate_stats;
use super::{io_err, EvalError, EvalOptions, RolloutResult};

/// Columns of `results.csv`, in order. `hit`: what a collision hit, or the error text of an
/// `error` rollout; `time_to_reach_s` is empty unless reached; `trajectory`: the rollout's
/// trajectory CSV, relative to the report folder.
pub const CSV_HEADER: &str = "method,model,task,start,rollout,heading_rad,outcome,hit,time_to_reach_s,flight_time_s,duration_s,path_length_m,min_truck_distance_m,failsafe_transitions,pilot_exit,guard_trips,frames,wall_s,wind_mps,wind_from_deg,trajectory";

/// Distinct trajectory colours, one per model (cycled).
pub const PALETTE: [[u8; 3]; 8] = [
    [0, 200, 255],
    [255, 60, 40],
    [255, 255, 255],
    [150, 60, 255],
    [255, 150, 0],
    [0, 90, 255],
    [255, 0, 160],
    [0, 0, 0],
];

/// Size of the trajectory figures, px.
pub const MAP_PX: u32 = 800;

fn opt(v: Option<f64>, prec: usize) -> String {
    v.map_or(String::new(), |x| format!("{x:.prec$}"))
}

/// Quotes a CSV field when it needs it.
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn traj_name(o: &EvalOptions, r: &RolloutResult) -> String {
    format!("trajectories/{}.csv", super::rollout_file_stem(o, &r.spec))
}

fn write(path: &Path, text: &str) -> Result<(), EvalError> {
    std::fs::write(path, text).map_err(io_err(path))
}

/// Writes the whole report folder.
pub fn write_report(
    world: &World,
    o: &EvalOptions,
    results: &[RolloutResult],
    gaze_strips: &[String],
) -> Result<(), EvalError> {
    let dir = &o.out_dir;
    let tdir = dir.join("trajectories");
    std::fs::create_dir_all(&tdir).map_err(io_err(&tdir))?;
    let mut csv = String::from(CSV_HEADER);
    csv.push('\n');
    for r in results {
        let m = &o.models[r.spec.model];
        let hit = match &r.outcome {
            super::RolloutOutcome::Collision(h) => h.clone(),
            super::RolloutOutcome::Error(e) => e.clone(),
            _ => String::new(),
        };
        let tname = traj_name(o, r);
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{:.4},{},{},{},{},{:.2},{:.2},{:.3},{},{},{},{},{:.2},{},{},{}",
            csv_field(&m.label),
            csv_field(&m.path.display().to_string()),
            r.spec.task,
            r.spec.start,
            r.spec.rollout,
            r.heading_rad,
            r.outcome.as_str(),
            csv_field(&hit),
            opt(r.time_to_reach_s, 2),
            opt(r.flight_time_s, 2),
            r.duration_s,
            r.path_length_m,
            r.min_truck_distance_m,
            r.failsafe_transitions,
            csv_field(&r.pilot_exit),
            r.guard_trips,
            r.frames,
            r.wall_s,
            opt(r.wind.map(|w| w.speed_mps), 2),
            opt(r.wind.map(|w| w.from_deg), 1),
            tname
        );
        let mut t = String::from(
            "t_s,north_m,east_m,down_m,yaw_rad,truck_north_m,truck_east_m,truck_down_m\n",
        );
        for s in &r.trajectory {
            let _ = writeln!(
                t,
                "{:.2},{:.3},{:.3},{:.3},{:.4},{:.3},{:.3},{:.3}",
                s.t_s,
                s.pos_ned[0],
                s.pos_ned[1],
                s.pos_ned[2],
                s.yaw_rad,
                s.truck_ned[0],
                s.truck_ned[1],
                s.truck_ned[2]
            );
        }
        write(&dir.join(&tname), &t)?;
    }
    write(&dir.join("results.csv"), &csv)?;
    let mut table = table_markdown(o, results);
    if !gaze_strips.is_empty() {
        let _ = writeln!(
            table,
            "\n## Gaze\n\n`gaze_<model>.png`: frames of the expert's flight from {} start {} (stationary \
             task), expert gaze as a magenta ring, the model's predicted gaze on the same frames as a \
             cyan disc. `gaze_rollouts/`: the frames served to the pilot in each rollout from that \
             start at {:?} s after the first command (those it lived to), with the model's predicted \
             gaze (cyan; there is no human gaze in the model's own flight).\n",
            o.start_set, o.plot_start, o.rollout_gaze_times_s
        );
        for f in gaze_strips {
            let _ = writeln!(table, "![{f}]({f})\n");
        }
    }
    write(&dir.join("table.md"), &table)?;
    for &task in &o.tasks {
        let img = trajectory_figure(world, task, o, results);
        let p = dir.join(format!("trajectories_{task}.png"));
        img.save(&p).map_err(|source| EvalError::Image {
            path: p.clone(),
            source,
        })?;
    }
    let cfg = config_json(o, world);
    let text = serde_json::to_string_pretty(&cfg).unwrap_or_else(|_| "{}".into());
    write(&dir.join("config.json"), &text)?;
    Ok(())
}

/// `table.md`: the paper's Table 1 form (TCR and CR, %, mean ± SE over the starts) per method
/// and task, plus mean time to reach and the rollouts that failed to fly.
pub fn table_markdown(o: &EvalOptions, results: &[RolloutResult]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Closed-loop evaluation (lockstep SITL, world seed {})\n",
        o.world_seed
    );
    let _ = writeln!(
        s,
        "{} start(s) x {} rollout(s) per method and task, time limit {} s. TCR: task completion rate, \
         CR: collision rate, in %, mean ± standard error over the starts (per start the rate over its \
         rollouts; SE = sample std / sqrt(n_starts)).\n",
        o.starts.count(), o.rollouts, o.max_time_s
    );
    let _ = write!(s, "| Method |");
    for t in &o.tasks {
        let _ = write!(s, " {t} TCR (%) | {t} CR (%) |");
    }
    let _ = write!(s, "\n|---|");
    for _ in &o.tasks {
        let _ = write!(s, "---|---|");
    }
    s.push('\n');
    for (mi, m) in o.models.iter().enumerate() {
        let _ = write!(s, "| {} |", m.label);
        for &t in &o.tasks {
            let it = results
                .iter()
                .filter(|r| r.spec.model == mi && r.spec.task == t)
                .map(|r| (r.spec.start, &r.outcome));
            match rate_stats(it) {
                Some(st) => {
                    let _ = write!(
                        s,
                        " {:.1} ± {:.1} | {:.1} ± {:.1} |",
                        st.tcr_mean_pct, st.tcr_se_pct, st.cr_mean_pct, st.cr_se_pct
                    );
                }
                None => {
                    let _ = write!(s, " - | - |");
                }
            }
        }
        s.push('\n');
    }
    let _ = writeln!(s, "\n## Details\n");
    let _ = writeln!(s, "| Method | Task | Rollouts | Reached | Collisions | Timeouts | Aborted/errors | Mean time to reach (s) | Mean min truck distance (m) | Guard trips |");
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
    for (mi, m) in o.models.iter().enumerate() {
        for &t in &o.tasks {
            let rs: Vec<&RolloutResult> = results
                .iter()
                .filter(|r| r.spec.model == mi && r.spec.task == t)
                .collect();
            let count = |f: &dyn Fn(&RolloutResult) -> bool| rs.iter().filter(|r| f(r)).count();
            let reach: Vec<f64> = rs.iter().filter_map(|r| r.time_to_reach_s).collect();
            let mean_reach =
                (!reach.is_empty()).then(|| reach.iter().sum::<f64>() / reach.len() as f64);
            let mind =
                rs.iter().map(|r| r.min_truck_distance_m).sum::<f64>() / rs.len().max(1) as f64;
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {:.2} | {} |",
                m.label,
                t,
                rs.len(),
                count(&|r| r.outcome.is_reached()),
                count(&|r| r.outcome.is_collision()),
                count(&|r| matches!(r.outcome, super::RolloutOutcome::Timeout)),
                count(&|r| matches!(
                    r.outcome,
                    super::RolloutOutcome::Aborted | super::RolloutOutcome::Error(_)
                )),
                mean_reach.map_or("-".into(), |x| format!("{x:.2}")),
                mind,
                rs.iter().map(|r| r.guard_trips).sum::<u64>()
            );
        }
    }
    let _ = writeln!(s, "\n## Models\n");
    let _ = writeln!(
        s,
        "| Method | Trajectory colour | File | Quantization | sha256 |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|");
    for (mi, m) in o.models.iter().enumerate() {
        let c = PALETTE[mi % PALETTE.len()];
        let _ = writeln!(
            s,
            "| {} | #{:02x}{:02x}{:02x} | `{}` | {} | `{}` |",
            m.label,
            c[0],
            c[1],
            c[2],
            m.path.display(),
            m.quantization,
            m.sha256
        );
    }
    let _ = writeln!(s);
    for t in &o.tasks {
        let _ = writeln!(
            s,
            "![{t}: rollouts from {} start {}](trajectories_{t}.png)",
            o.start_set, o.plot_start
        );
    }
    s
}

/// The bird's-eye map of `task` with every rollout from `o.plot_start` drawn, one colour per
/// model, the start marked by a white ring and each rollout's end by a dot.
pub fn trajectory_figure(
    world: &World,
    task: Task,
    o: &EvalOptions,
    results: &[RolloutResult],
) -> RgbImage {
    let mut cv = MapCanvas::new(world, task, MAP_PX);
    for r in results
        .iter()
        .filter(|r| r.spec.task == task && r.spec.start == o.plot_start)
    {
        let c = PALETTE[r.spec.model % PALETTE.len()];
        let pts: Vec<(f64, f64)> = r
            .trajectory
            .iter()
            .map(|s| cv.to_px(s.pos_ned[0], s.pos_ned[1]))
            .collect();
        for w in pts.windows(2) {
            cv.line(w[0].0, w[0].1, w[1].0, w[1].1, 2.5, c);
        }
        if let Some(&(x, y)) = pts.last() {
            cv.disc(x, y, 4.0, c, None);
        }
    }
    if let Ok(s) = o.start_ref(o.plot_start).resolve(world).as_ref() {
        let (x, y) = cv.to_px(s.north_m, s.east_m);
        // The start: a white ring.
        for k in 0..64 {
            let a = k as f64 / 64.0 * std::f64::consts::TAU;
            let (px, py) = (x + 9.0 * a.cos(), y + 9.0 * a.sin());
            cv.line(px, py, px, py, 1.0, [255, 255, 255]);
        }
    }
    cv.into_image()
}

/// `config.json`: the command, models with sha256, seeds and settings.
pub fn config_json(o: &EvalOptions, world: &World) -> serde_json::Value {
    serde_json::json!({
        "command": o.command,
        "pilot_config": o.config_path.display().to_string(),
        "world_seed": o.world_seed,
        "world_generated_seed": world.seed,
        "tasks": o.tasks.iter().map(|t| t.to_string()).collect::<Vec<_>>(),
        "start_set": o.start_set,
        "heading_seed": o.heading_seed,
        "start_indices": o.starts.only(),
        "starts": o.start_list().into_iter().map(|i| {
            let s = o.start_ref(i).resolve(world).ok();
            let s = s.as_ref();
            serde_json::json!({
                "start": o.start_ref(i).to_string(),
                "north_m": s.map(|s| s.north_m),
                "east_m": s.map(|s| s.east_m),
                "heading_rad": s.map(|s| s.heading_rad),
            })
        }).collect::<Vec<_>>(),
        "rollouts_per_start": o.rollouts,
        "jobs": o.jobs,
        "max_time_s": o.max_time_s,
        "plot_start": o.plot_start,
        "wind_max_mps": o.wind_max_mps,
        "face_truck": o.face_truck,
        "camera_px": [o.camera.width_px, o.camera.height_px],
        "wind": "per rollout: steady wind, speed uniform in [0, wind_max_mps], direction uniform; seeded by (world seed, task, start, rollout), the same for every model",
        "flight_stack": match &o.ardupilot {
            None => serde_json::json!("builtin (gril-sim's ArduCopter-like stack, lockstep)"),
            Some(a) => serde_json::json!({
                "kind": "ArduCopter SITL through gril-sim's JSON physics backend (real time)",
                "sitl_dir": a.sitl_dir.display().to_string(),
                "boot_speedup": a.boot_speedup,
                "params": a.params.iter().map(|(k, v)| format!("{k}={v}")).collect::<Vec<_>>(),
            }),
        },
        "lockstep": o.ardupilot.is_none(),
        "determinism": "lockstep SITL (start hold, frames answered at their capture time, link repeats filtered): fixed world seed, start and heading; a rollout is reproducible bit for bit unless a lockstep guard trips (counted in results.csv); rollouts of a start differ by their seeded wind. int8 models give the same outputs on every x86_64 CPU (integer kernels with one arithmetic on every path, machine-independent tanh/sigmoid), so their rollouts repeat across machines; the float model's matmuls are tract's per-CPU kernels",
        "cpu": crate::bench::cpu_info(),
        "models": o.models.iter().map(|m| serde_json::json!({
            "label": m.label,
            "path": m.path.display().to_string(),
            "sha256": m.sha256,
            "method": m.method,
            "quantization": m.quantization,
        })).collect::<Vec<_>>(),
        "gril_pilot_version": env!("CARGO_PKG_VERSION"),
    })
}

/// Today's UTC date as `YYYY-MM-DD` (for the default report folder name).
pub fn utc_date() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let z = (secs / 86_400) as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}")
}

/// How fast a campaign flew: simulated episode time against wall and CPU time.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Throughput {
    /// Rollouts flown.
    pub rollouts: usize,
    /// Sum of the rollouts' episode durations (simulated s).
    pub simulated_s: f64,
    /// Camera frames the pilots processed.
    pub frames: u64,
    /// Wall time of the whole campaign (s).
    pub wall_s: f64,
    /// CPU time of this process over the campaign, all threads (s): the world, the camera
    /// server, the flight stack and the pilots all run in it.
    pub cpu_s: f64,
    /// Parallel rollouts.
    pub jobs: usize,
    /// Logical CPUs of the machine.
    pub cpus: usize,
}

impl Throughput {
    /// Sums `results`; `wall_s` and `cpu_s` are measured around the campaign by the caller.
    pub fn of(results: &[RolloutResult], wall_s: f64, cpu_s: f64, jobs: usize, cpus: usize) -> Self {
        Throughput {
            rollouts: results.len(),
            simulated_s: results.iter().map(|r| r.duration_s).sum(),
            frames: results.iter().map(|r| r.frames).sum(),
            wall_s,
            cpu_s,
            jobs,
            cpus,
        }
    }

    /// Simulated seconds per wall second.
    pub fn real_time_factor(&self) -> f64 {
        self.simulated_s / self.wall_s.max(1e-9)
    }

    /// Simulated seconds per wall second per core in use (`min(jobs, cpus)`): the figure that
    /// compares machines and job counts.
    pub fn per_core(&self) -> f64 {
        self.real_time_factor() / self.jobs.min(self.cpus).max(1) as f64
    }

    /// Simulated seconds per CPU second.
    pub fn per_cpu_s(&self) -> f64 {
        self.simulated_s / self.cpu_s.max(1e-9)
    }

    /// CPU milliseconds per processed frame (everything: render, encode, decode, inference...).
    pub fn cpu_ms_per_frame(&self) -> f64 {
        1e3 * self.cpu_s / (self.frames.max(1) as f64)
    }
}

impl std::fmt::Display for Throughput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "throughput: {} rollouts, {:.1} s simulated in {:.1} s wall on {} job(s) / {} CPU(s): {:.2}x real time, {:.2}x per core; {:.1} s CPU: {:.2}x real time per CPU second, {:.2} ms CPU per frame ({} frames)",
            self.rollouts,
            self.simulated_s,
            self.wall_s,
            self.jobs,
            self.cpus,
            self.real_time_factor(),
            self.per_core(),
            self.cpu_s,
            self.per_cpu_s(),
            self.cpu_ms_per_frame(),
            self.frames
        )
    }
}

/// CPU time of this process, all threads (s).
pub fn process_cpu_s() -> f64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::ProcessCPUTime);
    t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn throughput_factors() {
        let t = Throughput { rollouts: 4, simulated_s: 160.0, frames: 2400, wall_s: 20.0, cpu_s: 40.0, jobs: 2, cpus: 2 };
        assert!((t.real_time_factor() - 8.0).abs() < 1e-12);
        assert!((t.per_core() - 4.0).abs() < 1e-12);
        assert!((t.per_cpu_s() - 4.0).abs() < 1e-12);
        assert!((t.cpu_ms_per_frame() - 1e3 * 40.0 / 2400.0).abs() < 1e-12);
        // More jobs than cores: per core counts the cores.
        let t4 = Throughput { jobs: 4, ..t };
        assert!((t4.per_core() - 4.0).abs() < 1e-12);
        let s = t.to_string();
        assert!(s.contains("8.00x real time") && s.contains("4.00x per core"), "{s}");
        // Degenerate inputs stay finite.
        let z = Throughput { rollouts: 0, simulated_s: 0.0, frames: 0, wall_s: 0.0, cpu_s: 0.0, jobs: 0, cpus: 0 };
        assert!(z.real_time_factor().is_finite() && z.per_core().is_finite() && z.cpu_ms_per_frame().is_finite());
    }

    #[test]
    fn process_cpu_time_counts_work() {
        let c0 = process_cpu_s();
        let mut x = 0u64;
        let t = std::time::Instant::now();
        while t.elapsed().as_secs_f64() < 0.05 {
            x = x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
        }
        std::hint::black_box(x);
        let used = process_cpu_s() - c0;
        assert!(used > 0.01, "{used}");
    }
}
