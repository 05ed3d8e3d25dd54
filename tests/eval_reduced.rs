//! Reduced closed-loop evaluation through the real `gril-pilot eval` binary (one test model,
//! 2 starts x 1 rollout, 10 s episodes), and the Table 1 arithmetic and outcome
//! classification on scripted episode reports.
#![cfg(feature = "sitl")]

use std::path::{Path, PathBuf};
use std::process::Command;

use gril_pilot::eval::{classify, mean_se, rate_stats, time_to_reach_s, RolloutOutcome};
use gril_pilot::policy::testmodel::{build_test_model, TestModelSpec};
use gril_pilot::policy::{sha256_hex, Method};
use gril_sim::episode::TrajectorySample;
use gril_sim::server::EpisodeReport;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// `gril-pilot eval --models MODEL` from the repository root, warnings only; the caller adds
/// the rest of the command line.
fn eval_command(model: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_gril-pilot"));
    c.current_dir(root()).env("RUST_LOG", "warn").args(["eval", "--models"]).arg(model);
    c
}

fn report(outcome: &str, hit: Option<&str>, flight_time_s: Option<f64>) -> EpisodeReport {
    EpisodeReport {
        task: "stationary".into(),
        start: "eval:0".into(),
        heading_rad: 0.3,
        outcome: outcome.into(),
        hit: hit.map(str::to_string),
        duration_s: 20.0,
        flight_time_s,
        path_length_m: 40.0,
        min_truck_distance_m: 4.0,
        trajectory: vec![TrajectorySample {
            t_s: 0.0,
            pos_ned: [0.0; 3],
            yaw_rad: 0.0,
            truck_ned: [10.0, 0.0, 0.0],
        }],
    }
}

#[test]
fn outcome_classification_of_scripted_reports() {
    assert_eq!(
        classify(&report("reached", None, Some(12.5))),
        RolloutOutcome::Reached
    );
    assert_eq!(
        time_to_reach_s(&report("reached", None, Some(12.5))),
        Some(12.5)
    );
    assert_eq!(
        classify(&report("collision", Some("tree"), Some(3.0))),
        RolloutOutcome::Collision("tree".into())
    );
    assert_eq!(
        classify(&report("collision", None, Some(3.0))),
        RolloutOutcome::Collision("unknown".into())
    );
    assert_eq!(
        time_to_reach_s(&report("collision", Some("tree"), Some(3.0))),
        None
    );
    assert_eq!(
        classify(&report("timeout", None, Some(60.0))),
        RolloutOutcome::Timeout
    );
    assert_eq!(time_to_reach_s(&report("timeout", None, Some(60.0))), None);
    // Stopped before an outcome, or an unknown word: never a success, never a collision.
    for w in ["none", "", "REACHED", "bogus"] {
        let o = classify(&report(w, None, None));
        assert_eq!(o, RolloutOutcome::Aborted, "{w:?}");
        assert!(!o.is_reached() && !o.is_collision());
    }
    assert!(RolloutOutcome::Collision("rock".into()).is_collision());
    assert!(!RolloutOutcome::Error("x".into()).is_reached());
}

#[test]
fn mean_and_standard_error_over_starts() {
    assert_eq!(mean_se(&[]), None);
    assert_eq!(mean_se(&[40.0]), Some((40.0, 0.0)));
    let (m, se) = mean_se(&[100.0, 0.0]).unwrap();
    assert!(
        (m - 50.0).abs() < 1e-12 && (se - 50.0).abs() < 1e-12,
        "{m} {se}"
    );
    let (m, se) = mean_se(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]).unwrap();
    // sample std = sqrt(32/7)
    assert!((m - 5.0).abs() < 1e-12);
    assert!(
        (se - (32.0f64 / 7.0).sqrt() / 8f64.sqrt()).abs() < 1e-12,
        "{se}"
    );
}

