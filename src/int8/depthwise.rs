//! int8 depthwise convolution, channel-first (CHW / NCHW with N = 1) or channel-last (HWC /
//! NHWC with N = 1) tensors.
//!
//! tract 0.23 runs a quantized depthwise conv as im2col plus one tiny matmul per channel (~70x
//! slower than its f32 depthwise kernel at 224x224), and leaving it in f32 costs a dequantize of
//! its input and a quantize of its output, the two largest tensors of each MobileNetV2 block.
//! This op takes the u8/i8 input as is and writes the requantized u8/i8 output in one pass:
//! `y = sat(round_half_even(acc * sx * sk[c] / sy) + zy)`, `acc = bias[c] + sum k * (x - zx)`,
//! the arithmetic of ONNX QLinearConv (and onnxruntime's QDQ kernels).
//!
//! The arithmetic runs channel-last, 16 channels per AVX-512 vector: each output pixel is
//! `bias + sum over in-bounds taps of w[tap][..] * (x[pixel + tap][..] - zx)`, read straight
//! from the input with the accumulators in registers (taps over the padding add nothing and
//! are skipped). The rewrite feeds it channel-last tensors only: a channel-first conv is
//! wrapped in two axis moves that the neighbouring matmuls absorb. A per-channel loop over a
//! channel-first plane (the earlier design) spends most of its time on loop overhead in
//! MobileNet's late layers, whose planes are 3x3 to 12x12 but have hundreds of channels.
//! With AVX2 but not AVX-512 the same kernel runs at 256 bits (two vectors of 8 channels).
//! Without either, or for channel-first tensors, a portable loop computes the same over a
//! zero-padded i16 copy of `x - zx`. Scratch buffers are per thread and reused, so the op
//! allocates nothing per frame but its output tensor (as every tract op does).

use std::cell::RefCell;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

use super::round_even;

/// Quantized depthwise conv (group = channels, channel multiplier 1), batch of one.
#[derive(Debug, Clone, PartialEq)]
pub struct QDepthWise {
    /// Channel-last tensors ([H, W, C] / [1, H, W, C]) instead of channel-first.
    pub channels_last: bool,
    /// Input shape: [C, H, W] or [1, C, H, W] (channel-first), [H, W, C] or [1, H, W, C].
    pub input_shape: TVec<usize>,
    /// Output shape (same rank and layout as the input).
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
    /// The weights rearranged for the kernels, derived from the fields above on the first
    /// eval (construct with `Default::default()`).
    pub(crate) packed: std::sync::OnceLock<Packed>,
}

impl Eq for QDepthWise {}

/// Weights rearranged once per op, so that no eval re-derives them.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Packed {
    /// By tap: [kh * kw][C] (portable path).
    by_tap: Vec<i16>,
    /// Tap pairs interleaved per channel: [pair][C rounded up to 16][2], 0 past the last tap
    /// (AVX-512 path).
    pairs: Vec<i16>,
    /// A row of zero points, C rounded up to 16: what taps over the padding read.
    zrow: Vec<u8>,
    /// `bias - zx * sum_t w[c][t]`, C rounded up to 16 (AVX2 path: it sums raw inputs times
    /// weights, so that no tap pays for subtracting the zero point; a padded tap reads `zx`
    /// and adds `zx * w`, which this bias takes back, as the direct loop's `(zx - zx) * w`).
    bias_adj: Vec<i32>,
    /// Every channel's largest |accumulator| times its multiplier is below 2^30: the clamp
    /// before `vcvtps2dq` cannot act (AVX2 path).
    no_clamp: bool,
}

