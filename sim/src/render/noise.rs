//! Value noise for procedural textures (deterministic, no RNG state): a hash for per-object
//! tints and table-driven (permutation) lattice noise for textures.

/// Hash of an integer lattice point to [0, 1).
#[inline(always)]
pub(crate) fn hash3(ix: i32, iy: i32, iz: i32) -> f32 {
    let mut h = (ix as u32).wrapping_mul(0x8da6_b343)
        ^ (iy as u32).wrapping_mul(0xd816_3841)
        ^ (iz as u32).wrapping_mul(0xcb1a_b31f);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2c1b_3c6d);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297a_2d39);
    h ^= h >> 15;
    (h >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// `x as usize` for an `x` in [0, 2^31), by one truncating conversion (x86-64: `cvttss2si`),
/// where Rust's saturating `as usize` is a branchy sequence: the same value for every such `x`.
/// NaN and larger values give 2^31 (not 0): callers bound the index (`min`) before use.
#[inline(always)]
pub(crate) fn index_f32(x: f32) -> usize {
    debug_assert!(!(x < 0.0), "{x}");
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_cvttss_si32, _mm_set_ss};
        // SAFETY: SSE is part of the x86-64 baseline.
        unsafe { _mm_cvttss_si32(_mm_set_ss(x)) as u32 as usize }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        if x < 2_147_483_648.0 { x as u32 as usize } else { 1 << 31 }
    }
}

/// `x as i32` for an `x` in (-2^31, 2^31), by one truncating conversion (x86-64:
/// `cvttss2si`): the same value there; NaN and values beyond give `i32::MIN` (where `as`
/// saturates, and gives 0 for NaN).
#[inline(always)]
pub(crate) fn trunc_i32(x: f32) -> i32 {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_cvttss_si32, _mm_set_ss};
        // SAFETY: SSE is part of the x86-64 baseline.
        unsafe { _mm_cvttss_si32(_mm_set_ss(x)) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        x as i32
    }
}

/// [`index_f32`] for an f64 (`cvttsd2si`).
#[inline(always)]
pub(crate) fn index_f64(x: f64) -> usize {
    debug_assert!(!(x < 0.0), "{x}");
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_cvttsd_si32, _mm_set_sd};
        // SAFETY: SSE2 is part of the x86-64 baseline.
        unsafe { _mm_cvttsd_si32(_mm_set_sd(x)) as u32 as usize }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        if x < 2_147_483_648.0 { x as u32 as usize } else { 1 << 31 }
    }
}

