//! Hash-based value noise for procedural textures (deterministic, no RNG state).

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

/// 2-D value noise in [0, 1) with unit lattice spacing.
#[inline(always)]
pub(crate) fn vnoise2(x: f64, y: f64) -> f32 {
    let fx = ffloor(x);
    let fy = ffloor(y);
    let (ix, iy) = (fx as i32, fy as i32);
    let s = smooth((x - fx) as f32);
    let r = smooth((y - fy) as f32);
    let a = hash3(ix, iy, 0);
    let b = hash3(ix + 1, iy, 0);
    let c = hash3(ix, iy + 1, 0);
    let d = hash3(ix + 1, iy + 1, 0);
    let ab = a + (b - a) * s;
    let cd = c + (d - c) * s;
    ab + (cd - ab) * r
}

/// 3-D value noise in [0, 1) with unit lattice spacing.
#[inline(always)]
pub(crate) fn vnoise3(x: f64, y: f64, z: f64) -> f32 {
    let fx = ffloor(x);
    let fy = ffloor(y);
    let fz = ffloor(z);
    let (ix, iy, iz) = (fx as i32, fy as i32, fz as i32);
    let s = smooth((x - fx) as f32);
    let r = smooth((y - fy) as f32);
    let q = smooth((z - fz) as f32);
    let l = |dz: i32| {
        let a = hash3(ix, iy, iz + dz);
        let b = hash3(ix + 1, iy, iz + dz);
        let c = hash3(ix, iy + 1, iz + dz);
        let d = hash3(ix + 1, iy + 1, iz + dz);
        let ab = a + (b - a) * s;
        let cd = c + (d - c) * s;
        ab + (cd - ab) * r
    };
    let lo = l(0);
    let hi = l(1);
    lo + (hi - lo) * q
}

#[cfg(test)]
mod tests {
    use super::*;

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
