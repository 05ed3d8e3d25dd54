//! int8 pointwise convolution (a quantized matmul `y[p][o] = sum_k x[p][k] * w[o][k]`) with
//! AVX-512 VNNI, AVX2 or portable code, all three with the same arithmetic and results.
//!
//! tract 0.23's int8 matmul kernel on this CPU is an 8x8 i32 tile (4 accumulator registers),
//! and every matmul packs its activations first: MobileNetV2's pointwise convs, whose inner
//! size is small (k = 8..320) and whose pixel count is large, run at 7-15 GMAC/s there. This op
//! keeps a tile of 6 pixels x 32 output channels in 12 registers and feeds `vpdpbusd`
//! (u8 x i8, four products per lane) straight from the channel-last activation rows, with the
//! weights packed once at load: `[k / 4][O rounded up to 16][4]` bytes.
//!
//! Arithmetic (ONNX QLinearConv / onnxruntime QDQ): `acc = sum_k x * w + bias - zx * sum_k w`,
//! `y = sat(round_half_even(acc * multiplier[o]) + zy)` with `multiplier = sx * sw[o] / sy`.
//! u8 activations only (what the training pipeline's quantization writes). A k that is not a
//! multiple of 4 (a head reading 576 features and a 3-value context: 579) is padded to one with
//! zero weights, and the rows are copied into a padded scratch (the padding adds `0 * x`).
//! Channel-first operands are transposed through a per-thread scratch buffer.

use std::cell::RefCell;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

use super::round_even;
use super::transpose::transpose_u8;

/// Quantized 2-D matmul of u8 activations by i8 weights, requantized to u8 or i8.
#[derive(Debug, Clone, PartialEq)]
pub struct QPointwise {
    /// Pixels (the matmul's free data axis).
    pub hw: usize,
    /// Input channels (k).
    pub ci: usize,
    /// Output channels.
    pub co: usize,
    /// Input layout: [hw, ci] (true) or [ci, hw].
    pub in_last: bool,
    /// Output layout: [hw, co] (true) or [co, hw].
    pub out_last: bool,
    /// i8 weights, [co, ci].
    pub weights: Vec<i8>,
    /// i32 bias per output channel, in units of `x_scale * w_scale[o]`.
    pub bias: Vec<i32>,
    /// Input zero point (u8).
    pub x_zero_point: i32,
    /// Per-output-channel requantization multiplier `x_scale * w_scale[o] / y_scale`.
    pub multiplier: Vec<f32>,
    /// Output zero point.
    pub y_zero_point: i32,
    /// Output type: u8 or i8.
    pub y_dt: DatumType,
    /// k rounded up to a multiple of 4: the row width the kernels read.
    kp: usize,
    /// Weights packed for `vpdpbusd`: [kp / 4][co_pad][4] (zero past `ci`).
    packed: Vec<i8>,
    /// Weights packed for the AVX2 kernel's `vpmaddwd`, widened to i16 and block-major
    /// (each block of 16 output channels contiguous, so that a block's weights stay in L1
    /// while a chunk of pixels runs past them): [co_pad / 16][kp / 2][16][2].
    packed16: Vec<i16>,
    /// `bias - zx * sum_k w`, padded to `co_pad`.
    bias_adj: Vec<i32>,
    /// Multipliers padded to `co_pad`.
    mult_pad: Vec<f32>,
    /// `bias_adj + 128 * sum_k w`, padded to `co_pad`: the bias of the aarch64 dot-product
    /// kernel, which sums `(x - 128) * w`.
    bias_s8: Vec<i32>,
    /// Every channel's largest possible |accumulator| times its multiplier is below 2^30, so
    /// the AVX2 kernel's clamp before `vcvtps2dq` can never act (its packs saturate).
    no_clamp: bool,
}

impl Eq for QPointwise {}

thread_local! {
    static SCRATCH: RefCell<Vec<u8>> = const { RefCell::new(Vec::new()) };
    /// The AVX2 kernel's activations as i16 pairs, one u32 per pair of k, and its channel-last
    /// output chunk when the op writes channel-first (each grows to the largest layer once,
    /// then is reused).
    static PAIRS: RefCell<(Vec<u32>, Vec<u8>)> = const { RefCell::new((Vec::new(), Vec::new())) };
    /// The aarch64 dot-product kernel's activations as `x - 128` (signed bytes).
    #[cfg(target_arch = "aarch64")]
    static SCRATCH_S8: RefCell<Vec<u8>> = const { RefCell::new(Vec::new()) };
}