/// Per-thread scratch of the portable path: the padded plane, one pixel's accumulators.
#[derive(Default)]
struct Scratch {
    plane: Vec<i16>,
    acc: Vec<i32>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

impl QDepthWise {
    fn packed(&self) -> &Packed {
        self.packed.get_or_init(|| {
            let c_n = self.channels();
            let taps = self.kernel_hw.0 * self.kernel_hw.1;
            let c_pad = c_n.div_ceil(16) * 16;
            let mut by_tap = vec![0i16; taps * c_n];
            let mut pairs = vec![0i16; taps.div_ceil(2) * c_pad * 2];
            for c in 0..c_n {
                for t in 0..taps {
                    let w = self.weights[c * taps + t] as i16;
                    by_tap[t * c_n + c] = w;
                    pairs[((t / 2) * c_pad + c) * 2 + t % 2] = w;
                }
            }
            let mut bias_adj = vec![0i32; c_pad];
            let mut no_clamp = true;
            for c in 0..c_n {
                let w = &self.weights[c * taps..(c + 1) * taps];
                let wsum: i32 = w.iter().map(|&w| i32::from(w)).sum();
                bias_adj[c] = self.bias[c] - self.x_zero_point * wsum;
                let abs_sum: f64 = w.iter().map(|&w| f64::from(i32::from(w).abs())).sum();
                // The AVX2 accumulator is bias_adj + sum of raw inputs (|x| <= 255, u8 or i8)
                // times weights.
                let worst = (255.0 * abs_sum + f64::from(bias_adj[c]).abs()) * f64::from(self.multiplier[c]).abs();
                no_clamp &= self.multiplier[c].is_finite() && worst < (1u64 << 30) as f64;
            }
            Packed {
                by_tap,
                pairs,
                zrow: vec![self.x_zero_point as u8; c_pad],
                bias_adj,
                no_clamp,
            }
        })
    }

    /// Channels.
    pub fn channels(&self) -> usize {
        if self.channels_last {
            self.input_shape[self.input_shape.len() - 1]
        } else {
            self.input_shape[self.input_shape.len() - 3]
        }
    }

    fn hw(&self, shape: &[usize]) -> (usize, usize) {
        let r = shape.len();
        if self.channels_last {
            (shape[r - 3], shape[r - 2])
        } else {
            (shape[r - 2], shape[r - 1])
        }
    }

    /// Fills `s.plane` (padded, channel-last `x - zx`).
    #[inline(always)]
    fn fill<X: Copy + Into<i32>>(&self, x: &[X], s: &mut Scratch) -> Geometry {
        let g = self.geometry();
        let Geometry { c_n, h, w, pt, pl, pw, rows, .. } = g;
        let zx = self.x_zero_point;
        s.plane.clear();
        s.plane.resize(rows * pw * c_n, 0);
        if self.channels_last {
            for y in 0..h {
                let src = &x[y * w * c_n..(y + 1) * w * c_n];
                let base = ((y + pt) * pw + pl) * c_n;
                for (d, v) in s.plane[base..base + w * c_n].iter_mut().zip(src) {
                    *d = ((*v).into() - zx) as i16;
                }
            }
        } else {
            for c in 0..c_n {
                let src = &x[c * h * w..(c + 1) * h * w];
                for y in 0..h {
                    let base = ((y + pt) * pw + pl) * c_n + c;
                    for (xi, v) in src[y * w..(y + 1) * w].iter().enumerate() {
                        s.plane[base + xi * c_n] = ((*v).into() - zx) as i16;
                    }
                }
            }
        }
        g
    }

    fn geometry(&self) -> Geometry {
        let c_n = self.channels();
        let (h, w) = self.hw(&self.input_shape);
        let (oh, ow) = self.hw(&self.output_shape);
        let (kh, kw) = self.kernel_hw;
        let (sy, sx) = self.strides;
        let (pt, pl) = self.pad_before;
        Geometry {
            c_n,
            h,
            w,
            oh,
            ow,
            kh,
            kw,
            sy,
            sx,
            pt,
            pl,
            rows: ((oh - 1) * sy + kh).max(h + pt),
            pw: ((ow - 1) * sx + kw).max(w + pl),
        }
    }

    /// The portable arithmetic compiled for AVX2 (the compiler vectorizes the channel loops;
    /// integer sums and IEEE f32 multiplies, so the results are the portable path's).
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn compute_avx2<Y: Copy>(&self, g: &Geometry, out: &mut [Y], sat: impl Fn(i32) -> Y, s: &mut Scratch) {
        self.compute(g, out, sat, s)
    }