/// floor() without a libm call (the baseline x86-64 target has no SSE4.1 round instruction).
#[inline(always)]
pub(crate) fn ffloor(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

#[inline(always)]
fn smooth(t: f32) -> f32 {
    t * t * (3.0 - 2.0 * t)
}

/// Lattice period of the table noise (cells).
const PERIOD: usize = 256;

/// A fixed permutation of 0..256, repeated twice (Fisher-Yates driven by [`hash3`]'s mixer).
const fn make_perm() -> [u8; 2 * PERIOD] {
    let mut p = [0u8; PERIOD];
    let mut i = 0;
    while i < PERIOD {
        p[i] = i as u8;
        i += 1;
    }
    let mut k = PERIOD - 1;
    let mut state: u32 = 0x9e37_79b9;
    while k > 0 {
        state = state.wrapping_mul(0x2c1b_3c6d).wrapping_add(0x297a_2d39);
        let mut h = state;
        h ^= h >> 15;
        h = h.wrapping_mul(0x8da6_b343);
        h ^= h >> 13;
        let j = (h as usize) % (k + 1);
        let t = p[k];
        p[k] = p[j];
        p[j] = t;
        k -= 1;
    }
    let mut out = [0u8; 2 * PERIOD];
    let mut i = 0;
    while i < 2 * PERIOD {
        out[i] = p[i % PERIOD];
        i += 1;
    }
    out
}

static PERM: [u8; 2 * PERIOD] = make_perm();

const fn make_vals() -> [f32; 2 * PERIOD] {
    let mut v = [0f32; 2 * PERIOD];
    let mut i = 0;
    while i < 2 * PERIOD {
        v[i] = PERM[i] as f32 * (1.0 / 256.0)
            + PERM[(i + 97) & (2 * PERIOD - 1)] as f32 * (1.0 / 65_536.0);
        i += 1;
    }
    v
}

/// Lattice values in [0, 1) per permuted index.
static VALS: [f32; 2 * PERIOD] = make_vals();

const MASK: usize = 2 * PERIOD - 1;

#[inline(always)]
fn perm(i: usize) -> usize {
    PERM[i & MASK] as usize
}

/// Lattice value in [0, 1) for a permuted index.
#[inline(always)]
fn val(i: usize) -> f32 {
    VALS[i & MASK]
}

/// Integer part (floor) and fraction of `x`, without a libm call.
/// Works in f32 (texture coordinates stay well below 2^20 cells here; beyond that the grain only
/// gets coarser).
#[inline(always)]
fn split(x: f64) -> (usize, f32) {
    let xf = x as f32;
    let t = trunc_i32(xf);
    let i = t - ((t as f32) > xf) as i32;
    ((i as usize) & (PERIOD - 1), xf - i as f32)
}

/// 2-D value noise in [0, 1) with unit lattice spacing (period 256 cells; table-driven).
#[inline(always)]
pub(crate) fn vnoise2(x: f64, y: f64) -> f32 {
    let (ix, fx) = split(x);
    let (iy, fy) = split(y);
    let s = smooth(fx);
    let r = smooth(fy);
    let a = perm(ix) + iy;
    let b = perm(ix + 1) + iy;
    let (v00, v01, v10, v11) = (val(a), val(a + 1), val(b), val(b + 1));
    let lo = v00 + (v10 - v00) * s;
    let hi = v01 + (v11 - v01) * s;
    lo + (hi - lo) * r
}

/// 3-D value noise in [0, 1) with unit lattice spacing (period 256 cells; table-driven).
#[inline(always)]
pub(crate) fn vnoise3(x: f64, y: f64, z: f64) -> f32 {
    let (ix, fx) = split(x);
    let (iy, fy) = split(y);
    let (iz, fz) = split(z);
    let s = smooth(fx);
    let r = smooth(fy);
    let q = smooth(fz);
    let a = perm(ix) + iy;
    let b = perm(ix + 1) + iy;
    let (aa, ab) = (perm(a) + iz, perm(a + 1) + iz);
    let (ba, bb) = (perm(b) + iz, perm(b + 1) + iz);
    let l = |dz: usize| {
        let x0 = val(aa + dz) + (val(ba + dz) - val(aa + dz)) * s;
        let x1 = val(ab + dz) + (val(bb + dz) - val(ab + dz)) * s;
        x0 + (x1 - x0) * r
    };
    let lo = l(0);
    let hi = l(1);
    lo + (hi - lo) * q
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_one_instruction_conversions_give_what_as_gives_in_their_ranges() {
        let mut x = 0.0f64;
        let mut vals = vec![0.0, 0.5, 0.999_999, 1.0, 255.5, 1e6 + 0.25, 2_147_483_520.0];
        while x < 3e9 {
            vals.push(x);
            x = x * 1.37 + 0.113;
        }
        for &v in &vals {
            if v < 2_147_483_648.0 {
                assert_eq!(index_f64(v), v as usize, "{v}");
                assert_eq!(index_f32(v as f32), v as f32 as usize, "{v}");
                assert_eq!(trunc_i32(v as f32), v as f32 as i32, "{v}");
                assert_eq!(trunc_i32(-v as f32), -v as f32 as i32, "{v}");
            } else {
                // Beyond the range: 2^31, which every caller bounds with `min`.
                assert_eq!(index_f64(v), 1 << 31, "{v}");
                assert_eq!(index_f32(v as f32), 1 << 31, "{v}");
            }
        }
        assert_eq!(index_f32(f32::NAN), 1 << 31);
        assert_eq!(index_f64(f64::NAN), 1 << 31);
    }

    #[test]
    fn noise_is_bounded_continuous_and_varied() {
        let mut lo = 1.0f32;
        let mut hi = 0.0f32;
        for k in 0..2000 {
            let x = k as f64 * 0.137 - 50.0;
            let v = vnoise3(x, x * 0.7 + 3.0, -x * 0.3);
            assert!((0.0..1.0).contains(&v));
            lo = lo.min(v);
            hi = hi.max(v);
            let w = vnoise2(x, 2.0 * x);
            assert!((w - vnoise2(x + 1e-4, 2.0 * x)).abs() < 1e-2);
        }
        assert!(hi - lo > 0.6);
    }
}