#[test]
fn rates_are_per_start_then_averaged() {
    use RolloutOutcome::*;
    let col = Collision("tree".into());
    // start 0: 1 of 2 reached, 1 collision; start 1: 0 of 2 reached, 0 collisions;
    // start 2: 4 of 4 reached (unequal rollout counts weigh starts equally).
    let v: Vec<(usize, RolloutOutcome)> = vec![
        (0, Reached),
        (0, col.clone()),
        (1, Timeout),
        (1, Aborted),
        (2, Reached),
        (2, Reached),
        (2, Reached),
        (2, Reached),
    ];
    let s = rate_stats(v.iter().map(|(s, o)| (*s, o))).unwrap();
    assert_eq!((s.n_starts, s.n_rollouts), (3, 8));
    assert!((s.tcr_mean_pct - 50.0).abs() < 1e-9, "{s:?}");
    assert!((s.tcr_se_pct - 50.0 / 3f64.sqrt()).abs() < 1e-9, "{s:?}");
    let cr_mean = 50.0 / 3.0;
    assert!((s.cr_mean_pct - cr_mean).abs() < 1e-9, "{s:?}");
    let cr_std = (((50.0 - cr_mean).powi(2) + 2.0 * cr_mean.powi(2)) / 2.0f64).sqrt();
    assert!((s.cr_se_pct - cr_std / 3f64.sqrt()).abs() < 1e-9, "{s:?}");
    assert!(rate_stats(std::iter::empty()).is_none());
}

/// Splits one CSV line (double-quoted fields may hold commas).
fn split_csv(line: &str) -> Vec<String> {
    let (mut out, mut cur, mut q) = (Vec::new(), String::new(), false);
    let mut it = line.chars().peekable();
    while let Some(c) = it.next() {
        match (c, q) {
            ('"', true) if it.peek() == Some(&'"') => {
                cur.push('"');
                it.next();
            }
            ('"', _) => q = !q,
            (',', false) => out.push(std::mem::take(&mut cur)),
            _ => cur.push(c),
        }
    }
    out.push(cur);
    out
}

fn write_model(dir: &Path) -> (PathBuf, String) {
    std::fs::create_dir_all(dir).unwrap();
    // Constant sticks: pitch forward (about 4 deg nose down), hold altitude.
    let spec = TestModelSpec::constant_action(Method::Gril, 32, 32, [0.0, 0.2027, 0.0, 0.0]);
    let bytes = build_test_model(&spec);
    let sha = sha256_hex(&bytes);
    let path = dir.join("test_gril.onnx");
    std::fs::write(&path, &bytes).unwrap();
    // A model card, as models/MODELS.md: the pilot verifies the hash from it.
    std::fs::write(
        dir.join("MODELS.md"),
        format!("| test_gril.onnx | {sha} |\n"),
    )
    .unwrap();
    (path, sha)
}

