//! Per-stage latency benchmark of the onboard pipeline: JPEG decode, resize, inference, action
//! mapping, MAVLink encode, and end to end, on recorded frames or synthetic JPEGs.
//!
//! `gril-pilot bench --model M [--frames N] [--frames-dir D]` calls [`run_bench`] and prints the
//! [`BenchReport`] (p50/p90/p99/max per stage, frames per second, model load time, CPU model and
//! SIMD features, peak RSS).

use std::fmt;
use std::path::{Path, PathBuf};
use std::time::Instant;

use mavlink::dialects::ardupilotmega::{AttitudeTargetTypemask, SET_ATTITUDE_TARGET_DATA};

use crate::camera::preprocess::{encode_jpeg, synthetic_scene, Preprocessor};
use crate::camera::replay::list_frames;
use crate::policy::{Inference, Policy, PolicyError, PolicyOptions};

/// Frames to run the pipeline on.
#[derive(Debug, Clone)]
pub enum FrameSet {
    /// `count` synthetic scenes encoded as JPEG (quality 85) at `width x height`, like a camera.
    Synthetic {
        /// Camera width, pixels.
        width: u32,
        /// Camera height, pixels.
        height: u32,
        /// Distinct frames (cycled).
        count: usize,
    },
    /// Every `.jpg`/`.png` of a folder (PNGs are re-encoded to JPEG at quality 85 first, so the
    /// decode stage always measures JPEG, as from an MJPEG camera).
    Dir(PathBuf),
    /// The frames of the inner set as raw packed YUYV (BT.601), as from a V4L2 camera in YUYV:
    /// the decode stage is the colour conversion with its box reduction
    /// ([`Preprocessor::decode_yuyv`]). The width must be even.
    Yuyv(Box<FrameSet>),
}

impl Default for FrameSet {
    fn default() -> Self {
        FrameSet::Synthetic {
            width: 640,
            height: 480,
            count: 16,
        }
    }
}

/// Why the benchmark could not run.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// The model was refused.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// Frames could not be prepared.
    #[error("bench frames: {0}")]
    Frames(String),
    /// A stage failed mid-run.
    #[error("bench stage {stage} failed: {message}")]
    Stage {
        /// Stage name.
        stage: &'static str,
        /// Error text.
        message: String,
    },
}

/// Latency statistics of one stage, milliseconds.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct StageStats {
    /// Mean.
    pub mean_ms: f64,
    /// Median.
    pub p50_ms: f64,
    /// 90th percentile.
    pub p90_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
    /// Maximum.
    pub max_ms: f64,
}

impl StageStats {
    /// Statistics of `samples_s` (seconds; sorted in place). Nearest-rank percentiles.
    pub fn from_samples(samples_s: &mut [f64]) -> Self {
        if samples_s.is_empty() {
            return Self::default();
        }
        samples_s.sort_by(|a, b| a.total_cmp(b));
        let n = samples_s.len();
        let pct =
            |p: f64| samples_s[((p / 100.0 * n as f64).ceil() as usize).clamp(1, n) - 1] * 1e3;
        Self {
            mean_ms: samples_s.iter().sum::<f64>() / n as f64 * 1e3,
            p50_ms: pct(50.0),
            p90_ms: pct(90.0),
            p99_ms: pct(99.0),
            max_ms: samples_s[n - 1] * 1e3,
        }
    }
}

/// CPU description from `/proc/cpuinfo`.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct CpuInfo {
    /// `model name`.
    pub model: String,
    /// Logical CPUs listed.
    pub logical_cpus: usize,
    /// The inference-relevant flags present (avx2, fma, avx512f, avx512_vnni, avx_vnni,
    /// amx_int8, ...).
    pub features: Vec<String>,
}

