//! The rewrite against the unrewritten QDQ graph, on a small model built in code:
//! u8 input -> [DQ -> 3x3 conv -> Q] -> [DQ -> depthwise 3x3 stride 2 -> Q]
//!          -> [DQ -> 1x1 conv -> Q] -> DQ -> f32 output.

use super::*;
use tract_onnx::tract_core::internal::{EvalContext, EvalOp};
use tract_onnx::tract_core::ops::cnn::{KernelFormat, PaddingSpec, PoolSpec};
use tract_onnx::tract_core::ops::nn::DataFormat;
use tract_onnx::tract_core::ops::quant::{quantize_linear_u8, DequantizeLinearF32};

/// Deterministic pseudo-random numbers in [0, 1).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32) / (1u64 << 24) as f32
    }
}

/// f32 weights on a per-output-channel int8 grid (what a QDQ model's folded weights are).
fn grid_weights(rng: &mut Lcg, shape: &[usize], step: f32) -> Tensor {
    let co = shape[0];
    let per: usize = shape[1..].iter().product();
    let mut v = Vec::with_capacity(co * per);
    for c in 0..co {
        let s = step * (1.0 + c as f32 * 0.1);
        for i in 0..per {
            // The first weight of each channel hits +-127 so that max|w| / 127 is the step.
            let q = if i == 0 {
                127.0
            } else {
                (rng.next() * 254.0 - 127.0).round()
            };
            v.push(q * s);
        }
    }
    tensor1(&v).into_shape(shape).unwrap()
}

fn conv(
    m: &mut TypedModel,
    name: &str,
    x: OutletId,
    w: Tensor,
    bias: Tensor,
    group: usize,
    stride: usize,
    pad: usize,
) -> OutletId {
    let (co, ci_g, kh, kw) = (w.shape()[0], w.shape()[1], w.shape()[2], w.shape()[3]);
    let pool_spec = PoolSpec {
        data_format: DataFormat::NCHW,
        kernel_shape: tvec![kh, kw],
        padding: PaddingSpec::Explicit(tvec![pad, pad], tvec![pad, pad]),
        dilations: None,
        strides: Some(tvec![stride, stride]),
        input_channels: ci_g * group,
        output_channels: co,
    };
    let op = Conv {
        pool_spec,
        kernel_fmt: KernelFormat::OIHW,
        group,
        q_params: None,
    };
    let w = m.add_const(format!("{name}.w"), w).unwrap();
    let b = m.add_const(format!("{name}.b"), bias).unwrap();
    m.wire_node(name, op, &[x, w, b]).unwrap()[0]
}

fn dq(m: &mut TypedModel, name: &str, x: OutletId, scale: f32, zp: i32) -> OutletId {
    m.wire_node(name, DequantizeLinearF32::new(scale, zp), &[x]).unwrap()[0]
}

fn q(m: &mut TypedModel, name: &str, x: OutletId, scale: f32, zp: u8) -> OutletId {
    m.wire_node(name, quantize_linear_u8(scale.recip(), zp), &[x]).unwrap()[0]
}

/// One layer of a QDQ test chain: `DQ -> conv -> Q`.
struct Layer {
    name: &'static str,
    /// OIHW weight shape.
    w: [usize; 4],
    /// Weight step (int8 grid) of the first output channel.
    step: f32,
    group: usize,
    stride: usize,
    pad: usize,
    /// Bias of output channel i: `bias.0 + bias.1 * i`.
    bias: (f32, f32),
    /// Scale and zero point of the layer's output quantization.
    out_q: (f32, u8),
}

/// A u8 [1, C, H, W] input, dequantized with `in_q`, then `layers` as QDQ sandwiches, then a
/// final DequantizeLinear to f32. Returns the model and the scale of its last quantized tensor.
fn qdq_chain(seed: u64, input: [usize; 4], in_q: (f32, i32), layers: &[Layer]) -> (TypedModel, f32) {
    let mut rng = Lcg(seed);
    let mut m = TypedModel::default();
    let x = m.add_source("image", u8::fact(input)).unwrap();
    let mut a = dq(&mut m, "dq_in", x, in_q.0, in_q.1);
    for (i, l) in layers.iter().enumerate() {
        if i > 0 {
            let (s, z) = layers[i - 1].out_q;
            a = dq(&mut m, &format!("dq_{}", l.name), a, s, z as i32);
        }
        let w = grid_weights(&mut rng, &l.w, l.step);
        let b = tensor1(&(0..l.w[0]).map(|c| l.bias.0 + l.bias.1 * c as f32).collect::<Vec<_>>());
        a = conv(&mut m, l.name, a, w, b, l.group, l.stride, l.pad);
        a = q(&mut m, &format!("q_{}", l.name), a, l.out_q.0, l.out_q.1);
    }
    let (s, z) = layers.last().map_or((in_q.0, in_q.1 as u8), |l| l.out_q);
    let y = dq(&mut m, "out", a, s, z as i32);
    m.select_output_outlets(&[y]).unwrap();
    (m, s)
}

