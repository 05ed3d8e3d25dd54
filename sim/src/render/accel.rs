//! Per-frame acceleration structures for the camera's primary rays.
//!
//! * Ground: per-frame terrain profiles along a fan of azimuths covering the view. Along each
//!   profile the running maximum of the terrain's elevation tangent seen from the camera is
//!   monotone, so a pixel's first ground hit is a binary search in its nearest profile plus a
//!   linear refinement between two samples. Frames whose view contains the vertical (or steep
//!   rays that hit right below the camera) fall back to the world's exact terrain ray march.
//! * Trees and rocks: every primitive (trunk cylinder, canopy, rock sphere) within the ray range
//!   is projected to a screen rectangle, sorted by its nearest possible distance and binned into
//!   8 x 8 pixel tiles. A pixel tests only the primitives of its tile whose rectangle covers it,
//!   near to far, and stops at the first one that cannot be closer than the best hit so far
//!   (which starts at the ground hit). Intersections are exact (same shapes as the world's).

use super::noise::{index_f32, index_f64};
use super::prims;
use crate::world::{HitKind, SurfHit, TreeKind, TruckFrame, World};
use nalgebra::{Matrix3, Vector3};

/// Tile size of the primitive bins (px). A pixel's candidates are the primitives whose
/// rectangle covers it, near to far, whatever the tile size: the size changes the speed only,
/// not one bit of a frame. 8 px gives 3.7 % fewer instructions per 112 px frame than 16 px
/// (callgrind, 144 bench poses), 0.8 % fewer at 224 px; 4 px saves nothing more.
const TILE: usize = 8;
/// Most profiles per frame (azimuth fan resolution cap).
const MAX_PROFILES: usize = 2048;
/// Pixel margin around projected primitive rectangles (covers rounding).
const RECT_MARGIN_PX: f32 = 1.0;
/// Radius of a sphere around the truck's centre that holds the whole truck (m).
const TRUCK_BOUND_M: f64 = 4.1;

/// f32 copy of the world's terrain nodes for fast profile sampling.
#[derive(Debug, Clone)]
pub(super) struct HeightGrid {
    x0: f32,
    y0: f32,
    inv_cell: f32,
    n: usize,
    h: Vec<f32>,
}

impl HeightGrid {
    pub(super) fn from_world(w: &World) -> HeightGrid {
        let t = &w.terrain;
        let n = t.n;
        let mut h = Vec::with_capacity((n + 1) * (n + 1));
        for i in 0..=n {
            for j in 0..=n {
                let x = t.x0 + i as f64 * t.cell_m;
                let y = t.y0 + j as f64 * t.cell_m;
                h.push(w.ground_height_m(x, y) as f32);
            }
        }
        HeightGrid {
            x0: t.x0 as f32,
            y0: t.y0 as f32,
            inv_cell: (1.0 / t.cell_m) as f32,
            n,
            h,
        }
    }

    /// Bilinear elevation, edge values continued outside the grid (as the world's terrain).
    #[inline(always)]
    pub(super) fn height(&self, x: f32, y: f32) -> f32 {
        let nf = self.n as f32;
        let gx = ((x - self.x0) * self.inv_cell).clamp(0.0, nf);
        let gy = ((y - self.y0) * self.inv_cell).clamp(0.0, nf);
        let i = index_f32(gx).min(self.n - 1);
        let j = index_f32(gy).min(self.n - 1);
        let s = gx - i as f32;
        let r = gy - j as f32;
        let w = self.n + 1;
        let k = i * w + j;
        let r0 = &self.h[k..k + 2];
        let r1 = &self.h[k + w..k + w + 2];
        let (h00, h01, h10, h11) = (r0[0], r0[1], r1[0], r1[1]);
        let a = h00 + (h01 - h00) * r;
        let b = h10 + (h11 - h10) * r;
        a + (b - a) * s
    }
}