/// Reads [`CpuInfo`] (empty fields where `/proc/cpuinfo` is unavailable).
pub fn cpu_info() -> CpuInfo {
    const INTERESTING: &[&str] = &[
        "sse4_1",
        "sse4_2",
        "avx",
        "avx2",
        "fma",
        "f16c",
        "avx512f",
        "avx512bw",
        "avx512vl",
        "avx512_vnni",
        "avx512_bf16",
        "avx512_fp16",
        "avx_vnni",
        "amx_tile",
        "amx_int8",
        "amx_bf16",
        "asimd",
        "asimddp",
        "i8mm",
        "sve",
    ];
    let text = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let mut info = CpuInfo::default();
    let mut flags_seen = false;
    for line in text.lines() {
        let Some((k, v)) = line.split_once(':') else {
            continue;
        };
        let (k, v) = (k.trim(), v.trim());
        match k {
            "processor" => info.logical_cpus += 1,
            "model name" | "Model" if info.model.is_empty() => info.model = v.to_string(),
            "flags" | "Features" if !flags_seen => {
                flags_seen = true;
                let have: std::collections::HashSet<&str> = v.split_whitespace().collect();
                info.features = INTERESTING
                    .iter()
                    .filter(|f| have.contains(*f))
                    .map(|f| f.to_string())
                    .collect();
            }
            _ => {}
        }
    }
    info
}

/// `VmHWM` (peak resident set) and `VmRSS` of this process, kB (0 where unavailable).
pub fn memory_kb() -> (u64, u64) {
    let text = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let get = |key: &str| {
        text.lines()
            .find(|l| l.starts_with(key))
            .and_then(|l| l[key.len()..].split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .unwrap_or(0)
    };
    (get("VmHWM:"), get("VmRSS:"))
}

/// Everything [`run_bench`] measured.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchReport {
    /// Model file.
    pub model: String,
    /// Model method, quantization, input size, sha256.
    pub model_method: String,
    /// `none` or `int8`.
    pub model_quantization: String,
    /// Model input `(height, width)`.
    pub model_input_hw: (u32, u32),
    /// sha256 of the file.
    pub model_sha256: String,
    /// Nodes in the optimized tract plan.
    pub model_plan_nodes: usize,
    /// Seconds to read, verify, optimize and warm up the model.
    pub model_load_s: f64,
    /// tract executor threads.
    pub threads: usize,
    /// Source frame size `(width, height)` of the first frame.
    pub frame_size: (u32, u32),
    /// `camera.jpeg_dct_min_ratio` used (0 = full decode).
    pub jpeg_dct_min_ratio: f64,
    /// DCT scale denominator of the first frame's decode (1 = full, 2, 4 or 8); for YUYV
    /// input, the box reduction factor.
    pub dct_denominator: u32,
    /// `JPEG` or `YUYV`: what the decode stage was given.
    pub input: &'static str,
    /// Distinct frames cycled through.
    pub distinct_frames: usize,
    /// Timed iterations (after warm-up).
    pub iterations: usize,
    /// JPEG decode.
    pub decode: StageStats,
    /// Resize to the model input.
    pub resize: StageStats,
    /// tract inference.
    pub inference: StageStats,
    /// Action -> attitude setpoint mapping.
    pub mapping: StageStats,
    /// SET_ATTITUDE_TARGET encode (MAVLink 2 frame into a buffer).
    pub encode: StageStats,
    /// All of the above for one frame.
    pub end_to_end: StageStats,
    /// Frames per second, sequentially (iterations / total end-to-end time).
    pub fps: f64,
    /// CPU.
    pub cpu: CpuInfo,
    /// Peak RSS of the process at the end, kB.
    pub peak_rss_kb: u64,
    /// RSS right after the model loaded, kB.
    pub rss_after_load_kb: u64,
}