/// Whether this CPU runs [`QPointwise`]'s VNNI kernel (the rewrite uses the op only then).
pub fn vnni_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512bw")
            && std::is_x86_feature_detected!("avx512vl")
            && std::is_x86_feature_detected!("avx512vnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Pixels per register tile.
const P: usize = 6;

/// Bytes of widened activations per chunk of pixels in the AVX2 kernel (half of a 512 KB L2).
const CHUNK_BYTES: usize = 256 * 1024;

/// u8 activations `x` (an even count) as i16 pairs, one u32 per pair: `out[i] = x[2i] | x[2i+1] << 16`.
fn widen_pairs(x: &[u8], out: &mut [std::mem::MaybeUninit<u32>]) {
    let n = x.len() / 2;
    assert!(out.len() >= n && x.len() % 2 == 0);
    #[allow(unused_mut)]
    let mut i = 0;
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 is present; the slices' lengths are checked above.
        i = unsafe { widen_pairs_avx2(x, out) };
    }
    for j in i..n {
        out[j].write(u32::from(x[2 * j]) | (u32::from(x[2 * j + 1]) << 16));
    }
}

/// [`widen_pairs`] 8 pairs at a time (one `vpmovzxbw` each); returns the pairs written.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn widen_pairs_avx2(x: &[u8], out: &mut [std::mem::MaybeUninit<u32>]) -> usize {
    use std::arch::x86_64::*;
    let n = (x.len() / 2).min(out.len());
    let mut i = 0;
    // 16-byte loads at 2i with i + 8 <= n end inside x; 32-byte stores of 8 pairs inside out.
    while i + 8 <= n {
        let b = _mm_loadu_si128(x.as_ptr().add(2 * i) as *const __m128i);
        _mm256_storeu_si256(out.as_mut_ptr().add(i) as *mut __m256i, _mm256_cvtepu8_epi16(b));
        i += 8;
    }
    i
}

/// `acc[i] += sum_t a[4i + t] * b[4i + t]` on signed bytes (`sdot`; its intrinsic
/// `vdotq_s32` is not stable Rust yet, so inline assembly).
#[cfg(target_arch = "aarch64")]
#[target_feature(enable = "neon,dotprod")]
#[inline]
unsafe fn sdot(
    acc: std::arch::aarch64::int32x4_t,
    a: std::arch::aarch64::int8x16_t,
    b: std::arch::aarch64::int8x16_t,
) -> std::arch::aarch64::int32x4_t {
    let mut acc = acc;
    std::arch::asm!("sdot {0:v}.4s, {1:v}.16b, {2:v}.16b", inout(vreg) acc, in(vreg) a, in(vreg) b, options(pure, nomem, nostack));
    acc
}