/// The profile loop's body for the first `8 * (n / 8)` directions, 8 at a time with AVX2
/// gathers; returns how many it did (the caller does the rest). The same operations in the same
/// order as [`HeightGrid::height`] and the loop (IEEE single precision, no FMA; the clamps as
/// max/min, the same for every finite position): the same bits.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn profile_row_avx2(
    g: &HeightGrid,
    px: f32,
    py: f32,
    hcam: f32,
    s: f32,
    inv_s: f32,
    dirs: &mut [[f32; 3]],
    row: &mut [[f32; 2]],
) -> usize {
    use std::arch::x86_64::*;
    let n = dirs.len().min(row.len()) / 8 * 8;
    let w = g.n + 1;
    // Every gathered index is below (n_grid + 1)^2 = h.len() (i, j <= n_grid - 1), which fits i32.
    assert!(g.h.len() == w * w && g.h.len() < i32::MAX as usize);
    let (vs, vinv) = (_mm256_set1_ps(s), _mm256_set1_ps(inv_s));
    let (vpx, vpy, vhcam) = (_mm256_set1_ps(px), _mm256_set1_ps(py), _mm256_set1_ps(hcam));
    let (vx0, vy0, vic) = (_mm256_set1_ps(g.x0), _mm256_set1_ps(g.y0), _mm256_set1_ps(g.inv_cell));
    let (zero, nf) = (_mm256_setzero_ps(), _mm256_set1_ps(g.n as f32));
    let nm1 = _mm256_set1_epi32(g.n as i32 - 1);
    let (vw, one, vw1) = (_mm256_set1_epi32(w as i32), _mm256_set1_epi32(1), _mm256_set1_epi32(w as i32 + 1));
    let h = g.h.as_ptr();
    let mut k = 0;
    while k < n {
        let d = &mut dirs[k..k + 8];
        let dx = _mm256_setr_ps(d[0][0], d[1][0], d[2][0], d[3][0], d[4][0], d[5][0], d[6][0], d[7][0]);
        let dy = _mm256_setr_ps(d[0][1], d[1][1], d[2][1], d[3][1], d[4][1], d[5][1], d[6][1], d[7][1]);
        let run = _mm256_setr_ps(d[0][2], d[1][2], d[2][2], d[3][2], d[4][2], d[5][2], d[6][2], d[7][2]);
        let x = _mm256_add_ps(vpx, _mm256_mul_ps(dx, vs));
        let y = _mm256_add_ps(vpy, _mm256_mul_ps(dy, vs));
        let gx = _mm256_max_ps(_mm256_min_ps(_mm256_mul_ps(_mm256_sub_ps(x, vx0), vic), nf), zero);
        let gy = _mm256_max_ps(_mm256_min_ps(_mm256_mul_ps(_mm256_sub_ps(y, vy0), vic), nf), zero);
        let i = _mm256_min_epi32(_mm256_cvttps_epi32(gx), nm1);
        let j = _mm256_min_epi32(_mm256_cvttps_epi32(gy), nm1);
        let fs = _mm256_sub_ps(gx, _mm256_cvtepi32_ps(i));
        let fr = _mm256_sub_ps(gy, _mm256_cvtepi32_ps(j));
        let kk = _mm256_add_epi32(_mm256_mullo_epi32(i, vw), j);
        let h00 = _mm256_i32gather_ps::<4>(h, kk);
        let h01 = _mm256_i32gather_ps::<4>(h, _mm256_add_epi32(kk, one));
        let h10 = _mm256_i32gather_ps::<4>(h, _mm256_add_epi32(kk, vw));
        let h11 = _mm256_i32gather_ps::<4>(h, _mm256_add_epi32(kk, vw1));
        let a = _mm256_add_ps(h00, _mm256_mul_ps(_mm256_sub_ps(h01, h00), fr));
        let b = _mm256_add_ps(h10, _mm256_mul_ps(_mm256_sub_ps(h11, h10), fr));
        let hgt = _mm256_add_ps(a, _mm256_mul_ps(_mm256_sub_ps(b, a), fs));
        let dh = _mm256_sub_ps(hgt, vhcam);
        // f32::max(run, v) for finite values; maxps returns its second operand on NaN.
        let run = _mm256_max_ps(_mm256_mul_ps(dh, vinv), run);
        let mut rs = [0f32; 8];
        let mut ds = [0f32; 8];
        _mm256_storeu_ps(rs.as_mut_ptr(), run);
        _mm256_storeu_ps(ds.as_mut_ptr(), dh);
        for l in 0..8 {
            d[l][2] = rs[l];
            row[k + l] = [rs[l], ds[l]];
        }
        k += 8;
    }
    n
}

/// Horizontal sample distances along a profile (m): fine near the camera, growing with range.
pub(super) fn profile_samples(max_dist_m: f64) -> Vec<f32> {
    let mut s = 0.3f64;
    let mut v = Vec::new();
    while s < max_dist_m + 2.0 {
        v.push(s as f32);
        s += (0.03 * s).max(0.4);
    }
    v.push(s as f32);
    v
}

#[derive(Debug, Clone, Copy)]
struct Prim {
    t_near: f32,
    x0: f32,
    x1: f32,
    y0: f32,
    y1: f32,
    /// 0 trunk, 1 canopy, 2 rock, 3 truck.
    kind: u8,
    id: u32,
}

/// Ground lookup result for one ray.
pub(super) enum Ground {
    /// Hit at this ray distance (m).
    Hit(f64),
    /// No ground within range.
    Miss,
    /// The profiles cannot answer; use the exact march.
    Exact,
}

