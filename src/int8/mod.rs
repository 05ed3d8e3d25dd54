//! Real int8 execution of QDQ-quantized ONNX models in tract.
//!
//! `onnxruntime.quantization.quantize_static` (QDQ format) writes every quantized convolution as a
//! float `Conv` sandwiched between `DequantizeLinear` (activations and weights) and
//! `QuantizeLinear` (output). tract-onnx 0.23 imports that literally: the convolution runs in f32
//! and every tensor pays for a quantize and a dequantize pass, so int8 is *slower* than float.
//!
//! [`optimize`] runs tract's declutter, then this module's passes, then tract's codegen:
//!
//! 1. [`fold_input_lut`]: the contract's input normalization (`Cast -> Mul -> Sub -> Mul`, and
//!    the int8 model's first `QuantizeLinear`) becomes one per-channel byte table
//!    ([`ChannelLut`]), computed by running the chain itself on all 256 bytes (exact).
//! 2. [`rewrite_qdq`] replaces each `DequantizeLinear(u8/i8) -> Conv/EinSum(f32) [-> bias Add]
//!    -> QuantizeLinear(u8/i8)` sandwich of the decluttered graph:
//!    - depthwise convs by [`QDepthWise`] (AVX-512 or AVX2 channel-last, else portable; tract runs a
//!      quantized depthwise conv as im2col + one matmul per channel: 440 ms at 224x224). A
//!      channel-first conv is wrapped in two axis moves, which the next step folds into its
//!      neighbours;
//!    - pointwise convs and Gemm heads on u8 activations by [`QPointwise`], an AVX-512 VNNI
//!      matmul (12 accumulator registers, weights packed at load), else AVX2 (`vpmaddwd` on
//!      widened pairs), else portable, reading and writing channel-last where the depthwise op
//!      next to it wants it;
//!    - full convs (the 3x3 stem, the extra 3x3 conv) by [`QIm2col`] + [`QPointwise`];
//!    - residual adds, `QuantizeLinear(DequantizeLinear(a) + DequantizeLinear(b))` on u8, by
//!      [`QResidualAdd`] (the same f32 operations in one pass: the same bytes, no f32 tensors).
//!
//!    Every kernel path computes the same integer arithmetic and rounds the same way (tested
//!    bit for bit against a direct loop), so a model's outputs are identical on every CPU. That
//!    is what makes a lockstep SITL flight the same flight on an AVX-512 and an AVX2 machine;
//!    tract's own quantized matmul (which the rewrite used without VNNI before) requantizes with
//!    a fixed-point multiplier and differs from these kernels by one step here and there.
//! 3. [`exact_activations`]: the heads' f32 `Tanh` / `Sigmoid`, which tract runs with a
//!    per-CPU approximation (AVX-512, FMA or generic), become [`ExactActivation`] (f64, rounded
//!    once), the last machine-dependent ops of a rewritten int8 model.
//!
//! The int8 weights and i32 bias are recovered exactly from the folded float weights (per
//! output channel or per tensor: `scale = max|w| / 127`, `q = round(w / scale)`), and the pass
//! leaves in float any op whose weights are not int8 values on that grid, so it cannot silently
//! quantize a float model. Outputs match the unrewritten QDQ model to about one quantization
//! step per layer (tests in `tests.rs`; each kernel also against a direct integer loop).
//!
//! How the policy loader uses it: replace `typed.into_optimized()` with
//!
//! ```no_run
//! # fn main() -> tract_onnx::prelude::TractResult<()> {
//! # use tract_onnx::prelude::*;
//! # let typed = TypedModel::default();
//! gril_pilot::int8::prefer_vnni_over_amx()?; // once, before the first model is loaded
//! let (typed, report) = gril_pilot::int8::optimize(typed, &Default::default())?;
//! log::info!("int8: {report}");
//! # Ok(()) }
//! ```
//!
//! or call [`load_optimized`] for a file; a float model gets [`optimize_float`] (the input
//! table only). Measured with `tools/bench_compare.sh` (one thread, GRIL-shaped models,
//! reports/2026-12-13-int8-bench): MobileNetV2 0.5 @ 96 int8 0.56 ms against tract f32 3.87 ms
//! and onnxruntime int8 0.66 ms; 1.0 @ 224 int8 5.09 ms against 22.64 and 5.14 ms.

mod activation;
mod depthwise;
mod input_lut;
mod pointwise;
mod residual;
mod transpose;

pub use activation::{exact_activations, Activation, ExactActivation};
pub use residual::{fuse_residual_adds, QResidualAdd};
pub use depthwise::QDepthWise;
pub use input_lut::{fold_input_lut, ChannelLut};
pub use pointwise::{vnni_available, QIm2col, QPointwise};

use std::fmt;
use std::path::Path;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::{bail, AxesMapping, AxisOp, TractErrorContext};
use tract_onnx::tract_core::ops::cnn::Conv;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;
use tract_onnx::tract_core::ops::quant::{DequantizeLinearF32, QuantizeLinearI8, QuantizeLinearU8};
use tract_onnx::tract_core::optim::Optimizer;

/// Round half to even with the 1.5 * 2^23 trick (exact for |v| < 2^22; the saturated range is
/// far inside it): vectorizes, unlike `f32::round_ties_even`. The kernels' portable paths use
/// it; their SIMD paths round with `vcvtps2dq` (the same rounding).
#[inline(always)]
pub(crate) fn round_even(v: f32) -> i32 {
    const MAGIC: f32 = 12_582_912.0;
    let v = v.clamp(-4_000_000.0, 4_000_000.0);
    ((v + MAGIC) - MAGIC) as i32
}