impl QPointwise {
    /// Builds the op and its packed weights. `weights` is [co, ci] row-major.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        hw: usize,
        ci: usize,
        co: usize,
        in_last: bool,
        out_last: bool,
        weights: Vec<i8>,
        bias: Vec<i32>,
        x_zero_point: i32,
        multiplier: &[f32],
        y_zero_point: i32,
        y_dt: DatumType,
    ) -> TractResult<Self> {
        ensure!(ci > 0, "QPointwise: k = 0");
        let kp = ci.div_ceil(4) * 4;
        ensure!(weights.len() == co * ci && bias.len() == co && multiplier.len() == co);
        ensure!((0..=255).contains(&x_zero_point), "QPointwise: u8 zero point {x_zero_point}");
        let co_pad = co.div_ceil(16) * 16;
        let mut packed = vec![0i8; kp * co_pad];
        for o in 0..co {
            for k in 0..ci {
                packed[((k / 4) * co_pad + o) * 4 + k % 4] = weights[o * ci + k];
            }
        }
        let mut packed16 = vec![0i16; kp * co_pad];
        let k2 = kp / 2;
        for o in 0..co {
            for k in 0..ci {
                packed16[(((o / 16) * k2 + k / 2) * 16 + o % 16) * 2 + k % 2] = i16::from(weights[o * ci + k]);
            }
        }
        let mut bias_adj = vec![0i32; co_pad];
        let mut mult_pad = vec![0f32; co_pad];
        let mut no_clamp = true;
        let mut bias_s8 = vec![0i32; co_pad];
        for o in 0..co {
            let w = &weights[o * ci..(o + 1) * ci];
            let wsum: i32 = w.iter().map(|&w| w as i32).sum();
            bias_adj[o] = bias[o] - x_zero_point * wsum;
            bias_s8[o] = bias_adj[o] + 128 * wsum;
            mult_pad[o] = multiplier[o];
            let abs_sum: f64 = w.iter().map(|&w| f64::from((w as i32).abs())).sum();
            let worst = (255.0 * abs_sum + f64::from(bias_adj[o]).abs()) * f64::from(multiplier[o]).abs();
            no_clamp &= multiplier[o].is_finite() && worst < (1u64 << 30) as f64;
        }
        Ok(QPointwise {
            hw,
            ci,
            co,
            in_last,
            out_last,
            weights,
            bias,
            x_zero_point,
            multiplier: multiplier.to_vec(),
            y_zero_point,
            y_dt,
            kp,
            packed,
            packed16,
            bias_adj,
            mult_pad,
            bias_s8,
            no_clamp,
        })
    }

    fn shape_in(&self) -> [usize; 2] {
        if self.in_last {
            [self.hw, self.ci]
        } else {
            [self.ci, self.hw]
        }
    }

    fn shape_out(&self) -> [usize; 2] {
        if self.out_last {
            [self.hw, self.co]
        } else {
            [self.co, self.hw]
        }
    }

    /// Portable reference: the same integer arithmetic, one output at a time. `x` is [hw, kp].
    fn run_portable(&self, x: &[u8], out: &mut [u8], signed: bool) {
        for p in 0..self.hw {
            let row = &x[p * self.kp..p * self.kp + self.ci];
            for o in 0..self.co {
                let w = &self.weights[o * self.ci..(o + 1) * self.ci];
                let dot: i32 = row.iter().zip(w).map(|(&a, &b)| a as i32 * b as i32).sum();
                let q = round_even((dot + self.bias_adj[o]) as f32 * self.mult_pad[o]) + self.y_zero_point;
                let y = if signed { q.clamp(-128, 127) as i8 as u8 } else { q.clamp(0, 255) as u8 };
                let at = if self.out_last { p * self.co + o } else { o * self.hw + p };
                out[at] = y;
            }
        }
    }

    /// One register tile: pixels `p0..p0 + NP`, output blocks `jb..jb + NJ` of 16 channels.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    #[inline]
    unsafe fn tile<const NP: usize, const NJ: usize>(&self, x: *const u8, p0: usize, jb: usize, out: *mut u8, signed: bool) {
        use std::arch::x86_64::*;
        let co_pad = self.bias_adj.len();
        let k4 = self.kp / 4;
        let mut acc = [[_mm512_setzero_si512(); NJ]; NP];
        let wp = self.packed.as_ptr();
        for k in 0..k4 {
            let mut b = [_mm512_setzero_si512(); NJ];
            for (j, bj) in b.iter_mut().enumerate() {
                *bj = _mm512_loadu_si512(wp.add((k * co_pad + (jb + j) * 16) * 4) as *const _);
            }
            for (p, accp) in acc.iter_mut().enumerate() {
                let a = _mm512_set1_epi32(std::ptr::read_unaligned(x.add((p0 + p) * self.kp + 4 * k) as *const i32));
                for j in 0..NJ {
                    accp[j] = _mm512_dpbusd_epi32(accp[j], a, b[j]);
                }
            }
        }
        let zy = _mm512_set1_epi32(self.y_zero_point);
        for j in 0..NJ {
            let o0 = (jb + j) * 16;
            let n = (self.co - o0).min(16);
            let mask: __mmask16 = if n == 16 { 0xFFFF } else { (1u16 << n) - 1 };
            let bias = _mm512_loadu_si512(self.bias_adj.as_ptr().add(o0) as *const _);
            let mult = _mm512_loadu_ps(self.mult_pad.as_ptr().add(o0));
            for (p, accp) in acc.iter().enumerate() {
                let y = super::requant16(_mm512_add_epi32(accp[j], bias), mult, zy, signed);
                let pix = p0 + p;
                if self.out_last {
                    _mm_mask_storeu_epi8(out.add(pix * self.co + o0) as *mut i8, mask, y);
                } else {
                    let mut lane = [0u8; 16];
                    _mm_storeu_si128(lane.as_mut_ptr() as *mut __m128i, y);
                    for (l, &v) in lane.iter().enumerate().take(n) {
                        *out.add((o0 + l) * self.hw + pix) = v;
                    }
                }
            }
        }
    }

    /// The VNNI kernel over `x` ([hw, kp] u8).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    unsafe fn run_vnni(&self, x: &[u8], out: &mut [u8], signed: bool) {
        let blocks = self.co.div_ceil(16);
        let xp = x.as_ptr();
        let op = out.as_mut_ptr();
        let mut p0 = 0;
        while p0 < self.hw {
            let full = self.hw - p0 >= P;
            let mut jb = 0;
            while jb < blocks {
                let two = blocks - jb >= 2;
                match (full, two) {
                    (true, true) => self.tile::<P, 2>(xp, p0, jb, op, signed),
                    (true, false) => self.tile::<P, 1>(xp, p0, jb, op, signed),
                    (false, true) => {
                        for p in p0..self.hw {
                            self.tile::<1, 2>(xp, p, jb, op, signed);
                        }
                    }
                    (false, false) => {
                        for p in p0..self.hw {
                            self.tile::<1, 1>(xp, p, jb, op, signed);
                        }
                    }
                }
                jb += if two { 2 } else { 1 };
            }
            p0 += P;
        }
    }

    /// One AVX2 register tile: pixels `p0..p0 + NP`, `8 * NV` output channels from `16 * jb`
    /// (NV = 2: a whole block of 16; NV = 1: the block's first 8, for a last block with at
    /// most 8 channels). Per pair of k: the two activations widened to i16 and broadcast,
    /// times the pair's i16 weights, summed by `vpmaddwd` (exact: |u8 x i8| pairs fit i32).
    /// The accumulators start at the adjusted bias. Requantized like the portable path: f32
    /// multiply, clamp (skipped where [`Self::no_clamp`] proves it idle), `vcvtps2dq` (round to
    /// nearest even), zero point, saturation. Output channel-last: pixel `p` at
    /// `out + (p - base) * stride`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    #[inline]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile_avx2<const NP: usize, const NV: usize>(&self, pairs: *const u32, p0: usize, jb: usize, out: *mut u8, base: usize, stride: usize, signed: bool) {
        use std::arch::x86_64::*;
        let k2 = self.kp / 2;
        let o0 = jb * 16;
        let mut bias = [_mm256_setzero_si256(); NV];
        let mut mult = [_mm256_setzero_ps(); NV];
        for h in 0..NV {
            bias[h] = _mm256_loadu_si256(self.bias_adj.as_ptr().add(o0 + 8 * h) as *const __m256i);
            mult[h] = _mm256_loadu_ps(self.mult_pad.as_ptr().add(o0 + 8 * h));
        }
        let mut acc = [bias; NP];
        let wp = self.packed16.as_ptr().add(jb * k2 * 32);
        let xp = pairs.add(p0 * k2);
        for k in 0..k2 {
            let mut w = [_mm256_setzero_si256(); NV];
            for (h, wh) in w.iter_mut().enumerate() {
                *wh = _mm256_loadu_si256(wp.add(k * 32 + 16 * h) as *const __m256i);
            }
            for (p, accp) in acc.iter_mut().enumerate() {
                let a = _mm256_set1_epi32(*xp.add(p * k2 + k) as i32);
                for h in 0..NV {
                    accp[h] = _mm256_add_epi32(accp[h], _mm256_madd_epi16(a, w[h]));
                }
            }
        }
        let n = (self.co - o0).min(8 * NV);
        let lo = _mm256_set1_ps(-4_000_000.0);
        let hi = _mm256_set1_ps(4_000_000.0);
        let zy = _mm256_set1_epi32(self.y_zero_point);
        // The zero point added to the i16 packs, saturating: sat8(sat16(q) + zy) equals
        // sat8(sat16(q + zy)) for |zy| <= 255 (a q past the i16 range stays past the u8 / i8
        // range either way), one add per 16 outputs instead of two.
        let zy16 = _mm256_set1_epi16(self.y_zero_point as i16);
        let mut lane = [0i32; 16];
        for (p, accp) in acc.iter().enumerate() {
            let mut q = [_mm256_setzero_si256(); 2];
            for h in 0..NV {
                let mut v = _mm256_mul_ps(_mm256_cvtepi32_ps(accp[h]), mult[h]);
                if !self.no_clamp {
                    v = _mm256_min_ps(_mm256_max_ps(v, lo), hi);
                }
                q[h] = _mm256_cvtps_epi32(v);
            }
            let dst = out.add((p0 + p - base) * stride + o0);
            if n == 8 * NV {
                // Saturating packs (i32 -> i16 -> u8 / i8) are the clamp; the permute undoes
                // the per-lane interleave of `vpackssdw`.
                let w16 = _mm256_adds_epi16(_mm256_packs_epi32(q[0], if NV == 2 { q[1] } else { q[0] }), zy16);
                let w = _mm256_permute4x64_epi64::<0xD8>(w16);
                let (wl, wh) = (_mm256_castsi256_si128(w), _mm256_extracti128_si256::<1>(w));
                let b = if signed { _mm_packs_epi16(wl, wh) } else { _mm_packus_epi16(wl, wh) };
                if NV == 2 {
                    _mm_storeu_si128(dst as *mut __m128i, b);
                } else {
                    _mm_storel_epi64(dst as *mut __m128i, b);
                }
                continue;
            }
            _mm256_storeu_si256(lane.as_mut_ptr() as *mut __m256i, _mm256_add_epi32(q[0], zy));
            _mm256_storeu_si256(lane.as_mut_ptr().add(8) as *mut __m256i, _mm256_add_epi32(q[1], zy));
            for (l, &q) in lane.iter().enumerate().take(n) {
                *dst.add(l) = if signed { q.clamp(-128, 127) as i8 as u8 } else { q.clamp(0, 255) as u8 };
            }
        }
    }

    /// The AVX2 kernel over `x` ([hw, kp] u8): the activations widened to i16 pairs once, then
    /// chunks of pixels whose pairs fit in L2 ([`CHUNK_BYTES`]); in a chunk, each block of 16
    /// output channels (its weights, at most 32 KB at k = 1024, stay in L1) meets every tile of
    /// [`P`] pixels, then one tile of the pixels left. (Not one tile per pixel: a tile streams
    /// all its block's weights, and late MobileNet layers have 9 pixels and 200-400 KB of them.)
    /// A channel-first output is written channel-last into a per-thread chunk buffer and
    /// transposed into place (16 x 16 byte blocks), not stored one byte at a time.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn run_avx2(&self, x: &[u8], out: &mut [u8], signed: bool) {
        let blocks = self.co.div_ceil(16);
        let k2 = self.kp / 2;
        PAIRS.with(|cell| {
            let (pairs, chunk_out) = &mut *cell.borrow_mut();
            let n = self.hw * k2;
            pairs.clear();
            pairs.reserve(n);
            widen_pairs(&x[..self.hw * self.kp], pairs.spare_capacity_mut());
            // SAFETY: `widen_pairs` wrote the first n elements.
            pairs.set_len(n);
            let xp = pairs.as_ptr();
            let chunk = (CHUNK_BYTES / (4 * k2) / P).max(1) * P;
            if !self.out_last {
                chunk_out.clear();
                chunk_out.resize(chunk.min(self.hw) * self.co, 0);
            }
            let mut c0 = 0;
            while c0 < self.hw {
                let c1 = (c0 + chunk).min(self.hw);
                let (op, base) = if self.out_last { (out.as_mut_ptr(), 0) } else { (chunk_out.as_mut_ptr(), c0) };
                for jb in 0..blocks {
                    // A last block of at most 8 channels runs half-width tiles.
                    let half = self.co - 16 * jb <= 8;
                    let mut p0 = c0;
                    while p0 < c1 {
                        let rest = (c1 - p0).min(P);
                        let (b, st) = (base, self.co);
                        match (rest, half) {
                            (1, false) => self.tile_avx2::<1, 2>(xp, p0, jb, op, b, st, signed),
                            (2, false) => self.tile_avx2::<2, 2>(xp, p0, jb, op, b, st, signed),
                            (3, false) => self.tile_avx2::<3, 2>(xp, p0, jb, op, b, st, signed),
                            (4, false) => self.tile_avx2::<4, 2>(xp, p0, jb, op, b, st, signed),
                            (5, false) => self.tile_avx2::<5, 2>(xp, p0, jb, op, b, st, signed),
                            (_, false) => self.tile_avx2::<P, 2>(xp, p0, jb, op, b, st, signed),
                            (1, true) => self.tile_avx2::<1, 1>(xp, p0, jb, op, b, st, signed),
                            (2, true) => self.tile_avx2::<2, 1>(xp, p0, jb, op, b, st, signed),
                            (3, true) => self.tile_avx2::<3, 1>(xp, p0, jb, op, b, st, signed),
                            (4, true) => self.tile_avx2::<4, 1>(xp, p0, jb, op, b, st, signed),
                            (5, true) => self.tile_avx2::<5, 1>(xp, p0, jb, op, b, st, signed),
                            (_, true) => self.tile_avx2::<P, 1>(xp, p0, jb, op, b, st, signed),
                        }
                        p0 += rest;
                    }
                }
                if !self.out_last {
                    transpose_u8(chunk_out, c1 - c0, self.co, self.co, &mut out[c0..], self.hw);
                }
                c0 = c1;
            }
        })
    }

    /// The aarch64 dot-product kernel (ARMv8.2 FEAT_DotProd, `sdot`: Cortex-A76 / Raspberry Pi
    /// 5 and later) over `x` ([hw, kp] u8). `sdot` multiplies signed bytes, so the activations
    /// are shifted to `x - 128` (a byte XOR) and the bias takes back `128 * sum_k w`: the same
    /// integer sums as the other paths. A tile is 4 pixels x 16 output channels (16 i32x4
    /// accumulators); the weights are the VNNI layout ([kp / 4][co_pad][4]: one 16-byte vector
    /// holds 4 channels x 4 k). Requantized like the x86 paths: f32 multiply, clamp,
    /// `fcvtns` (round to nearest even, as `vcvtps2dq`), zero point, saturating narrows.
    #[cfg(target_arch = "aarch64")]
    #[target_feature(enable = "neon,dotprod")]
    unsafe fn run_sdot(&self, x: &[u8], out: &mut [u8], signed: bool) {
        use std::arch::aarch64::*;
        const NP: usize = 4;
        let co_pad = self.bias_adj.len();
        let k4 = self.kp / 4;
        let wp = self.packed.as_ptr();
        let bias = &self.bias_s8;
        SCRATCH_S8.with(|cell| {
        let mut xs = cell.borrow_mut();
        xs.clear();
        xs.extend(x[..self.hw * self.kp].iter().map(|&v| v ^ 0x80));
        let (lo, hi) = (vdupq_n_f32(-4_000_000.0), vdupq_n_f32(4_000_000.0));
        let zy = vdupq_n_s32(self.y_zero_point);
        let mut p0 = 0;
        while p0 < self.hw {
            let np = (self.hw - p0).min(NP);
            for jb in 0..co_pad / 16 {
                let o0 = jb * 16;
                let mut acc = [[vdupq_n_s32(0); 4]; NP];
                for accp in acc.iter_mut() {
                    for (j, a) in accp.iter_mut().enumerate() {
                        *a = vld1q_s32(bias.as_ptr().add(o0 + 4 * j));
                    }
                }
                for k in 0..k4 {
                    let mut w = [vdupq_n_s8(0); 4];
                    for (j, wj) in w.iter_mut().enumerate() {
                        *wj = vld1q_s8(wp.add((k * co_pad + o0 + 4 * j) * 4));
                    }
                    for (p, accp) in acc.iter_mut().enumerate().take(np) {
                        let a = vreinterpretq_s8_s32(vdupq_n_s32(std::ptr::read_unaligned(xs.as_ptr().add((p0 + p) * self.kp + 4 * k) as *const i32)));
                        for j in 0..4 {
                            accp[j] = sdot(accp[j], w[j], a);
                        }
                    }
                }
                let n = (self.co - o0.min(self.co)).min(16);
                for (p, accp) in acc.iter().enumerate().take(np) {
                    let mut q = [vdupq_n_s32(0); 4];
                    for j in 0..4 {
                        let m = vld1q_f32(self.mult_pad.as_ptr().add(o0 + 4 * j));
                        let v = vminq_f32(vmaxq_f32(vmulq_f32(vcvtq_f32_s32(accp[j]), m), lo), hi);
                        q[j] = vaddq_s32(vcvtnq_s32_f32(v), zy);
                    }
                    let h0 = vcombine_s16(vqmovn_s32(q[0]), vqmovn_s32(q[1]));
                    let h1 = vcombine_s16(vqmovn_s32(q[2]), vqmovn_s32(q[3]));
                    let mut b = [0u8; 16];
                    if signed {
                        vst1q_s8(b.as_mut_ptr() as *mut i8, vcombine_s8(vqmovn_s16(h0), vqmovn_s16(h1)));
                    } else {
                        vst1q_u8(b.as_mut_ptr(), vcombine_u8(vqmovun_s16(h0), vqmovun_s16(h1)));
                    }
                    let pix = p0 + p;
                    for (l, &v) in b.iter().enumerate().take(n) {
                        let at = if self.out_last { pix * self.co + o0 + l } else { (o0 + l) * self.hw + pix };
                        out[at] = v;
                    }
                }
            }
            p0 += np;
        }
        })
    }

    fn run(&self, x: &[u8], out: &mut [u8], signed: bool) {
        let go = |rows: &[u8], out: &mut [u8]| {
            #[cfg(target_arch = "x86_64")]
            {
                if super::level_allowed(super::LEVEL_AVX512) && vnni_available() {
                    // SAFETY: the CPU has the features; `rows` is [hw, ci] and `out` holds
                    // hw * co bytes, and the kernel reads and writes inside them only (weights
                    // padded).
                    return unsafe { self.run_vnni(rows, out, signed) };
                }
                if super::level_allowed(super::LEVEL_AVX2) && std::is_x86_feature_detected!("avx2") {
                    // SAFETY: as above, for AVX2.
                    return unsafe { self.run_avx2(rows, out, signed) };
                }
            }
            #[cfg(target_arch = "aarch64")]
            {
                // The dot-product kernel takes the top level's slot (tests compare it with the
                // portable path exactly as VNNI on x86).
                if super::level_allowed(super::LEVEL_AVX512) && std::arch::is_aarch64_feature_detected!("dotprod") {
                    // SAFETY: the CPU has NEON and the dot-product extension; bounds as above.
                    return unsafe { self.run_sdot(rows, out, signed) };
                }
            }
            self.run_portable(rows, out, signed)
        };
        if self.in_last && self.kp == self.ci {
            return go(x, out);
        }
        SCRATCH.with(|cell| {
            let mut t = cell.borrow_mut();
            t.clear();
            // Rows of kp bytes; the padding past ci meets zero weights.
            t.resize(self.hw * self.kp, 0);
            if self.in_last {
                for (d, s) in t.chunks_exact_mut(self.kp).zip(x.chunks_exact(self.ci)) {
                    d[..self.ci].copy_from_slice(s);
                }
                return go(&t, out);
            }
            // [ci, hw] -> [hw, kp]; the padding past ci stays zero.
            transpose_u8(x, self.ci, self.hw, self.hw, &mut t, self.kp);
            go(&t, out)
        })
    }
}