    /// Portable arithmetic over the filled scratch; `sat` saturates and casts an i32.
    #[inline(always)]
    fn compute<Y: Copy>(&self, g: &Geometry, out: &mut [Y], sat: impl Fn(i32) -> Y, s: &mut Scratch) {
        let Geometry { c_n, oh, ow, kh, kw, sy, sx, pw, .. } = *g;
        let by_tap = &self.packed().by_tap;
        s.acc.clear();
        s.acc.resize(c_n, 0);
        let zy = self.y_zero_point;
        let ohw = oh * ow;
        for oy in 0..oh {
            for ox in 0..ow {
                let acc = &mut s.acc[..c_n];
                acc.copy_from_slice(&self.bias[..c_n]);
                for ky in 0..kh {
                    let row = ((oy * sy + ky) * pw + ox * sx) * c_n;
                    for kx in 0..kw {
                        let p = &s.plane[row + kx * c_n..row + (kx + 1) * c_n];
                        let k = &by_tap[(ky * kw + kx) * c_n..(ky * kw + kx + 1) * c_n];
                        for ((a, &pv), &kv) in acc.iter_mut().zip(p).zip(k) {
                            *a += pv as i32 * kv as i32;
                        }
                    }
                }
                for (a, &m) in acc.iter_mut().zip(&self.multiplier[..c_n]) {
                    *a = round_even(*a as f32 * m) + zy;
                }
                let pix = oy * ow + ox;
                if self.channels_last {
                    for (o, &a) in out[pix * c_n..(pix + 1) * c_n].iter_mut().zip(acc.iter()) {
                        *o = sat(a);
                    }
                } else {
                    for (c, &a) in acc.iter().enumerate() {
                        out[c * ohw + pix] = sat(a);
                    }
                }
            }
        }
    }

    /// AVX-512 arithmetic straight from a channel-last input (no padded copy): 16 channels
    /// per vector, two taps per `vpmaddwd` (the two taps' bytes interleaved and widened to i16,
    /// minus the zero point, times the interleaved weights), the accumulators in registers.
    /// Taps over the padding read a row of zero points (they add `w * 0`). Rounding by
    /// `vcvtps2dq` (round to nearest even, the default MXCSR mode), saturation by `vpmovusdb` /
    /// `vpmovsdb`. `x` and `out` are the tensors' bytes (i8 where `signed_in` / `signed_out`).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    unsafe fn compute_avx512_hwc(&self, g: &Geometry, x: &[u8], signed_in: bool, out: &mut [u8], signed_out: bool) {
        use std::arch::x86_64::*;
        let Geometry { c_n, oh, ow, kh, kw, .. } = *g;
        let blocks = c_n.div_ceil(16);
        let c_pad = blocks * 16;
        let taps = kh * kw;
        let pairs = taps.div_ceil(2);
        let packed = self.packed();
        let wts = packed.pairs.as_ptr();
        let zrow = packed.zrow.as_ptr();
        let zx = _mm512_set1_epi16(self.x_zero_point as i16);
        let zy = _mm512_set1_epi32(self.y_zero_point);
        let xp = x.as_ptr();
        let op = out.as_mut_ptr();
        let mut src = [zrow; 50];
        let toff = g.tap_offsets();
        for oy in 0..oh {
            for ox in 0..ow {
                g.tap_sources(xp, zrow, &toff, oy, ox, &mut src);
                let pix = oy * ow + ox;
                for b in 0..blocks {
                    let c0 = b * 16;
                    let n = (c_n - c0).min(16);
                    let mask: __mmask16 = if n == 16 { 0xFFFF } else { (1u16 << n) - 1 };
                    let mut acc = _mm512_maskz_loadu_epi32(mask, self.bias.as_ptr().add(c0));
                    for pr in 0..pairs {
                        let a = _mm_maskz_loadu_epi8(mask, src[2 * pr].add(c0) as *const i8);
                        let bb = _mm_maskz_loadu_epi8(mask, src[2 * pr + 1].add(c0) as *const i8);
                        let ab = _mm256_set_m128i(_mm_unpackhi_epi8(a, bb), _mm_unpacklo_epi8(a, bb));
                        let v = if signed_in {
                            _mm512_cvtepi8_epi16(ab)
                        } else {
                            _mm512_cvtepu8_epi16(ab)
                        };
                        let k = _mm512_loadu_si512(wts.add((pr * c_pad + c0) * 2) as *const _);
                        acc = _mm512_add_epi32(acc, _mm512_madd_epi16(_mm512_sub_epi16(v, zx), k));
                    }
                    let mult = _mm512_maskz_loadu_ps(mask, self.multiplier.as_ptr().add(c0));
                    let y = super::requant16(acc, mult, zy, signed_out);
                    _mm_mask_storeu_epi8(op.add(pix * c_n + c0) as *mut i8, mask, y);
                }
            }
        }
    }

