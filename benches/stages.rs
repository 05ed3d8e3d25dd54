//! Criterion benches of the per-frame stages: JPEG decode (640x480), resize to the model input,
//! and inference, on the built-in test model and, when `GRIL_BENCH_MODEL=<file.onnx>` is set,
//! on that model too (e.g. a shipped GRIL model or its int8 twin).
//!
//! `cargo bench -p gril-pilot --bench stages`

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};

use gril_pilot::camera::preprocess::{encode_jpeg, synthetic_scene};
use gril_pilot::camera::Preprocessor;
use gril_pilot::policy::testmodel::{build_test_model, TestModelSpec};
use gril_pilot::policy::{Method, Policy, PolicyOptions};

fn stages(c: &mut Criterion) {
    let (cw, ch) = (640u32, 480u32);
    let jpeg = encode_jpeg(&synthetic_scene(cw, ch, 3), cw, ch, 85).expect("encode");

    let mut models: Vec<(String, Policy)> = Vec::new();
    let spec = TestModelSpec::new(Method::Gril, 224, 224);
    models.push((
        "testmodel-224".into(),
        Policy::from_bytes(
            &build_test_model(&spec),
            "testmodel",
            PolicyOptions::default(),
        )
        .expect("test model"),
    ));
    if let Ok(path) = std::env::var("GRIL_BENCH_MODEL") {
        let threads = std::env::var("GRIL_BENCH_THREADS")
            .ok()
            .and_then(|t| t.parse().ok())
            .unwrap_or(1);
        match Policy::load(
            &path,
            PolicyOptions {
                threads,
                ..Default::default()
            },
        ) {
            Ok(p) => models.push((
                format!("{}-t{threads}", path.rsplit('/').next().unwrap_or(&path)),
                p,
            )),
            Err(e) => eprintln!("GRIL_BENCH_MODEL {path}: {e}"),
        }
    }

    let mut g = c.benchmark_group("decode");
    let mut pre = Preprocessor::new(cw, ch, 224, 224);
    g.bench_function("jpeg_640x480", |b| {
        b.iter(|| pre.decode(&jpeg).expect("decode"))
    });
    g.finish();

    // Where the scaled decode's time goes (issue 15): libjpeg-turbo at 1/1, 1/2, 1/4 and 1/8
    // scale, with and without its fancy (interpolating) chroma upsampling, at quality 85 (the
    // camera frames above) and 70. At 1/8 the inverse DCT is one coefficient per block and the
    // output is 80x60, so what is left is the entropy (Huffman) decoding of every coefficient,
    // which no scale avoids: the floor of any baseline-JPEG frame path.
    #[cfg(feature = "jpeg-dct-scaling")]
    for q in [85u8, 70] {
        let jq = encode_jpeg(&synthetic_scene(cw, ch, 3), cw, ch, q).expect("encode");
        let mut g = c.benchmark_group(format!("libjpeg_turbo_640x480_q{q}"));
        for denom in [1u32, 2, 4, 8] {
            for fancy in [true, false] {
                let (w, h) = (cw.div_ceil(denom) as usize, ch.div_ceil(denom) as usize);
                let mut out = vec![0u8; w * h * 3];
                let name = format!("1_{denom}{}", if fancy { "" } else { "_plain_upsampling" });
                g.bench_function(name, |b| {
                    b.iter(|| {
                        let mut d = mozjpeg::Decompress::new_mem(&jq).expect("header");
                        d.scale((8 / denom) as u8);
                        d.do_fancy_upsampling(fancy);
                        let mut s = d.rgb().expect("start");
                        s.read_scanlines_into(&mut out).expect("rows");
                        s.finish().expect("finish")
                    })
                });
            }
        }
        g.finish();
        eprintln!("libjpeg_turbo_640x480_q{q}: {} bytes", jq.len());
    }

    let mut g = c.benchmark_group("resize");
    for side in [128u32, 224] {
        let mut pre = Preprocessor::new(cw, ch, side, side);
        pre.decode(&jpeg).expect("decode");
        let mut out = vec![0u8; (side * side * 3) as usize];
        g.bench_with_input(BenchmarkId::new("640x480_to", side), &side, |b, _| {
            b.iter(|| pre.resize_decoded(&mut out).expect("resize"))
        });
    }
    // For comparison: fast_image_resize (SIMD, but it rebuilds its coefficient tables, ~450 heap
    // allocations, on every call).
    {
        use fast_image_resize::images::{Image, ImageRef};
        use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};
        let mut pre = Preprocessor::new(cw, ch, 224, 224);
        pre.decode(&jpeg).expect("decode");
        let mut src = vec![0u8; (cw * ch * 3) as usize];
        let mut same = Preprocessor::new(cw, ch, cw, ch);
        same.process(&jpeg, &mut src).expect("decode");
        let mut out = vec![0u8; 224 * 224 * 3];
        let mut resizer = Resizer::new();
        let opts = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear));
        g.bench_function("fast_image_resize_640x480_to/224", |b| {
            b.iter(|| {
                let s = ImageRef::new(cw, ch, &src, PixelType::U8x3).expect("src");
                let mut d = Image::from_slice_u8(224, 224, &mut out, PixelType::U8x3).expect("dst");
                resizer.resize(&s, &mut d, &opts).expect("resize")
            })
        });
    }
    g.finish();

    // The latency histogram the loop records four samples a tick into (HdrHistogram since
    // issue 18: 16.2 ns a sample, exact count, mean and max included, against 28.8 ns for the
    // hand-written 1024-log-bin one it replaced; p50/p90/p99 1.10 µs against 0.64 µs, once a flight;
    // 2-core EPYC): one sample recorded, and the p50/p90/p99 a summary reads.
    let mut g = c.benchmark_group("latency_histogram");
    let samples_ms: Vec<f64> = (0..4096).map(|i| 0.2 + 30.0 * ((i * 7919) % 4096) as f64 / 4096.0).collect();
    let mut h = gril_pilot::pilot::LatencyHistogram::new();
    let mut i = 0usize;
    g.bench_function("record_ms", |b| {
        b.iter(|| {
            i = (i + 1) & 4095;
            h.record_ms(criterion::black_box(samples_ms[i]))
        })
    });
    g.bench_function("stats", |b| b.iter(|| h.stats()));
    g.finish();

    let mut g = c.benchmark_group("inference");
    for (name, policy) in &mut models {
        let (h, w) = policy.input_hw();
        let frame = synthetic_scene(w, h, 1);
        g.bench_function(name.as_str(), |b| {
            b.iter(|| policy.infer(&frame).expect("infer"))
        });
    }
    g.finish();
}

criterion_group!(benches, stages);
criterion_main!(benches);