impl Op for QPointwise {
    fn name(&self) -> StaticName {
        "GrilQPointwise".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{}x{} -> {} ({} in, {} out) x0 {} y0 {} -> {:?}",
            self.hw,
            self.ci,
            self.co,
            if self.in_last { "HWC" } else { "CHW" },
            if self.out_last { "HWC" } else { "CHW" },
            self.x_zero_point,
            self.y_zero_point,
            self.y_dt
        )])
    }

    op_as_typed_op!();
}

impl EvalOp for QPointwise {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let x = &inputs[0];
        ensure!(
            x.datum_type().unquantized() == DatumType::U8 && x.shape() == self.shape_in(),
            "GrilQPointwise: input {:?} {:?}, expected u8 {:?}",
            x.datum_type(),
            x.shape(),
            self.shape_in()
        );
        let signed = match self.y_dt.unquantized() {
            DatumType::U8 => false,
            DatumType::I8 => true,
            other => bail!("GrilQPointwise: output type {other:?}"),
        };
        let mut out = unsafe { Tensor::uninitialized_dt(self.y_dt, &self.shape_out())? };
        let xr = x.try_as_plain_ram()?;
        let xs = xr.as_slice::<u8>()?;
        {
            let mut or = out.try_as_plain_ram_mut()?;
            let bytes: &mut [u8] = if signed {
                let s = or.as_slice_mut::<i8>()?;
                // SAFETY: i8 and u8 have the same size and every bit pattern is valid.
                unsafe { std::slice::from_raw_parts_mut(s.as_mut_ptr() as *mut u8, s.len()) }
            } else {
                or.as_slice_mut::<u8>()?
            };
            self.run(xs, bytes, signed);
        }
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for QPointwise {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1);
        Ok(tvec!(self.y_dt.fact(self.shape_out())))
    }

    as_op!();
}