/// Reusable per-frame buffers.
#[derive(Debug, Default)]
pub(super) struct Accel {
    // Ground profiles.
    profiles_ok: bool,
    fh: [f64; 2],
    rh: [f64; 2],
    u_min: f64,
    inv_du: f64,
    n_prof: usize,
    hcam: f32,
    /// Largest running tangent maximum over all profiles.
    tau_max: f32,
    /// Sample-major profile table `prof[j * n_prof + k] = (running max tangent, height gap)`
    /// of sample `j` in profile `k` (neighbouring pixels share cache lines).
    prof: Vec<[f32; 2]>,
    inv_samples: Vec<f32>,
    dirs: Vec<[f32; 3]>,
    // Primitive bins.
    prims: Vec<Prim>,
    order: Vec<u32>,
    tiles_x: usize,
    truck: Option<TruckFrame>,
    tile_start: Vec<u32>,
    tile_items: Vec<u32>,
}

/// What the per-frame build needs from the renderer.
pub(super) struct View<'a> {
    pub world: &'a World,
    pub grid: &'a HeightGrid,
    pub samples: &'a [f32],
    pub pos: Vector3<f64>,
    pub m: Matrix3<f64>,
    pub focal_px: f64,
    pub width_px: usize,
    pub height_px: usize,
    pub max_dist_m: f64,
    pub truck: TruckFrame,
    /// The CPU has AVX2 and the renderer uses it ([`super::RenderIsa::Avx2`]).
    pub avx2: bool,
}

/// The camera as the binning sees it: where an axis-aligned box lands on the screen.
struct Projector {
    mt: Matrix3<f64>,
    pos: Vector3<f64>,
    f: f64,
    w: usize,
    h: usize,
    maxd: f64,
    /// Cosine of the largest angle between the optical axis and a pixel ray (with slack).
    cos_edge: f64,
}

impl Projector {
    fn new(v: &View) -> Projector {
        Projector::with(v.m, v.pos, v.focal_px, v.width_px, v.height_px, v.max_dist_m)
    }

    /// A camera with rotation `m` (camera -> NED) at `pos`, focal length `f` (px), a `w` x `h`
    /// image, and primitives out to `maxd` (m).
    fn with(m: Matrix3<f64>, pos: Vector3<f64>, f: f64, w: usize, h: usize, maxd: f64) -> Projector {
        let (hw, hh) = (0.5 * w as f64 / f, 0.5 * h as f64 / f);
        Projector {
            mt: m.transpose(),
            pos,
            f,
            w,
            h,
            maxd,
            cos_edge: 0.99 / (1.0 + hw * hw + hh * hh).sqrt(),
        }
    }

    /// The box `lo`..`hi` (NED) as a primitive: its nearest distance and its screen rectangle
    /// (with margin); `None` when it is out of range or out of view.
    #[inline(always)]
    fn prim(&self, lo: [f64; 3], hi: [f64; 3], kind: u8, id: u32) -> Option<Prim> {
        let (pos, maxd) = (self.pos, self.maxd);
        // Nearest point of the box.
        let q = Vector3::new(
            pos.x.clamp(lo[0], hi[0]),
            pos.y.clamp(lo[1], hi[1]),
            pos.z.clamp(lo[2], hi[2]),
        );
        let t_near = (q - pos).norm();
        if t_near > maxd || self.behind(lo, hi, t_near) {
            return None;
        }
        self.prim_in_front(lo, hi, t_near, kind, id)
    }

