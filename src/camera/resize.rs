//! Allocation-free separable resize of RGB8 images with a triangle (bilinear) filter that
//! widens with the scale factor when shrinking (antialiased, like PIL's `BILINEAR`).
//!
//! Coefficient tables are computed once for a source/destination size pair; every frame then
//! runs a vertical pass (contiguous rows, vectorizes well) into a reused intermediate and a
//! horizontal pass into the output. Fixed-point weights (14 bits), rounded to u8 between passes.
//! fast_image_resize was measured first: it recomputes its coefficients per call (454 heap
//! allocations per 640x480 -> 224x224 frame), which the real-time path cannot afford.

const PRECISION: u32 = 14;

/// Per-output-index taps: `starts[i]`, `lens[i]`, and `window` weights at `weights[i * window..]`.
#[derive(Debug, Clone, Default)]
struct Taps {
    starts: Vec<u32>,
    lens: Vec<u32>,
    window: usize,
    weights: Vec<i32>,
    /// Every output reads exactly `window` inputs (true unless the input is narrower).
    full: bool,
}

impl Taps {
    fn new(in_size: u32, out_size: u32) -> Taps {
        let scale = in_size as f64 / out_size as f64;
        let support = scale.max(1.0); // triangle radius 1, scaled when shrinking
        let window = (support.ceil() as usize) * 2 + 1;
        let mut t = Taps {
            starts: Vec::new(),
            lens: Vec::new(),
            window,
            weights: vec![0; window * out_size as usize],
            full: false,
        };
        let mut w = vec![0f64; window];
        for o in 0..out_size as usize {
            let center = (o as f64 + 0.5) * scale;
            let lo = ((center - support).floor().max(0.0)) as u32;
            let hi = ((center + support).ceil().min(in_size as f64)) as u32;
            let mut sum = 0.0;
            let mut n = 0usize;
            for x in lo..hi {
                if n == window {
                    break;
                }
                let d = (x as f64 + 0.5 - center) / support;
                let v = (1.0 - d.abs()).max(0.0);
                w[n] = v;
                sum += v;
                n += 1;
            }
            // Fixed point, with the rounding error put on the largest tap so weights sum exactly.
            let row = &mut t.weights[o * window..o * window + window];
            let mut total = 0i32;
            let mut big = 0usize;
            for k in 0..n {
                let q = if sum > 0.0 {
                    (w[k] / sum * (1 << PRECISION) as f64).round() as i32
                } else {
                    0
                };
                row[k] = q;
                total += q;
                if q > row[big] {
                    big = k;
                }
            }
            if n > 0 {
                row[big] += (1 << PRECISION) - total;
            }
            // Shift the window left where it would run past the input's end, so that every
            // output can read a full `window` of pixels (zero weights pad it).
            let mut lo = lo;
            if in_size as usize >= window && lo as usize + window > in_size as usize {
                let shift = lo as usize + window - in_size as usize;
                row.copy_within(0..n, shift);
                row[..shift].fill(0);
                lo -= shift as u32;
                n += shift;
            }
            t.starts.push(lo);
            t.lens.push(n as u32);
        }
        t.full = in_size as usize >= window;
        t
    }
}

/// A resizer for one `src_w x src_h -> dst_w x dst_h` RGB8 size pair.
#[derive(Debug, Clone)]
pub struct RgbResizer {
    src_w: u32,
    src_h: u32,
    dst_w: u32,
    dst_h: u32,
    xt: Taps,
    yt: Taps,
    tmp: Vec<u8>,
    acc: Vec<i32>,
    /// The CPU has AVX2: the passes run compiled for it ([`RgbResizer::resize`]).
    avx2: bool,
}

#[inline]
fn round_u8(v: i32) -> u8 {
    ((v + (1 << (PRECISION - 1))) >> PRECISION).clamp(0, 255) as u8
}

impl RgbResizer {
    /// Tables and buffers for the size pair (all sizes >= 1).
    pub fn new(src_w: u32, src_h: u32, dst_w: u32, dst_h: u32) -> Self {
        let (src_w, src_h, dst_w, dst_h) = (src_w.max(1), src_h.max(1), dst_w.max(1), dst_h.max(1));
        Self {
            src_w,
            src_h,
            dst_w,
            dst_h,
            xt: Taps::new(src_w, dst_w),
            yt: Taps::new(src_h, dst_h),
            tmp: vec![0; src_w as usize * 3 * dst_h as usize],
            acc: vec![0; src_w as usize * 3],
            #[cfg(target_arch = "x86_64")]
            avx2: std::is_x86_feature_detected!("avx2"),
            #[cfg(not(target_arch = "x86_64"))]
            avx2: false,
        }
    }