    /// AVX2 arithmetic straight from a channel-last input: the AVX-512 kernel at 256 bits.
    /// 16 channels per step in two vectors of 8 i32 accumulators, two taps per `vpmaddwd` (the
    /// taps' bytes interleaved by `vpunpck[lh]bw`, widened to i16, minus the zero point, times
    /// the interleaved weights); a block of 8 channels loads 8 bytes a tap; fewer than 8 left
    /// are summed in scalar code (the same integers). Requantized as the pointwise AVX2 kernel
    /// does: f32 multiply, clamp, `vcvtps2dq` (round to nearest even), zero point, saturating
    /// packs. Reads only inside the pixels' channels, the zero-point row and the padded weights.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn compute_avx2_hwc(&self, g: &Geometry, x: &[u8], signed_in: bool, out: &mut [u8], signed_out: bool) {
        use std::arch::x86_64::*;
        let Geometry { c_n, oh, ow, kh, kw, .. } = *g;
        let c_pad = c_n.div_ceil(16) * 16;
        let taps = kh * kw;
        let pairs = taps.div_ceil(2);
        let packed = self.packed();
        let wts = packed.pairs.as_ptr();
        let zrow = packed.zrow.as_ptr();
        let zy = _mm256_set1_epi32(self.y_zero_point);
        let (lo, hi) = (_mm256_set1_ps(-4_000_000.0), _mm256_set1_ps(4_000_000.0));
        let no_clamp = packed.no_clamp;
        let bias = packed.bias_adj.as_ptr();
        let mult = self.multiplier.as_ptr();
        // Macros, not closures, so that the intrinsics are compiled with this function's AVX2.
        // 8 requantized i32 lanes of channels c0.. (before saturation).
        macro_rules! requant8 {
            ($acc:expr, $c0:expr) => {{
                let v = _mm256_mul_ps(_mm256_cvtepi32_ps($acc), _mm256_loadu_ps(mult.add($c0)));
                let v = if no_clamp { v } else { _mm256_min_ps(_mm256_max_ps(v, lo), hi) };
                _mm256_add_epi32(_mm256_cvtps_epi32(v), zy)
            }};
        }
        // i32 lanes -> bytes, saturating (i32 -> i16 -> u8 / i8), in channel order.
        macro_rules! pack16 {
            ($q0:expr, $q1:expr) => {{
                let w = _mm256_permute4x64_epi64::<0xD8>(_mm256_packs_epi32($q0, $q1));
                let (wl, wh) = (_mm256_castsi256_si128(w), _mm256_extracti128_si256::<1>(w));
                if signed_out { _mm_packs_epi16(wl, wh) } else { _mm_packus_epi16(wl, wh) }
            }};
        }
        macro_rules! widen {
            ($v:expr) => {
                if signed_in { _mm256_cvtepi8_epi16($v) } else { _mm256_cvtepu8_epi16($v) }
            };
        }
        let xp = x.as_ptr();
        let op = out.as_mut_ptr();
        let mut src = [zrow; 50];
        let toff = g.tap_offsets();
        for oy in 0..oh {
            for ox in 0..ow {
                g.tap_sources(xp, zrow, &toff, oy, ox, &mut src);
                let dst = op.add((oy * ow + ox) * c_n);
                let mut c0 = 0;
                while c0 + 16 <= c_n {
                    let mut acc0 = _mm256_loadu_si256(bias.add(c0) as *const __m256i);
                    let mut acc1 = _mm256_loadu_si256(bias.add(c0 + 8) as *const __m256i);
                    for pr in 0..pairs {
                        let a = _mm_loadu_si128(src[2 * pr].add(c0) as *const __m128i);
                        let b = _mm_loadu_si128(src[2 * pr + 1].add(c0) as *const __m128i);
                        let vl = widen!(_mm_unpacklo_epi8(a, b));
                        let vh = widen!(_mm_unpackhi_epi8(a, b));
                        let k = wts.add((pr * c_pad + c0) * 2);
                        acc0 = _mm256_add_epi32(acc0, _mm256_madd_epi16(vl, _mm256_loadu_si256(k as *const __m256i)));
                        acc1 = _mm256_add_epi32(acc1, _mm256_madd_epi16(vh, _mm256_loadu_si256(k.add(16) as *const __m256i)));
                    }
                    _mm_storeu_si128(dst.add(c0) as *mut __m128i, pack16!(requant8!(acc0, c0), requant8!(acc1, c0 + 8)));
                    c0 += 16;
                }
                if c0 + 8 <= c_n {
                    let mut acc = _mm256_loadu_si256(bias.add(c0) as *const __m256i);
                    for pr in 0..pairs {
                        let a = _mm_loadl_epi64(src[2 * pr].add(c0) as *const __m128i);
                        let b = _mm_loadl_epi64(src[2 * pr + 1].add(c0) as *const __m128i);
                        let v = widen!(_mm_unpacklo_epi8(a, b));
                        let k = _mm256_loadu_si256(wts.add((pr * c_pad + c0) * 2) as *const __m256i);
                        acc = _mm256_add_epi32(acc, _mm256_madd_epi16(v, k));
                    }
                    let q = requant8!(acc, c0);
                    _mm_storel_epi64(dst.add(c0) as *mut __m128i, pack16!(q, q));
                    c0 += 8;
                }
                for c in c0..c_n {
                    let mut acc = self.bias[c];
                    for (t, s) in src[..taps].iter().enumerate() {
                        let v = if signed_in { *s.add(c) as i8 as i32 } else { *s.add(c) as i32 };
                        acc += (v - self.x_zero_point) * packed.by_tap[t * c_n + c] as i32;
                    }
                    let q = round_even(acc as f32 * self.multiplier[c]) + self.y_zero_point;
                    *dst.add(c) = if signed_out { q.clamp(-128, 127) as i8 as u8 } else { q.clamp(0, 255) as u8 };
                }
            }
        }
    }

    fn dispatch<X: Copy + Into<i32>, Y: Copy>(&self, x: &[X], out: &mut [Y], sat: impl Fn(i32) -> Y, signed: (bool, bool)) {
        #[cfg(not(target_arch = "x86_64"))]
        let _ = signed;
        #[cfg(target_arch = "x86_64")]
        if self.channels_last && self.kernel_hw.0 * self.kernel_hw.1 < 50 {
            let avx512 = super::level_allowed(super::LEVEL_AVX512)
                && std::is_x86_feature_detected!("avx512f")
                && std::is_x86_feature_detected!("avx512bw")
                && std::is_x86_feature_detected!("avx512vl");
            let avx2 = !avx512 && super::level_allowed(super::LEVEL_AVX2) && std::is_x86_feature_detected!("avx2");
            if avx512 || avx2 {
                debug_assert!(std::mem::size_of::<X>() == 1 && std::mem::size_of::<Y>() == 1);
                let g = self.geometry();
                // SAFETY: the CPU has the features; X and Y are u8 or i8 (one byte, any bit
                // pattern valid), so their buffers may be read and written as bytes; every
                // index read or written is inside them (pixels and channels in range; AVX-512
                // loads and stores masked to the channels left, AVX2 full loads only where 16
                // or 8 channels are left, scalar code for the rest).
                unsafe {
                    let xb = std::slice::from_raw_parts(x.as_ptr() as *const u8, x.len());
                    let ob = std::slice::from_raw_parts_mut(out.as_mut_ptr() as *mut u8, out.len());
                    if avx512 {
                        self.compute_avx512_hwc(&g, xb, signed.0, ob, signed.1);
                    } else {
                        self.compute_avx2_hwc(&g, xb, signed.0, ob, signed.1);
                    }
                }
                return;
            }
        }
        SCRATCH.with(|cell| {
            let mut s = cell.borrow_mut();
            let g = self.fill(x, &mut s);
            #[cfg(target_arch = "x86_64")]
            if super::level_allowed(super::LEVEL_AVX2) && std::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2.
                return unsafe { self.compute_avx2(&g, out, sat, &mut s) };
            }
            self.compute(&g, out, sat, &mut s)
        })
    }
}

