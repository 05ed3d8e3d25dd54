//! Real int8 execution of QDQ-quantized ONNX models in tract.
//!
//! `onnxruntime.quantization.quantize_static` (QDQ format) writes every quantized convolution as a
//! float `Conv` sandwiched between `DequantizeLinear` (activations and weights) and
//! `QuantizeLinear` (output). tract-onnx 0.23 imports that literally: the convolution runs in f32
//! and every tensor pays for a quantize and a dequantize pass, so int8 is *slower* than float.
//!
//! [`rewrite_qdq`] is a graph pass over the typed (not yet decluttered) model that replaces each
//! `DequantizeLinear(u8/i8) -> Conv(f32) -> QuantizeLinear(u8/i8)` sandwich by tract-core's
//! quantized `Conv` (`q_params = Some(u8)`), whose codegen runs the i8 x i8 -> i32 matrix kernels
//! (AVX-512 VNNI / AMX-INT8 / AVX2 on x86_64, dot-product kernels on arm64). The int8 weights and
//! i32 bias are recovered exactly from the folded float weights (per output channel:
//! `scale = max|w| / 127`, `q = round(w / scale)`), and the pass refuses (leaves in float) any
//! convolution whose weights are not int8 values on that grid, so it cannot silently quantize a
//! float model. Depthwise convolutions stay in float by default: tract has fast f32 depthwise
//! kernels but runs int8 depthwise as im2col plus one small matmul per group, which is slower.
//!
//! How the policy loader uses it (one call instead of `into_optimized`):
//!
//! ```no_run
//! # fn main() -> tract_onnx::prelude::TractResult<()> {
//! use tract_onnx::prelude::*;
//! let (plan, report) = gril_pilot::int8::load_optimized("models/gril_int8.onnx", &Default::default())?;
//! log::info!("int8: {report}");
//! let image = Tensor::zero::<u8>(&[1, 96, 96, 3])?;
//! let outputs = plan.run(tvec!(image.into()))?;
//! # Ok(()) }
//! ```
//!
//! or, when the loader already holds the typed model (after `into_typed()`, before
//! `into_optimized()`): `int8::rewrite_qdq(&mut typed, &opts)?;` then `typed.into_optimized()?`.
//! On a float model both are no-ops (the report says 0 rewritten).

use std::fmt;
use std::path::Path;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::{bail, AxesMapping, AxisOp, TractErrorContext};
use tract_onnx::tract_core::ops::cnn::Conv;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;
use tract_onnx::tract_core::ops::quant::{DequantizeLinearF32, QuantizeLinearI8, QuantizeLinearU8};
use tract_onnx::tract_core::optim::Optimizer;

/// Choices of the QDQ rewrite.
#[derive(Debug, Clone, PartialEq)]
pub struct RewriteOptions {
    /// Also rewrite depthwise / grouped convolutions (group > 1) to int8. Off by default: tract's
    /// f32 depthwise kernel is faster than its int8 grouped im2col path.
    pub quantize_grouped: bool,
    /// Largest allowed distance, in units of the per-channel weight step, between a folded float
    /// weight and the int8 grid. Weights further off mean the conv was not int8-quantized.
    pub weight_grid_tolerance: f32,
}

impl Default for RewriteOptions {
    fn default() -> Self {
        RewriteOptions { quantize_grouped: false, weight_grid_tolerance: 1e-3 }
    }
}

/// What [`rewrite_qdq`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RewriteReport {
    /// DQ -> Conv -> Q sandwiches now running as tract's quantized `Conv`.
    pub convs_rewritten: usize,
    /// Grouped (depthwise) convolutions left in f32 because of [`RewriteOptions::quantize_grouped`].
    pub grouped_left_float: usize,
    /// Convolutions in a sandwich whose weights are not on an int8 grid (left in f32).
    pub weights_not_int8: usize,
    /// Convolutions without a DQ input or a single Q successor (left in f32).
    pub not_sandwiched: usize,
}

impl fmt::Display for RewriteReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} conv(s) rewritten to int8, {} grouped left in f32, {} with non-int8 weights, {} not in a QDQ sandwich",
            self.convs_rewritten, self.grouped_left_float, self.weights_not_int8, self.not_sandwiched
        )
    }
}

/// Quantization parameters of a `QuantizeLinear` node as tract-onnx imports it.
#[derive(Debug, Clone, Copy)]
struct OutQ {
    /// Real scale (tract stores its reciprocal).
    scale: f32,
    zero_point: i32,
    dt: DatumType,
}

fn dequant_params(node: &TypedNode) -> Option<(f32, i32)> {
    let dq = node.op_as::<DequantizeLinearF32>()?;
    Some((dq.scale, dq.zero_point))
}

fn quant_params(node: &TypedNode) -> Option<OutQ> {
    let ew = node.op_as::<ElementWiseOp>()?;
    if let Some(q) = ew.0.downcast_ref::<QuantizeLinearU8>() {
        return Some(OutQ { scale: q.scale.recip(), zero_point: q.zero_point as i32, dt: u8::datum_type() });
    }
    if let Some(q) = ew.0.downcast_ref::<QuantizeLinearI8>() {
        return Some(OutQ { scale: q.scale.recip(), zero_point: q.zero_point as i32, dt: i8::datum_type() });
    }
    None
}

