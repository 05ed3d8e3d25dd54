//! Latency and per-node profile of ONNX model files in tract, through the pilot's own code path
//! (`gril_pilot::bench::run_bench` and `profile_model`), for issue 7's tract-vs-onnxruntime
//! table (onnxruntime side: `tools/ort_bench.py`).
//!
//! `cargo bench -p gril-pilot --bench tract_models -- [--runs N] [--threads T] [--profile] MODEL.onnx...`

use std::path::PathBuf;

use gril_pilot::bench::{profile_model, run_bench, FrameSet};

fn main() {
    let mut runs = 200usize;
    let mut threads = 1usize;
    let mut profile = false;
    let mut models: Vec<PathBuf> = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--runs" => runs = args.next().and_then(|v| v.parse().ok()).unwrap_or(runs),
            "--threads" => threads = args.next().and_then(|v| v.parse().ok()).unwrap_or(threads),
            "--profile" => profile = true,
            "--bench" => {} // added by `cargo bench`
            other if other.ends_with(".onnx") => models.push(other.into()),
            other => eprintln!("ignoring argument {other:?}"),
        }
    }
    if models.is_empty() {
        eprintln!("usage: cargo bench --bench tract_models -- [--runs N] [--threads T] [--profile] MODEL.onnx...");
        return;
    }
    for m in &models {
        match run_bench(m, FrameSet::default(), runs, threads, gril_pilot::config::CameraConfig::default().jpeg_dct_min_ratio) {
            Ok(r) => println!("{r}\n"),
            Err(e) => {
                println!("{}: {e}\n", m.display());
                continue;
            }
        }
        if profile {
            match profile_model(m, (runs / 4).max(10), threads) {
                Ok(p) => println!("{p}"),
                Err(e) => println!("{}: profile: {e}\n", m.display()),
            }
        }
    }
}