/// The QDQ test model: 3x3 conv 3 -> 8, depthwise 3x3 stride 2, 1x1 conv 8 -> 16.
fn qdq_model() -> (TypedModel, f32) {
    qdq_chain(
        7,
        [1, 3, 12, 12],
        (0.02, 128),
        &[
            Layer { name: "conv0", w: [8, 3, 3, 3], step: 0.004, group: 1, stride: 1, pad: 1, bias: (-0.04, 0.01), out_q: (0.03, 100) },
            Layer { name: "dw1", w: [8, 1, 3, 3], step: 0.006, group: 8, stride: 2, pad: 1, bias: (0.0, 0.003), out_q: (0.025, 120) },
            Layer { name: "pw2", w: [16, 8, 1, 1], step: 0.005, group: 1, stride: 1, pad: 0, bias: (0.016, -0.002), out_q: (0.02, 110) },
        ],
    )
}

fn run(model: TypedModel, input: &Tensor) -> Vec<f32> {
    let plan = model.into_runnable().unwrap();
    let out = plan.run(tvec!(input.clone().into())).unwrap();
    out[0].try_as_plain_ram().unwrap().as_slice::<f32>().unwrap().to_vec()
}

fn inputs() -> Vec<Tensor> {
    let mut rng = Lcg(11);
    let noise: Vec<u8> = (0..3 * 12 * 12).map(|_| (rng.next() * 256.0) as u8).collect();
    // A "frame-like" input: smooth gradients, a bright blob, saturated corners.
    let smooth: Vec<u8> = (0..3 * 12 * 12)
        .map(|i| {
            let (c, y, x) = (i / 144, (i / 12) % 12, i % 12);
            let blob = if (y as i32 - 6).pow(2) + (x as i32 - 4).pow(2) < 6 {
                120
            } else {
                0
            };
            (20 * c + 10 * y + 5 * x + blob).min(255) as u8
        })
        .collect();
    vec![
        Tensor::from_shape(&[1, 3, 12, 12], &noise).unwrap(),
        Tensor::from_shape(&[1, 3, 12, 12], &smooth).unwrap(),
        Tensor::from_shape(&[1, 3, 12, 12], &[0u8; 432]).unwrap(),
        Tensor::from_shape(&[1, 3, 12, 12], &[255u8; 432]).unwrap(),
    ]
}

#[test]
fn rewritten_model_matches_qdq_and_runs_int8_ops() {
    let (model, out_scale) = qdq_model();
    let (rewritten, report) = optimize(model.clone(), &RewriteOptions::default()).unwrap();
    assert_eq!(report.convs_rewritten, 2, "{report}");
    assert_eq!(report.depthwise_rewritten, 1, "{report}");
    let census = op_census(&rewritten);
    assert!(census.contains_key("GrilQDepthWise"), "{census:?}");
    assert!(!census.contains_key("DepthWiseConv"), "f32 depthwise left: {census:?}");
    // Every float conv/matmul is gone: the only matmuls left multiply i8 (their c type is i32
    // inside, u8 out), and no f32 Conv/EinSum remains before codegen either.
    let mut decl = model.clone();
    decl.declutter().unwrap();
    rewrite_qdq(&mut decl, &RewriteOptions::default()).unwrap();
    for n in decl.nodes() {
        if let Some(c) = n.op_as::<Conv>() {
            assert!(c.q_params.is_some(), "float conv left: {}", n.name);
        }
        if let Some(e) = n.op_as::<EinSum>() {
            assert!(e.q_params.is_some(), "float einsum left: {}", n.name);
        }
    }
    let plain = model.into_optimized().unwrap();
    let mut worst = 0f32;
    for x in inputs() {
        let a = run(plain.clone(), &x);
        let b = run(rewritten.clone(), &x);
        assert_eq!(a.len(), b.len());
        for (u, v) in a.iter().zip(&b) {
            worst = worst.max((u - v).abs());
        }
    }
    // Integer requantization against f32-then-round may differ by one step per layer; three
    // quantized layers in a row: at most 3 output steps.
    assert!(
        worst <= 3.0 * out_scale + 1e-6,
        "max diff {worst} > 3 steps of {out_scale}"
    );
}

#[test]
fn float_weights_are_left_alone() {
    let mut rng = Lcg(3);
    let mut m = TypedModel::default();
    let x = m.add_source("image", u8::fact([1, 3, 8, 8])).unwrap();
    let a = dq(&mut m, "dq0", x, 0.02, 128);
    // Off-grid weights: a float model with Q/DQ around, must not be re-quantized silently.
    let w: Vec<f32> = (0..4 * 3 * 3 * 3).map(|_| rng.next() - 0.5).collect();
    let a = conv(
        &mut m,
        "conv0",
        a,
        tensor1(&w).into_shape(&[4, 3, 3, 3]).unwrap(),
        tensor1(&[0f32; 4]),
        1,
        1,
        1,
    );
    let a = q(&mut m, "q0", a, 0.03, 100);
    let y = dq(&mut m, "out", a, 0.03, 100);
    m.select_output_outlets(&[y]).unwrap();
    let (_, report) = optimize(m, &RewriteOptions::default()).unwrap();
    assert_eq!(report.convs_rewritten, 0, "{report}");
    assert_eq!(report.weights_not_int8, 1, "{report}");
}

