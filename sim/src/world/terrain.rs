//! Heightfield terrain: a regular grid of elevations, bilinear between nodes, with a two-level
//! max-height pyramid so rays skip empty space quickly.

use nalgebra::Vector3;

/// Cells per side of one coarse block of the max-height pyramid.
const BLOCK: usize = 4;

/// Bilinear heightfield over a square `[x0, x0 + n*cell] x [y0, y0 + n*cell]` (x north, y east).
/// Elevations are up-positive metres. Outside the grid the edge values continue.
#[derive(Debug, Clone)]
pub(crate) struct Terrain {
    pub x0: f64,
    pub y0: f64,
    pub cell_m: f64,
    inv_cell: f64,
    /// Cells per side.
    pub n: usize,
    /// Node elevations, `h[i * (n + 1) + j]`, i along north, j along east.
    h: Vec<f64>,
    cell_max: Vec<f64>,
    nb: usize,
    block_max: Vec<f64>,
    pub max_h: f64,
    pub min_h: f64,
}

/// Walks the cells of a uniform 2-D grid (origin `x0, y0`, square cells, `nx * ny` cells) that
/// the ray `o + d t` crosses for `t` in `[t0, t1]`, in order. `f(ix, iy, t_enter, t_exit)` returns
/// `true` to stop; the function returns whether it was stopped.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn dda2d(
    ox: f64,
    oy: f64,
    dx: f64,
    dy: f64,
    x0: f64,
    y0: f64,
    cell: f64,
    nx: usize,
    ny: usize,
    mut t0: f64,
    mut t1: f64,
    mut f: impl FnMut(usize, usize, f64, f64) -> bool,
) -> bool {
    if nx == 0 || ny == 0 {
        return false;
    }
    let xmax = x0 + nx as f64 * cell;
    let ymax = y0 + ny as f64 * cell;
    if dx.abs() < 1e-12 {
        if ox < x0 || ox > xmax {
            return false;
        }
    } else {
        let ta = (x0 - ox) / dx;
        let tb = (xmax - ox) / dx;
        t0 = t0.max(ta.min(tb));
        t1 = t1.min(ta.max(tb));
    }
    if dy.abs() < 1e-12 {
        if oy < y0 || oy > ymax {
            return false;
        }
    } else {
        let ta = (y0 - oy) / dy;
        let tb = (ymax - oy) / dy;
        t0 = t0.max(ta.min(tb));
        t1 = t1.min(ta.max(tb));
    }
    if !(t0 < t1) {
        return false;
    }
    let inv = 1.0 / cell;
    let px = ox + dx * t0;
    let py = oy + dy * t0;
    let mut ix = (((px - x0) * inv) as isize).clamp(0, nx as isize - 1);
    let mut iy = (((py - y0) * inv) as isize).clamp(0, ny as isize - 1);
    let (step_x, mut tnx, dtx) = if dx > 1e-12 {
        (1, (x0 + (ix + 1) as f64 * cell - ox) / dx, cell / dx)
    } else if dx < -1e-12 {
        (-1, (x0 + ix as f64 * cell - ox) / dx, -cell / dx)
    } else {
        (0, f64::INFINITY, f64::INFINITY)
    };
    let (step_y, mut tny, dty) = if dy > 1e-12 {
        (1, (y0 + (iy + 1) as f64 * cell - oy) / dy, cell / dy)
    } else if dy < -1e-12 {
        (-1, (y0 + iy as f64 * cell - oy) / dy, -cell / dy)
    } else {
        (0, f64::INFINITY, f64::INFINITY)
    };
    let mut ta = t0;
    loop {
        let tb = tnx.min(tny).min(t1);
        if f(ix as usize, iy as usize, ta, tb) {
            return true;
        }
        if tb >= t1 {
            return false;
        }
        if tnx < tny {
            ix += step_x;
            if ix < 0 || ix >= nx as isize {
                return false;
            }
            ta = tnx;
            tnx += dtx;
        } else {
            iy += step_y;
            if iy < 0 || iy >= ny as isize {
                return false;
            }
            ta = tny;
            tny += dty;
        }
    }
}