    /// `(src_w, src_h, dst_w, dst_h)`.
    pub fn sizes(&self) -> (u32, u32, u32, u32) {
        (self.src_w, self.src_h, self.dst_w, self.dst_h)
    }

    /// Resizes `src` (`src_w * src_h * 3`) into `dst` (`dst_w * dst_h * 3`). Returns false (and
    /// writes nothing) when a buffer has the wrong length.
    ///
    /// Where the CPU has AVX2 the same passes run compiled for it: integer arithmetic, so the
    /// same bytes (tested), with 8-lane 32-bit multiplies where the x86-64 baseline has none.
    pub fn resize(&mut self, src: &[u8], dst: &mut [u8]) -> bool {
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: `avx2` is set only where the CPU has AVX2 (`new`).
            return unsafe { self.resize_avx2(src, dst) };
        }
        self.resize_body(src, dst)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn resize_avx2(&mut self, src: &[u8], dst: &mut [u8]) -> bool {
        self.resize_body(src, dst)
    }

    #[inline(always)]
    fn resize_body(&mut self, src: &[u8], dst: &mut [u8]) -> bool {
        let (sw, dw, dh) = (
            self.src_w as usize,
            self.dst_w as usize,
            self.dst_h as usize,
        );
        let row_len = sw * 3;
        if src.len() != row_len * self.src_h as usize || dst.len() != dw * dh * 3 {
            return false;
        }
        // Vertical pass: dst_h rows of src_w pixels.
        let yw = self.yt.window;
        for oy in 0..dh {
            let start = self.yt.starts[oy] as usize;
            let n = self.yt.lens[oy] as usize;
            let weights = &self.yt.weights[oy * yw..oy * yw + n];
            self.acc.fill(0);
            for (k, &c) in weights.iter().enumerate() {
                let row = &src[(start + k) * row_len..(start + k + 1) * row_len];
                for (a, &p) in self.acc.iter_mut().zip(row) {
                    *a += c * p as i32;
                }
            }
            let out = &mut self.tmp[oy * row_len..(oy + 1) * row_len];
            for (o, &a) in out.iter_mut().zip(&self.acc) {
                *o = round_u8(a);
            }
        }
        // Horizontal pass.
        let xw = self.xt.window;
        if self.xt.full {
            match xw {
                3 => horizontal_fixed::<3>(&self.tmp, dst, &self.xt, row_len, dw, dh),
                5 => horizontal_fixed::<5>(&self.tmp, dst, &self.xt, row_len, dw, dh),
                7 => horizontal_fixed::<7>(&self.tmp, dst, &self.xt, row_len, dw, dh),
                9 => horizontal_fixed::<9>(&self.tmp, dst, &self.xt, row_len, dw, dh),
                _ => horizontal_any(&self.tmp, dst, &self.xt, row_len, dw, dh),
            }
        } else {
            horizontal_any(&self.tmp, dst, &self.xt, row_len, dw, dh);
        }
        true
    }
}

#[inline(always)]
fn horizontal_any(tmp: &[u8], dst: &mut [u8], xt: &Taps, row_len: usize, dw: usize, dh: usize) {
    let xw = xt.window;
    for oy in 0..dh {
        let row = &tmp[oy * row_len..(oy + 1) * row_len];
        let out = &mut dst[oy * dw * 3..(oy + 1) * dw * 3];
        for ox in 0..dw {
            let start = xt.starts[ox] as usize;
            let n = xt.lens[ox] as usize;
            let weights = &xt.weights[ox * xw..ox * xw + n];
            let px = &row[start * 3..(start + n) * 3];
            let (mut r, mut g, mut b) = (0i32, 0i32, 0i32);
            for (c, p) in weights.iter().zip(px.chunks_exact(3)) {
                r += c * p[0] as i32;
                g += c * p[1] as i32;
                b += c * p[2] as i32;
            }
            out[ox * 3] = round_u8(r);
            out[ox * 3 + 1] = round_u8(g);
            out[ox * 3 + 2] = round_u8(b);
        }
    }
}

