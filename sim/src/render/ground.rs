//! Baked ground colour: the lit ground albedo (terrain slope, soil patches, rock, the truck's
//! dirt track, sun with tree shadows, sky ambient) on a regular texel grid, sampled bilinearly.
//! Everything baked depends on the ground position only, never on the view.

use super::noise::index_f32;

/// RGB8 texture over a square of the world (x north, y east), edge texels continued outside.
#[derive(Debug, Clone, Default)]
pub(super) struct GroundTex {
    x0: f64,
    y0: f64,
    inv_texel: f64,
    /// Texels per side minus one.
    n: usize,
    /// `[r, g, b, pad]` per texel, row `i` along north, value / 255 = linear colour.
    rgb: Vec<[u8; 4]>,
}

impl GroundTex {
    /// Bakes `lit(x, y)` (linear RGB, 0..1) at texel spacing `texel_m` over
    /// `[x0, x0 + extent_m] x [y0, y0 + extent_m]`.
    pub(super) fn bake(
        x0: f64,
        y0: f64,
        extent_m: f64,
        texel_m: f64,
        lit: impl Fn(f64, f64) -> [f32; 3],
    ) -> GroundTex {
        let n = ((extent_m / texel_m).ceil() as usize).max(1);
        let mut rgb = Vec::with_capacity((n + 1) * (n + 1));
        let q = |v: f32| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
        for i in 0..=n {
            for j in 0..=n {
                let c = lit(x0 + i as f64 * texel_m, y0 + j as f64 * texel_m);
                rgb.push([q(c[0]), q(c[1]), q(c[2]), 0]);
            }
        }
        GroundTex {
            x0,
            y0,
            inv_texel: 1.0 / texel_m,
            n,
            rgb,
        }
    }

    /// Half-resolution copy (each texel the 3 x 3 tent-weighted mean around it).
    pub(super) fn downsampled(&self) -> GroundTex {
        let w = self.n + 1;
        let n2 = (self.n / 2).max(1);
        let mut rgb = Vec::with_capacity((n2 + 1) * (n2 + 1));
        for i in 0..=n2 {
            for j in 0..=n2 {
                let mut acc = [0.0f32; 3];
                let mut wsum = 0.0f32;
                for di in -1i64..=1 {
                    for dj in -1i64..=1 {
                        let a = (2 * i as i64 + di).clamp(0, self.n as i64) as usize;
                        let b = (2 * j as i64 + dj).clamp(0, self.n as i64) as usize;
                        let wt = ((2 - di.abs()) * (2 - dj.abs())) as f32;
                        let t = self.rgb[a * w + b];
                        for ch in 0..3 {
                            acc[ch] += wt * t[ch] as f32;
                        }
                        wsum += wt;
                    }
                }
                let q = |v: f32| (v / wsum + 0.5).min(255.0) as u8;
                rgb.push([q(acc[0]), q(acc[1]), q(acc[2]), 0]);
            }
        }
        GroundTex {
            x0: self.x0,
            y0: self.y0,
            inv_texel: self.inv_texel * 0.5,
            n: n2,
            rgb,
        }
    }

    /// Bilinear colour at (x, y).
    #[inline(always)]
    pub(super) fn sample(&self, x: f64, y: f64) -> [f32; 3] {
        if self.rgb.is_empty() {
            return [0.0; 3];
        }
        let nf = self.n as f32;
        let gx = (((x - self.x0) * self.inv_texel) as f32).clamp(0.0, nf);
        let gy = (((y - self.y0) * self.inv_texel) as f32).clamp(0.0, nf);
        let i = index_f32(gx).min(self.n - 1);
        let j = index_f32(gy).min(self.n - 1);
        let s = gx - i as f32;
        let r = gy - j as f32;
        let w = self.n + 1;
        let k = i * w + j;
        let (a, b, c, d) = (
            self.rgb[k],
            self.rgb[k + 1],
            self.rgb[k + w],
            self.rgb[k + w + 1],
        );
        let mut out = [0.0f32; 3];
        for ch in 0..3 {
            let ab = a[ch] as f32 + (b[ch] as f32 - a[ch] as f32) * r;
            let cd = c[ch] as f32 + (d[ch] as f32 - c[ch] as f32) * r;
            out[ch] = (ab + (cd - ab) * s) * (1.0 / 255.0);
        }
        out
    }
}