/// Sizes of one op's arithmetic (input, output, kernel, padded plane).
#[derive(Debug, Clone, Copy)]
struct Geometry {
    c_n: usize,
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    kh: usize,
    kw: usize,
    sy: usize,
    sx: usize,
    pt: usize,
    pl: usize,
    /// Rows of the padded plane.
    rows: usize,
    /// Columns of the padded plane.
    pw: usize,
}

impl Geometry {
    /// Offset of each tap from its window's top-left input pixel, bytes of a channel-last input.
    #[inline(always)]
    fn tap_offsets(&self) -> [usize; 49] {
        let mut toff = [0usize; 49];
        for ky in 0..self.kh {
            for kx in 0..self.kw {
                toff[ky * self.kw + kx] = (ky * self.w + kx) * self.c_n;
            }
        }
        toff
    }

    /// The input pixel each tap of output pixel (oy, ox) reads, or the zero-point row where
    /// the tap is over the padding; `src[taps]` is the zero-point row too (an odd tap count
    /// pairs its last tap with it; its weight is 0).
    ///
    /// # Safety
    /// `xp` is a channel-last [h, w, c_n] input (the pointers made are inside it).
    #[inline(always)]
    unsafe fn tap_sources(&self, xp: *const u8, zrow: *const u8, toff: &[usize; 49], oy: usize, ox: usize, src: &mut [*const u8; 50]) {
        let Geometry { c_n, h, w, kh, kw, sy, sx, pt, pl, .. } = *self;
        let taps = kh * kw;
        let iy0 = (oy * sy) as isize - pt as isize;
        let ix0 = (ox * sx) as isize - pl as isize;
        if iy0 >= 0 && iy0 as usize + kh <= h && ix0 >= 0 && ix0 as usize + kw <= w {
            let base = xp.add((iy0 as usize * w + ix0 as usize) * c_n);
            for (s, &o) in src.iter_mut().zip(&toff[..taps]) {
                *s = base.add(o);
            }
        } else {
            for ky in 0..kh {
                let iy = iy0 + ky as isize;
                for kx in 0..kw {
                    let ix = ix0 + kx as isize;
                    src[ky * kw + kx] = if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                        xp.add((iy as usize * w + ix as usize) * c_n)
                    } else {
                        zrow
                    };
                }
            }
        }
        src[taps] = zrow;
    }
}