/// Requantizes 16 i32 accumulators: `sat(round_half_even(acc * mult) + zy)` as 16 bytes (i8
/// when `signed`, else u8). `vcvtps2dq` rounds to nearest even (the default MXCSR mode); the
/// clamp keeps the conversion in range.
///
/// # Safety
/// The CPU must have AVX-512 F/BW/VL.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl")]
#[inline]
pub(crate) unsafe fn requant16(
    acc: std::arch::x86_64::__m512i,
    mult: std::arch::x86_64::__m512,
    zy: std::arch::x86_64::__m512i,
    signed: bool,
) -> std::arch::x86_64::__m128i {
    use std::arch::x86_64::*;
    let v = _mm512_mul_ps(_mm512_cvtepi32_ps(acc), mult);
    let v = _mm512_min_ps(_mm512_max_ps(v, _mm512_set1_ps(-4_000_000.0)), _mm512_set1_ps(4_000_000.0));
    let q = _mm512_add_epi32(_mm512_cvtps_epi32(v), zy);
    if signed {
        _mm512_cvtsepi32_epi8(q)
    } else {
        _mm512_cvtusepi32_epi8(_mm512_max_epi32(q, _mm512_setzero_si512()))
    }
}

/// Kernel levels: every kernel has a portable path and SIMD paths that compute the same
/// integer arithmetic and the same rounding, so a model gives bit-identical outputs on every
/// CPU (and a lockstep flight is the same flight on every machine).
#[cfg_attr(not(test), allow(dead_code))]
pub(crate) const LEVEL_PORTABLE: u8 = 0;
/// AVX2 (x86_64).
pub(crate) const LEVEL_AVX2: u8 = 1;
/// AVX-512 F/BW/VL (and VNNI for the pointwise kernel).
pub(crate) const LEVEL_AVX512: u8 = 2;

thread_local! {
    /// Tests: the highest kernel level this thread may use (to compare every path on one CPU).
    static MAX_LEVEL: std::cell::Cell<u8> = const { std::cell::Cell::new(u8::MAX) };
}

/// Whether kernels on this thread may use level `level` (the CPU check is the caller's).
pub(crate) fn level_allowed(level: u8) -> bool {
    MAX_LEVEL.with(|m| m.get()) >= level
}

/// Runs `f` with the kernels limited to `level` on this thread (tests compare every path).
#[cfg(test)]
pub(crate) fn with_max_level<R>(level: u8, f: impl FnOnce() -> R) -> R {
    let before = MAX_LEVEL.with(|m| m.replace(level));
    let r = f();
    MAX_LEVEL.with(|m| m.set(before));
    r
}

/// Choices of the QDQ rewrite.
#[derive(Debug, Clone, PartialEq)]
pub struct RewriteOptions {
    /// Rewrite grouped convolutions that [`QDepthWise`] does not cover to tract's quantized
    /// `Conv`. Off by default: tract runs those as im2col plus one matmul per group, far slower
    /// than its f32 depthwise kernel.
    pub quantize_grouped: bool,
    /// Run depthwise convolutions (group = channels, channel-first or channel-last) with this crate's
    /// int8 kernel ([`QDepthWise`]) instead of f32. On by default.
    pub int8_depthwise: bool,
    /// Largest allowed distance, in units of the per-channel weight step, between a folded float
    /// weight and the int8 grid. Weights further off mean the conv was not int8-quantized.
    pub weight_grid_tolerance: f32,
    /// Run pointwise convs, full convs (through [`QIm2col`]) and Gemms on u8 activations with
    /// this crate's kernel ([`QPointwise`]: AVX-512 VNNI, AVX2 or portable, one arithmetic with
    /// the same results on every CPU; a k that is not a multiple of 4 is padded with zero
    /// weights) instead of tract's quantized matmul (whose requantization rounds differently).
    /// On by default.
    pub int8_pointwise: bool,
    /// Run residual adds (`QuantizeLinear(DequantizeLinear(a) + DequantizeLinear(b))` on u8)
    /// as one u8 op ([`QResidualAdd`], the same f32 arithmetic, bit-identical outputs) instead
    /// of four f32 passes. On by default.
    pub fuse_residual_adds: bool,
}

impl Default for RewriteOptions {
    fn default() -> Self {
        RewriteOptions {
            quantize_grouped: false,
            int8_depthwise: true,
            weight_grid_tolerance: 1e-3,
            int8_pointwise: true,
            fuse_residual_adds: true,
        }
    }
}

/// What [`rewrite_qdq`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RewriteReport {
    /// DQ -> Conv/matmul -> Q sandwiches now running in int8: [`QPointwise`] (with [`QIm2col`]
    /// for full convs), or tract's quantized `Conv` / `EinSum` where that does not apply (i8
    /// activations, or [`RewriteOptions::int8_pointwise`] off).
    pub convs_rewritten: usize,
    /// Depthwise sandwiches now running as [`QDepthWise`].
    pub depthwise_rewritten: usize,
    /// Grouped (depthwise) convolutions left in f32 because of [`RewriteOptions::quantize_grouped`].
    pub grouped_left_float: usize,
    /// Convolutions in a sandwich whose weights are not on an int8 grid (left in f32).
    pub weights_not_int8: usize,
    /// Convolutions without a DQ input or a single Q successor (left in f32).
    pub not_sandwiched: usize,
    /// Ops of the input normalization chain folded into one [`ChannelLut`] (by [`optimize`]).
    pub input_ops_folded: usize,
    /// f32 `Tanh` / `Sigmoid` ops replaced by [`ExactActivation`] (by [`optimize`]).
    pub activations_exact: usize,
    /// Residual adds (`Q(DQ(a) + DQ(b))`) now running as one u8 op, [`QResidualAdd`].
    pub adds_fused: usize,
}

impl fmt::Display for RewriteReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} conv/matmul(s) and {} depthwise rewritten to int8, {} grouped left in f32, {} with non-int8 weights, {} not in a QDQ sandwich, {} input ops folded into a table, {} activation(s) made machine-independent, {} residual add(s) fused",
            self.convs_rewritten,
            self.depthwise_rewritten,
            self.grouped_left_float,
            self.weights_not_int8,
            self.not_sandwiched,
            self.input_ops_folded,
            self.activations_exact,
            self.adds_fused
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
        return Some(OutQ {
            scale: q.scale.recip(),
            zero_point: q.zero_point as i32,
            dt: u8::datum_type(),
        });
    }
    if let Some(q) = ew.0.downcast_ref::<QuantizeLinearI8>() {
        return Some(OutQ {
            scale: q.scale.recip(),
            zero_point: q.zero_point as i32,
            dt: i8::datum_type(),
        });
    }
    None
}

