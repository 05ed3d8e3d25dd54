//! Demonstration writer tests: read-back with the reference columns, byte-for-byte determinism,
//! and (ignored) the full 90-episode dataset with its timing.
use gril_sim::dataset::{
    demos_view, read_log, read_manifest, write_demos, DemosOptions, StartSet, ViewOptions,
    LOG_COLUMNS,
};
use gril_sim::episode::EpisodeConfig;
use std::path::{Path, PathBuf};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gril_demos_{}_{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn env<T: std::str::FromStr>(k: &str, d: T) -> T {
    std::env::var(k)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(d)
}

fn files(root: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(root).unwrap().to_string_lossy().to_string();
                out.push((rel, std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn writer_output_reads_back_and_is_deterministic() {
    let a = tmp("a");
    let b = tmp("b");
    let opts = |out: &Path| DemosOptions {
        episodes: 2,
        seed: 11,
        out_dir: out.to_path_buf(),
        threads: 2,
        // Short episodes keep the test fast; they end in a timeout, so they are failed ones.
        episode: EpisodeConfig {
            max_time_s: 2.5,
            ..Default::default()
        },
        progress: false,
        ..Default::default()
    };
    let sa = write_demos(&opts(&a)).unwrap();
    let sb = write_demos(&opts(&b)).unwrap();
    assert_eq!(sa.dataset_id, sb.dataset_id);
    let (fa, fb) = (files(&a), files(&b));
    assert_eq!(fa.len(), fb.len());
    for (x, y) in fa.iter().zip(&fb) {
        assert_eq!(x.0, y.0);
        assert!(x.1 == y.1, "{} differs between runs", x.0);
    }
    // A different seed gives a different dataset.
    let c = tmp("c");
    let sc = write_demos(&DemosOptions {
        seed: 12,
        ..opts(&c)
    })
    .unwrap();
    assert_ne!(sc.dataset_id, sa.dataset_id);

    // Layout and read-back.
    let m = read_manifest(&a).unwrap();
    assert_eq!(m.dataset_id, sa.dataset_id);
    assert_eq!(m.episodes.len(), 2);
    assert_eq!(m.failed, 2, "timeouts are failures");
    assert_eq!(m.starts, StartSet::Train);
    for e in &m.episodes {
        assert!(!e.success && e.outcome == "timeout");
        assert!(e.dir.starts_with("failed/stationary_l"), "{}", e.dir);
        let dir = a.join(&e.dir);
        let header = std::fs::read_to_string(dir.join("log.csv")).unwrap();
        let header = header.lines().next().unwrap();
        assert!(header.starts_with("rgb_addr,gaze_x,gaze_y,act_roll,act_pitch,act_yaw,act_throttle,t_s,x,y,z,yaw,target_visible"));
        assert_eq!(header, LOG_COLUMNS.join(","));
        let rows = read_log(&dir.join("log.csv")).unwrap();
        assert_eq!(rows.len(), e.frames);
        assert_eq!(rows.len(), 38, "2.5 s at 15 Hz");
        for (i, r) in rows.iter().enumerate() {
            assert_eq!(r.rgb_addr, format!("rgb/rgb_{i}.png"));
            assert!((r.t_s - i as f64 / 15.0).abs() < 1.0 / 400.0);
            let valid = (0.0..=1.0).contains(&r.gaze_x) && (0.0..=1.0).contains(&r.gaze_y);
            assert!(
                valid || (r.gaze_x == -1.0 && r.gaze_y == -1.0),
                "gaze {:?}",
                (r.gaze_x, r.gaze_y)
            );
            assert!(r.act.iter().all(|v| (-1.0..=1.0).contains(v)));
        }
        // Take-off: the first frames command a climb.
        assert!(
            rows[10].act[3] > 0.3,
            "throttle up during take-off: {:?}",
            rows[10].act
        );
        let img = image::open(dir.join(&rows[5].rgb_addr)).unwrap();
        assert_eq!((img.width(), img.height()), (224, 224));
        let meta: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("meta.json")).unwrap()).unwrap();
        assert_eq!(meta["world_seed"], 0);
        assert_eq!(meta["success"], false);
        assert!(meta["expert"]["gaze"]["tracker_noise_deg"].is_number());
    }
    // The overlay strip.
    let png = a.join("overlay.png");
    let picks = demos_view(
        &a.join(&m.episodes[0].dir),
        &png,
        &ViewOptions {
            n_frames: 3,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(picks.len(), 3);
    let strip = image::open(&png).unwrap();
    assert_eq!((strip.width(), strip.height()), (3 * 448 + 2 * 8, 448));
    // Refuses to write into a non-empty directory without overwrite.
    assert!(write_demos(&opts(&a)).is_err());
    for d in [a, b, c] {
        let _ = std::fs::remove_dir_all(d);
    }
}

/// The full dataset as `gril-sim demos` writes it: DEMOS_OUT, DEMOS_EPISODES (90), DEMOS_THREADS (2).
#[test]
#[ignore]
fn full_dataset() {
    let out = PathBuf::from(env("DEMOS_OUT", "/tmp/gril_demos_full".to_string()));
    let opts = DemosOptions {
        episodes: env("DEMOS_EPISODES", 90),
        seed: env("DEMOS_SEED", 0),
        out_dir: out.clone(),
        threads: env("DEMOS_THREADS", 2),
        overwrite: true,
        ..Default::default()
    };
    let s = write_demos(&opts).unwrap();
    eprintln!("{s:?}");
    let m = read_manifest(&out).unwrap();
    assert_eq!(m.dataset_id, s.dataset_id);
    let first = m.episodes.iter().find(|e| e.success).unwrap();
    let ep = out.join(&first.dir);
    demos_view(&ep, &out.join("overlay.png"), &ViewOptions::default()).unwrap();
}

/// Overlay strip of one episode: VIEW_EP (episode dir), VIEW_OUT (png), VIEW_N (frames).
#[test]
#[ignore]
fn view() {
    let ep = PathBuf::from(env("VIEW_EP", String::new()));
    let out = PathBuf::from(env("VIEW_OUT", "/tmp/overlay.png".to_string()));
    let last: usize = env("VIEW_LAST", usize::MAX);
    let vo = ViewOptions {
        n_frames: env("VIEW_N", 6),
        first: env("VIEW_FIRST", 0),
        last: (last != usize::MAX).then_some(last),
        ..Default::default()
    };
    let picks = demos_view(&ep, &out, &vo).unwrap();
    eprintln!("frames {picks:?} -> {}", out.display());
}