/// A 1x1, stride 1, dilation 1, unpadded, ungrouped NCHW conv on a batch of one.
fn pointwise_nchw(conv: &Conv, x_shape: &[usize]) -> bool {
    use tract_onnx::tract_core::ops::nn::DataFormat;
    let ps = &conv.pool_spec;
    x_shape.len() == 4
        && x_shape[0] == 1
        && ps.data_format == DataFormat::NCHW
        && conv.group == 1
        && ps.kernel_shape.iter().all(|&k| k == 1)
        && ps.strides().iter().all(|&s| s == 1)
        && ps.dilations().iter().all(|&d| d == 1)
        && ps.computed_padding(&x_shape[2..]).iter().all(|p| p.pad_before == 0 && p.pad_after == 0)
}

/// Per-output-channel symmetric int8 weights recovered from folded f32 OIHW (or any O-first)
/// weights. `None` when some weight is further than `tol` steps off the grid.
fn weights_to_i8(w: &Tensor, tol: f32) -> TractResult<Option<(Tensor, Tensor)>> {
    let co = w.shape()[0];
    let per = w.len() / co.max(1);
    let data = w.try_as_plain_ram()?.as_slice::<f32>()?.to_vec();
    let mut q = Vec::with_capacity(data.len());
    let mut scales = Vec::with_capacity(co);
    for c in 0..co {
        let row = &data[c * per..(c + 1) * per];
        let amax = row.iter().fold(0f32, |m, v| m.max(v.abs()));
        let s = if amax > 0.0 { amax / 127.0 } else { 1.0 };
        for &v in row {
            let r = (v / s).round();
            if !v.is_finite() || (v / s - r).abs() > tol || r.abs() > 127.0 {
                return Ok(None);
            }
            q.push(r as i8);
        }
        scales.push(s);
    }
    Ok(Some((tensor1(&q).into_shape(w.shape())?, tensor1(&scales))))
}