#[test]
fn depthwise_op_matches_reference_arithmetic() {
    // Channel counts below, at and past a vector width (AVX2: 16- and 8-channel blocks and a
    // scalar rest: 2, 8, 19 = 16 + 3, 27 = 16 + 8 + 3, 40 = 2 x 16 + 8); both layouts; strides 1 and 2; odd
    // sizes so that stride 2 leaves a column of padding unused.
    for level in [super::LEVEL_AVX512, super::LEVEL_AVX2, super::LEVEL_PORTABLE] {
        for signed_out in [false, true] {
            for channels_last in [false, true] {
                for c in [2usize, 8, 16, 19, 27, 40] {
                    for stride in [1usize, 2] {
                        for hw in [5usize, 6] {
                            super::with_max_level(level, || depthwise_case(channels_last, c, hw, stride, signed_out, 1.0));
                        }
                    }
                }
                // Multipliers that take acc * multiplier out of the i32 range: the clamp
                // before vcvtps2dq acts (below 2^30 it is proven idle and skipped).
                super::with_max_level(level, || depthwise_case(channels_last, 27, 5, 1, signed_out, 1e9));
            }
        }
    }
}

fn depthwise_case(channels_last: bool, c_n: usize, hw: usize, stride: usize, signed_out: bool, mult_scale: f32) {
    // c_n channels, hw x hw, 3x3 pad 1, against a direct loop over CHW indices.
    let o = (hw + 2 - 3) / stride + 1;
    let x_chw: Vec<u8> = (0..c_n * hw * hw).map(|i| (i * 37 % 256) as u8).collect();
    let weights: Vec<i8> = (0..c_n * 9).map(|i| (i * 29 % 255) as i8).collect();
    let bias: Vec<i32> = (0..c_n).map(|i| 100 - 37 * i as i32).collect();
    let multiplier: Vec<f32> = (0..c_n).map(|i| (0.005 + 0.001 * (i % 7) as f32) * mult_scale).collect();
    // Signed cases: i8 input (the same bytes read as i8) and i8 output. Stride 2 on an even
    // size leaves the last padded column unused; 19 and 40 channels end in a partial vector.
    let x_val = |b: u8| if signed_out { b as i8 as i32 } else { b as i32 };
    let zx = if signed_out { -8 } else { 120 };
    let (input_shape, output_shape) = if channels_last {
        (tvec![1, hw, hw, c_n], tvec![1, o, o, c_n])
    } else {
        (tvec![c_n, hw, hw], tvec![c_n, o, o])
    };
    let op = QDepthWise {
        channels_last,
        input_shape: input_shape.clone(),
        output_shape,
        kernel_hw: (3, 3),
        strides: (stride, stride),
        pad_before: (1, 1),
        weights: weights.clone(),
        bias: bias.clone(),
        x_zero_point: zx,
        multiplier: multiplier.clone(),
        y_zero_point: if signed_out { 0 } else { 128 },
        y_dt: if signed_out { i8::datum_type() } else { u8::datum_type() },
        packed: Default::default(),
    };
    let x_in: Vec<u8> = if channels_last {
        (0..c_n * hw * hw)
            .map(|i| {
                let (p, c) = (i / c_n, i % c_n);
                x_chw[c * hw * hw + p]
            })
            .collect()
    } else {
        x_chw.clone()
    };
    let input = if signed_out {
        let xi: Vec<i8> = x_in.iter().map(|&b| b as i8).collect();
        Tensor::from_shape(&input_shape, &xi).unwrap()
    } else {
        Tensor::from_shape(&input_shape, &x_in).unwrap()
    };
    let out = op.eval(&EvalContext::out_of_plan(), tvec!(input.into())).unwrap();
    let got: Vec<i32> = if signed_out {
        out[0].try_as_plain_ram().unwrap().as_slice::<i8>().unwrap().iter().map(|&v| v as i32).collect()
    } else {
        out[0].try_as_plain_ram().unwrap().as_slice::<u8>().unwrap().iter().map(|&v| v as i32).collect()
    };
    let mut want = vec![0i32; c_n * o * o];
    for c in 0..c_n {
        for oy in 0..o as i32 {
            for ox in 0..o as i32 {
                let mut acc = bias[c];
                for ky in 0..3i32 {
                    for kx in 0..3i32 {
                        let (iy, ix) = (oy * stride as i32 + ky - 1, ox * stride as i32 + kx - 1);
                        let n = hw as i32;
                        if (0..n).contains(&iy) && (0..n).contains(&ix) {
                            let xv = x_val(x_chw[c * hw * hw + (iy * n + ix) as usize]) - zx;
                            acc += weights[c * 9 + (ky * 3 + kx) as usize] as i32 * xv;
                        }
                    }
                }
                let r = (acc as f32 * multiplier[c]).round_ties_even() as i64;
                let v = if signed_out { r.clamp(-128, 127) } else { (r + 128).clamp(0, 255) } as i32;
                let pix = oy as usize * o + ox as usize;
                let at = if channels_last { pix * c_n + c } else { c * o * o + pix };
                want[at] = v;
            }
        }
    }
    assert_eq!(got, want, "channels_last {channels_last}, {c_n} channels, {hw}x{hw}, stride {stride}, signed {signed_out}");
}