/// Horizontal pass where every output reads exactly `W` inputs (unrolled by the compiler).
#[inline(always)]
fn horizontal_fixed<const W: usize>(
    tmp: &[u8],
    dst: &mut [u8],
    xt: &Taps,
    row_len: usize,
    dw: usize,
    dh: usize,
) {
    for oy in 0..dh {
        let row = &tmp[oy * row_len..(oy + 1) * row_len];
        let out = &mut dst[oy * dw * 3..(oy + 1) * dw * 3];
        for (ox, o) in out.chunks_exact_mut(3).enumerate() {
            let start = xt.starts[ox] as usize * 3;
            let Some(px) = row.get(start..start + W * 3) else {
                continue;
            };
            let Some(w) = xt.weights.get(ox * W..ox * W + W) else {
                continue;
            };
            let (mut r, mut g, mut b) = (0i32, 0i32, 0i32);
            for k in 0..W {
                let c = w[k];
                r += c * px[k * 3] as i32;
                g += c * px[k * 3 + 1] as i32;
                b += c * px[k * 3 + 2] as i32;
            }
            o[0] = round_u8(r);
            o[1] = round_u8(g);
            o[2] = round_u8(b);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_avx2_passes_give_the_baseline_bytes() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        for (sw, sh, dw, dh) in [(112, 112, 96, 96), (640, 480, 96, 96), (224, 224, 96, 96), (97, 61, 128, 40), (5, 3, 96, 96)] {
            let src: Vec<u8> = (0..sw * sh * 3)
                .map(|_| {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    (state >> 24) as u8
                })
                .collect();
            let mut base = RgbResizer::new(sw, sh, dw, dh);
            base.avx2 = false;
            let mut fast = RgbResizer::new(sw, sh, dw, dh);
            let (mut a, mut b) = (vec![0u8; (dw * dh * 3) as usize], vec![1u8; (dw * dh * 3) as usize]);
            assert!(base.resize(&src, &mut a) && fast.resize(&src, &mut b));
            assert_eq!(a, b, "{sw}x{sh} -> {dw}x{dh} (AVX2 here: {})", fast.avx2);
        }
    }

    #[test]
    fn weights_sum_to_one_and_stay_in_range() {
        for (i, o) in [
            (640u32, 224u32),
            (480, 224),
            (100, 100),
            (50, 200),
            (7, 3),
            (1, 5),
        ] {
            let t = Taps::new(i, o);
            for k in 0..o as usize {
                let s: i32 = t.weights[k * t.window..(k + 1) * t.window].iter().sum();
                assert_eq!(s, 1 << PRECISION, "{i}->{o} tap {k}");
                assert!(t.starts[k] + t.lens[k] <= i);
                assert!(t.lens[k] as usize <= t.window);
                if t.full {
                    assert!(t.starts[k] as usize + t.window <= i as usize);
                }
            }
        }
    }

    #[test]
    fn constant_stays_constant_and_identity_is_exact() {
        let src = vec![77u8; 64 * 48 * 3];
        let mut r = RgbResizer::new(64, 48, 23, 17);
        let mut dst = vec![0u8; 23 * 17 * 3];
        assert!(r.resize(&src, &mut dst));
        assert!(dst.iter().all(|&v| v == 77));
        let src: Vec<u8> = (0..40 * 30 * 3).map(|i| (i * 7 % 256) as u8).collect();
        let mut same = RgbResizer::new(40, 30, 40, 30);
        let mut out = vec![0u8; src.len()];
        assert!(same.resize(&src, &mut out));
        assert_eq!(out, src);
        assert!(!same.resize(&src[1..], &mut out));
    }

    #[test]
    fn halving_is_a_smooth_average() {
        // A horizontal ramp halves to (close to) the ramp sampled at pixel-pair centres.
        let (w, h) = (200u32, 10u32);
        let src: Vec<u8> = (0..h)
            .flat_map(|_| (0..w).flat_map(|x| [x as u8, 255 - x as u8, 128]))
            .collect();
        let mut r = RgbResizer::new(w, h, 100, 5);
        let mut dst = vec![0u8; 100 * 5 * 3];
        assert!(r.resize(&src, &mut dst));
        for x in 2..98usize {
            let want = 2.0 * x as f64 + 0.5;
            assert!(
                (dst[x * 3] as f64 - want).abs() <= 1.0,
                "x {x}: {} vs {want}",
                dst[x * 3]
            );
            assert_eq!(dst[x * 3 + 2], 128);
        }
    }
}