/// Patches of a u8 image for a full convolution run as a [`QPointwise`] matmul: output
/// `[OH * OW, K]` with `K = kh * kw * C` rounded up to 4, patch order (ky, kx, c); padded
/// positions and the K padding hold the input zero point (so they add nothing).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct QIm2col {
    /// Input layout: [.., H, W, C] (true) or [.., C, H, W] with unit leading axes.
    pub channels_last: bool,
    /// Input shape.
    pub input_shape: TVec<usize>,
    /// Output height and width.
    pub out_hw: (usize, usize),
    /// Kernel height and width.
    pub kernel_hw: (usize, usize),
    /// Strides (y, x).
    pub strides: (usize, usize),
    /// Padding before (top, left).
    pub pad_before: (usize, usize),
    /// Input zero point (the padding value).
    pub x_zero_point: u8,
}

impl QIm2col {
    /// Patch length: kh * kw * C rounded up to a multiple of 4.
    pub fn k(&self) -> usize {
        (self.kernel_hw.0 * self.kernel_hw.1 * self.chw().0).div_ceil(4) * 4
    }

    /// (C, H, W) of the input.
    fn chw(&self) -> (usize, usize, usize) {
        let s = &self.input_shape;
        let r = s.len();
        if self.channels_last {
            (s[r - 1], s[r - 3], s[r - 2])
        } else {
            (s[r - 3], s[r - 2], s[r - 1])
        }
    }