impl fmt::Display for BenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "gril-pilot bench")?;
        writeln!(
            f,
            "  model      {} ({} {}, input {}x{}, {} plan nodes)",
            self.model,
            self.model_method,
            self.model_quantization,
            self.model_input_hw.0,
            self.model_input_hw.1,
            self.model_plan_nodes
        )?;
        writeln!(f, "  sha256     {}", self.model_sha256)?;
        writeln!(
            f,
            "  load       {:.1} ms   threads {}",
            self.model_load_s * 1e3,
            self.threads
        )?;
        writeln!(
            f,
            "  cpu        {} ({} logical), features: {}",
            self.cpu.model,
            self.cpu.logical_cpus,
            self.cpu.features.join(" ")
        )?;
        writeln!(
            f,
            "  frames     {} distinct, {}x{} {}, {} timed iterations",
            self.distinct_frames, self.frame_size.0, self.frame_size.1, self.input, self.iterations
        )?;
        let (fw, fh) = self.frame_size;
        let k = self.dct_denominator.max(1);
        let how = if self.input == "YUYV" {
            format!("colour conversion with a {k}x{k} box")
        } else {
            format!("at 1/{k} DCT scale")
        };
        writeln!(
            f,
            "  decode     {how} ({}x{}; camera.jpeg_dct_min_ratio = {})",
            fw.div_ceil(k),
            fh.div_ceil(k),
            self.jpeg_dct_min_ratio
        )?;
        writeln!(
            f,
            "  {:<12} {:>9} {:>9} {:>9} {:>9} {:>9}",
            "stage [ms]", "mean", "p50", "p90", "p99", "max"
        )?;
        for (name, s) in [
            ("decode", &self.decode),
            ("resize", &self.resize),
            ("inference", &self.inference),
            ("mapping", &self.mapping),
            ("encode", &self.encode),
            ("end-to-end", &self.end_to_end),
        ] {
            writeln!(
                f,
                "  {:<12} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3}",
                name, s.mean_ms, s.p50_ms, s.p90_ms, s.p99_ms, s.max_ms
            )?;
        }
        writeln!(f, "  throughput {:.1} frames/s (sequential)", self.fps)?;
        write!(
            f,
            "  memory     peak RSS {:.1} MiB, RSS after load {:.1} MiB",
            self.peak_rss_kb as f64 / 1024.0,
            self.rss_after_load_kb as f64 / 1024.0
        )
    }
}

/// JPEG frames of a [`FrameSet`] (for [`FrameSet::Yuyv`], of its inner set).
pub fn prepare_frames(frames: &FrameSet) -> Result<Vec<Vec<u8>>, BenchError> {
    match frames {
        FrameSet::Yuyv(inner) => prepare_frames(inner),
        FrameSet::Synthetic {
            width,
            height,
            count,
        } => (0..(*count).max(1) as u32)
            .map(|i| {
                encode_jpeg(&synthetic_scene(*width, *height, i), *width, *height, 85)
                    .map_err(|e| BenchError::Frames(e.to_string()))
            })
            .collect(),
        FrameSet::Dir(dir) => {
            let files = list_frames(dir).map_err(|e| BenchError::Frames(e.to_string()))?;
            if files.is_empty() {
                return Err(BenchError::Frames(format!(
                    "{} has no .jpg/.png frames",
                    dir.display()
                )));
            }
            files
                .iter()
                .take(256)
                .map(|p| {
                    let bytes = std::fs::read(p)
                        .map_err(|e| BenchError::Frames(format!("{}: {e}", p.display())))?;
                    if bytes.starts_with(&[0xFF, 0xD8]) {
                        return Ok(bytes);
                    }
                    let img = image::load_from_memory(&bytes)
                        .map_err(|e| BenchError::Frames(format!("{}: {e}", p.display())))?
                        .into_rgb8();
                    encode_jpeg(img.as_raw(), img.width(), img.height(), 85)
                        .map_err(|e| BenchError::Frames(e.to_string()))
                })
                .collect()
        }
    }
}

/// Fixed reference mapping used by [`run_bench`]: the docs/architecture.md defaults (roll, pitch ×
/// 20°, yaw rate × 90°/s integrated into the yaw target over `dt_s`, ArduPilot climb-rate thrust
/// 0.5 + 0.5·throttle), non-finite values replaced by neutral ones and everything clamped.
pub fn reference_mapping(
    inf: &Inference,
    yaw_target_rad: &mut f32,
    dt_s: f32,
) -> SET_ATTITUDE_TARGET_DATA {
    let clean = |v: f32| {
        if v.is_finite() {
            v.clamp(-1.0, 1.0)
        } else {
            0.0
        }
    };
    let max_tilt_rad = 20f32.to_radians();
    let max_yaw_rate_rads = 90f32.to_radians();
    let roll = clean(inf.action[0]) * max_tilt_rad;
    let pitch = -clean(inf.action[1]) * max_tilt_rad; // +pitch stick = nose down = negative pitch angle
    let yaw_rate = clean(inf.action[2]) * max_yaw_rate_rads;
    let thrust = 0.5 + 0.5 * clean(inf.action[3]);
    *yaw_target_rad = (*yaw_target_rad + yaw_rate * dt_s).rem_euclid(std::f32::consts::TAU);
    let q = nalgebra::UnitQuaternion::from_euler_angles(roll, pitch, *yaw_target_rad);
    SET_ATTITUDE_TARGET_DATA {
        time_boot_ms: 0,
        q: [q.w, q.i, q.j, q.k],
        body_roll_rate: 0.0,
        body_pitch_rate: 0.0,
        body_yaw_rate: yaw_rate,
        thrust,
        target_system: 1,
        target_component: 1,
        type_mask: AttitudeTargetTypemask::empty(),
    }
}