/// u8 NHWC [1, 16, 16, 3] input holding every byte in every channel, then the contract's
/// normalization chain, then (with `quantize`) a QuantizeLinear, as tract-onnx declutters it.
fn normalization_model(quantize: bool) -> TypedModel {
    use tract_onnx::tract_core::ops::{cast::cast, math};
    let mut m = TypedModel::default();
    let x = m.add_source("image", u8::fact([1, 16, 16, 3])).unwrap();
    let a = m.wire_node("cast", cast(f32::datum_type()), &[x]).unwrap()[0];
    let k = m.add_const("k255", tensor4(&[[[[1.0f32 / 255.0]]]])).unwrap();
    let a = m.wire_node("scale", math::mul(), &[a, k]).unwrap()[0];
    let mean = m.add_const("mean", tensor4(&[[[[0.485f32, 0.456, 0.406]]]])).unwrap();
    let a = m.wire_node("sub", math::sub(), &[a, mean]).unwrap()[0];
    let rstd = m.add_const("rstd", tensor4(&[[[[1.0f32 / 0.229, 1.0 / 0.224, 1.0 / 0.225]]]])).unwrap();
    let mut a = m.wire_node("div", math::mul(), &[a, rstd]).unwrap()[0];
    if quantize {
        a = q(&mut m, "q", a, 0.0186, 113);
        a = dq(&mut m, "out", a, 0.0186, 113);
    }
    m.select_output_outlets(&[a]).unwrap();
    m
}

#[test]
fn input_normalization_folds_into_an_exact_table() {
    let bytes: Vec<u8> = (0..16 * 16 * 3).map(|i| ((i / 3) % 256) as u8).collect();
    let input = Tensor::from_shape(&[1, 16, 16, 3], &bytes).unwrap();
    for quantize in [false, true] {
        let model = normalization_model(quantize);
        let plain = run(model.clone().into_optimized().unwrap(), &input);
        let (folded, n) = optimize_float(model.clone()).unwrap();
        assert_eq!(n, if quantize { 5 } else { 4 }, "ops folded");
        let census = op_census(&folded);
        assert_eq!(census.get("GrilChannelLut"), Some(&1), "{census:?}");
        assert!(!census.contains_key("Sub"), "{census:?}");
        let got = run(folded, &input);
        assert_eq!(plain, got, "quantize {quantize}");
        let (rewritten, report) = optimize(model, &RewriteOptions::default()).unwrap();
        assert_eq!(report.input_ops_folded, n);
        assert_eq!(run(rewritten, &input), plain);
    }
}

/// A MobileNetV2 inverted-residual block, QDQ: u8 [1, 3, 8, 8] -> [DQ -> 1x1 expand 3->16 ->
/// Q] -> [DQ -> depthwise 3x3 -> Q] -> [DQ -> 1x1 project 16->8 -> Q] -> DQ.
fn block_model() -> (TypedModel, f32) {
    qdq_chain(
        5,
        [1, 3, 8, 8],
        (0.02, 128),
        &[
            Layer { name: "expand", w: [16, 3, 1, 1], step: 0.01, group: 1, stride: 1, pad: 0, bias: (-0.08, 0.01), out_q: (0.03, 100) },
            Layer { name: "dw", w: [16, 1, 3, 3], step: 0.006, group: 16, stride: 1, pad: 1, bias: (0.0, 0.003), out_q: (0.025, 120) },
            Layer { name: "project", w: [8, 16, 1, 1], step: 0.005, group: 1, stride: 1, pad: 0, bias: (0.008, -0.002), out_q: (0.02, 110) },
        ],
    )
}

#[test]
fn depthwise_runs_channel_last_between_matmuls_without_transposes() {
    let (model, out_scale) = block_model();
    let (rewritten, report) = optimize(model.clone(), &RewriteOptions::default()).unwrap();
    assert_eq!((report.convs_rewritten, report.depthwise_rewritten), (2, 1), "{report}");
    // The depthwise op's axis moves are folded into the matmuls on either side.
    for n in rewritten.nodes() {
        if let Some(op) = n.op_as::<AxisOp>() {
            assert!(!matches!(op, AxisOp::Move(..)), "transpose left: {} {op:?}", n.name);
        }
    }
    let census = op_census(&rewritten);
    assert!(census.contains_key("GrilQDepthWise"), "{census:?}");
    let plain = model.into_optimized().unwrap();
    let mut rng = Lcg(17);
    let mut worst = 0f32;
    for _ in 0..4 {
        let x: Vec<u8> = (0..3 * 64).map(|_| (rng.next() * 256.0) as u8).collect();
        let x = Tensor::from_shape(&[1, 3, 8, 8], &x).unwrap();
        for (u, v) in run(plain.clone(), &x).iter().zip(&run(rewritten.clone(), &x)) {
            worst = worst.max((u - v).abs());
        }
    }
    assert!(worst <= 3.0 * out_scale + 1e-6, "max diff {worst} > 3 steps of {out_scale}");
}

#[test]
fn pointwise_op_matches_reference_arithmetic() {
    // Pixel counts off the 6-pixel tile (rests of 1 to 5 pixels), k off a multiple of 4 (6, 19,
    // 579: padded), channel counts off the 16-lane blocks (one, two and
    // three blocks), pixels split over AVX2 chunks with a rest (200 at k = 1024: 128 + 72), both layouts each side, u8 and i8 output, VNNI, AVX2 and portable paths
    // (each where this CPU has it; a level the CPU lacks runs the next one down).
    for level in [super::LEVEL_AVX512, super::LEVEL_AVX2, super::LEVEL_PORTABLE] {
        for (hw, ci, co) in [(13usize, 12usize, 40usize), (6, 4, 16), (1, 8, 3), (50, 32, 20), (9, 16, 33), (11, 8, 16), (4, 20, 48), (1, 579, 33), (7, 6, 20), (5, 19, 16), (200, 1024, 20)] {
            for in_last in [false, true] {
                for out_last in [false, true] {
                    for signed in [false, true] {
                        super::with_max_level(level, || pointwise_case(hw, ci, co, in_last, out_last, signed, 1.0));
                    }
                }
            }
        }
    }
}