#[test]
fn reduced_evaluation_writes_consistent_report() {
    let base = root().join("target/eval_test");
    let _ = std::fs::remove_dir_all(&base);
    let (model, sha) = write_model(&base.join("models"));
    let out = base.join("report");
    let o = Command::new(env!("CARGO_BIN_EXE_gril-pilot"))
        .current_dir(root())
        .env("RUST_LOG", "warn")
        .args(["eval", "--expert", "--models"])
        .arg(&model)
        .args([
            "--task",
            "stationary",
            "--starts",
            "2",
            "--rollouts",
            "1",
            "--jobs",
            "2",
            "--max-time-s",
            "10",
            "--out",
        ])
        .arg(&out)
        .output()
        .expect("run gril-pilot eval");
    let text = format!(
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "eval failed:\n{text}");
    assert!(!text.contains("panicked"), "{text}");

    for f in [
        "results.csv",
        "table.md",
        "trajectories_stationary.png",
        "config.json",
        "gaze_test_gril.png",
    ] {
        assert!(out.join(f).is_file(), "{f} missing\n{text}");
    }
    // Figure: the map at its size, decodable.
    let img = image::open(out.join("trajectories_stationary.png")).unwrap();
    assert_eq!((img.width(), img.height()), (800, 800));
    // Gaze strip: six 224 px frames side by side (4 px gaps), with the expert's magenta ring
    // and the model's cyan disc drawn on them.
    let strip = image::open(out.join("gaze_test_gril.png")).unwrap().to_rgb8();
    assert_eq!((strip.width(), strip.height()), (6 * 228 - 4, 224));
    let has = |c: [u8; 3]| strip.pixels().any(|p| p.0 == c);
    assert!(has([0, 255, 255]), "no predicted-gaze (cyan) pixels");
    assert!(has([255, 0, 255]), "no expert-gaze (magenta) pixels");
    // The plotted start's rollout keeps the frames served at 2, 6, 12, 20 s after the first
    // command (those it lived to) with the predicted gaze; start 1 keeps none. They are the
    // served frames: the SITL camera's default 112 px (the strip above renders the
    // demonstrations' 224 px camera).
    let rg = out.join("gaze_rollouts/m0_test_gril_stationary_s0_r0.png");
    let rs = image::open(&rg).unwrap_or_else(|e| panic!("{}: {e}", rg.display())).to_rgb8();
    assert!(
        (1..=4).any(|k| rs.width() == k * 116 - 4) && rs.height() == 112,
        "{}x{}",
        rs.width(),
        rs.height()
    );
    assert!(rs.pixels().any(|p| p.0 == [0, 255, 255]), "no predicted gaze drawn");
    assert!(!out.join("gaze_rollouts/m0_test_gril_stationary_s1_r0.png").exists());

    // results.csv: header + one row per rollout, plausible values.
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    let mut lines = csv.lines();
    let header = split_csv(lines.next().unwrap());
    let col = |n: &str| {
        header
            .iter()
            .position(|h| h == n)
            .unwrap_or_else(|| panic!("column {n}"))
    };
    let all: Vec<Vec<String>> = lines.map(split_csv).collect();
    assert_eq!(all.len(), 4, "{csv}");
    let (rows, expert): (Vec<Vec<String>>, Vec<Vec<String>>) =
        all.into_iter().partition(|r| r[col("method")] != "expert");
    assert_eq!((rows.len(), expert.len()), (2, 2), "{csv}");
    // The expert flies the same starts in the same wind (seeded per start and rollout).
    for (m, e) in rows.iter().zip(&expert) {
        assert_eq!(m[col("start")], e[col("start")]);
        assert_eq!(m[col("wind_mps")], e[col("wind_mps")]);
        assert_eq!(m[col("wind_from_deg")], e[col("wind_from_deg")]);
        let w: f64 = m[col("wind_mps")].parse().unwrap();
        assert!((0.0..=1.0).contains(&w), "wind {w}");
        assert!(
            ["reached", "collision", "timeout"].contains(&e[col("outcome")].as_str()),
            "{e:?}"
        );
    }
    assert_ne!(rows[0][col("wind_from_deg")], rows[1][col("wind_from_deg")]);
    let mut starts: Vec<usize> = Vec::new();
    let mut outcomes = Vec::new();
    for r in &rows {
        assert_eq!(r.len(), header.len(), "{r:?}");
        assert_eq!(r[col("method")], "gril");
        assert_eq!(r[col("task")], "stationary");
        let oc = r[col("outcome")].clone();
        assert!(
            ["reached", "collision", "timeout"].contains(&oc.as_str()),
            "rollout not flown: {r:?}\n{text}"
        );
        let dur: f64 = r[col("duration_s")].parse().unwrap();
        assert!(dur > 0.0 && dur <= 10.0 + 0.2, "duration {dur}");
        let path_m: f64 = r[col("path_length_m")].parse().unwrap();
        assert!(path_m > 1.0, "the forward model should move: {path_m} m");
        let dmin: f64 = r[col("min_truck_distance_m")].parse().unwrap();
        assert!(dmin.is_finite() && dmin >= 0.0);
        assert_eq!(r[col("time_to_reach_s")].is_empty(), oc != "reached");
        let traj = std::fs::read_to_string(out.join(&r[col("trajectory")])).unwrap();
        assert!(
            traj.lines().count() > 10,
            "trajectory {}",
            r[col("trajectory")]
        );
        starts.push(r[col("start")].parse().unwrap());
        outcomes.push(oc);
    }
    starts.sort();
    assert_eq!(starts, vec![0, 1]);

    // table.md: the Table 1 cell recomputed from results.csv (1 rollout per start).
    let tcr: Vec<f64> = outcomes
        .iter()
        .map(|o| if o == "reached" { 100.0 } else { 0.0 })
        .collect();
    let cr: Vec<f64> = outcomes
        .iter()
        .map(|o| if o == "collision" { 100.0 } else { 0.0 })
        .collect();
    let (tm, ts) = mean_se(&tcr).unwrap();
    let (cm, cs) = mean_se(&cr).unwrap();
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    let row = format!("| gril | {tm:.1} ± {ts:.1} | {cm:.1} ± {cs:.1} |");
    assert!(table.contains(&row), "expected {row} in\n{table}");
    assert!(table.contains("| expert |"), "{table}");
    assert!(table.contains("](gaze_test_gril.png)"), "{table}");
    assert!(
        table.contains("](gaze_rollouts/m0_test_gril_stationary_s0_r0.png)"),
        "{table}"
    );

    // config.json: model hash, seed, plan.
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).unwrap()).unwrap();
    assert_eq!(cfg["models"][0]["sha256"], sha.as_str());
    assert_eq!(cfg["world_seed"], 7);
    assert_eq!(cfg["rollouts_per_start"], 1);
    assert_eq!(cfg["starts"].as_array().map(Vec::len), Some(2));
    assert!(cfg["command"]
        .as_array()
        .is_some_and(|c| c.iter().any(|a| a == "eval")));
}