    /// Whether the box is behind the clip plane as a whole: every corner's forward coordinate
    /// is at most the centre's plus the half-diagonal, so when that is below
    /// `t_near * cos_edge` (less a slack far above the rounding of the corner transforms) no
    /// corner is in front, and [`Projector::prim_in_front`] would refuse the box too. It skips
    /// the 8 corner transforms for the boxes behind the camera: the same primitives, the same
    /// frames (tested).
    #[inline(always)]
    fn behind(&self, lo: [f64; 3], hi: [f64; 3], t_near: f64) -> bool {
        let centre = Vector3::new(0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), 0.5 * (lo[2] + hi[2]));
        let half_diag = 0.5 * Vector3::new(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]).norm();
        let rel = centre - self.pos;
        let mt = &self.mt;
        let fwd = mt[(0, 0)] * rel.x + mt[(0, 1)] * rel.y + mt[(0, 2)] * rel.z;
        let slack = 1e-6 * (rel.norm() + half_diag) + 1e-9;
        fwd + half_diag + slack < t_near * self.cos_edge
    }

    /// [`Projector::prim`] after the range and `behind` tests: the box's screen rectangle
    /// from its corners clipped at the plane `t_near * cos_edge`.
    #[inline(always)]
    fn prim_in_front(&self, lo: [f64; 3], hi: [f64; 3], t_near: f64, kind: u8, id: u32) -> Option<Prim> {
        let Projector { mt, pos, f, w, h, maxd: _, cos_edge } = *self;
        let (wf, hf) = (w as f32, h as f32);
        let mut x0 = f32::INFINITY;
        let mut x1 = f32::NEG_INFINITY;
        let mut y0 = f32::INFINITY;
        let mut y1 = f32::NEG_INFINITY;
        // Camera-space corners. Any in-view ray point on the box has a forward coordinate of
        // at least t_near * cos_edge, so the box is clipped at that plane (exact bound).
        let eps = t_near * cos_edge;
        let mut k = [Vector3::zeros(); 8];
        let mut front = 0;
        for (c, kc) in k.iter_mut().enumerate() {
            let p = Vector3::new(
                if c & 1 == 0 { lo[0] } else { hi[0] },
                if c & 2 == 0 { lo[1] } else { hi[1] },
                if c & 4 == 0 { lo[2] } else { hi[2] },
            );
            *kc = mt * (p - pos);
            if kc.x >= eps {
                front += 1;
            }
        }
        if front == 0 {
            return None;
        }
        if eps < 1e-3 {
            x0 = f32::NEG_INFINITY;
            y0 = f32::NEG_INFINITY;
            x1 = f32::INFINITY;
            y1 = f32::INFINITY;
        } else {
            let mut add = |q: &Vector3<f64>| {
                let cx = (0.5 * w as f64 + f * q.y / q.x) as f32;
                let cy = (0.5 * h as f64 + f * q.z / q.x) as f32;
                x0 = x0.min(cx);
                x1 = x1.max(cx);
                y0 = y0.min(cy);
                y1 = y1.max(cy);
            };
            for kc in &k {
                if kc.x >= eps {
                    add(kc);
                }
            }
            if front < 8 {
                // Edges crossing the clip plane.
                for a in 0..8usize {
                    for bit in [1usize, 2, 4] {
                        let b = a | bit;
                        if b == a {
                            continue;
                        }
                        let (ka, kb) = (&k[a], &k[b]);
                        if (ka.x >= eps) != (kb.x >= eps) {
                            let s = (eps - ka.x) / (kb.x - ka.x);
                            let mut q = ka + (kb - ka) * s;
                            q.x = eps;
                            add(&q);
                        }
                    }
                }
            }
            x0 -= RECT_MARGIN_PX;
            y0 -= RECT_MARGIN_PX;
            x1 += RECT_MARGIN_PX;
            y1 += RECT_MARGIN_PX;
            if x1 < 0.0 || y1 < 0.0 || x0 > wf || y0 > hf {
                return None;
            }
        }
        Some(Prim {
            t_near: t_near as f32,
            x0,
            x1,
            y0,
            y1,
            kind,
            id,
        })
    }
}

impl Accel {
    /// Rebuilds everything for one frame.
    #[inline(always)]
    pub(super) fn build(&mut self, v: &View) {
        self.build_profiles(v);
        self.build_bins(v);
    }

    fn pixel_dir(v: &View, col: f64, row: f64) -> Vector3<f64> {
        let c = Vector3::new(
            v.focal_px,
            col - 0.5 * v.width_px as f64,
            row - 0.5 * v.height_px as f64,
        );
        v.m * c
    }