#[test]
fn pointwise_op_saturates_huge_multipliers_on_every_path() {
    // Multipliers large enough that acc * multiplier leaves the i32 range (the AVX2 kernel's
    // clamp before vcvtps2dq then acts; below 2^30 it is proven idle and skipped).
    for level in [super::LEVEL_AVX512, super::LEVEL_AVX2, super::LEVEL_PORTABLE] {
        for out_last in [false, true] {
            for signed in [false, true] {
                super::with_max_level(level, || pointwise_case(13, 40, 20, true, out_last, signed, 1e9));
            }
        }
    }
}

fn pointwise_case(hw: usize, ci: usize, co: usize, in_last: bool, out_last: bool, signed: bool, mult_scale: f32) {
    let x_pk: Vec<u8> = (0..hw * ci).map(|i| (i * 53 % 256) as u8).collect(); // [hw][ci]
    let w: Vec<i8> = (0..co * ci).map(|i| ((i * 71 % 255) as i32 - 127) as i8).collect();
    let bias: Vec<i32> = (0..co).map(|o| 500 - 97 * o as i32).collect();
    let mult: Vec<f32> = (0..co).map(|o| (0.0004 + 0.00007 * (o % 5) as f32) * mult_scale).collect();
    let (zx, zy) = (117, if signed { -3 } else { 121 });
    let dt = if signed { i8::datum_type() } else { u8::datum_type() };
    let op = QPointwise::new(hw, ci, co, in_last, out_last, w.clone(), bias.clone(), zx, &mult, zy, dt).unwrap();
    let x_in: Vec<u8> = if in_last {
        x_pk.clone()
    } else {
        (0..ci * hw).map(|i| x_pk[(i % hw) * ci + i / hw]).collect()
    };
    let shape = if in_last { [hw, ci] } else { [ci, hw] };
    let out = op
        .eval(&EvalContext::out_of_plan(), tvec!(Tensor::from_shape(&shape, &x_in).unwrap().into()))
        .unwrap();
    let got: Vec<i32> = if signed {
        out[0].try_as_plain_ram().unwrap().as_slice::<i8>().unwrap().iter().map(|&v| v as i32).collect()
    } else {
        out[0].try_as_plain_ram().unwrap().as_slice::<u8>().unwrap().iter().map(|&v| v as i32).collect()
    };
    let mut want = vec![0i32; hw * co];
    for p in 0..hw {
        for o in 0..co {
            let acc: i32 = bias[o] + (0..ci).map(|k| (x_pk[p * ci + k] as i32 - zx) * w[o * ci + k] as i32).sum::<i32>();
            let r = (acc as f32 * mult[o]).round_ties_even() as i64 + zy as i64;
            let v = if signed { r.clamp(-128, 127) } else { r.clamp(0, 255) } as i32;
            want[if out_last { p * co + o } else { o * hw + p }] = v;
        }
    }
    assert_eq!(got, want, "hw {hw} ci {ci} co {co} in_last {in_last} out_last {out_last} signed {signed}");
}

/// Time per eval of the depthwise op on MobileNetV2-0.5@96 shapes (not a timed assertion; run
/// with `cargo test --release --lib depthwise_speed -- --ignored --nocapture`).
#[test]
#[ignore]
fn depthwise_speed() {
    for (channels_last, c, hw, stride) in [(true, 96usize, 24usize, 1usize), (true, 48, 48, 2), (true, 16, 48, 1), (true, 288, 6, 1), (true, 960, 3, 1), (true, 96, 112, 2), (true, 144, 56, 1), (false, 96, 24, 1)] {
        let o = (hw + 2 - 3) / stride + 1;
        let (input_shape, output_shape) = if channels_last {
            (tvec![1, hw, hw, c], tvec![1, o, o, c])
        } else {
            (tvec![c, hw, hw], tvec![c, o, o])
        };
        let op = QDepthWise {
            channels_last,
            input_shape: input_shape.clone(),
            output_shape,
            kernel_hw: (3, 3),
            strides: (stride, stride),
            pad_before: (1, 1),
            weights: (0..c * 9).map(|i| (i * 29 % 255) as i8).collect(),
            bias: vec![3; c],
            x_zero_point: 120,
            multiplier: vec![0.01; c],
            y_zero_point: 128,
            y_dt: u8::datum_type(),
            packed: Default::default(),
        };
        let x: Vec<u8> = (0..c * hw * hw).map(|i| (i * 37 % 256) as u8).collect();
        let input: TValue = Tensor::from_shape(&input_shape, &x).unwrap().into();
        let n = 300;
        let t0 = std::time::Instant::now();
        for _ in 0..n {
            std::hint::black_box(op.eval(&EvalContext::out_of_plan(), tvec!(input.clone())).unwrap());
        }
        let us = t0.elapsed().as_secs_f64() * 1e6 / n as f64;
        let macs = (c * o * o * 9) as f64;
        println!("dw {} c {c} {hw}x{hw} s{stride}: {us:.1} us, {:.2} GMAC/s", if channels_last { "HWC" } else { "CHW" }, macs / us / 1e3);
    }
}