/// On-policy collection (DAgger) through the pilot's real code path: the constant test model
/// flies 2 training starts in lockstep, the shadow expert labels every frame. The dataset is in
/// the reference layout, its labels are the expert's (they vary; the model's sticks are
/// constant), with `beta = 1` every executed command is the expert's, and a second collection
/// of the same flights gives the same dataset id (deterministic).
#[test]
fn on_policy_collection_writes_the_shadow_experts_labels() {
    let base = root().join("target/collect_test");
    let _ = std::fs::remove_dir_all(&base);
    let (model, _) = write_model(&base.join("models"));
    let collect = |name: &str, beta: &str| -> (PathBuf, String) {
        let data = base.join(name);
        let o = eval_command(&model)
            .args(["--task", "stationary", "--start-set", "train", "--starts", "2", "--rollouts", "1"])
            .args(["--heading-seed", "3", "--jobs", "2", "--max-time-s", "8", "--no-gaze-strips"])
            .args(["--beta", beta, "--collect-note", "test round 0", "--out"])
            .arg(base.join(format!("{name}_report")))
            .arg("--collect")
            .arg(&data)
            .output()
            .expect("run gril-pilot eval --collect");
        let text = format!("{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
        assert!(o.status.success() && !text.contains("panicked"), "collect failed:\n{text}");
        (data, text)
    };
    let (data, text) = collect("policy", "0");
    let man: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(data.join("manifest.json")).unwrap()).unwrap();
    let eps = man["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), 2, "{man}");
    let mut labels = Vec::new();
    for e in eps {
        let dir = data.join(e["dir"].as_str().unwrap());
        assert!(dir.starts_with(data.join("stationary_l0")) || dir.starts_with(data.join("stationary_l1")), "{dir:?}");
        let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).unwrap()).unwrap();
        assert_eq!(meta["on_policy"], true);
        assert_eq!(meta["collection"]["extra"]["info"]["note"], "test round 0");
        let log = std::fs::read_to_string(dir.join("log.csv")).unwrap();
        let mut lines = log.lines();
        let header = split_csv(lines.next().unwrap());
        assert_eq!(&header[..7], ["rgb_addr", "gaze_x", "gaze_y", "act_roll", "act_pitch", "act_yaw", "act_throttle"]);
        assert_eq!(header.last().map(String::as_str), Some("executed"));
        let rows: Vec<Vec<String>> = lines.map(split_csv).collect();
        assert!(rows.len() > 30, "{} frames\n{text}", rows.len());
        assert_eq!(rows.len() as u64, e["frames"].as_u64().unwrap());
        for r in &rows {
            assert!(dir.join(&r[0]).is_file(), "{}", r[0]);
            assert_eq!(r.last().map(String::as_str), Some("policy"), "beta 0: the model flies");
            labels.push([r[3].parse::<f64>().unwrap(), r[4].parse().unwrap(), r[5].parse().unwrap(), r[6].parse().unwrap()]);
        }
    }
    // The model always says (0, 0.2027, 0, 0); the labels are the expert's: they take off,
    // turn, and differ from the model's sticks.
    let distinct = labels.iter().filter(|a| (a[1] - 0.2027).abs() > 0.02 || a[2].abs() > 0.02 || a[3].abs() > 0.02).count();
    assert!(distinct * 2 > labels.len(), "{distinct} of {} labels differ from the model's constant sticks", labels.len());
    assert!(labels.iter().any(|a| a[3] > 0.2), "take-off climb labelled");

    // beta = 1: the expert flies every frame; the same flights again give the same data.
    let (d1, _) = collect("expert_a", "1");
    let (d2, _) = collect("expert_b", "1");
    let m1: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d1.join("manifest.json")).unwrap()).unwrap();
    let m2: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d2.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m1["dataset_id"], m2["dataset_id"], "lockstep collection is deterministic");
    // The pilot's own take-off is never taken over; from there on the expert flies every frame.
    for e in m1["episodes"].as_array().unwrap() {
        let log = std::fs::read_to_string(d1.join(e["dir"].as_str().unwrap()).join("log.csv")).unwrap();
        let exec: Vec<String> = log.lines().skip(1).map(|l| split_csv(l).pop().unwrap()).collect();
        let first = exec.iter().position(|x| x == "expert").unwrap_or_else(|| panic!("no expert frame: {e}"));
        assert!(exec[first..].iter().all(|x| x == "expert"), "{exec:?}");
        assert!(first > 0 && exec[..first].iter().all(|x| x == "policy"), "the take-off is the pilot's: {exec:?}");
        assert_eq!(e["expert_frames"].as_u64().unwrap() as usize, exec.len() - first);
        assert!(exec.len() - first > exec.len() / 3, "{e}");
    }
    // A folder that holds a dataset is refused (nothing is overwritten).
    let o = Command::new(env!("CARGO_BIN_EXE_gril-pilot"))
        .current_dir(root())
        .args(["eval", "--models"])
        .arg(&model)
        .args(["--task", "stationary", "--start-set", "train", "--starts", "1", "--rollouts", "1", "--out"])
        .arg(base.join("again_report"))
        .arg("--collect")
        .arg(&d1)
        .output()
        .unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("holds a dataset already"));
}

