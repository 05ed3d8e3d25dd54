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

/// The QDQ test model, and the scale of its last quantized tensor.
fn qdq_model() -> (TypedModel, f32) {
    let mut rng = Lcg(7);
    let mut m = TypedModel::default();
    let x = m.add_source("image", u8::fact([1, 3, 12, 12])).unwrap();
    let a = dq(&mut m, "dq0", x, 0.02, 128);
    let w0 = grid_weights(&mut rng, &[8, 3, 3, 3], 0.004);
    let b0 = tensor1(&(0..8).map(|i| (i as f32 - 4.0) * 0.01).collect::<Vec<_>>());
    let a = conv(&mut m, "conv0", a, w0, b0, 1, 1, 1);
    let a = q(&mut m, "q0", a, 0.03, 100);
    let a = dq(&mut m, "dq1", a, 0.03, 100);
    let w1 = grid_weights(&mut rng, &[8, 1, 3, 3], 0.006);
    let b1 = tensor1(&(0..8).map(|i| i as f32 * 0.003).collect::<Vec<_>>());
    let a = conv(&mut m, "dw1", a, w1, b1, 8, 2, 1);
    let a = q(&mut m, "q1", a, 0.025, 120);
    let a = dq(&mut m, "dq2", a, 0.025, 120);
    let w2 = grid_weights(&mut rng, &[16, 8, 1, 1], 0.005);
    let b2 = tensor1(&(0..16).map(|i| (8.0 - i as f32) * 0.002).collect::<Vec<_>>());
    let a = conv(&mut m, "pw2", a, w2, b2, 1, 1, 0);
    let a = q(&mut m, "q2", a, 0.02, 110);
    let y = dq(&mut m, "out", a, 0.02, 110);
    m.select_output_outlets(&[y]).unwrap();
    (m, 0.02)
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
    for stride in [1usize, 2] {
        depthwise_case(stride);
    }
}

fn depthwise_case(stride: usize) {
    // 2 channels, 5x5, 3x3 pad 1, against a direct loop.
    let o = (5 + 2 - 3) / stride + 1;
    let x: Vec<u8> = (0..50).map(|i| (i * 37 % 256) as u8).collect();
    let weights: Vec<i8> = (0..18).map(|i| (i * 29 % 255) as i8).collect();
    let op = QDepthWiseChw {
        input_shape: tvec![2, 5, 5],
        output_shape: tvec![2, o, o],
        kernel_hw: (3, 3),
        strides: (stride, stride),
        pad_before: (1, 1),
        weights: weights.clone(),
        bias: vec![100, -50],
        x_zero_point: 120,
        multiplier: vec![0.01, 0.02],
        y_zero_point: 128,
        y_dt: u8::datum_type(),
    };
    let input = Tensor::from_shape(&[2, 5, 5], &x).unwrap();
    let out = op.eval(&EvalContext::out_of_plan(), tvec!(input.into())).unwrap();
    let got = out[0].try_as_plain_ram().unwrap().as_slice::<u8>().unwrap().to_vec();
    let mut want = vec![];
    for c in 0..2 {
        for oy in 0..o as i32 {
            for ox in 0..o as i32 {
                let mut acc = op.bias[c];
                for ky in 0..3i32 {
                    for kx in 0..3i32 {
                        let (iy, ix) = (oy * stride as i32 + ky - 1, ox * stride as i32 + kx - 1);
                        if (0..5).contains(&iy) && (0..5).contains(&ix) {
                            let xv = x[c * 25 + (iy * 5 + ix) as usize] as i32 - 120;
                            acc += weights[c * 9 + (ky * 3 + kx) as usize] as i32 * xv;
                        }
                    }
                }
                let v = (acc as f32 * op.multiplier[c]).round_ties_even() as i32 + 128;
                want.push(v.clamp(0, 255) as u8);
            }
        }
    }
    assert_eq!(got, want, "stride {stride}");
}