#[test]
fn full_conv_as_im2col_matmul_matches_reference() {
    // 3x3 stride 2 pad 1 conv, 3 -> 8 channels, u8 NHWC and NCHW, against a direct loop in i32
    // (the QIm2col + QPointwise pair the rewrite builds for the stem conv).
    for channels_last in [true, false] {
        let (h, w, ci, co) = (7usize, 6usize, 3usize, 8usize);
        let (oh, ow) = ((h + 2 - 3) / 2 + 1, (w + 2 - 3) / 2 + 1);
        let x_hwc: Vec<u8> = (0..h * w * ci).map(|i| (i * 41 % 256) as u8).collect();
        let x_in: Vec<u8> = if channels_last {
            x_hwc.clone()
        } else {
            (0..ci * h * w).map(|i| x_hwc[(i % (h * w)) * ci + i / (h * w)]).collect()
        };
        let shape: TVec<usize> = if channels_last { tvec![1, h, w, ci] } else { tvec![1, ci, h, w] };
        let im = QIm2col {
            channels_last,
            input_shape: shape.clone(),
            out_hw: (oh, ow),
            kernel_hw: (3, 3),
            strides: (2, 2),
            pad_before: (1, 1),
            x_zero_point: 113,
        };
        let k = im.k();
        assert_eq!(k, 28);
        let w_oihw: Vec<i8> = (0..co * ci * 9).map(|i| ((i * 37 % 251) as i32 - 125) as i8).collect();
        let mut w_k = vec![0i8; co * k];
        for o in 0..co {
            for c in 0..ci {
                for t in 0..9 {
                    w_k[o * k + t * ci + c] = w_oihw[(o * ci + c) * 9 + t];
                }
            }
        }
        let mult = vec![0.0009f32; co];
        let mm = QPointwise::new(oh * ow, k, co, true, true, w_k, vec![7; co], 113, &mult, 128, u8::datum_type()).unwrap();
        let cols = im
            .eval(&EvalContext::out_of_plan(), tvec!(Tensor::from_shape(&shape, &x_in).unwrap().into()))
            .unwrap();
        let y = mm.eval(&EvalContext::out_of_plan(), cols).unwrap();
        let got = y[0].try_as_plain_ram().unwrap().as_slice::<u8>().unwrap().to_vec();
        for oy in 0..oh {
            for ox in 0..ow {
                for o in 0..co {
                    let mut acc = 7i32;
                    for c in 0..ci {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (iy, ix) = ((oy * 2 + ky) as isize - 1, (ox * 2 + kx) as isize - 1);
                                if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                                    let xv = x_hwc[(iy as usize * w + ix as usize) * ci + c] as i32 - 113;
                                    acc += xv * w_oihw[(o * ci + c) * 9 + ky * 3 + kx] as i32;
                                }
                            }
                        }
                    }
                    let v = ((acc as f32 * 0.0009).round_ties_even() as i32 + 128).clamp(0, 255) as u8;
                    assert_eq!(got[(oy * ow + ox) * co + o], v, "channels_last {channels_last} at {oy},{ox},{o}");
                }
            }
        }
    }
}

/// The shipped GRIL int8 model, rewritten, gives bit-identical outputs with every kernel path
/// (AVX-512, AVX2, portable; each where this CPU has it), and no quantized matmul or conv is
/// left to tract (whose requantization rounds differently). This is what makes a lockstep SITL
/// flight the same on every machine.
#[test]
fn shipped_gril_int8_is_bit_identical_on_every_kernel_path() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/gril_int8.onnx");
    let (plan, report) = load_optimized(&path, &RewriteOptions::default()).unwrap();
    let census = op_census(plan.model());
    assert!(census.contains_key("GrilQPointwise") && census.contains_key("GrilQDepthWise"), "{census:?}");
    for (op, n) in &census {
        assert!(
            !op.contains("EinSum") && !op.contains("Conv") && !op.contains("Mmm") && !op.to_lowercase().contains("matmul"),
            "{op} x {n} left to tract: {census:?} ({report})"
        );
    }
    let fact = plan.model().input_fact(0).unwrap().clone();
    let shape = fact.shape.as_concrete().unwrap().to_vec();
    let n: usize = shape.iter().product();
    // A context model's second input (the shipped GRIL has one: turn memory + body velocity).
    let context = (plan.model().inputs.len() > 1).then(|| {
        let f = plan.model().input_fact(1).unwrap().clone();
        let cshape = f.shape.as_concrete().unwrap().to_vec();
        let width: usize = cshape.iter().product();
        (cshape, width)
    });
    let mut rng = Lcg(5);
    for frame in 0..3 {
        let x: Vec<u8> = (0..n)
            .map(|i| if frame == 0 { (rng.next() * 256.0) as u8 } else { ((i * (7 + frame)) % 251) as u8 })
            .collect();
        let x = Tensor::from_shape(&shape, &x).unwrap();
        let c = context.as_ref().map(|(cshape, width)| {
            let vals: Vec<f32> = [[1.0f32, 0.5, -0.25], [0.0, 0.0, 0.0], [-1.0, 1.2, 0.3]][frame][..*width].to_vec();
            Tensor::from_shape(cshape, &vals).unwrap()
        });
        let outs: Vec<Vec<Vec<u32>>> = [super::LEVEL_AVX512, super::LEVEL_AVX2, super::LEVEL_PORTABLE]
            .iter()
            .map(|&level| {
                super::with_max_level(level, || {
                    let inputs = match &c {
                        Some(c) => tvec!(x.clone().into(), c.clone().into()),
                        None => tvec!(x.clone().into()),
                    };
                    let out = plan.run(inputs).unwrap();
                    out.iter()
                        .map(|t| t.try_as_plain_ram().unwrap().as_slice::<f32>().unwrap().iter().map(|v| v.to_bits()).collect())
                        .collect()
                })
            })
            .collect();
        assert_eq!(outs[0], outs[1], "AVX-512 vs AVX2, frame {frame}");
        assert_eq!(outs[1], outs[2], "AVX2 vs portable, frame {frame}");
    }
}