    fn fill(&self, x: &[u8], out: &mut [u8]) {
        let (c_n, h, w) = self.chw();
        let (oh, ow) = self.out_hw;
        let (kh, kw) = self.kernel_hw;
        let (sy, sx) = self.strides;
        let (pt, pl) = self.pad_before;
        let k = self.k();
        out.fill(self.x_zero_point);
        let run = kw * c_n;
        for oy in 0..oh {
            for ox in 0..ow {
                let row = &mut out[(oy * ow + ox) * k..(oy * ow + ox + 1) * k];
                let ix0 = (ox * sx) as isize - pl as isize;
                if self.channels_last && ix0 >= 0 && ix0 as usize + kw <= w {
                    // Every kx in bounds: each kernel row is one contiguous run of kw * C bytes.
                    for ky in 0..kh {
                        let iy = (oy * sy + ky) as isize - pt as isize;
                        if iy < 0 || iy >= h as isize {
                            continue;
                        }
                        let at = (iy as usize * w + ix0 as usize) * c_n;
                        for (d, &v) in row[ky * run..(ky + 1) * run].iter_mut().zip(&x[at..at + run]) {
                            *d = v;
                        }
                    }
                    continue;
                }
                for ky in 0..kh {
                    let iy = (oy * sy + ky) as isize - pt as isize;
                    if iy < 0 || iy >= h as isize {
                        continue;
                    }
                    for kx in 0..kw {
                        let ix = (ox * sx + kx) as isize - pl as isize;
                        if ix < 0 || ix >= w as isize {
                            continue;
                        }
                        let (iy, ix) = (iy as usize, ix as usize);
                        let dst = &mut row[(ky * kw + kx) * c_n..(ky * kw + kx + 1) * c_n];
                        if self.channels_last {
                            dst.copy_from_slice(&x[(iy * w + ix) * c_n..(iy * w + ix + 1) * c_n]);
                        } else {
                            for (c, d) in dst.iter_mut().enumerate() {
                                *d = x[(c * h + iy) * w + ix];
                            }
                        }
                    }
                }
            }
        }
    }
}