/// `gril-pilot eval` of `model` from training start 0 (heading seed 3, 1 rollout, 1 job) for
/// `max_time_s`, with `extra` arguments, collected into `base/name` (report `base/name_report`).
fn collect_one(model: &Path, base: &Path, name: &str, max_time_s: &str, extra: &[&str]) -> std::process::Output {
    eval_command(model)
        .args(["--task", "stationary", "--start-set", "train", "--starts", "1", "--rollouts", "1"])
        .args(["--heading-seed", "3", "--jobs", "1", "--max-time-s", max_time_s, "--no-gaze-strips"])
        .args(extra)
        .arg("--out")
        .arg(base.join(format!("{name}_report")))
        .arg("--collect")
        .arg(base.join(name))
        .output()
        .expect("run gril-pilot eval --collect")
}

/// `--collect-frames served`: each frame of the dataset is the camera's JPEG as the pilot
/// received it, byte for byte: the camera's coding of the very render that `render` (the
/// default) keeps as PNG. The flights are the same either way (what is kept does not change
/// what flies), and meta.json says which was kept.
#[test]
fn served_frames_are_the_cameras_jpeg_of_the_same_flights() {
    let base = root().join("target/served_frames_test");
    let _ = std::fs::remove_dir_all(&base);
    let (model, _) = write_model(&base.join("models"));
    let run = |frames: &str| {
        let o = collect_one(&model, &base, frames, "5", &["--collect-frames", frames]);
        let text = format!("{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
        assert!(o.status.success() && !text.contains("panicked"), "collect failed:\n{text}");
        let results = std::fs::read_to_string(base.join(format!("{frames}_report/results.csv"))).unwrap();
        // Every field but the wall time (column 18).
        let rows: Vec<Vec<String>> = results.lines().map(|l| {
            let mut f = split_csv(l);
            f.remove(17);
            f
        }).collect();
        let ep = base.join(frames).join("stationary_l0/fly0");
        let log = std::fs::read_to_string(ep.join("log.csv")).unwrap();
        let files: Vec<String> = log.lines().skip(1).map(|l| split_csv(l).remove(0)).collect();
        let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(ep.join("meta.json")).unwrap()).unwrap();
        (rows, ep, files, meta)
    };
    let (rows_r, ep_r, files_r, meta_r) = run("render");
    let (rows_s, ep_s, files_s, meta_s) = run("served");
    assert_eq!(rows_r, rows_s, "the same flight whichever image is kept");
    assert_eq!(meta_r["collection"].get("frames"), None, "the default is not written (files as before)");
    assert_eq!(meta_s["collection"]["frames"], "served");
    assert!(files_r.len() > 20 && files_r.len() == files_s.len(), "{} / {}", files_r.len(), files_s.len());
    let quality = gril_sim::server::ServeOptions::default().jpeg_quality;
    let mut enc = gril_sim::jpeg::FrameEncoder::new();
    for (r, s) in files_r.iter().zip(&files_s) {
        assert!(r.ends_with(".png") && s.ends_with(".jpg"), "{r} {s}");
        let rgb = image::open(ep_r.join(r)).unwrap().to_rgb8();
        let mut want = Vec::new();
        enc.encode(rgb.as_raw(), rgb.width(), rgb.height(), quality, &mut want).unwrap();
        assert_eq!(std::fs::read(ep_s.join(s)).unwrap(), want, "{s}: not the camera's JPEG of {r}");
    }
}