    #[inline(always)]
    fn build_profiles(&mut self, v: &View) {
        self.profiles_ok = false;
        let f = v.m.column(0);
        let fhn = f.x.hypot(f.y);
        if fhn < 0.1 {
            return;
        }
        let fh = [f.x / fhn, f.y / fhn];
        let rh = [-fh[1], fh[0]];
        let (w, h) = (v.width_px as f64, v.height_px as f64);
        let mut u_min = f64::INFINITY;
        let mut u_max = f64::NEG_INFINITY;
        for (c, r) in [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)] {
            let d = Self::pixel_dir(v, c, r);
            let dhf = d.x * fh[0] + d.y * fh[1];
            let dhr = d.x * rh[0] + d.y * rh[1];
            if dhf <= 0.1 * d.x.hypot(d.y) {
                return;
            }
            let u = dhr / dhf;
            u_min = u_min.min(u);
            u_max = u_max.max(u);
        }
        // About 1.3 px spacing at the image centre (finer towards the edges).
        let du0 = 1.3 / v.focal_px;
        let n = (((u_max - u_min) / du0).ceil() as usize + 1).clamp(2, MAX_PROFILES);
        let du = (u_max - u_min).max(1e-9) / (n - 1) as f64;
        let ns = v.samples.len();
        self.prof.resize(n * ns, [0.0; 2]);
        let hcam = (-v.pos.z) as f32;
        let (px, py) = (v.pos.x as f32, v.pos.y as f32);
        let mut tau_max = f32::NEG_INFINITY;
        self.inv_samples.clear();
        self.inv_samples.extend(v.samples.iter().map(|s| 1.0 / s));
        let inv_samples = &self.inv_samples;
        self.dirs.clear();
        for k in 0..n {
            let u = u_min + du * k as f64;
            let ex = fh[0] + u * rh[0];
            let ey = fh[1] + u * rh[1];
            let en = ex.hypot(ey);
            // (direction x, direction y, running max tangent)
            self.dirs
                .push([(ex / en) as f32, (ey / en) as f32, f32::NEG_INFINITY]);
        }
        // Sample-major so the table is written contiguously.
        for (j, (&s, &inv_s)) in v.samples.iter().zip(inv_samples).enumerate() {
            let row = &mut self.prof[j * n..(j + 1) * n];
            let mut done = 0;
            #[cfg(target_arch = "x86_64")]
            if v.avx2 {
                // SAFETY: `avx2` is set only where the CPU has AVX2 (`RenderIsa::available`).
                done = unsafe { profile_row_avx2(v.grid, px, py, hcam, s, inv_s, &mut self.dirs, row) };
            }
            for (cell, dir) in row[done..].iter_mut().zip(self.dirs[done..].iter_mut()) {
                let dh = v.grid.height(px + dir[0] * s, py + dir[1] * s) - hcam;
                dir[2] = dir[2].max(dh * inv_s);
                *cell = [dir[2], dh];
            }
        }
        for dir in &self.dirs {
            tau_max = tau_max.max(dir[2]);
        }
        self.tau_max = tau_max;
        self.fh = fh;
        self.rh = rh;
        self.u_min = u_min;
        self.inv_du = 1.0 / du;
        self.n_prof = n;
        self.hcam = hcam;
        self.profiles_ok = true;
    }

    /// Ground hit of the unit ray `d` from the camera.
    #[inline(always)]
    /// `hint` is the sample index found for the previous (neighbouring) pixel; it speeds up the
    /// search and is updated.
    pub(super) fn ground(
        &self,
        samples: &[f32],
        d: &Vector3<f64>,
        max_dist_m: f64,
        hint: &mut usize,
    ) -> Ground {
        if !self.profiles_ok {
            return Ground::Exact;
        }
        let dh = (d.x * d.x + d.y * d.y).sqrt();
        if dh < 1e-6 {
            return Ground::Exact;
        }
        let tau = (-d.z / dh) as f32;
        // Above every profile's horizon: sky (cheap exit for the upper image).
        if tau > self.tau_max {
            return Ground::Miss;
        }
        let dhf = d.x * self.fh[0] + d.y * self.fh[1];
        let dhr = d.x * self.rh[0] + d.y * self.rh[1];
        if !(dhf > 0.05 * dh) {
            return Ground::Exact;
        }
        let kf = (dhr / dhf - self.u_min) * self.inv_du + 0.5;
        if !(kf >= -0.5 && kf < self.n_prof as f64 + 0.5) {
            return Ground::Exact;
        }
        let k = index_f64(kf.max(0.0)).min(self.n_prof - 1);
        let ns = samples.len();
        let np = self.n_prof;
        let at = |j: usize| self.prof[j * np + k];
        // First sample whose running tangent maximum reaches the ray's tangent.
        if at(ns - 1)[0] < tau {
            return Ground::Miss;
        }
        let j = search_from(ns, |j| at(j)[0], tau, *hint);
        *hint = j;
        if j == 0 {
            return Ground::Exact;
        }
        let (s0, s1) = (samples[j - 1], samples[j]);
        let g0 = at(j - 1)[1] - tau * s0; // < 0: ray above the ground
        let g1 = at(j)[1] - tau * s1; // >= 0
        let den = g1 - g0;
        let s = if den > 1e-12 {
            s0 + (s1 - s0) * (-g0 / den)
        } else {
            s1
        };
        let t = s as f64 / dh;
        if t > max_dist_m {
            Ground::Miss
        } else {
            Ground::Hit(t)
        }
    }

    #[inline(always)]
    fn build_bins(&mut self, v: &View) {
        let proj = Projector::new(v);
        self.prims.clear();
        self.collect_prims(v, &proj);
        self.truck = Some(v.truck);
        self.sort_prims();
        self.bin_tiles(v.width_px, v.height_px);
    }

    #[inline(always)]
    fn push_prim(&mut self, proj: &Projector, lo: [f64; 3], hi: [f64; 3], kind: u8, id: u32) {
        if let Some(p) = proj.prim(lo, hi, kind, id) {
            self.prims.push(p);
        }
    }

    /// The boxes in view: each tree's trunk and canopy, each rock, the truck (by its bounding
    /// sphere, as the world's truck test).
    #[inline(always)]
    fn collect_prims(&mut self, v: &View, proj: &Projector) {
        let (world, pos, maxd) = (v.world, v.pos, v.max_dist_m);
        for (k, t) in world.trees.iter().enumerate() {
            let (x, y) = (t.north_m, t.east_m);
            // Quick range cull on the horizontal distance.
            let rr = t.canopy_radius_m.max(t.trunk_radius_m);
            let dx = (x - pos.x).abs() - rr;
            let dy = (y - pos.y).abs() - rr;
            if dx > maxd || dy > maxd {
                continue;
            }
            let tr = t.trunk_radius_m;
            self.push_prim(
                proj,
                [x - tr, y - tr, -(t.base_height_m + t.trunk_height_m)],
                [x + tr, y + tr, -(t.base_height_m - 0.5)],
                0,
                k as u32,
            );
            let cr = t.canopy_radius_m;
            self.push_prim(
                proj,
                [x - cr, y - cr, -t.canopy_top_m],
                [x + cr, y + cr, -t.canopy_bottom_m],
                1,
                k as u32,
            );
        }
        for (k, r) in world.rocks.iter().enumerate() {
            let c = r.center_ned;
            let rr = r.radius_m;
            self.push_prim(
                proj,
                [c.x - rr, c.y - rr, c.z - rr],
                [c.x + rr, c.y + rr, c.z + rr],
                2,
                k as u32,
            );
        }
        // The truck, by its bounding sphere (as the world's truck test).
        {
            let c = v.truck.center;
            let rr = TRUCK_BOUND_M;
            self.push_prim(
                proj,
                [c.x - rr, c.y - rr, c.z - rr],
                [c.x + rr, c.y + rr, c.z + rr],
                3,
                0,
            );
        }
    }

    /// Primitive order near to far.
    fn sort_prims(&mut self) {
        // Sort near to far (ties by index: deterministic).
        let prims = &self.prims;
        self.order.clear();
        self.order.extend(0..prims.len() as u32);
        self.order.sort_unstable_by(|&a, &b| {
            prims[a as usize]
                .t_near
                .total_cmp(&prims[b as usize].t_near)
                .then(a.cmp(&b))
        });
    }

    /// Per screen tile, the primitives whose rectangle touches it, near to far.
    #[inline(always)]
    fn bin_tiles(&mut self, w: usize, h: usize) {
        let (wf, hf) = (w as f32, h as f32);
        let tx = w.div_ceil(TILE);
        let ty = h.div_ceil(TILE);
        self.tiles_x = tx;
        let tile_range = |p: &Prim| -> (usize, usize, usize, usize) {
            let c0 = (index_f32(p.x0.max(0.0)) / TILE).min(tx - 1);
            let c1 = (index_f32(p.x1.min(wf - 1.0).max(0.0)) / TILE).min(tx - 1);
            let r0 = (index_f32(p.y0.max(0.0)) / TILE).min(ty - 1);
            let r1 = (index_f32(p.y1.min(hf - 1.0).max(0.0)) / TILE).min(ty - 1);
            (c0, c1, r0, r1)
        };
        self.tile_start.clear();
        self.tile_start.resize(tx * ty + 1, 0);
        for p in &self.prims {
            let (c0, c1, r0, r1) = tile_range(p);
            for r in r0..=r1 {
                for c in c0..=c1 {
                    self.tile_start[r * tx + c + 1] += 1;
                }
            }
        }
        for k in 0..tx * ty {
            self.tile_start[k + 1] += self.tile_start[k];
        }
        let total = self.tile_start[tx * ty] as usize;
        self.tile_items.clear();
        self.tile_items.resize(total, 0);
        // Fill in sorted order so each tile's list is sorted too.
        let mut fill: Vec<u32> = self.tile_start[..tx * ty].to_vec();
        for &pi in &self.order {
            let (c0, c1, r0, r1) = tile_range(&self.prims[pi as usize]);
            for r in r0..=r1 {
                for c in c0..=c1 {
                    let slot = &mut fill[r * tx + c];
                    self.tile_items[*slot as usize] = pi;
                    *slot += 1;
                }
            }
        }
    }

    /// Nearest tree/rock hit of pixel (`col`, `row`)'s unit ray `d` closer than `t_max`.
    #[inline(always)]
    pub(super) fn obstacles(
        &self,
        world: &World,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        col: usize,
        row: usize,
        t_max: f64,
    ) -> Option<SurfHit> {
        let tile = (row / TILE) * self.tiles_x + col / TILE;
        let (a, b) = (
            self.tile_start[tile] as usize,
            self.tile_start[tile + 1] as usize,
        );
        let (cx, cy) = (col as f32 + 0.5, row as f32 + 0.5);
        let mut best_t = t_max;
        let mut best: Option<SurfHit> = None;
        for &pi in &self.tile_items[a..b] {
            let p = &self.prims[pi as usize];
            if p.t_near as f64 >= best_t {
                break;
            }
            if cx < p.x0 || cx > p.x1 || cy < p.y0 || cy > p.y1 {
                continue;
            }
            match p.kind {
                0 => {
                    let t = &world.trees[p.id as usize];
                    if let Some((tt, n)) = prims::ray_cylinder(
                        o,
                        d,
                        t.north_m,
                        t.east_m,
                        t.trunk_radius_m,
                        t.base_height_m - 0.5,
                        t.base_height_m + t.trunk_height_m,
                        best_t,
                    ) {
                        best_t = tt;
                        best = Some(SurfHit {
                            t: tt,
                            kind: HitKind::Tree,
                            id: p.id,
                            part: 0,
                            normal: n,
                        });
                    }
                }
                1 => {
                    let t = &world.trees[p.id as usize];
                    let hit = match t.kind {
                        TreeKind::Conifer => prims::ray_cone(
                            o,
                            d,
                            t.north_m,
                            t.east_m,
                            t.canopy_bottom_m,
                            t.canopy_top_m,
                            t.canopy_radius_m,
                            best_t,
                        ),
                        TreeKind::Broadleaf => {
                            let rv = 0.5 * (t.canopy_top_m - t.canopy_bottom_m);
                            prims::ray_ellipsoid(
                                o,
                                d,
                                t.north_m,
                                t.east_m,
                                t.canopy_bottom_m + rv,
                                t.canopy_radius_m,
                                rv,
                                best_t,
                            )
                        }
                    };
                    if let Some((tt, n)) = hit {
                        if tt < best_t {
                            best_t = tt;
                            best = Some(SurfHit {
                                t: tt,
                                kind: HitKind::Tree,
                                id: p.id,
                                part: 1,
                                normal: n,
                            });
                        }
                    }
                }
                3 => {
                    let hit = self
                        .truck
                        .and_then(|tr| world.trace_truck(o, d, best_t, &tr));
                    if let Some(hh) = hit {
                        if hh.t < best_t {
                            best_t = hh.t;
                            best = Some(hh);
                        }
                    }
                }
                _ => {
                    let rk = &world.rocks[p.id as usize];
                    if let Some((tt, n)) =
                        prims::ray_sphere(o, d, &rk.center_ned, rk.radius_m, best_t)
                    {
                        best_t = tt;
                        best = Some(SurfHit {
                            t: tt,
                            kind: HitKind::Rock,
                            id: p.id,
                            part: 0,
                            normal: n,
                        });
                    }
                }
            }
        }
        best
    }
}