impl Terrain {
    /// Builds the terrain from node elevations `h[i * (n + 1) + j]`.
    pub fn from_nodes(x0: f64, y0: f64, cell_m: f64, n: usize, h: Vec<f64>) -> Terrain {
        debug_assert_eq!(h.len(), (n + 1) * (n + 1));
        let idx = |i: usize, j: usize| i * (n + 1) + j;
        let mut cell_max = vec![f64::NEG_INFINITY; n * n];
        for i in 0..n {
            for j in 0..n {
                cell_max[i * n + j] = h[idx(i, j)]
                    .max(h[idx(i + 1, j)])
                    .max(h[idx(i, j + 1)])
                    .max(h[idx(i + 1, j + 1)]);
            }
        }
        let nb = n.div_ceil(BLOCK);
        let mut block_max = vec![f64::NEG_INFINITY; nb * nb];
        for i in 0..n {
            for j in 0..n {
                let b = (i / BLOCK) * nb + j / BLOCK;
                block_max[b] = block_max[b].max(cell_max[i * n + j]);
            }
        }
        let max_h = h.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let min_h = h.iter().cloned().fold(f64::INFINITY, f64::min);
        Terrain {
            x0,
            y0,
            cell_m,
            inv_cell: 1.0 / cell_m,
            n,
            h,
            cell_max,
            nb,
            block_max,
            max_h,
            min_h,
        }
    }

    #[inline(always)]
    fn node(&self, i: usize, j: usize) -> f64 {
        self.h[i * (self.n + 1) + j]
    }

    /// Cell index and fractional position in it, clamped to the grid.
    #[inline(always)]
    fn locate(&self, x: f64, y: f64) -> (usize, usize, f64, f64) {
        let n = self.n as f64;
        let gx = ((x - self.x0) * self.inv_cell).clamp(0.0, n);
        let gy = ((y - self.y0) * self.inv_cell).clamp(0.0, n);
        let i = (gx as usize).min(self.n - 1);
        let j = (gy as usize).min(self.n - 1);
        (i, j, gx - i as f64, gy - j as f64)
    }

    /// Elevation (up-positive, metres) at (north, east).
    #[inline]
    pub fn height(&self, x: f64, y: f64) -> f64 {
        if !(x.is_finite() && y.is_finite()) {
            return self.min_h;
        }
        let (i, j, s, r) = self.locate(x, y);
        let h00 = self.node(i, j);
        let h10 = self.node(i + 1, j);
        let h01 = self.node(i, j + 1);
        let h11 = self.node(i + 1, j + 1);
        h00 + (h10 - h00) * s + (h01 - h00) * r + (h00 - h10 - h01 + h11) * s * r
    }

    /// Surface normal (NED, unit, pointing up) at (north, east).
    #[inline]
    pub fn normal_ned(&self, x: f64, y: f64) -> Vector3<f64> {
        let (i, j, s, r) = self.locate(x, y);
        self.cell_normal(i, j, s, r)
    }

    #[inline(always)]
    fn cell_normal(&self, i: usize, j: usize, s: f64, r: f64) -> Vector3<f64> {
        let h00 = self.node(i, j);
        let h10 = self.node(i + 1, j);
        let h01 = self.node(i, j + 1);
        let h11 = self.node(i + 1, j + 1);
        let g = h00 - h10 - h01 + h11;
        let hx = ((h10 - h00) + g * r) * self.inv_cell;
        let hy = ((h01 - h00) + g * s) * self.inv_cell;
        Vector3::new(-hx, -hy, -1.0).normalize()
    }