impl Op for QIm2col {
    fn name(&self) -> StaticName {
        "GrilQIm2col".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{} kernel {:?} strides {:?} pad {:?} -> [{}, {}]",
            if self.channels_last { "HWC" } else { "CHW" },
            self.kernel_hw,
            self.strides,
            self.pad_before,
            self.out_hw.0 * self.out_hw.1,
            self.k()
        )])
    }

    op_as_typed_op!();
}

impl EvalOp for QIm2col {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let x = &inputs[0];
        ensure!(
            x.datum_type().unquantized() == DatumType::U8 && x.shape() == &*self.input_shape,
            "GrilQIm2col: input {:?} {:?}, expected u8 {:?}",
            x.datum_type(),
            x.shape(),
            self.input_shape
        );
        let mut out = unsafe { Tensor::uninitialized_dt(u8::datum_type(), &[self.out_hw.0 * self.out_hw.1, self.k()])? };
        let xr = x.try_as_plain_ram()?;
        {
            let mut or = out.try_as_plain_ram_mut()?;
            self.fill(xr.as_slice::<u8>()?, or.as_slice_mut::<u8>()?);
        }
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for QIm2col {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1);
        Ok(tvec!(u8::fact([self.out_hw.0 * self.out_hw.1, self.k()])))
    }

    as_op!();
}