/// First index `j` with `a(j) >= tau` in the non-decreasing sequence `a(0..n)` (whose last
/// element is `>= tau`), galloping out from `start`.
#[inline(always)]
fn search_from(n: usize, a: impl Fn(usize) -> f32, tau: f32, start: usize) -> usize {
    let j = start.min(n - 1);
    let (lo, hi) = if a(j) >= tau {
        if j == 0 || a(j - 1) < tau {
            return j;
        }
        // Answer in [0, j - 1]: gallop down.
        let mut hi = j - 1;
        let mut step = 1;
        loop {
            if hi < step {
                break (0, hi);
            }
            let probe = hi - step;
            if a(probe) < tau {
                break (probe + 1, hi);
            }
            hi = probe;
            step *= 2;
        }
    } else {
        // Answer in [j + 1, n - 1]: gallop up.
        let mut lo = j + 1;
        let mut step = 1;
        loop {
            let probe = lo + step;
            if probe >= n - 1 {
                break (lo, n - 1);
            }
            if a(probe) >= tau {
                break (lo, probe);
            }
            lo = probe + 1;
            step *= 2;
        }
    };
    // Binary search in [lo, hi] (a(hi) >= tau).
    let (mut lo, mut hi) = (lo, hi);
    while lo < hi {
        let mid = (lo + hi) / 2;
        if a(mid) < tau {
            lo = mid + 1;
        } else {
            hi = mid;
        }
    }
    lo
}