    /// First intersection of the ray `o + d t` (NED, `d` need not be unit) with the terrain for
    /// `t` in `[0, t_max]`: returns `(t, normal_ned)`.
    pub fn raymarch(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        t_max: f64,
    ) -> Option<(f64, Vector3<f64>)> {
        let u0 = -o.z;
        let du = -d.z;
        let mut t0 = 0.0;
        let mut t1 = t_max;
        if u0 > self.max_h {
            if du >= 0.0 {
                return None;
            }
            t0 = (u0 - self.max_h) / -du;
        } else if du > 0.0 {
            t1 = t1.min((self.max_h - u0) / du);
        }
        if !(t0 < t1) {
            return None;
        }
        let bcell = self.cell_m * BLOCK as f64;
        let mut best: Option<(f64, usize, usize)> = None;
        let n = self.n;
        dda2d(
            o.x,
            o.y,
            d.x,
            d.y,
            self.x0,
            self.y0,
            bcell,
            self.nb,
            self.nb,
            t0,
            t1,
            |bx, by, ta, tb| {
                let umin = (u0 + du * ta).min(u0 + du * tb);
                if umin > self.block_max[bx * self.nb + by] {
                    return false;
                }
                let cx0 = bx * BLOCK;
                let cy0 = by * BLOCK;
                let nbx = BLOCK.min(n - cx0);
                let nby = BLOCK.min(n - cy0);
                let sx0 = self.x0 + cx0 as f64 * self.cell_m;
                let sy0 = self.y0 + cy0 as f64 * self.cell_m;
                // Widen the sub-walk a hair so boundary rounding never drops a cell.
                dda2d(
                    o.x,
                    o.y,
                    d.x,
                    d.y,
                    sx0,
                    sy0,
                    self.cell_m,
                    nbx,
                    nby,
                    ta - 1e-9,
                    tb + 1e-9,
                    |cx, cy, ca, cb| {
                        let i = cx0 + cx;
                        let j = cy0 + cy;
                        let umin = (u0 + du * ca).min(u0 + du * cb);
                        if umin > self.cell_max[i * n + j] {
                            return false;
                        }
                        if let Some(t) = self.cell_hit(i, j, o, d, ca.max(0.0), cb) {
                            best = Some((t, i, j));
                            return true;
                        }
                        false
                    },
                )
            },
        );
        best.map(|(t, i, j)| {
            let s = ((o.x + d.x * t - (self.x0 + i as f64 * self.cell_m)) * self.inv_cell)
                .clamp(0.0, 1.0);
            let r = ((o.y + d.y * t - (self.y0 + j as f64 * self.cell_m)) * self.inv_cell)
                .clamp(0.0, 1.0);
            (t, self.cell_normal(i, j, s, r))
        })
    }

    /// Exact ray / bilinear-patch intersection in cell (i, j) for t in [ca, cb].
    #[inline(always)]
    fn cell_hit(
        &self,
        i: usize,
        j: usize,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        ca: f64,
        cb: f64,
    ) -> Option<f64> {
        let h00 = self.node(i, j);
        let h10 = self.node(i + 1, j);
        let h01 = self.node(i, j + 1);
        let h11 = self.node(i + 1, j + 1);
        let b = h10 - h00;
        let e = h01 - h00;
        let g = h00 - h10 - h01 + h11;
        let s0 = (o.x + d.x * ca - (self.x0 + i as f64 * self.cell_m)) * self.inv_cell;
        let r0 = (o.y + d.y * ca - (self.y0 + j as f64 * self.cell_m)) * self.inv_cell;
        let ds = d.x * self.inv_cell;
        let dr = d.y * self.inv_cell;
        let c = (-o.z - d.z * ca) - (h00 + b * s0 + e * r0 + g * s0 * r0);
        if c <= 0.0 {
            return Some(ca);
        }
        let bq = -d.z - (b * ds + e * dr + g * (s0 * dr + r0 * ds));
        let aq = -(g * ds * dr);
        let len = cb - ca;
        let tau = if aq.abs() < 1e-12 {
            if bq >= 0.0 {
                return None;
            }
            -c / bq
        } else {
            let disc = bq * bq - 4.0 * aq * c;
            if disc < 0.0 {
                return None;
            }
            let sq = disc.sqrt();
            let r1 = (-bq - sq) / (2.0 * aq);
            let r2 = (-bq + sq) / (2.0 * aq);
            let (lo, hi) = if r1 < r2 { (r1, r2) } else { (r2, r1) };
            if lo >= 0.0 {
                lo
            } else {
                hi
            }
        };
        if (0.0..=len).contains(&tau) {
            Some(ca + tau)
        } else {
            None
        }
    }
}
