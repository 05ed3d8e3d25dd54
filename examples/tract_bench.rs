//! Latency of one ONNX model in tract, one JSON line per run mode, for tools/bench_compare.sh.
//!
//! ```text
//! target/release/examples/tract_bench MODEL.onnx [--mode plain|int8|both] [--runs 200] [--warmup 20] [--threads 1]
//!             [--frames FRAMES.npy] [--reference FLOAT.onnx] [--profile] [--grouped-int8]
//! ```
//!
//! `plain` = tract-onnx as is (`into_typed().into_optimized()`); `int8` =
//! `gril_pilot::int8::optimize` instead of `into_optimized()` (declutter, int8 rewrite, codegen).
//! tract's int8 matmuls are kept off AMX (`prefer_vnni_over_amx`) unless GRIL_KEEP_AMX is set.
//! `--frames` takes a uint8 [n, H, W, 3] .npy file (input frames; outputs are compared on them).
//! `--threads N` uses tract's multithreaded matmul executor.
//! `--reference FLOAT.onnx` compares every mode's outputs with that (float) model's on the
//! same frames (`max_abs_diff_vs_ref`, and `ref_std`, the spread of the reference outputs);
//! without it the first mode is the reference.
//! `--profile` prints the time per op kind (and the 12 slowest nodes, `TRACT_BENCH_TOP=N` for N)
//! over the timed runs.

use std::collections::HashMap;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use tract_onnx::prelude::*;

use gril_pilot::int8::{op_census, optimize, RewriteOptions, RewriteReport};

#[derive(Clone)]
struct Args {
    model: String,
    mode: String,
    runs: usize,
    warmup: usize,
    threads: usize,
    frames: Option<String>,
    profile: bool,
    grouped: bool,
    reference: Option<String>,
}

fn parse_args() -> Result<Args> {
    let mut it = std::env::args().skip(1);
    let mut a = Args {
        model: String::new(),
        mode: "both".into(),
        runs: 200,
        warmup: 20,
        threads: 1,
        frames: None,
        profile: false,
        grouped: false,
        reference: None,
    };
    while let Some(s) = it.next() {
        match s.as_str() {
            "--mode" => a.mode = it.next().context("--mode value")?,
            "--runs" => a.runs = it.next().context("--runs value")?.parse()?,
            "--warmup" => a.warmup = it.next().context("--warmup value")?.parse()?,
            "--threads" => a.threads = it.next().context("--threads value")?.parse()?,
            "--frames" => a.frames = Some(it.next().context("--frames value")?),
            "--profile" => a.profile = true,
            "--grouped-int8" => a.grouped = true,
            "--reference" => a.reference = Some(it.next().context("--reference value")?),
            _ if s.starts_with("--") => bail!("unknown option {s}"),
            _ => a.model = s,
        }
    }
    if a.model.is_empty() {
        bail!("usage: tract_bench MODEL.onnx [--mode plain|int8|both] [--runs N] [--frames F.npy] [--profile]");
    }
    Ok(a)
}

/// Minimal .npy reader for C-order uint8 arrays.
fn read_npy_u8(path: &str) -> Result<(Vec<usize>, Vec<u8>)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {path}"))?;
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        bail!("{path}: not a .npy file");
    }
    let (hlen, off) = if bytes[6] == 1 {
        (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10)
    } else {
        (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        )
    };
    let header = std::str::from_utf8(&bytes[off..off + hlen])?;
    if !header.contains("'|u1'") || header.contains("'fortran_order': True") {
        bail!("{path}: expected a C-order uint8 array, header {header}");
    }
    let shape_s = header
        .split("'shape': (")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .context("npy shape")?;
    let shape: Vec<usize> = shape_s
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse())
        .collect::<Result<_, _>>()?;
    let data = bytes[off + hlen..].to_vec();
    if data.len() != shape.iter().product::<usize>() {
        bail!("{path}: data length {} does not match shape {shape:?}", data.len());
    }
    Ok((shape, data))
}

fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmHWM:")).map(|l| l.to_string()))
        .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse::<f64>().ok()))
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    let i = ((v.len() as f64 - 1.0) * p / 100.0).round() as usize;
    v[i.min(v.len() - 1)]
}

struct Built {
    plan: Arc<TypedRunnableModel>,
    load_ms: f64,
    report: Option<RewriteReport>,
    census: std::collections::BTreeMap<String, usize>,
}

/// One run's inputs: the frame, then zeros for any further input (a context model's context
/// vector, e.g. the shipped GRIL's turn memory and body velocity).
fn inputs_for(b: &Built, frame: &Tensor) -> Result<TVec<TValue>> {
    let mut v: TVec<TValue> = tvec!(frame.clone().into());
    let m = b.plan.model();
    for i in 1..m.inputs.len() {
        let fact = m.input_fact(i)?;
        let shape = fact.shape.as_concrete().context("context input shape")?.to_vec();
        v.push(Tensor::zero_dt(fact.datum_type, &shape)?.into());
    }
    Ok(v)
}