/// Runs the pipeline `n` times (after `n / 10` warm-up iterations, at least 3) on `frames` with
/// the model at `model` and [`reference_mapping`].
/// `jpeg_dct_min_ratio` is `camera.jpeg_dct_min_ratio` (0: every frame decoded in full).
pub fn run_bench(
    model: &Path,
    frames: FrameSet,
    n: usize,
    threads: usize,
    jpeg_dct_min_ratio: f64,
) -> Result<BenchReport, BenchError> {
    let mut yaw = 0.0f32;
    run_bench_with_mapping(model, frames, n, threads, jpeg_dct_min_ratio, move |inf| {
        reference_mapping(inf, &mut yaw, 0.05)
    })
}

/// Like [`run_bench`] with the caller's action -> setpoint mapping (e.g. the pilot's own
/// mapper and safety gate).
pub fn run_bench_with_mapping(
    model: &Path,
    frames: FrameSet,
    n: usize,
    threads: usize,
    jpeg_dct_min_ratio: f64,
    mut map: impl FnMut(&Inference) -> SET_ATTITUDE_TARGET_DATA,
) -> Result<BenchReport, BenchError> {
    let jpegs = prepare_frames(&frames)?;
    // Raw YUYV input: every JPEG decoded in full and converted, before the timing.
    let raw: Option<Vec<(Vec<u8>, u32, u32)>> = match &frames {
        FrameSet::Yuyv(_) => Some(
            jpegs
                .iter()
                .map(|j| {
                    let img = image::load_from_memory(j)
                        .map_err(|e| BenchError::Frames(e.to_string()))?
                        .into_rgb8();
                    let (w, h) = img.dimensions();
                    if w % 2 != 0 {
                        return Err(BenchError::Frames(format!("YUYV needs an even width, not {w}")));
                    }
                    Ok((crate::camera::yuyv::rgb_to_yuyv(img.as_raw(), w, h), w, h))
                })
                .collect::<Result<_, _>>()?,
        ),
        _ => None,
    };
    let policy = Policy::load(
        model,
        PolicyOptions {
            expected_sha256: None,
            expect_method: None,
            threads,
            int8_rewrite: true,
        },
    )?;
    let (_, rss_after_load_kb) = memory_kb();
    let mut policy = policy;
    let (h, w) = policy.input_hw();
    let first = crate::camera::preprocess::read_jpeg_size(&jpegs[0])
        .map_err(|e| BenchError::Frames(e.to_string()))?;
    let mut pre = Preprocessor::new(first.0, first.1, w, h);
    pre.set_dct_min_ratio(jpeg_dct_min_ratio);
    let dct_denominator = match raw {
        Some(_) => crate::camera::yuyv::box_factor(first.0, first.1, w, h, jpeg_dct_min_ratio),
        None => pre.dct_denominator(first.0, first.1),
    };
    let mut rgb = vec![0u8; policy.frame_len()];
    let mut wire: Vec<u8> = Vec::with_capacity(300);
    let header = mavlink::MavHeader {
        system_id: 1,
        component_id: 191,
        sequence: 0,
    };

    let n = n.max(1);
    let warmup = (n / 10).max(3);
    let mut samples: [Vec<f64>; 6] = std::array::from_fn(|_| Vec::with_capacity(n));
    let stage = |name: &'static str| {
        move |e: String| BenchError::Stage {
            stage: name,
            message: e,
        }
    };
    for i in 0..warmup + n {
        let jpeg = &jpegs[i % jpegs.len()];
        let t0 = Instant::now();
        match &raw {
            Some(frames) => {
                let (yuyv, fw, fh) = &frames[i % frames.len()];
                pre.decode_yuyv(yuyv, *fw, *fh, 0)
            }
            None => pre.decode(jpeg),
        }
        .map_err(|e| stage("decode")(e.to_string()))?;
        let t1 = Instant::now();
        pre.resize_decoded(&mut rgb)
            .map_err(|e| stage("resize")(e.to_string()))?;
        let t2 = Instant::now();
        let inf = policy
            .infer(&rgb)
            .map_err(|e| stage("inference")(e.to_string()))?;
        let t3 = Instant::now();
        let sp = map(&inf);
        let t4 = Instant::now();
        wire.clear();
        mavlink::write_v2_msg(
            &mut wire,
            header,
            &mavlink::dialects::ardupilotmega::MavMessage::SET_ATTITUDE_TARGET(sp),
        )
        .map_err(|e| stage("encode")(format!("{e:?}")))?;
        let t5 = Instant::now();
        std::hint::black_box(&wire);
        if i >= warmup {
            let ts = [t0, t1, t2, t3, t4, t5];
            for k in 0..5 {
                samples[k].push((ts[k + 1] - ts[k]).as_secs_f64());
            }
            samples[5].push((t5 - t0).as_secs_f64());
        }
    }
    let total_s: f64 = samples[5].iter().sum();
    let [mut s_dec, mut s_res, mut s_inf, mut s_map, mut s_enc, mut s_e2e] = samples;
    let (peak_rss_kb, _) = memory_kb();
    Ok(BenchReport {
        model: model.display().to_string(),
        model_method: policy.method().to_string(),
        model_quantization: policy.quantization().to_string(),
        model_input_hw: (h, w),
        model_sha256: policy.sha256().to_string(),
        model_plan_nodes: policy.node_count(),
        model_load_s: policy.load_time_s(),
        threads: threads.max(1),
        frame_size: first,
        jpeg_dct_min_ratio,
        dct_denominator,
        input: if raw.is_some() { "YUYV" } else { "JPEG" },
        distinct_frames: jpegs.len(),
        iterations: n,
        decode: StageStats::from_samples(&mut s_dec),
        resize: StageStats::from_samples(&mut s_res),
        inference: StageStats::from_samples(&mut s_inf),
        mapping: StageStats::from_samples(&mut s_map),
        encode: StageStats::from_samples(&mut s_enc),
        end_to_end: StageStats::from_samples(&mut s_e2e),
        fps: if total_s > 0.0 {
            n as f64 / total_s
        } else {
            0.0
        },
        cpu: cpu_info(),
        peak_rss_kb,
        rss_after_load_kb,
    })
}

