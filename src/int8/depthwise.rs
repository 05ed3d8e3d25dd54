//! int8 depthwise convolution for channel-first (CHW / NCHW with N = 1) tensors.
//!
//! tract 0.23 runs a quantized depthwise conv as im2col plus one tiny matmul per channel (~70x
//! slower than its f32 depthwise kernel at 224x224), and leaving it in f32 costs a dequantize of
//! its input and a quantize of its output, the two largest tensors of each MobileNetV2 block.
//! This op takes the u8/i8 input as is and writes the requantized u8/i8 output in one pass:
//! `y = sat(round_half_even(acc * sx * sk[c] / sy) + zy)`, `acc = bias[c] + sum k * (x - zx)`,
//! the arithmetic of ONNX QLinearConv (and onnxruntime's QDQ kernels).

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

/// Quantized depthwise conv (group = channels, channel multiplier 1), CHW layout.
#[derive(Debug, Clone, PartialEq)]
pub struct QDepthWiseChw {
    /// Input shape: [C, H, W] or [1, C, H, W].
    pub input_shape: TVec<usize>,
    /// Output shape (same rank as the input).
    pub output_shape: TVec<usize>,
    /// Kernel height and width.
    pub kernel_hw: (usize, usize),
    /// Strides (y, x).
    pub strides: (usize, usize),
    /// Padding before (top, left); padded positions hold the input zero point.
    pub pad_before: (usize, usize),
    /// int8 weights, [C, kh, kw].
    pub weights: Vec<i8>,
    /// i32 bias per channel, in units of `x_scale * k_scale[c]`.
    pub bias: Vec<i32>,
    /// Input zero point.
    pub x_zero_point: i32,
    /// Per-channel requantization multiplier `x_scale * k_scale[c] / y_scale`.
    pub multiplier: Vec<f32>,
    /// Output zero point.
    pub y_zero_point: i32,
    /// Output type: u8 or i8 (the input type is read at run time: u8 or i8).
    pub y_dt: DatumType,
}

impl Eq for QDepthWiseChw {}

impl QDepthWiseChw {
    fn channels(&self) -> usize {
        self.input_shape[self.input_shape.len() - 3]
    }

    fn hw(shape: &[usize]) -> (usize, usize) {
        (shape[shape.len() - 2], shape[shape.len() - 1])
    }