fn build(a: &Args, int8: bool) -> Result<Built> {
    let t0 = Instant::now();
    let typed = tract_onnx::onnx().model_for_path(&a.model)?.into_typed()?;
    let (opt, report) = if int8 {
        let (m, r) = optimize(
            typed,
            &RewriteOptions {
                quantize_grouped: a.grouped,
                ..Default::default()
            },
        )?;
        (m, Some(r))
    } else {
        (typed.into_optimized()?, None)
    };
    let census = op_census(&opt);
    let mut ro = RunOptions::default();
    if a.threads > 1 {
        ro.executor = Some(tract_linalg::multithread::Executor::multithread(a.threads));
    }
    let plan = opt.into_runnable_with_options(&ro)?;
    Ok(Built {
        plan,
        load_ms: t0.elapsed().as_secs_f64() * 1e3,
        report,
        census,
    })
}

fn main() -> Result<()> {
    let a = parse_args()?;
    if std::env::var("GRIL_KEEP_AMX").is_err() {
        gril_pilot::int8::prefer_vnni_over_amx()?;
    }
    let modes: Vec<bool> = match a.mode.as_str() {
        "plain" => vec![false],
        "int8" => vec![true],
        "both" => vec![false, true],
        m => bail!("unknown mode {m}"),
    };
    let mut first_outputs: Option<Vec<Vec<Tensor>>> = None;
    if let Some(r) = &a.reference {
        let ra = Args {
            model: r.clone(),
            mode: "plain".into(),
            frames: a.frames.clone(),
            reference: None,
            ..a.clone()
        };
        let b = build(&ra, false)?;
        let frames = load_frames(&ra, &b)?;
        let mut state = b.plan.spawn()?;
        let mut outs = vec![];
        for f in &frames {
            let o = state.run(inputs_for(&b, f)?)?;
            outs.push(o.into_iter().map(|t| t.into_tensor()).collect());
        }
        first_outputs = Some(outs);
    }
    for int8 in modes {
        let b = build(&a, int8)?;
        let frames = load_frames(&a, &b)?;
        let mut state = b.plan.spawn()?;
        let mut outs: Vec<Vec<Tensor>> = vec![];
        for f in &frames {
            let o = state.run(inputs_for(&b, f)?)?;
            outs.push(o.into_iter().map(|t| t.into_tensor()).collect());
        }
        for i in 0..a.warmup {
            state.run(inputs_for(&b, &frames[i % frames.len()])?)?;
        }
        let mut times = Vec::with_capacity(a.runs);
        let mut prof: HashMap<usize, f64> = HashMap::new();
        for i in 0..a.runs {
            let x = inputs_for(&b, &frames[i % frames.len()])?;
            let t = Instant::now();
            if a.profile {
                state.run_plan_with_eval(x, |ctx, st, node, inputs| {
                    let t = Instant::now();
                    let r = tract_onnx::tract_core::plan::eval(ctx, st, node, inputs);
                    *prof.entry(node.id).or_insert(0.0) += t.elapsed().as_secs_f64();
                    r
                })?;
            } else {
                state.run(x)?;
            }
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let mut diff = serde_like_diff(&first_outputs, &outs);
        let ref_std = output_std(first_outputs.as_ref().unwrap_or(&outs));
        if first_outputs.is_none() {
            first_outputs = Some(outs);
            diff = "null".into();
        }
        let mean = times.iter().sum::<f64>() / times.len() as f64;
        let (p50, p90) = (pct(&mut times, 50.0), pct(&mut times, 90.0));
        let census: Vec<String> = b.census.iter().map(|(k, v)| format!("\"{k}\":{v}")).collect();
        println!(
            "{{\"engine\":\"tract\",\"mode\":\"{}\",\"model\":\"{}\",\"threads\":{},\"runs\":{},\"load_ms\":{:.1},\"p50_ms\":{:.3},\"p90_ms\":{:.3},\"mean_ms\":{:.3},\"peak_rss_mib\":{:.1},\"rewrite\":\"{}\",\"max_abs_diff_vs_ref\":{},\"ref_std\":{},\"ops\":{{{}}}}}",
            if int8 { "int8" } else { "plain" },
            a.model,
            a.threads,
            a.runs,
            b.load_ms,
            p50,
            p90,
            mean,
            peak_rss_mib(),
            b.report.map(|r| r.to_string()).unwrap_or_default(),
            diff,
            ref_std,
            census.join(",")
        );
        if a.profile {
            let model = b.plan.model();
            let total: f64 = prof.values().sum();
            let mut by_op: HashMap<String, f64> = HashMap::new();
            for (id, t) in &prof {
                *by_op.entry(model.node(*id).op.name().to_string()).or_insert(0.0) += t;
            }
            let mut v: Vec<_> = by_op.into_iter().collect();
            v.sort_by(|a, b| b.1.partial_cmp(&a.1).unwrap_or(std::cmp::Ordering::Equal));
            eprintln!(
                "profile ({} runs, {:.3} ms/run in nodes):",
                a.runs,
                total * 1e3 / a.runs as f64
            );
            for (k, t) in &v {
                eprintln!("  {:>7.3} ms {:>5.1}%  {k}", t * 1e3 / a.runs as f64, 100.0 * t / total);
            }
            let mut nodes: Vec<_> = prof.iter().collect();
            nodes.sort_by(|a, b| b.1.partial_cmp(a.1).unwrap_or(std::cmp::Ordering::Equal));
            let top = std::env::var("TRACT_BENCH_TOP").ok().and_then(|v| v.parse().ok()).unwrap_or(12);
            for (id, t) in nodes.iter().take(top) {
                let n = model.node(**id);
                let f = model.outlet_fact(OutletId::new(n.id, 0))?;
                eprintln!(
                    "  {:>7.3} ms  {} {} -> {:?} {}",
                    **t * 1e3 / a.runs as f64,
                    n.op.name(),
                    n.name,
                    f.shape,
                    n.op.info().map(|i| i.join(" ")).unwrap_or_default()
                );
            }
        }
    }
    Ok(())
}

fn load_frames(a: &Args, b: &Built) -> Result<Vec<Tensor>> {
    let in_fact = b.plan.model().input_fact(0)?.clone();
    let shape: Vec<usize> = in_fact.shape.as_concrete().context("input shape")?.to_vec();
    let frames: Vec<Tensor> = if let Some(f) = &a.frames {
        let (fs, data) = read_npy_u8(f)?;
        if fs.len() != 4 || fs[1..] != shape[1..] {
            bail!("frames {fs:?} do not fit input {shape:?}");
        }
        let per: usize = fs[1..].iter().product();
        (0..fs[0])
            .map(|i| Tensor::from_shape(&shape, &data[i * per..(i + 1) * per]))
            .collect::<TractResult<_>>()?
    } else {
        let n: usize = shape.iter().product();
        (0..4u32)
            .map(|s| {
                let v: Vec<u8> = (0..n as u32)
                    .map(|i| (i.wrapping_mul(2654435761).wrapping_add(s * 97) >> 13) as u8)
                    .collect();
                Tensor::from_shape(&shape, &v)
            })
            .collect::<TractResult<_>>()?
    };
    Ok(frames)
}

/// Max |a - b| per output over all frames, as a JSON list (f32 outputs only).
fn serde_like_diff(first: &Option<Vec<Vec<Tensor>>>, outs: &[Vec<Tensor>]) -> String {
    let Some(first) = first else { return "null".into() };
    let n_out = outs.first().map(|o| o.len()).unwrap_or(0);
    let mut d = vec![0f32; n_out];
    for (fa, fb) in first.iter().zip(outs) {
        for (k, (ta, tb)) in fa.iter().zip(fb).enumerate() {
            if let (Ok(a), Ok(b)) = (
                ta.try_as_plain_ram().and_then(|r| Ok(r.as_slice::<f32>()?.to_vec())),
                tb.try_as_plain_ram().and_then(|r| Ok(r.as_slice::<f32>()?.to_vec())),
            ) {
                for (x, y) in a.iter().zip(b) {
                    d[k] = d[k].max((x - y).abs());
                }
            }
        }
    }
    format!(
        "[{}]",
        d.iter().map(|v| format!("{v:.6}")).collect::<Vec<_>>().join(",")
    )
}

/// Standard deviation over frames of each f32 output element, averaged per output, as JSON.
fn output_std(outs: &[Vec<Tensor>]) -> String {
    let n_out = outs.first().map(|o| o.len()).unwrap_or(0);
    let mut res = vec![];
    for k in 0..n_out {
        let vals: Vec<Vec<f32>> = outs
            .iter()
            .filter_map(|o| {
                o[k].try_as_plain_ram()
                    .ok()
                    .and_then(|r| r.as_slice::<f32>().ok().map(|s| s.to_vec()))
            })
            .collect();
        if vals.len() < 2 {
            res.push(0.0);
            continue;
        }
        let len = vals[0].len();
        let mut acc = 0.0f64;
        for j in 0..len {
            let m = vals.iter().map(|v| v[j] as f64).sum::<f64>() / vals.len() as f64;
            acc += (vals.iter().map(|v| (v[j] as f64 - m).powi(2)).sum::<f64>() / vals.len() as f64).sqrt();
        }
        res.push(acc / len as f64);
    }
    format!(
        "[{}]",
        res.iter().map(|v| format!("{v:.6}")).collect::<Vec<_>>().join(",")
    )
}