/// Where inference time goes: per-node and per-operator times of the optimized tract plan.
#[derive(Debug, Clone)]
pub struct ProfileReport {
    /// Model file.
    pub model: String,
    /// Runs averaged.
    pub runs: usize,
    /// Sum of all nodes, ms per run.
    pub total_ms: f64,
    /// Every node, slowest first.
    pub nodes: Vec<crate::policy::NodeTime>,
    /// Per operator name: (op, nodes, ms per run), slowest first.
    pub by_op: Vec<(String, usize, f64)>,
}

impl fmt::Display for ProfileReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "tract profile of {} ({} runs): {:.3} ms per run in plan nodes",
            self.model, self.runs, self.total_ms
        )?;
        writeln!(f, "  by operator:")?;
        for (op, count, ms) in &self.by_op {
            writeln!(
                f,
                "    {:<28} {:>4} nodes {:>9.3} ms {:>5.1}%",
                op,
                count,
                ms,
                100.0 * ms / self.total_ms.max(1e-12)
            )?;
        }
        writeln!(f, "  slowest nodes:")?;
        for n in self.nodes.iter().take(25) {
            let detail: String = n.detail.chars().take(90).collect();
            writeln!(
                f,
                "    {:>9.3} ms  #{:<4} {:<30} {}",
                n.mean_ms,
                n.id,
                n.name.chars().take(30).collect::<String>(),
                detail
            )?;
        }
        Ok(())
    }
}