    /// The whole op for one input/output type pair; `sat` saturates and casts an i32.
    #[inline(always)]
    fn run<X: Copy + Into<i32>, Y: Copy>(&self, x: &[X], out: &mut [Y], sat: impl Fn(i32) -> Y) {
        let c_n = self.channels();
        let (h, w) = Self::hw(&self.input_shape);
        let (oh, ow) = Self::hw(&self.output_shape);
        let (kh, kw) = self.kernel_hw;
        let (sy, sx) = self.strides;
        let (pt, pl) = self.pad_before;
        // Padded plane of (x - zx), split in `sx` column phases so every tap reads a contiguous
        // run: padded column ox * sx + kx lives in phase kx % sx at ox + kx / sx.
        let rows = ((oh - 1) * sy + kh).max(h + pt);
        let pw = ((ow - 1) * sx + kw).max(w + pl);
        let phase_w = pw.div_ceil(sx);
        let mut plane = vec![0i32; sx * rows * phase_w];
        let mut acc = vec![0i32; ow];
        let mut flat = vec![0i32; if sx == 1 && sy == 1 { rows * pw } else { 0 }];
        for c in 0..c_n {
            let src = &x[c * h * w..(c + 1) * h * w];
            plane.iter_mut().for_each(|v| *v = 0);
            let zx = self.x_zero_point;
            for y in 0..h {
                let srow = &src[y * w..(y + 1) * w];
                if sx == 1 {
                    let base = (y + pt) * phase_w + pl;
                    for (d, s) in plane[base..base + w].iter_mut().zip(srow) {
                        *d = (*s).into() - zx;
                    }
                } else {
                    // Padded column col = xi + pl goes to phase col % sx, index col / sx.
                    for p in 0..sx {
                        let first = (p + sx - pl % sx) % sx; // first xi with (xi + pl) % sx == p
                        let base = (p * rows + y + pt) * phase_w + (first + pl) / sx;
                        let n = if first < w { (w - first).div_ceil(sx) } else { 0 };
                        for (j, d) in plane[base..base + n].iter_mut().enumerate() {
                            *d = srow[first + j * sx].into() - zx;
                        }
                    }
                }
            }
            let k = &self.weights[c * kh * kw..(c + 1) * kh * kw];
            let m = self.multiplier[c];
            let dst = &mut out[c * oh * ow..(c + 1) * oh * ow];
            const MAGIC: f32 = 12_582_912.0;
            let zy = self.y_zero_point;
            if sx == 1 && sy == 1 {
                // Stride 1: each tap is one long contiguous multiply-add over the padded plane
                // (row pitch pw; the pw - ow columns past each row's end are discarded).
                let len = (oh - 1) * pw + ow;
                flat.iter_mut().take(len).for_each(|a| *a = self.bias[c]);
                for ky in 0..kh {
                    for kx in 0..kw {
                        let wv = k[ky * kw + kx] as i32;
                        let off = ky * pw + kx;
                        for (a, p) in flat[..len].iter_mut().zip(&plane[off..off + len]) {
                            *a += wv * *p;
                        }
                    }
                }
                for oy in 0..oh {
                    for (o, a) in dst[oy * ow..(oy + 1) * ow].iter_mut().zip(&flat[oy * pw..oy * pw + ow]) {
                        let v = (*a as f32 * m).clamp(-4_000_000.0, 4_000_000.0);
                        *o = sat(((v + MAGIC) - MAGIC) as i32 + zy);
                    }
                }
                continue;
            }
            for oy in 0..oh {
                acc.iter_mut().for_each(|a| *a = self.bias[c]);
                for ky in 0..kh {
                    for kx in 0..kw {
                        let wv = k[ky * kw + kx] as i32;
                        let start = ((kx % sx) * rows + oy * sy + ky) * phase_w + kx / sx;
                        for (a, p) in acc.iter_mut().zip(&plane[start..start + ow]) {
                            *a += wv * *p;
                        }
                    }
                }
                // Round half to even with the 1.5 * 2^23 trick (exact for |v| < 2^22, the
                // saturated range is far inside it): vectorizes, unlike f32::round_ties_even.
                for (o, a) in dst[oy * ow..(oy + 1) * ow].iter_mut().zip(&acc) {
                    let v = (*a as f32 * m).clamp(-4_000_000.0, 4_000_000.0);
                    *o = sat(((v + MAGIC) - MAGIC) as i32 + zy);
                }
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run_avx2<X: Copy + Into<i32>, Y: Copy>(&self, x: &[X], out: &mut [Y], sat: impl Fn(i32) -> Y) {
        self.run(x, out, sat)
    }

    fn dispatch<X: Copy + Into<i32>, Y: Copy>(&self, x: &[X], out: &mut [Y], sat: impl Fn(i32) -> Y) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports the features the function is compiled for.
            return unsafe { self.run_avx2(x, out, sat) };
        }
        self.run(x, out, sat)
    }
}

impl Op for QDepthWiseChw {
    fn name(&self) -> StaticName {
        "GrilQDepthWise".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "kernel {:?} strides {:?} pad {:?} x0 {} y0 {} -> {:?}",
            self.kernel_hw, self.strides, self.pad_before, self.x_zero_point, self.y_zero_point, self.y_dt
        )])
    }

    op_as_typed_op!();
}

impl EvalOp for QDepthWiseChw {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let x = &inputs[0];
        ensure!(
            x.shape() == &*self.input_shape,
            "GrilQDepthWise: input {:?}, expected {:?}",
            x.shape(),
            self.input_shape
        );
        let mut out = unsafe { Tensor::uninitialized_dt(self.y_dt, &self.output_shape)? };
        let (xdt, ydt) = (x.datum_type().unquantized(), self.y_dt.unquantized());
        let xr = x.try_as_plain_ram()?;
        let mut or = out.try_as_plain_ram_mut()?;
        let sat_u8 = |v: i32| v.clamp(0, 255) as u8;
        let sat_i8 = |v: i32| v.clamp(-128, 127) as i8;
        match (xdt, ydt) {
            (DatumType::U8, DatumType::U8) => self.dispatch(xr.as_slice::<u8>()?, or.as_slice_mut::<u8>()?, sat_u8),
            (DatumType::U8, DatumType::I8) => self.dispatch(xr.as_slice::<u8>()?, or.as_slice_mut::<i8>()?, sat_i8),
            (DatumType::I8, DatumType::U8) => self.dispatch(xr.as_slice::<i8>()?, or.as_slice_mut::<u8>()?, sat_u8),
            (DatumType::I8, DatumType::I8) => self.dispatch(xr.as_slice::<i8>()?, or.as_slice_mut::<i8>()?, sat_i8),
            _ => bail!("GrilQDepthWise: unsupported types {xdt:?} -> {ydt:?}"),
        }
        drop(or);
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for QDepthWiseChw {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1);
        Ok(tvec!(self.y_dt.fact(&*self.output_shape)))
    }

    as_op!();
}