impl Op for QDepthWise {
    fn name(&self) -> StaticName {
        "GrilQDepthWise".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{} kernel {:?} strides {:?} pad {:?} x0 {} y0 {} -> {:?}",
            if self.channels_last { "HWC" } else { "CHW" },
            self.kernel_hw,
            self.strides,
            self.pad_before,
            self.x_zero_point,
            self.y_zero_point,
            self.y_dt
        )])
    }

    op_as_typed_op!();
}

impl EvalOp for QDepthWise {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let x = &inputs[0];
        ensure!(
            x.shape() == &*self.input_shape,
            "GrilQDepthWise: input {:?}, expected {:?}",
            x.shape(),
            self.input_shape
        );
        let c = self.channels();
        ensure!(
            self.weights.len() == c * self.kernel_hw.0 * self.kernel_hw.1
                && self.bias.len() == c
                && self.multiplier.len() == c,
            "GrilQDepthWise: parameters do not match {c} channels"
        );
        let mut out = unsafe { Tensor::uninitialized_dt(self.y_dt, &self.output_shape)? };
        let (xdt, ydt) = (x.datum_type().unquantized(), self.y_dt.unquantized());
        let xr = x.try_as_plain_ram()?;
        let mut or = out.try_as_plain_ram_mut()?;
        let sat_u8 = |v: i32| v.clamp(0, 255) as u8;
        let sat_i8 = |v: i32| v.clamp(-128, 127) as i8;
        match (xdt, ydt) {
            (DatumType::U8, DatumType::U8) => self.dispatch(xr.as_slice::<u8>()?, or.as_slice_mut::<u8>()?, sat_u8, (false, false)),
            (DatumType::U8, DatumType::I8) => self.dispatch(xr.as_slice::<u8>()?, or.as_slice_mut::<i8>()?, sat_i8, (false, true)),
            (DatumType::I8, DatumType::U8) => self.dispatch(xr.as_slice::<i8>()?, or.as_slice_mut::<u8>()?, sat_u8, (true, false)),
            (DatumType::I8, DatumType::I8) => self.dispatch(xr.as_slice::<i8>()?, or.as_slice_mut::<i8>()?, sat_i8, (true, true)),
            _ => bail!("GrilQDepthWise: unsupported types {xdt:?} -> {ydt:?}"),
        }
        drop(or);
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for QDepthWise {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1);
        Ok(tvec!(self.y_dt.fact(&*self.output_shape)))
    }

    as_op!();
}