/// The residual-add fusion changes no bit of the shipped model's outputs (it computes the same
/// f32 operations as tract's DequantizeLinear + Add + QuantizeLinear, in one pass).
#[test]
fn shipped_gril_int8_outputs_are_the_same_with_and_without_the_add_fusion() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/gril_int8.onnx");
    let (fused, report) = load_optimized(&path, &RewriteOptions::default()).unwrap();
    assert!(report.adds_fused > 0, "{report}");
    assert!(op_census(fused.model()).contains_key("GrilQResidualAdd"));
    let (plain, report) = load_optimized(&path, &RewriteOptions { fuse_residual_adds: false, ..Default::default() }).unwrap();
    assert_eq!(report.adds_fused, 0);
    let shape = fused.model().input_fact(0).unwrap().shape.as_concrete().unwrap().to_vec();
    let n: usize = shape.iter().product();
    let cshape = (fused.model().inputs.len() > 1).then(|| fused.model().input_fact(1).unwrap().shape.as_concrete().unwrap().to_vec());
    let mut rng = Lcg(11);
    for frame in 0..4 {
        let x: Vec<u8> = (0..n).map(|i| if frame % 2 == 0 { (rng.next() * 256.0) as u8 } else { ((i * (5 + frame)) % 253) as u8 }).collect();
        let inputs = || {
            let mut v = tvec!(Tensor::from_shape(&shape, &x).unwrap().into_tvalue());
            if let Some(cs) = &cshape {
                let w: usize = cs.iter().product();
                let vals: Vec<f32> = (0..w).map(|i| (i as f32 * 0.37 + frame as f32 * 0.2).sin()).collect();
                v.push(Tensor::from_shape(cs, &vals).unwrap().into_tvalue());
            }
            v
        };
        let bits = |plan: &std::sync::Arc<TypedRunnableModel>| -> Vec<Vec<u32>> {
            plan.run(inputs())
                .unwrap()
                .iter()
                .map(|t| t.try_as_plain_ram().unwrap().as_slice::<f32>().unwrap().iter().map(|v| v.to_bits()).collect())
                .collect()
        };
        assert_eq!(bits(&fused), bits(&plain), "frame {frame}");
    }
}

/// Time per eval of the pointwise op on MobileNetV2-1.0@224 shapes, median of 7 rounds (not a
/// timed assertion; run with `cargo test --release --lib pointwise_speed -- --ignored --nocapture`).
#[test]
#[ignore]
fn pointwise_speed() {
    for (hw, ci, co, in_last, out_last) in [
        (12544usize, 16usize, 96usize, false, true),
        (12544, 28, 32, true, true),
        (12544, 32, 16, true, false),
        (3136, 24, 144, false, true),
        (3136, 144, 24, true, false),
        (196, 576, 96, true, false),
        (49, 320, 1280, false, false),
    ] {
        // PW_SHAPE=HWxCI: only that shape (for a profiler).
        if std::env::var("PW_SHAPE").is_ok_and(|s| s != format!("{hw}x{ci}")) {
            continue;
        }
        let w: Vec<i8> = (0..co * ci).map(|i| ((i * 71 % 255) as i32 - 127) as i8).collect();
        let op = QPointwise::new(hw, ci, co, in_last, out_last, w, vec![9; co], 117, &vec![0.0004; co], 3, u8::datum_type()).unwrap();
        let shape = if in_last { [hw, ci] } else { [ci, hw] };
        let x: Vec<u8> = (0..hw * ci).map(|i| (i * 53 % 256) as u8).collect();
        let input: TValue = Tensor::from_shape(&shape, &x).unwrap().into();
        let n = (20_000_000 / (hw * ci * co)).clamp(20, 2000);
        let mut rounds: Vec<f64> = (0..7)
            .map(|_| {
                let t0 = std::time::Instant::now();
                for _ in 0..n {
                    std::hint::black_box(op.eval(&EvalContext::out_of_plan(), tvec!(input.clone())).unwrap());
                }
                t0.elapsed().as_secs_f64() * 1e6 / n as f64
            })
            .collect();
        rounds.sort_by(f64::total_cmp);
        let us = rounds[3];
        println!(
            "pw {hw}x{ci} -> {co} ({} in, {} out): {us:.1} us, {:.1} GMAC/s",
            if in_last { "HWC" } else { "CHW" },
            if out_last { "HWC" } else { "CHW" },
            (hw * ci * co) as f64 / us / 1e3
        );
    }
}