/// `--camera-px`: the simulated camera renders and serves frames of that size (the pilot resizes
/// them to the model's input), collection records them, `config.json` names the size, and a size
/// outside [32, 1024] is refused by name before anything flies.
#[test]
fn camera_size_sets_the_frames_served_and_collected() {
    let base = root().join("target/camera_px_test");
    let _ = std::fs::remove_dir_all(&base);
    let (model, _) = write_model(&base.join("models"));
    let run = |px: &str, name: &str| collect_one(&model, &base, name, "6", &["--camera-px", px]);
    // 160: neither the default (112) nor the demonstrations' 224.
    let o = run("160", "cam160");
    let text = format!("{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success() && !text.contains("panicked"), "eval failed:\n{text}");
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(base.join("cam160_report/config.json")).unwrap()).unwrap();
    assert_eq!(cfg["camera_px"], serde_json::json!([160, 160]));
    let results = std::fs::read_to_string(base.join("cam160_report/results.csv")).unwrap();
    assert_eq!(results.lines().count(), 2, "{results}");
    let data = base.join("cam160");
    let man: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(data.join("manifest.json")).unwrap()).unwrap();
    let dir = data.join(man["episodes"][0]["dir"].as_str().unwrap());
    let log = std::fs::read_to_string(dir.join("log.csv")).unwrap();
    let frames: Vec<String> = log.lines().skip(1).map(|l| split_csv(l).remove(0)).collect();
    assert!(frames.len() > 20, "{} frames", frames.len());
    for f in [&frames[0], &frames[frames.len() / 2], &frames[frames.len() - 1]] {
        assert_eq!(image::image_dimensions(dir.join(f)).unwrap(), (160, 160), "{f}");
    }
    // Out of range: refused by name, nothing flown or written.
    for bad in ["16", "2048"] {
        let o = run(bad, &format!("bad{bad}"));
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains("--camera-px") && err.contains("[32, 1024]"), "{err}");
        assert!(!base.join(format!("bad{bad}_report")).exists());
    }
}

/// The turn-memory search rule through the real pilot and server: a model that always yaws one
/// way (action +-0.5, beyond the 0.25 memory threshold) gets search labels that turn the same
/// way, at the steady rate, wherever the truck is; the manifest records the rule.
#[test]
fn turn_memory_search_labels_follow_the_pilots_own_turn() {
    let base = root().join("target/collect_memory_test");
    let _ = std::fs::remove_dir_all(&base);
    std::fs::create_dir_all(&base).unwrap();
    for (name, yaw) in [("right", 0.5f32), ("left", -0.5)] {
        let spec = TestModelSpec::constant_action(Method::Gril, 32, 32, [0.0, 0.0, yaw, 0.0]);
        let bytes = build_test_model(&spec);
        let model = base.join(format!("yaw_{name}.onnx"));
        std::fs::write(&model, &bytes).unwrap();
        let data = base.join(name);
        let o = eval_command(&model)
            .args(["--sha256", &sha256_hex(&bytes)])
            .args(["--task", "stationary", "--start-set", "train", "--starts", "2", "--rollouts", "1"])
            .args(["--heading-seed", "5", "--jobs", "2", "--max-time-s", "14", "--no-gaze-strips"])
            .args(["--search-rule", "turn-memory", "--out"])
            .arg(base.join(format!("{name}_report")))
            .arg("--collect")
            .arg(&data)
            .output()
            .expect("run gril-pilot eval --collect --search-rule turn-memory");
        let text = format!("{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
        assert!(o.status.success() && !text.contains("panicked"), "collect failed:\n{text}");
        let man: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(data.join("manifest.json")).unwrap()).unwrap();
        assert_eq!(man["collection"]["search_rule"]["rule"], "turn_memory", "{man}");
        let mut search = Vec::new();
        for e in man["episodes"].as_array().unwrap() {
            let log = std::fs::read_to_string(data.join(e["dir"].as_str().unwrap()).join("log.csv")).unwrap();
            let mut lines = log.lines();
            let header = split_csv(lines.next().unwrap());
            let col = |n: &str| header.iter().position(|h| h == n).unwrap();
            let (phase, act_yaw) = (col("phase"), col("act_yaw"));
            let rows: Vec<Vec<String>> = lines.map(split_csv).collect();
            // Before the policy engages (the pilot's own take-off, yaw 0) the memory is clear and
            // the search goes the short way; from the first turn the model's way on, it must
            // never turn the other way. Past the hand's delay into each search stretch.
            let sign = f64::from(yaw.signum());
            let Some(first) = rows.iter().position(|r| r[act_yaw].parse::<f64>().unwrap() * sign > 0.4) else {
                continue;
            };
            for k in (first + 4)..rows.len() {
                if (k - 4..=k).all(|j| rows[j][phase] == "search") {
                    search.push(rows[k][act_yaw].parse::<f64>().unwrap());
                }
            }
        }
        assert!(search.len() > 20, "{name}: {} settled search frames\n{text}", search.len());
        let sign = f64::from(yaw.signum());
        // Never the other way; at the steady rate except while the hand eases into a new
        // search stretch (a glimpse of the truck, an exploration leg in between).
        assert!(search.iter().all(|y| y * sign > 0.0), "{name}: search labels {search:?}");
        let steady = search.iter().filter(|y| *y * sign > 0.45).count();
        assert!(steady * 10 >= search.len() * 8, "{name}: {steady} of {} at the steady rate: {search:?}", search.len());
    }
}