/// Profiles `model` over `runs` runs (after 5 warm-up runs) on a synthetic scene.
pub fn profile_model(
    model: &Path,
    runs: usize,
    threads: usize,
) -> Result<ProfileReport, BenchError> {
    let mut policy = Policy::load(
        model,
        PolicyOptions {
            expected_sha256: None,
            expect_method: None,
            threads,
            int8_rewrite: true,
        },
    )?;
    let (h, w) = policy.input_hw();
    let frame = synthetic_scene(w, h, 0);
    policy.profile(&frame, 5)?;
    let nodes = policy.profile(&frame, runs)?;
    let total_ms = nodes.iter().map(|n| n.mean_ms).sum();
    let mut by: std::collections::BTreeMap<String, (usize, f64)> = Default::default();
    for n in &nodes {
        let e = by.entry(n.op.clone()).or_default();
        e.0 += 1;
        e.1 += n.mean_ms;
    }
    let mut by_op: Vec<(String, usize, f64)> =
        by.into_iter().map(|(k, (c, t))| (k, c, t)).collect();
    by_op.sort_by(|a, b| b.2.total_cmp(&a.2));
    Ok(ProfileReport {
        model: model.display().to_string(),
        runs: runs.max(1),
        total_ms,
        nodes,
        by_op,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::testmodel::{build_test_model, TestModelSpec};
    use crate::policy::Method;

    #[test]
    fn percentiles() {
        let mut v: Vec<f64> = (1..=100).rev().map(|i| i as f64 * 1e-3).collect();
        let s = StageStats::from_samples(&mut v);
        assert!((s.p50_ms - 50.0).abs() < 1e-9 && (s.p90_ms - 90.0).abs() < 1e-9);
        assert!((s.p99_ms - 99.0).abs() < 1e-9 && (s.max_ms - 100.0).abs() < 1e-9);
        assert!((s.mean_ms - 50.5).abs() < 1e-9);
    }

    #[test]
    fn mapping_is_bounded_and_neutral_on_nan() {
        let mut yaw = 0.0;
        let sp = reference_mapping(
            &Inference {
                action: [f32::NAN, 7.0, -7.0, f32::INFINITY],
                gaze: None,
            },
            &mut yaw,
            0.05,
        );
        assert!((sp.thrust - 0.5).abs() < 1e-6);
        assert!((sp.body_yaw_rate + 90f32.to_radians()).abs() < 1e-5);
        let (r, p, _) = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            sp.q[0], sp.q[1], sp.q[2], sp.q[3],
        ))
        .euler_angles();
        assert!(
            r.abs() < 1e-6 && (p + 20f32.to_radians()).abs() < 1e-5,
            "{r} {p}"
        );
    }

    #[test]
    fn bench_runs_on_the_test_model() {
        let dir = std::env::temp_dir().join(format!("gril-bench-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("m.onnx");
        std::fs::write(
            &path,
            build_test_model(&TestModelSpec::new(Method::Gril, 64, 64)),
        )
        .unwrap();
        let r = run_bench(
            &path,
            FrameSet::Synthetic {
                width: 160,
                height: 120,
                count: 3,
            },
            20,
            1,
            0.0,
        )
        .unwrap();
        assert_eq!(r.iterations, 20);
        assert_eq!(r.dct_denominator, 1);
        assert_eq!(r.model_input_hw, (64, 64));
        assert_eq!(r.frame_size, (160, 120));
        assert!(r.end_to_end.p50_ms > 0.0 && r.fps > 0.0);
        assert!(r.end_to_end.max_ms >= r.inference.max_ms);
        let text = r.to_string();
        assert!(text.contains("inference") && text.contains("p99"), "{text}");
        let p = profile_model(&path, 5, 1).unwrap();
        assert_eq!(p.nodes.len(), p.by_op.iter().map(|o| o.1).sum::<usize>());
        assert!(p.total_ms > 0.0);
        assert!(p.to_string().contains("by operator"));
        // A raw YUYV camera: 640x480 for the 64 x 64 model, box-reduced by 4 (160 x 120).
        let set = FrameSet::Synthetic { width: 640, height: 480, count: 2 };
        let y = run_bench(&path, FrameSet::Yuyv(Box::new(set)), 10, 1, 3.0).unwrap();
        assert_eq!((y.input, y.dct_denominator, y.frame_size), ("YUYV", 4, (640, 480)));
        assert!(y.to_string().contains("colour conversion with a 4x4 box (160x120"), "{y}");
        assert!(y.decode.p50_ms > 0.0);
        std::fs::remove_dir_all(&dir).ok();
    }
}