/// The shipped GRIL int8's outputs on fixed frames, as f32 bits recorded on x86_64 (AVX2 and
/// AVX-512 VNNI machines give these bits). Every kernel path and every architecture must give
/// them: this is the test that an aarch64 build (portable paths, run under `qemu-aarch64`, see
/// docs/arm.md) and any future NEON kernel compute the same flight as x86. A new shipped model
/// changes them (its sha256 in models/MODELS.md changes too): the failure prints the new bits.
#[test]
fn shipped_gril_int8_outputs_are_the_recorded_bits() {
    const RECORDED: [[u32; 6]; 3] = [
        [0xbdb71b8b, 0x3f2d7a7b, 0x3ee62735, 0xbf3c5e8f, 0x3f10f26b, 0x3edb10e6],
        [0xbf3a3c94, 0x3ea7f857, 0x3d12d0bb, 0x3c12dfd5, 0x3f1ab8ba, 0x3ed98cc5],
        [0x00000000, 0x00000000, 0x3d92a082, 0xbe7320a3, 0x3f17be24, 0x3ed80958],
    ];
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/gril_int8.onnx");
    let (plan, _) = load_optimized(&path, &RewriteOptions::default()).unwrap();
    let shape = plan.model().input_fact(0).unwrap().shape.as_concrete().unwrap().to_vec();
    let n: usize = shape.iter().product();
    let cshape = (plan.model().inputs.len() > 1).then(|| plan.model().input_fact(1).unwrap().shape.as_concrete().unwrap().to_vec());
    let mut rng = Lcg(23);
    let got: Vec<Vec<u32>> = (0..3)
        .map(|frame| {
            let x: Vec<u8> = (0..n).map(|i| if frame == 1 { ((i * 13) % 251) as u8 } else { (rng.next() * 256.0) as u8 }).collect();
            let mut inputs = tvec!(Tensor::from_shape(&shape, &x).unwrap().into_tvalue());
            if let Some(cs) = &cshape {
                let w: usize = cs.iter().product();
                let vals: Vec<f32> = (0..w).map(|i| [0.5f32, -1.0, 0.25, 1.5, 0.0][(i + frame) % 5]).collect();
                inputs.push(Tensor::from_shape(cs, &vals).unwrap().into_tvalue());
            }
            plan.run(inputs)
                .unwrap()
                .iter()
                .flat_map(|t| t.try_as_plain_ram().unwrap().as_slice::<f32>().unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>())
                .collect()
        })
        .collect();
    let want: Vec<Vec<u32>> = RECORDED.iter().map(|r| r.to_vec()).collect();
    let hex: Vec<String> = got.iter().map(|r| format!("[{}]", r.iter().map(|b| format!("0x{b:08x}")).collect::<Vec<_>>().join(", "))).collect();
    assert_eq!(got, want, "the shipped model's output bits changed; now: [{}]", hex.join(", "));
}

/// A lockstep flight must not depend on what ran before on the same thread: the kernels keep
/// per-thread scratch buffers (pairs, chunk buffers, padded planes) that other layers, other
/// frames and other models (other rollouts of an evaluation on the same worker) wrote. The
/// shipped GRIL's outputs on six frames, in order on a fresh thread, must equal the same frames'
/// outputs in reverse order on a thread that ran every other shipped model first, and again with
/// two threads running at once.
#[test]
fn shipped_int8_outputs_do_not_depend_on_earlier_runs() {
    fn run_all(name: &str, order: &[usize]) -> Vec<(usize, Vec<u32>)> {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
        let (plan, _) = load_optimized(&root.join(name), &RewriteOptions::default()).unwrap();
        let shape = plan.model().input_fact(0).unwrap().shape.as_concrete().unwrap().to_vec();
        let n: usize = shape.iter().product();
        let cshape =
            (plan.model().inputs.len() > 1).then(|| plan.model().input_fact(1).unwrap().shape.as_concrete().unwrap().to_vec());
        order
            .iter()
            .map(|&frame| {
                let mut rng = Lcg(101 + frame as u64);
                let x: Vec<u8> = (0..n)
                    .map(|i| match frame % 3 {
                        0 => (rng.next() * 256.0) as u8,
                        1 => ((i * (13 + frame)) % 251) as u8,
                        _ => if (i / 97) % 2 == 0 { 250 } else { 3 },
                    })
                    .collect();
                let mut inputs = tvec!(Tensor::from_shape(&shape, &x).unwrap().into_tvalue());
                if let Some(cs) = &cshape {
                    let w: usize = cs.iter().product();
                    let vals: Vec<f32> = (0..w).map(|i| [0.5f32, -1.0, 0.25, 1.5, 0.0][(i + frame) % 5]).collect();
                    inputs.push(Tensor::from_shape(cs, &vals).unwrap().into_tvalue());
                }
                let bits = plan
                    .run(inputs)
                    .unwrap()
                    .iter()
                    .flat_map(|t| t.try_as_plain_ram().unwrap().as_slice::<f32>().unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>())
                    .collect();
                (frame, bits)
            })
            .collect()
    }
    let fresh = std::thread::spawn(|| run_all("gril_int8.onnx", &[0, 1, 2, 3, 4, 5])).join().unwrap();
    let dirty = std::thread::spawn(|| {
        for other in ["bc_int8.onnx", "agil_int8.onnx", "cgl_int8.onnx"] {
            run_all(other, &[5, 2, 0]);
        }
        let mut v = run_all("gril_int8.onnx", &[5, 4, 3, 2, 1, 0, 3]);
        v.sort_by_key(|(f, _)| *f);
        v.dedup_by(|a, b| a == b);
        v
    });
    let beside = std::thread::spawn(|| run_all("gril_int8.onnx", &[2, 0, 4, 1, 5, 3]));
    let dirty = dirty.join().unwrap();
    let mut beside = beside.join().unwrap();
    beside.sort_by_key(|(f, _)| *f);
    assert_eq!(dirty, fresh, "outputs depend on what ran before on the thread");
    assert_eq!(beside, fresh, "outputs depend on a second thread running at once");
}