/// A 1x1, stride 1, dilation 1, unpadded, ungrouped conv on a batch of one (any data format).
fn pointwise(conv: &Conv, x_shape: &[usize]) -> bool {
    let ps = &conv.pool_spec;
    let Ok(shape) = ps.data_format.shape(x_shape.iter().copied().collect::<TVec<usize>>()) else {
        return false;
    };
    shape.n().is_none_or(|n| *n == 1)
        && conv.group == 1
        && ps.kernel_shape.iter().all(|&k| k == 1)
        && ps.strides().iter().all(|&s| s == 1)
        && ps.dilations().iter().all(|&d| d == 1)
        && ps
            .computed_padding(shape.hw_dims())
            .iter()
            .all(|p| p.pad_before == 0 && p.pad_after == 0)
}

/// Per-output-channel symmetric int8 weights recovered from folded f32 OIHW (or any O-first)
/// weights. `None` when some weight is further than `tol` steps off the grid.
fn weights_to_i8(w: &Tensor, tol: f32) -> TractResult<Option<(Tensor, Tensor)>> {
    if let Some((q, s)) = weights_to_i8_grid(w, tol, false)? {
        return Ok(Some((q, s)));
    }
    weights_to_i8_grid(w, tol, true)
}

/// Symmetric int8 grid per output channel (`per_tensor == false`, scales [Co]) or for the whole
/// tensor (scalar scale).
fn weights_to_i8_grid(w: &Tensor, tol: f32, per_tensor: bool) -> TractResult<Option<(Tensor, Tensor)>> {
    let co = w.shape()[0];
    let per = w.len() / co.max(1);
    let data = w.try_as_plain_ram()?.as_slice::<f32>()?.to_vec();
    let mut q = Vec::with_capacity(data.len());
    let mut scales = Vec::with_capacity(co);
    let abs_max = |vals: &[f32]| vals.iter().fold(0f32, |m, v| m.max(v.abs()));
    // Per tensor: one maximum for all rows (computed once; per row it made the load quadratic).
    let tensor_amax = per_tensor.then(|| abs_max(&data));
    for c in 0..co {
        let row = &data[c * per..(c + 1) * per];
        let amax = tensor_amax.unwrap_or_else(|| abs_max(row));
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
    let scales = if per_tensor {
        tensor0(scales[0])
    } else {
        tensor1(&scales)
    };
    Ok(Some((tensor1(&q).into_shape(w.shape())?, scales)))
}

/// Rewrites the QDQ sandwiches of a decluttered typed model into int8 ops (see the module
/// docs); run tract's codegen (`model.optimize()`) afterwards. [`optimize`] does all three steps.
///
/// Constants are propagated first (the weights' DequantizeLinear folds to f32). Outputs then
/// match the QDQ model up to one quantization step of each rewritten tensor (the i32
/// accumulator is rounded once instead of f32 math then rounding).
pub fn rewrite_qdq(model: &mut TypedModel, opts: &RewriteOptions) -> TractResult<RewriteReport> {
    Optimizer::prop_consts().optimize(model)?;
    let mut report = RewriteReport::default();
    let candidates: Vec<usize> = model
        .nodes()
        .iter()
        .filter(|n| n.op_as::<Conv>().is_some_and(|c| c.q_params.is_none()))
        .map(|n| n.id)
        .collect();
    for id in candidates {
        match rewrite_conv(model, id, opts)? {
            ConvRewrite::NotSandwiched => report.not_sandwiched += 1,
            ConvRewrite::Depthwise => report.depthwise_rewritten += 1,
            ConvRewrite::WeightsNotInt8 => report.weights_not_int8 += 1,
            ConvRewrite::GroupedLeftFloat => report.grouped_left_float += 1,
            ConvRewrite::Rewritten => report.convs_rewritten += 1,
        }
    }
    // Drop the dead float convs (and their DQ nodes), so that the matmul pass below sees the
    // depthwise ops' axis moves as the only consumers of the tensors they read.
    let cleaned = model.clone().into_compact()?;
    *model = cleaned;
    let einsums: Vec<usize> = model
        .nodes()
        .iter()
        .filter(|n| {
            n.op_as::<EinSum>()
                .is_some_and(|e| e.q_params.is_none() && n.inputs.len() == 2)
        })
        .map(|n| n.id)
        .collect();
    for id in einsums {
        match rewrite_einsum(model, id, opts)? {
            Some(true) => report.convs_rewritten += 1,
            Some(false) => report.weights_not_int8 += 1,
            None => report.not_sandwiched += 1,
        }
    }
    // Drop the now dead float matmuls and quantize/dequantize nodes.
    let cleaned = model.clone().into_compact()?;
    *model = cleaned;
    if opts.fuse_residual_adds {
        report.adds_fused = fuse_residual_adds(model)?;
        let cleaned = model.clone().into_compact()?;
        *model = cleaned;
    }
    Ok(report)
}

/// What [`rewrite_conv`] did with one float conv.
enum ConvRewrite {
    /// Not between a DequantizeLinear and a QuantizeLinear.
    NotSandwiched,
    /// A depthwise conv, rewritten as [`QDepthWise`].
    Depthwise,
    /// Weights or bias not constant f32 on the int8 grid, or a layout this pass does not take.
    WeightsNotInt8,
    /// A grouped conv left in float (`quantize_grouped` off).
    GroupedLeftFloat,
    /// Rewritten as an int8 conv or matmul.
    Rewritten,
}

/// One float conv of a QDQ sandwich as int8: depthwise ([`rewrite_depthwise`]), a full conv as
/// im2col + matmul, a pointwise conv as one 2-D quantized matmul, or tract's quantized conv.
fn rewrite_conv(model: &mut TypedModel, id: usize, opts: &RewriteOptions) -> TractResult<ConvRewrite> {
    let node = model.node(id).clone();
    let conv = node.op_as::<Conv>().context("conv downcast")?.clone();
    let dq_node = model.node(node.inputs[0].node).clone();
    let succ = &node.outputs[0].successors;
    let q_node = if succ.len() == 1 && !model.output_outlets()?.contains(&OutletId::new(id, 0)) {
        Some(model.node(succ[0].node))
    } else {
        None
    };
    let (Some((x_scale, x_zp)), Some(outq)) = (dequant_params(&dq_node), q_node.and_then(quant_params)) else {
        return Ok(ConvRewrite::NotSandwiched);
    };
    let q_id = q_node.map(|n| n.id).context("q node")?;
    if conv.group != 1 && opts.int8_depthwise {
        match rewrite_depthwise(model, id, q_id, (x_scale, x_zp), outq, opts.weight_grid_tolerance)? {
            Some(true) => return Ok(ConvRewrite::Depthwise),
            Some(false) => return Ok(ConvRewrite::WeightsNotInt8),
            None => (),
        }
    }
    if conv.group != 1 && !opts.quantize_grouped {
        return Ok(ConvRewrite::GroupedLeftFloat);
    }
    let x_outlet = dq_node.inputs[0];
    let x_dt = model.outlet_fact(x_outlet)?.datum_type.unquantized();
    let (Some(kernel), Some(bias)) = (
        model.outlet_fact(node.inputs[1])?.konst.clone(),
        model.outlet_fact(node.inputs[2])?.konst.clone(),
    ) else {
        return Ok(ConvRewrite::WeightsNotInt8);
    };
    if kernel.datum_type() != f32::datum_type()
        || bias.datum_type() != f32::datum_type()
        || !(x_dt == u8::datum_type() || x_dt == i8::datum_type())
    {
        return Ok(ConvRewrite::WeightsNotInt8);
    }
    // Kernel layout: output channels first for OIHW / OHWI (what ONNX import produces).
    use tract_onnx::tract_core::ops::cnn::KernelFormat;
    if conv.kernel_fmt == KernelFormat::HWIO {
        return Ok(ConvRewrite::WeightsNotInt8);
    }
    let Some((k_i8, k_scale)) = weights_to_i8(&kernel, opts.weight_grid_tolerance)? else {
        return Ok(ConvRewrite::WeightsNotInt8);
    };
    let co = conv.output_channels();
    let k_scales = k_scale.try_as_plain_ram()?.as_slice::<f32>()?.to_vec();
    let k_scales = if k_scales.len() == 1 {
        vec![k_scales[0]; co]
    } else {
        k_scales
    };
    let b = bias.cast_to::<f32>()?;
    let b = b.try_as_plain_ram()?.as_slice::<f32>()?.to_vec();
    let bias_i32: Vec<i32> = (0..co)
        .map(|c| {
            let bv = if b.len() == 1 { b[0] } else { b[c] };
            (bv / (x_scale * k_scales[c])).round() as i32
        })
        .collect();

    if opts.int8_pointwise && x_dt == u8::datum_type() {
        if let Some(patch) = full_conv_as_matmul(model, &node, &conv, x_outlet, (x_scale, x_zp), outq, &k_i8, &k_scales, &bias_i32)? {
            patch.apply(model)?;
            return Ok(ConvRewrite::Rewritten);
        }
    }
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
    let out = match x_shape.filter(|s| pointwise(&conv, s)) {
        // 1x1 stride-1 unpadded conv on one image: a single [HW, Ci] x [Co, Ci] quantized
        // matmul (tract's own quantized Conv batches over H: H small matmuls).
        Some(shape) => {
            let c_last = conv.pool_spec.data_format.c_is_last();
            let ci = if c_last { shape[shape.len() - 1] } else { shape[1] };
            let hw: usize = shape.iter().product::<usize>() / ci;
            let from: TVec<TDim> = shape.iter().map(|d| d.to_dim()).collect();
            let flat: TVec<TDim> = if c_last {
                tvec![hw.to_dim(), ci.to_dim()]
            } else {
                tvec![ci.to_dim(), hw.to_dim()]
            };
            let x2 = patch.wire_node(
                format!("{name}.int8.flatten"),
                AxisOp::Reshape(0, from.clone(), flat),
                &[x],
            )?[0];
            let k_shape: TVec<TDim> = patch.outlet_fact(k)?.shape.iter().cloned().collect();
            let k2 = patch.wire_node(
                format!("{name}.int8.kernel2d"),
                AxisOp::Reshape(0, k_shape, tvec![co.to_dim(), ci.to_dim()]),
                &[k],
            )?[0];
            let ks_axes = if patch.outlet_fact(ks)?.rank() == 1 { "m" } else { "" };
            let (x_axes, y_axes) = if c_last { ("nk", "nm") } else { ("kn", "mn") };
            let axes: AxesMapping = format!("{x_axes},mk,m,,,,{ks_axes},,->{y_axes}").parse()?;
            let op = EinSum::newq(axes, i32::datum_type(), outq.dt);
            let y2 = patch.wire_node(format!("{name}.int8"), op, &[x2, k2, bias, x0, xs, k0, ks, y0, ys])?[0];
            let y_flat: TVec<TDim> = if c_last {
                tvec![hw.to_dim(), co.to_dim()]
            } else {
                tvec![co.to_dim(), hw.to_dim()]
            };
            let mut to = from;
            let c_axis = if c_last { to.len() - 1 } else { 1 };
            to[c_axis] = co.to_dim();
            patch.wire_node(format!("{name}.int8.unflatten"), AxisOp::Reshape(0, y_flat, to), &[y2])?[0]
        }
        None => {
            let qconv = Conv {
                q_params: Some(outq.dt),
                ..conv.clone()
            };
            patch.wire_node(format!("{name}.int8"), qconv, &[x, k, bias, x0, xs, k0, ks, y0, ys])?[0]
        }
    };
    patch.shunt_outside(model, OutletId::new(q_id, 0), out)?;
    patch.apply(model)?;
    Ok(ConvRewrite::Rewritten)
}

/// A full (ungrouped) conv on u8 activations as [`QIm2col`] + [`QPointwise`] (the VNNI
/// matmul), replacing the conv's Q output. `None`: a shape this path does not cover (grouped,
/// dilated, batch > 1, non-concrete shapes).
#[allow(clippy::too_many_arguments)]
fn full_conv_as_matmul(
    model: &TypedModel,
    node: &TypedNode,
    conv: &Conv,
    x_outlet: OutletId,
    (x_scale, x_zp): (f32, i32),
    outq: OutQ,
    k_i8: &Tensor,
    k_scales: &[f32],
    bias_i32: &[i32],
) -> TractResult<Option<TypedModelPatch>> {
    use tract_onnx::tract_core::ops::cnn::KernelFormat;
    let ps = &conv.pool_spec;
    let Some(x_shape) = model.outlet_fact(x_outlet)?.shape.as_concrete().map(|s| s.to_vec()) else {
        return Ok(None);
    };
    let q_out = OutletId::new(node.outputs[0].successors[0].node, 0);
    let Some(y_shape) = model.outlet_fact(q_out)?.shape.as_concrete().map(|s| s.to_vec()) else {
        return Ok(None);
    };
    let r = x_shape.len();
    let channels_last = ps.data_format.c_is_last();
    if conv.group != 1
        || ps.kernel_shape.len() != 2
        || conv.kernel_fmt != KernelFormat::OIHW
        || ps.dilations().iter().any(|&d| d != 1)
        || !(r == 3 || (r == 4 && x_shape[0] == 1))
        || y_shape.len() != r
        || !(0..=255).contains(&x_zp)
    {
        return Ok(None);
    }
    let (ci, (oh, ow)) = if channels_last {
        (x_shape[r - 1], (y_shape[r - 3], y_shape[r - 2]))
    } else {
        (x_shape[r - 3], (y_shape[r - 2], y_shape[r - 1]))
    };
    let (kh, kw) = (ps.kernel_shape[0], ps.kernel_shape[1]);
    let hw_in = if channels_last { &x_shape[r - 3..r - 1] } else { &x_shape[r - 2..] };
    let pad = ps.computed_padding(hw_in);
    let strides = ps.strides();
    let im2col = QIm2col {
        channels_last,
        input_shape: x_shape.iter().copied().collect(),
        out_hw: (oh, ow),
        kernel_hw: (kh, kw),
        strides: (strides[0], strides[1]),
        pad_before: (pad[0].pad_before, pad[1].pad_before),
        x_zero_point: x_zp as u8,
    };
    let k = im2col.k();
    // OIHW weights -> [O][ky][kx][c], zero-padded to k.
    let co = conv.output_channels();
    let src = k_i8.try_as_plain_ram()?.as_slice::<i8>()?.to_vec();
    if src.len() != co * ci * kh * kw {
        return Ok(None);
    }
    let mut w = vec![0i8; co * k];
    for o in 0..co {
        for c in 0..ci {
            for ky in 0..kh {
                for kx in 0..kw {
                    w[o * k + (ky * kw + kx) * ci + c] = src[((o * ci + c) * kh + ky) * kw + kx];
                }
            }
        }
    }
    let mult: Vec<f32> = k_scales.iter().map(|s| x_scale * s / outq.scale).collect();
    let mm = QPointwise::new(
        oh * ow,
        k,
        co,
        true,
        channels_last,
        w,
        bias_i32.to_vec(),
        x_zp,
        &mult,
        outq.zero_point,
        outq.dt,
    )?;
    let name = &node.name;
    let mut patch = TypedModelPatch::new(format!("int8 rewrite of {name}"));
    let x = patch.tap_model(model, x_outlet)?;
    let cols = patch.wire_node(format!("{name}.int8.im2col"), im2col, &[x])?[0];
    let y2 = patch.wire_node(format!("{name}.int8pw"), mm, &[cols])?[0];
    let y_flat: TVec<TDim> = if channels_last {
        tvec![(oh * ow).to_dim(), co.to_dim()]
    } else {
        tvec![co.to_dim(), (oh * ow).to_dim()]
    };
    let to: TVec<TDim> = y_shape.iter().map(|d| d.to_dim()).collect();
    let y = patch.wire_node(format!("{name}.int8.unflatten"), AxisOp::Reshape(0, y_flat, to), &[y2])?[0];
    patch.shunt_outside(model, q_out, y)?;
    Ok(Some(patch))
}

/// A DQ -> depthwise Conv -> Q sandwich (batch of one, channel multiplier 1, no dilation)
/// rewritten as [`QDepthWise`]. `None`: not that shape of conv.
fn rewrite_depthwise(
    model: &mut TypedModel,
    id: usize,
    q_id: usize,
    (x_scale, x_zp): (f32, i32),
    outq: OutQ,
    tol: f32,
) -> TractResult<Option<bool>> {
    use tract_onnx::tract_core::ops::cnn::KernelFormat;
    let node = model.node(id).clone();
    let Some(conv) = node.op_as::<Conv>() else {
        return Ok(None);
    };
    let x_outlet = model.node(node.inputs[0].node).inputs[0];
    let Some(x_shape) = model.outlet_fact(x_outlet)?.shape.as_concrete().map(|s| s.to_vec()) else {
        return Ok(None);
    };
    let Some(y_shape) = model
        .outlet_fact(OutletId::new(q_id, 0))?
        .shape
        .as_concrete()
        .map(|s| s.to_vec())
    else {
        return Ok(None);
    };
    let ps = &conv.pool_spec;
    let channels_last = ps.data_format.c_is_last();
    let batch_of_one = x_shape.len() == 3 || (x_shape.len() == 4 && x_shape[0] == 1);
    if !batch_of_one
        || ps.kernel_shape.len() != 2
        || conv.group != ps.input_channels
        || ps.input_channels != ps.output_channels
        || conv.kernel_fmt != KernelFormat::OIHW
        || ps.dilations().iter().any(|&d| d != 1)
        || y_shape.len() != x_shape.len()
    {
        return Ok(None);
    }
    let (Some(kernel), Some(bias)) = (
        model.outlet_fact(node.inputs[1])?.konst.clone(),
        model.outlet_fact(node.inputs[2])?.konst.clone(),
    ) else {
        return Ok(Some(false));
    };
    if kernel.datum_type() != f32::datum_type() || bias.datum_type() != f32::datum_type() {
        return Ok(Some(false));
    }
    let Some((k_i8, k_scale)) = weights_to_i8(&kernel, tol)? else {
        return Ok(Some(false));
    };
    let c = ps.input_channels;
    let ks = k_scale.try_as_plain_ram()?.as_slice::<f32>()?.to_vec();
    let ks = if ks.len() == 1 { vec![ks[0]; c] } else { ks };
    let b = bias.try_as_plain_ram()?.as_slice::<f32>()?.to_vec();
    let bias_i32 = (0..c)
        .map(|i| ((if b.len() == 1 { b[0] } else { b[i] }) / (x_scale * ks[i])).round() as i32)
        .collect();
    let r = x_shape.len();
    let hw = if channels_last { &x_shape[r - 3..r - 1] } else { &x_shape[r - 2..] };
    let pad = ps.computed_padding(hw);
    let strides = ps.strides();
    // Channel-first tensors: run channel-last between two axis moves; the matmul pass folds
    // them into the pointwise convs on either side (a matmul's operand axis order is free).
    let (c_axis, last) = (r - 3, r - 1);
    let to_last = |shape: &[usize]| -> TVec<usize> {
        let mut v: TVec<usize> = shape.iter().copied().collect();
        if !channels_last {
            let c = v.remove(c_axis);
            v.push(c);
        }
        v
    };
    let op = QDepthWise {
        channels_last: true,
        input_shape: to_last(&x_shape),
        output_shape: to_last(&y_shape),
        kernel_hw: (ps.kernel_shape[0], ps.kernel_shape[1]),
        strides: (strides[0], strides[1]),
        pad_before: (pad[0].pad_before, pad[1].pad_before),
        weights: k_i8.try_as_plain_ram()?.as_slice::<i8>()?.to_vec(),
        bias: bias_i32,
        x_zero_point: x_zp,
        multiplier: ks.iter().map(|k| x_scale * k / outq.scale).collect(),
        y_zero_point: outq.zero_point,
        y_dt: outq.dt,
        packed: Default::default(),
    };
    let mut patch = TypedModelPatch::new(format!("int8 depthwise {}", node.name));
    let mut x = patch.tap_model(model, x_outlet)?;
    if !channels_last {
        x = patch.wire_node(format!("{}.int8dw.to_hwc", node.name), AxisOp::Move(c_axis, last), &[x])?[0];
    }
    let mut y = patch.wire_node(format!("{}.int8dw", node.name), op, &[x])?[0];
    if !channels_last {
        y = patch.wire_node(format!("{}.int8dw.to_chw", node.name), AxisOp::Move(last, c_axis), &[y])?[0];
    }
    patch.shunt_outside(model, OutletId::new(q_id, 0), y)?;
    patch.apply(model)?;
    Ok(Some(true))
}

/// The matched pattern of [`rewrite_einsum`]: the data (dequantized from u8/i8 at `x_scale`,
/// `x_zp`), the constant f32 weights, the layout, the optional bias, the QuantizeLinear node.
struct EinsumSandwich {
    node_name: String,
    x_scale: f32,
    x_zp: i32,
    x_outlet: OutletId,
    x_shape: Vec<usize>,
    w: Arc<Tensor>,
    /// Axis of the weights that is O (the other is I).
    w_o_pos: usize,
    co: usize,
    ci: usize,
    bias_f: Option<Vec<f32>>,
    /// I's axis in the data, O's in the output, and their ranks.
    i_pos: usize,
    o_pos: usize,
    x_rank: usize,
    out_rank: usize,
    /// Whether I is first (after unit axes) in the data, O first in the output (else last).
    in_first: bool,
    out_first: bool,
    q_id: usize,
    outq: OutQ,
}

/// Matches [`rewrite_einsum`]'s pattern at node `id`; `None` when it is not that pattern.
fn einsum_sandwich(model: &TypedModel, id: usize) -> TractResult<Option<EinsumSandwich>> {
    let node = model.node(id).clone();
    let Some(op) = node.op_as::<EinSum>() else {
        return Ok(None);
    };
    if op.operating_dt != f32::datum_type() {
        return Ok(None);
    }
    let Some((x_scale, x_zp)) = dequant_params(model.node(node.inputs[0].node)) else {
        return Ok(None);
    };
    let x_outlet = model.node(node.inputs[0].node).inputs[0];
    let x_fact = model.outlet_fact(x_outlet)?.clone();
    let Some(x_shape) = x_fact.shape.as_concrete().map(|s| s.to_vec()) else {
        return Ok(None);
    };
    let Some(w) = model.outlet_fact(node.inputs[1])?.konst.clone() else {
        return Ok(None);
    };
    if w.rank() != 2 || w.datum_type() != f32::datum_type() {
        return Ok(None);
    }
    // Axis roles: O (weights and output), I (data and weights, contracted), spatial (data, output).
    // Unit axes of the data only or of the output only (a batch of one that tract's declutter
    // dropped or added) do not matter: the matmul runs on flattened operands.
    let Some(y_dims) = node.outputs[0].fact.shape.as_concrete().map(|s| s.to_vec()) else {
        return Ok(None);
    };
    let (mut o_ax, mut i_ax, mut spatial) = (None, None, vec![]);
    for ax in op.axes.iter_all_axes() {
        match (ax.inputs[0].len(), ax.inputs[1].len(), ax.outputs[0].len()) {
            (0, 1, 1) if o_ax.is_none() => o_ax = Some(ax.clone()),
            (1, 1, 0) if i_ax.is_none() => i_ax = Some(ax.clone()),
            (1, 0, 1) => spatial.push(ax.clone()),
            (1, 0, 0) if x_shape[ax.inputs[0][0]] == 1 => (),
            (0, 0, 1) if y_dims[ax.outputs[0][0]] == 1 => (),
            _ => return Ok(None),
        }
    }
    let (Some(o_ax), Some(i_ax)) = (o_ax, i_ax) else {
        return Ok(None);
    };
    let x_rank = x_shape.len();
    let out_rank = y_dims.len();
    let i_pos = i_ax.inputs[0][0];
    let o_pos = o_ax.outputs[0][0];
    // Spatial axes keep their order; I first or last in the data, O first or last in the
    // output (CHW/HWC/Gemm layouts, and HWC in -> CHW out).
    let mut sp_in: Vec<_> = spatial.iter().map(|a| (a.inputs[0][0], a.outputs[0][0])).collect();
    sp_in.sort();
    let in_order_ok = sp_in.windows(2).all(|w| w[0].1 < w[1].1);
    // Unit axes (a batch of one) before the channel axis do not change the memory order.
    let in_first = x_shape[..i_pos].iter().all(|&d| d == 1);
    let out_first = y_dims[..o_pos].iter().all(|&d| d == 1);
    let in_last = i_pos == x_rank - 1;
    let out_last = o_pos == out_rank - 1;
    if !in_order_ok || !(in_first || in_last) || !(out_first || out_last) {
        return Ok(None);
    }
    // Bias: an Add of a const varying along O only.
    let mut tail = node.id;
    let mut bias_f: Option<Vec<f32>> = None;
    let succ = |m: &TypedModel, n: usize| -> Option<usize> {
        let s = &m.node(n).outputs[0].successors;
        (s.len() == 1 && !m.output_outlets().ok()?.contains(&OutletId::new(n, 0))).then(|| s[0].node)
    };
    let Some(mut next) = succ(model, tail) else {
        return Ok(None);
    };
    let co = w.shape()[o_ax.inputs[1][0]];
    let ci = w.shape()[i_ax.inputs[1][0]];
    if model.node(next).op.name() == "Add" {
        let add = model.node(next);
        let other = if add.inputs[0].node == tail {
            add.inputs[1]
        } else {
            add.inputs[0]
        };
        let Some(b) = model.outlet_fact(other)?.konst.clone() else {
            return Ok(None);
        };
        let bshape = b.shape().to_vec();
        let along_o = bshape.len() == out_rank
            && bshape
                .iter()
                .enumerate()
                .all(|(ix, &d)| d == 1 || (ix == o_pos && d == co));
        if !along_o || b.datum_type() != f32::datum_type() {
            return Ok(None);
        }
        let v = b.try_as_plain_ram()?.as_slice::<f32>()?.to_vec();
        bias_f = Some(if v.len() == co { v } else { vec![v[0]; co] });
        tail = next;
        let Some(n2) = succ(model, tail) else { return Ok(None) };
        next = n2;
    }
    let Some(outq) = quant_params(model.node(next)) else {
        return Ok(None);
    };
    Ok(Some(EinsumSandwich {
        node_name: node.name.clone(),
        x_scale,
        x_zp,
        x_outlet,
        x_shape,
        w,
        w_o_pos: o_ax.inputs[1][0],
        co,
        ci,
        bias_f,
        i_pos,
        o_pos,
        x_rank,
        out_rank,
        in_first,
        out_first,
        q_id: next,
        outq,
    }))
}

/// A float matmul-like `EinSum` (a pointwise conv or a Gemm as tract declutters them: data x
/// const weights, optional per-output-channel bias `Add`) between a DequantizeLinear and a
/// QuantizeLinear, rewritten as one 2-D quantized `EinSum`. `None`: not that pattern;
/// `Some(false)`: the pattern, but weights off the int8 grid; `Some(true)`: rewritten.
fn rewrite_einsum(model: &mut TypedModel, id: usize, opts: &RewriteOptions) -> TractResult<Option<bool>> {
    let Some(EinsumSandwich {
        node_name,
        x_scale,
        x_zp,
        x_outlet,
        x_shape,
        w,
        w_o_pos,
        co,
        ci,
        bias_f,
        i_pos,
        o_pos,
        x_rank,
        out_rank,
        in_first,
        out_first,
        q_id,
        outq,
    }) = einsum_sandwich(model, id)?
    else {
        return Ok(None);
    };
    // Weights as [Co, Ci].
    let w_oi = if w_o_pos == 0 {
        w.into_tensor()
    } else {
        w.into_tensor().permute_axes(&[1, 0])?
    };
    let Some((k_i8, k_scale)) = weights_to_i8(&w_oi, 1e-3)? else {
        return Ok(Some(false));
    };
    let k_scales = k_scale.try_as_plain_ram()?.as_slice::<f32>()?.to_vec();
    let k_scales = if k_scales.len() == 1 {
        vec![k_scales[0]; co]
    } else {
        k_scales
    };
    let bias_i32: Vec<i32> = (0..co)
        .map(|c| {
            bias_f
                .as_ref()
                .map(|b| (b[c] / (x_scale * k_scales[c])).round() as i32)
                .unwrap_or(0)
        })
        .collect();
    let hw: usize = x_shape.iter().product::<usize>() / ci;
    // Channel-first matmuls next to a channel-last depthwise op (which `rewrite_depthwise`
    // wraps in axis moves): read its channel-last output, or write channel-last for it,
    // instead of paying for the transposes.
    let (mut x_outlet, mut x_shape, mut in_last, mut out_last) = (x_outlet, x_shape, !in_first, !out_first);
    let mut q_out = OutletId::new(q_id, 0);
    if !in_last {
        let c_pos = i_pos;
        let src = model.node(x_outlet.node);
        if let Some(AxisOp::Move(from, to)) = src.op_as::<AxisOp>() {
            let inner = src.inputs[0];
            if *to == c_pos && *from == x_rank - 1 {
                if let Some(shape) = model.outlet_fact(inner)?.shape.as_concrete() {
                    x_shape = shape.to_vec();
                    x_outlet = inner;
                    in_last = true;
                }
            }
        }
    }
    if !out_last {
        let succ = &model.node(q_id).outputs[0].successors;
        if succ.len() == 1 && !model.output_outlets()?.contains(&q_out) {
            let next = model.node(succ[0].node);
            if let Some(AxisOp::Move(from, to)) = next.op_as::<AxisOp>() {
                if *from == o_pos && *to == out_rank - 1 {
                    q_out = OutletId::new(next.id, 0);
                    out_last = true;
                }
            }
        }
    }
    let name = node_name.trim_end_matches(".einsum").to_string();
    let mut patch = TypedModelPatch::new(format!("int8 rewrite of {name}"));
    let x = patch.tap_model(model, x_outlet)?;
    let from: TVec<TDim> = x_shape.iter().map(|d| d.to_dim()).collect();
    let (flat, x_axes) = if in_last {
        (tvec![hw.to_dim(), ci.to_dim()], "nk")
    } else {
        (tvec![ci.to_dim(), hw.to_dim()], "kn")
    };
    let (y_axes, y_flat) = if out_last {
        ("nm", tvec![hw.to_dim(), co.to_dim()])
    } else {
        ("mn", tvec![co.to_dim(), hw.to_dim()])
    };
    let x2 = patch.wire_node(format!("{name}.int8.flatten"), AxisOp::Reshape(0, from, flat), &[x])?[0];
    let x_dt = model.outlet_fact(x_outlet)?.datum_type.unquantized();
    if opts.int8_pointwise && x_dt == u8::datum_type() {
        let mult: Vec<f32> = k_scales.iter().map(|k| x_scale * k / outq.scale).collect();
        let w = k_i8.try_as_plain_ram()?.as_slice::<i8>()?.to_vec();
        let op = QPointwise::new(
            hw,
            ci,
            co,
            in_last,
            out_last,
            w,
            bias_i32,
            x_zp,
            &mult,
            outq.zero_point,
            outq.dt,
        )?;
        let y2 = patch.wire_node(format!("{name}.int8pw"), op, &[x2])?[0];
        let to: TVec<TDim> = model.outlet_fact(q_out)?.shape.iter().cloned().collect();
        let y = patch.wire_node(format!("{name}.int8.unflatten"), AxisOp::Reshape(0, y_flat, to), &[y2])?[0];
        patch.shunt_outside(model, q_out, y)?;
        patch.apply(model)?;
        return Ok(Some(true));
    }
    let k = patch.add_const(format!("{name}.int8.kernel"), k_i8)?;
    let ks_axes = if k_scale.rank() == 1 { "m" } else { "" };
    let ks = patch.add_const(format!("{name}.int8.k_scale"), k_scale)?;
    let bias = patch.add_const(format!("{name}.int8.bias"), tensor1(&bias_i32))?;
    let x0 = patch.add_const(format!("{name}.int8.x0"), tensor0(x_zp))?;
    let xs = patch.add_const(format!("{name}.int8.x_scale"), tensor0(x_scale))?;
    let k0 = patch.add_const(format!("{name}.int8.k0"), tensor0(0i32))?;
    let y0 = patch.add_const(format!("{name}.int8.y0"), tensor0(outq.zero_point))?;
    let ys = patch.add_const(format!("{name}.int8.y_scale"), tensor0(outq.scale))?;
    let axes: AxesMapping = format!("{x_axes},mk,m,,,,{ks_axes},,->{y_axes}").parse()?;
    let y2 = patch.wire_node(
        format!("{name}.int8"),
        EinSum::newq(axes, i32::datum_type(), outq.dt),
        &[x2, k, bias, x0, xs, k0, ks, y0, ys],
    )?[0];
    let to: TVec<TDim> = model.outlet_fact(q_out)?.shape.iter().cloned().collect();
    let y = patch.wire_node(format!("{name}.int8.unflatten"), AxisOp::Reshape(0, y_flat, to), &[y2])?[0];
    patch.shunt_outside(model, q_out, y)?;
    patch.apply(model)?;
    Ok(Some(true))}

/// Keeps tract's int8 matmuls off AMX-INT8 (uses AVX-512 VNNI instead) on CPUs that have both.
///
/// Measured on a Xeon with AMX (this project's dev machine): tract 0.23's AMX int8 kernels are
/// 2-10x slower than its VNNI ones on MobileNetV2-sized matmuls (k = 8..320, where tile set-up
/// dominates), which turned the int8 model slower than float. The choice is process-wide and is
/// read once, when tract first probes the CPU: call this before loading any model (
/// [`load_optimized`] does). An explicit `TRACT_CPU_ISA` environment variable still wins.
pub fn prefer_vnni_over_amx() -> TractResult<()> {
    tract_onnx::tract_core::knobs::set_config_global("TRACT_CPU_ISA", "-amx-int8")
}

/// `into_optimized()` with the int8 rewrite: declutter, [`rewrite_qdq`], then codegen.
///
/// The rewrite runs on the decluttered graph (tract has then settled the layout, e.g. NHWC for
/// the contract's NHWC input), so the pointwise matmuls it writes are not split again.
pub fn optimize(mut model: TypedModel, opts: &RewriteOptions) -> TractResult<(TypedModel, RewriteReport)> {
    model.declutter()?;
    let mut report = RewriteReport {
        input_ops_folded: fold_input_lut(&mut model)?,
        ..RewriteReport::default()
    };
    let q = rewrite_qdq(&mut model, opts)?;
    report = RewriteReport {
        input_ops_folded: report.input_ops_folded,
        activations_exact: exact_activations(&mut model)?,
        ..q
    };
    model.optimize()?;
    Ok((model, report))
}

/// `into_optimized()` for a float model, with the contract's input normalization folded into
/// one table lookup ([`fold_input_lut`]); returns the model and the number of ops folded.
pub fn optimize_float(mut model: TypedModel) -> TractResult<(TypedModel, usize)> {
    model.declutter()?;
    let folded = fold_input_lut(&mut model)?;
    model.optimize()?;
    Ok((model, folded))
}

/// Loads an ONNX file, applies [`rewrite_qdq`] and optimizes it into a runnable plan.
///
/// The input fact is taken from the model (the contract fixes `[1, H, W, 3]` u8).
pub fn load_optimized(
    path: impl AsRef<Path>,
    opts: &RewriteOptions,
) -> TractResult<(Arc<TypedRunnableModel>, RewriteReport)> {
    let path = path.as_ref();
    prefer_vnni_over_amx()?;
    let typed = tract_onnx::onnx()
        .model_for_path(path)
        .with_context(|| format!("loading {}", path.display()))?
        .into_typed()?;
    // The contract's input is [1, H, W, 3] u8; a symbolic batch would stop shape-specific kernels.
    let fact = typed.input_fact(0)?.clone();
    if fact.shape.as_concrete().is_none() {
        bail!("{}: input shape {:?} is not concrete", path.display(), fact.shape);
    }
    let (typed, report) = optimize(typed, opts)?;
    let plan = typed.into_runnable()?;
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

#[cfg(test)]
mod tests;