#[cfg(test)]
impl Accel {
    /// (primitives, tile entries, rect checks, exact tests) for one pixel ray, for profiling.
    pub(super) fn stats(&self, col: usize, row: usize, t_max: f64) -> (usize, usize, usize, usize) {
        let tile = (row / TILE) * self.tiles_x + col / TILE;
        let (a, b) = (
            self.tile_start[tile] as usize,
            self.tile_start[tile + 1] as usize,
        );
        let (cx, cy) = (col as f32 + 0.5, row as f32 + 0.5);
        let (mut checks, mut tests) = (0, 0);
        for &pi in &self.tile_items[a..b] {
            let p = &self.prims[pi as usize];
            if p.t_near as f64 >= t_max {
                break;
            }
            checks += 1;
            if cx < p.x0 || cx > p.x1 || cy < p.y0 || cy > p.y1 {
                continue;
            }
            tests += 1;
        }
        (self.prims.len(), self.tile_items.len(), checks, tests)
    }
}

/// Full primary-ray trace: ground (profiles or exact), then truck, trees and rocks before it.
/// Ground hits carry a straight-up normal (the renderer bakes the ground's lighting).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(super) fn trace(
    acc: &Accel,
    world: &World,
    samples: &[f32],
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    col: usize,
    row: usize,
    max_dist_m: f64,
    hint: &mut usize,
) -> Option<SurfHit> {
    let ground = match acc.ground(samples, d, max_dist_m, hint) {
        Ground::Hit(t) => Some(t),
        Ground::Miss => None,
        Ground::Exact => world.terrain.raymarch(o, d, max_dist_m).map(|(t, _)| t),
    };
    let lim = ground.unwrap_or(max_dist_m);
    let best = acc.obstacles(world, o, d, col, row, lim);
    if best.is_none() {
        if let Some(t) = ground {
            // The ground's shading is baked per position: its normal is not needed here.
            return Some(SurfHit {
                t,
                kind: HitKind::Ground,
                id: 0,
                part: 0,
                normal: Vector3::new(0.0, 0.0, -1.0),
            });
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::{search_from, Projector};
    use nalgebra::{UnitQuaternion, Vector3};

    /// The `behind` pre-test only refuses boxes that the corner test refuses too: random
    /// cameras (any attitude) and boxes of every size around them, inside them included.
    #[test]
    fn the_behind_test_refuses_only_boxes_the_corner_test_refuses() {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut uniform = move || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let (mut behind, mut visible, mut boxes) = (0usize, 0usize, 0usize);
        for _ in 0..400 {
            let pos = Vector3::new(200.0 * uniform() - 100.0, 200.0 * uniform() - 100.0, -30.0 * uniform());
            let att = UnitQuaternion::from_euler_angles(
                (uniform() - 0.5) * 1.2,
                (uniform() - 0.5) * 1.2,
                uniform() * std::f64::consts::TAU,
            );
            let m = *att.to_rotation_matrix().matrix();
            for (w, focal) in [(112usize, 56.0f64), (224, 112.0), (97, 48.5)] {
                let proj = Projector::with(m, pos, focal, w, w, 120.0);
                for _ in 0..60 {
                    let r = 40.0 * uniform() * uniform();
                    let c = pos + Vector3::new(uniform() - 0.5, uniform() - 0.5, uniform() - 0.5) * (2.0 * r + 1.0);
                    let half = Vector3::new(uniform(), uniform(), uniform()) * (0.05 + 6.0 * uniform());
                    let (lo, hi): ([f64; 3], [f64; 3]) = ((c - half).into(), (c + half).into());
                    let q = Vector3::new(pos.x.clamp(lo[0], hi[0]), pos.y.clamp(lo[1], hi[1]), pos.z.clamp(lo[2], hi[2]));
                    let t_near = (q - pos).norm();
                    boxes += 1;
                    let exact = proj.prim_in_front(lo, hi, t_near, 1, 0);
                    visible += exact.is_some() as usize;
                    if proj.behind(lo, hi, t_near) {
                        behind += 1;
                        assert!(exact.is_none(), "refused a box in view: {lo:?}..{hi:?} from {pos:?}");
                    }
                }
            }
        }
        // Both cases occur often, so the check means something.
        assert!(behind > boxes / 5 && visible > boxes / 10, "{behind} behind, {visible} visible of {boxes}");
    }

    #[test]
    fn galloping_search_matches_partition_point() {
        let a: Vec<f32> = (0..200).map(|k| ((k / 3) as f32).sqrt()).collect();
        for tau_k in 0..120 {
            let tau = tau_k as f32 * 0.07;
            let want = a.partition_point(|&v| v < tau);
            if want == a.len() {
                continue;
            }
            for start in [0usize, 1, 5, 50, 120, 199, 500] {
                assert_eq!(
                    search_from(a.len(), |j| a[j], tau, start),
                    want,
                    "tau {tau} start {start}"
                );
            }
        }
    }
}