/// The plan split over processes (a campaign's workers): `--rollout-index` runs write one record
/// per rollout, `--assemble` writes the report from them, and the report equals a local run's
/// (lockstep flights are deterministic: every `results.csv` field but the wall time, the
/// trajectories, the table and the figures). Assembly names a rollout that has no record and
/// refuses a record of another plan.
#[test]
fn sharded_evaluation_assembles_the_same_report() {
    let base = root().join("target/eval_shard_test");
    let _ = std::fs::remove_dir_all(&base);
    let (model, _) = write_model(&base.join("models"));
    let common: Vec<String> = [
        "eval", "--expert", "--task", "stationary", "--starts", "2", "--rollouts", "1", "--max-time-s", "8",
        "--models",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([model.display().to_string()])
    .collect();
    let run = |extra: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_gril-pilot"))
            .current_dir(root())
            .env("RUST_LOG", "warn")
            .args(&common)
            .args(extra)
            .output()
            .expect("run gril-pilot eval");
        let text = format!("{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
        (o.status.success(), text)
    };
    let (local, sharded) = (base.join("local"), base.join("sharded"));
    let (ok, text) = run(&["--jobs", "2", "--out", local.to_str().unwrap()]);
    assert!(ok, "{text}");

    let (ok, plan) = run(&["--list-rollouts", "--out", sharded.to_str().unwrap()]);
    assert!(ok, "{plan}");
    let rows: Vec<serde_json::Value> =
        plan.lines().filter(|l| l.starts_with('{')).map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(rows.len(), 4, "{plan}");
    assert_eq!(rows[3]["stem"], "m1_expert_stationary_s1_r0");
    assert!(!sharded.exists(), "--list-rollouts flies and writes nothing");
    // Two "workers", each with its share of the plan, into the same folder.
    for share in ["3,0", "1,2"] {
        let (ok, text) = run(&["--jobs", "1", "--rollout-index", share, "--out", sharded.to_str().unwrap()]);
        assert!(ok, "{text}");
        assert!(!sharded.join("results.csv").exists(), "a shard writes records, not the report");
    }
    let (ok, text) = run(&["--assemble", "--out", sharded.to_str().unwrap()]);
    assert!(ok, "{text}");
    let rows_of = |dir: &Path| -> Vec<Vec<String>> {
        let csv = std::fs::read_to_string(dir.join("results.csv")).unwrap();
        let header = split_csv(csv.lines().next().unwrap());
        let wall = header.iter().position(|h| h == "wall_s").unwrap();
        csv.lines().map(|l| split_csv(l).into_iter().enumerate().filter(|(i, _)| *i != wall).map(|(_, v)| v).collect()).collect()
    };
    assert_eq!(rows_of(&local), rows_of(&sharded));
    assert_eq!(rows_of(&local).len(), 5);
    for f in [
        "table.md",
        "trajectories_stationary.png",
        "gaze_test_gril.png",
        "gaze_rollouts/m0_test_gril_stationary_s0_r0.png",
        "trajectories/m0_test_gril_stationary_s1_r0.csv",
        "trajectories/m1_expert_stationary_s0_r0.csv",
    ] {
        assert_eq!(std::fs::read(local.join(f)).unwrap(), std::fs::read(sharded.join(f)).unwrap(), "{f}");
    }

    // A missing record is named; a record of other options (here another time limit) refused.
    let rec = sharded.join("rollouts/m0_test_gril_stationary_s1_r0.json");
    let kept = std::fs::read(&rec).unwrap();
    std::fs::remove_file(&rec).unwrap();
    let (ok, text) = run(&["--assemble", "--out", sharded.to_str().unwrap()]);
    assert!(!ok && text.contains("1 of 4 rollouts have no record") && text.contains("#1 m0_test_gril_stationary_s1_r0"), "{text}");
    std::fs::write(&rec, &kept).unwrap();
    let mut other = common.clone();
    let i = other.iter().position(|a| a == "8").unwrap();
    other[i] = "9".into();
    let o = Command::new(env!("CARGO_BIN_EXE_gril-pilot"))
        .current_dir(root())
        .args(&other)
        .args(["--assemble", "--out", sharded.to_str().unwrap()])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && text.contains("flown by another plan"), "{text}");
}