/// Rewrites every `DequantizeLinear -> Conv -> QuantizeLinear` sandwich of a typed model (as
/// `into_typed()` leaves it, before `into_optimized()`) into tract's quantized `Conv`.
///
/// Constants are propagated first (the weights' DequantizeLinear folds to f32). Outputs then
/// match the QDQ model up to one quantization step of each rewritten tensor (tract rounds the
/// i32 accumulator once instead of f32 math then rounding).
pub fn rewrite_qdq(model: &mut TypedModel, opts: &RewriteOptions) -> TractResult<RewriteReport> {
    Optimizer::prop_consts().optimize(model)?;
    let mut report = RewriteReport::default();
    let candidates: Vec<usize> =
        model.nodes().iter().filter(|n| n.op_as::<Conv>().is_some_and(|c| c.q_params.is_none())).map(|n| n.id).collect();
    for id in candidates {
        let node = model.node(id).clone();
        let conv = node.op_as::<Conv>().context("conv downcast")?.clone();
        let dq_node = model.node(node.inputs[0].node);
        let succ = &node.outputs[0].successors;
        let q_node = if succ.len() == 1 && !model.output_outlets()?.contains(&OutletId::new(id, 0)) {
            Some(model.node(succ[0].node))
        } else {
            None
        };
        let (Some((x_scale, x_zp)), Some(outq)) = (dequant_params(dq_node), q_node.and_then(quant_params)) else {
            report.not_sandwiched += 1;
            continue;
        };
        let q_id = q_node.map(|n| n.id).context("q node")?;
        if conv.group != 1 && !opts.quantize_grouped {
            report.grouped_left_float += 1;
            continue;
        }
        let x_outlet = dq_node.inputs[0];
        let x_dt = model.outlet_fact(x_outlet)?.datum_type.unquantized();
        let (Some(kernel), Some(bias)) =
            (model.outlet_fact(node.inputs[1])?.konst.clone(), model.outlet_fact(node.inputs[2])?.konst.clone())
        else {
            report.weights_not_int8 += 1;
            continue;
        };
        if kernel.datum_type() != f32::datum_type()
            || bias.datum_type() != f32::datum_type()
            || !(x_dt == u8::datum_type() || x_dt == i8::datum_type())
        {
            report.weights_not_int8 += 1;
            continue;
        }
        // Kernel layout: output channels first for OIHW / OHWI (what ONNX import produces).
        use tract_onnx::tract_core::ops::cnn::KernelFormat;
        if conv.kernel_fmt == KernelFormat::HWIO {
            report.weights_not_int8 += 1;
            continue;
        }
        let Some((k_i8, k_scale)) = weights_to_i8(&kernel, opts.weight_grid_tolerance)? else {
            report.weights_not_int8 += 1;
            continue;
        };
        let co = conv.output_channels();
        let k_scales = k_scale.try_as_plain_ram()?.as_slice::<f32>()?.to_vec();
        let b = bias.cast_to::<f32>()?;
        let b = b.try_as_plain_ram()?.as_slice::<f32>()?.to_vec();
        let bias_i32: Vec<i32> = (0..co)
            .map(|c| {
                let bv = if b.len() == 1 { b[0] } else { b[c] };
                (bv / (x_scale * k_scales[c])).round() as i32
            })
            .collect();

        let mut patch = TypedModelPatch::new(format!("int8 rewrite of {}", node.name));
        let x = patch.tap_model(model, x_outlet)?;
        let name = &node.name;
        let k = patch.add_const(format!("{name}.int8.kernel"), k_i8)?;
        let bias = patch.add_const(format!("{name}.int8.bias"), tensor1(&bias_i32))?;
        let x0 = patch.add_const(format!("{name}.int8.x0"), tensor0(x_zp))?;
        let xs = patch.add_const(format!("{name}.int8.x_scale"), tensor0(x_scale))?;
        let k0 = patch.add_const(format!("{name}.int8.k0"), tensor0(0i32))?;
        let ks = patch.add_const(format!("{name}.int8.k_scale"), k_scale)?;
        let y0 = patch.add_const(format!("{name}.int8.y0"), tensor0(outq.zero_point))?;
        let ys = patch.add_const(format!("{name}.int8.y_scale"), tensor0(outq.scale))?;
        let x_shape = model.outlet_fact(x_outlet)?.shape.as_concrete().map(|s| s.to_vec());
        let out = match x_shape.filter(|s| pointwise_nchw(&conv, s)) {
            // 1x1 stride-1 unpadded conv on [1, C, H, W]: one [Co, Ci] x [Ci, H*W] quantized
            // matmul. tract's own quantized Conv would batch over H (H small matmuls).
            Some(shape) => {
                let (ci, h, w) = (shape[1], shape[2], shape[3]);
                let x2 = patch.wire_node(
                    format!("{name}.int8.flatten"),
                    AxisOp::Reshape(0, tvec![1.to_dim(), ci.to_dim(), h.to_dim(), w.to_dim()], tvec![ci.to_dim(), (h * w).to_dim()]),
                    &[x],
                )?[0];
                let k2 = patch.wire_node(
                    format!("{name}.int8.kernel2d"),
                    AxisOp::Reshape(0, tvec![co.to_dim(), ci.to_dim(), 1.to_dim(), 1.to_dim()], tvec![co.to_dim(), ci.to_dim()]),
                    &[k],
                )?[0];
                let ks_axes = if patch.outlet_fact(ks)?.rank() == 1 { "m" } else { "" };
                let axes: AxesMapping = format!("kn,mk,m,,,,{ks_axes},,->mn").parse()?;
                let op = EinSum::newq(axes, i32::datum_type(), outq.dt);
                let y2 = patch.wire_node(format!("{name}.int8"), op, &[x2, k2, bias, x0, xs, k0, ks, y0, ys])?[0];
                patch.wire_node(
                    format!("{name}.int8.unflatten"),
                    AxisOp::Reshape(0, tvec![co.to_dim(), (h * w).to_dim()], tvec![1.to_dim(), co.to_dim(), h.to_dim(), w.to_dim()]),
                    &[y2],
                )?[0]
            }
            None => {
                let qconv = Conv { q_params: Some(outq.dt), ..conv.clone() };
                patch.wire_node(format!("{name}.int8"), qconv, &[x, k, bias, x0, xs, k0, ks, y0, ys])?[0]
            }
        };
        patch.shunt_outside(model, OutletId::new(q_id, 0), out)?;
        patch.apply(model)?;
        report.convs_rewritten += 1;
    }
    // Drop the now dead float convs and quantize/dequantize nodes.
    let cleaned = model.clone().into_compact()?;
    *model = cleaned;
    Ok(report)
}

/// Loads an ONNX file, applies [`rewrite_qdq`] and optimizes it into a runnable plan.
///
/// The input fact is taken from the model (the contract fixes `[1, H, W, 3]` u8).
pub fn load_optimized(
    path: impl AsRef<Path>,
    opts: &RewriteOptions,
) -> TractResult<(Arc<TypedRunnableModel>, RewriteReport)> {
    let path = path.as_ref();
    let mut typed = tract_onnx::onnx()
        .model_for_path(path)
        .with_context(|| format!("loading {}", path.display()))?
        .into_typed()?;
    // The contract's input is [1, H, W, 3] u8; a symbolic batch would stop shape-specific kernels.
    let fact = typed.input_fact(0)?.clone();
    if fact.shape.as_concrete().is_none() {
        bail!("{}: input shape {:?} is not concrete", path.display(), fact.shape);
    }
    let report = rewrite_qdq(&mut typed, opts)?;
    let plan = typed.into_optimized()?.into_runnable()?;
    Ok((plan, report))
}

/// Number of nodes per op name (e.g. to check that a rewritten model runs int8 matmuls).
pub fn op_census(model: &TypedModel) -> std::collections::BTreeMap<String, usize> {
    let mut m = std::collections::BTreeMap::new();
    for n in model.nodes() {
        *m.entry(n.op.name().to_string()).or_insert(0) += 1;
    }
    m
}