/// `--start-indices`: only the listed starts fly, each with its own index, so a subset run gives
/// the same rows as those starts in a full run (headings and winds are seeded per start index);
/// `config.json` names the subset; a list that is not ascending, repeats a start or leaves the
/// set is refused by name before anything flies.
#[test]
fn start_indices_fly_those_starts_as_a_full_run_does() {
    let base = root().join("target/start_indices_test");
    let _ = std::fs::remove_dir_all(&base);
    let (model, _) = write_model(&base.join("models"));
    let run = |starts: &[&str], name: &str| {
        eval_command(&model)
            .args(["--task", "stationary", "--start-set", "train", "--rollouts", "1", "--heading-seed", "5"])
            .args(["--jobs", "2", "--max-time-s", "5", "--no-gaze-strips"])
            .args(starts)
            .arg("--out")
            .arg(base.join(name))
            .output()
            .expect("run gril-pilot eval")
    };
    let rows = |name: &str| -> Vec<Vec<String>> {
        let csv = std::fs::read_to_string(base.join(name).join("results.csv")).unwrap();
        let mut lines = csv.lines();
        let header = split_csv(lines.next().unwrap());
        let skip: Vec<usize> = ["wall_s", "trajectory"].iter().map(|c| header.iter().position(|h| h == c).unwrap()).collect();
        lines
            .map(|l| split_csv(l).into_iter().enumerate().filter(|(i, _)| !skip.contains(i)).map(|(_, v)| v).collect())
            .collect()
    };
    let ok = |o: &std::process::Output| {
        let text = format!("{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
        assert!(o.status.success() && !text.contains("panicked"), "eval failed:\n{text}");
    };
    ok(&run(&["--starts", "4"], "full"));
    ok(&run(&["--start-indices", "1,3"], "subset"));
    let (full, subset) = (rows("full"), rows("subset"));
    let header = split_csv(std::fs::read_to_string(base.join("full/results.csv")).unwrap().lines().next().unwrap());
    let start_col = header.iter().position(|h| h == "start").unwrap();
    let picked: Vec<Vec<String>> = full.iter().filter(|r| r[start_col] == "1" || r[start_col] == "3").cloned().collect();
    assert_eq!(picked.len(), 2);
    assert_eq!(subset, picked, "the subset's rows are the full run's rows of those starts");
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(base.join("subset/config.json")).unwrap()).unwrap();
    assert_eq!(cfg["start_indices"], serde_json::json!([1, 3]));
    assert_eq!(cfg["starts"].as_array().map(|a| a.len()), Some(2));
    for (bad, name) in [("3,1", "bad_order"), ("1,1", "bad_repeat"), ("1,24", "bad_range")] {
        let o = run(&["--start-indices", bad], name);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains("start indices"), "{bad}: {err}");
        assert!(!base.join(name).join("results.csv").exists(), "{bad}");
    }
}
