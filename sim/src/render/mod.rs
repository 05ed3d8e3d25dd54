//! CPU ray-caster of the vehicle's forward camera.
//!
//! One primary ray per pixel through per-frame acceleration structures (see `accel`): terrain
//! profiles along a fan of azimuths (ground hit = a search in a monotone array) and screen-space
//! tiles of the trees, rocks and truck sorted near to far (exact intersections, early exit at the
//! ground hit). Shading: sky gradient, sun disc, Lambert diffuse with the sun plus sky ambient,
//! precomputed tree shadows on the ground (the lit ground colour is baked into a 0.5 m texture,
//! 1 m far away), distance haze, sun glare (halo, veiling glare and lens-flare ghosts, attenuated
//! when the sun is behind trees), and value-noise textures on ground, bark, leaves and rocks.
//! Deterministic: a pure function of world, pose, task and time.

mod accel;
mod ground;
mod noise;
mod prims;

use crate::world::{
    HitKind, StartPoint, Task, TreeKind, TruckFrame, World, PART_CAB, PART_CARGO, PART_CHASSIS,
};
use accel::{Accel, HeightGrid, View};
use ground::GroundTex;
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use noise::{hash3, index_f32, index_f64, vnoise2, vnoise3};
use std::cell::RefCell;
use std::sync::Arc;
use std::time::Instant;

/// Camera intrinsics and mounting.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct CameraConfig {
    /// Image width (px). Default 224, range 8..=4096.
    pub width_px: u32,
    /// Image height (px). Default 224, range 8..=4096.
    pub height_px: u32,
    /// Horizontal field of view (deg). Default 90, range 10..=170.
    pub hfov_deg: f64,
    /// Camera tilt relative to the body x axis (deg, positive = up). Default 0, range -90..=90.
    pub mount_pitch_deg: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            width_px: 224,
            height_px: 224,
            hfov_deg: 90.0,
            mount_pitch_deg: 0.0,
        }
    }
}

/// An invalid [`CameraConfig`] field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("camera config: {field} = {value} is outside {lo}..={hi}")]
pub struct CameraConfigError {
    /// Field name.
    pub field: &'static str,
    /// Offending value.
    pub value: f64,
    /// Lowest allowed value.
    pub lo: f64,
    /// Highest allowed value.
    pub hi: f64,
}

impl CameraConfig {
    /// Checks every field against its range.
    pub fn validate(&self) -> Result<(), CameraConfigError> {
        let f = [
            ("width_px", self.width_px as f64, 8.0, 4096.0),
            ("height_px", self.height_px as f64, 8.0, 4096.0),
            ("hfov_deg", self.hfov_deg, 10.0, 170.0),
            ("mount_pitch_deg", self.mount_pitch_deg, -90.0, 90.0),
        ];
        for (field, value, lo, hi) in f {
            if !(value.is_finite() && value >= lo && value <= hi) {
                return Err(CameraConfigError {
                    field,
                    value,
                    lo,
                    hi,
                });
            }
        }
        Ok(())
    }

    /// A copy with every field clamped into range (non-finite angles take the default).
    pub fn sanitized(&self) -> CameraConfig {
        let d = CameraConfig::default();
        let fin = |v: f64, dv: f64| if v.is_finite() { v } else { dv };
        CameraConfig {
            width_px: self.width_px.clamp(8, 4096),
            height_px: self.height_px.clamp(8, 4096),
            hfov_deg: fin(self.hfov_deg, d.hfov_deg).clamp(10.0, 170.0),
            mount_pitch_deg: fin(self.mount_pitch_deg, d.mount_pitch_deg).clamp(-90.0, 90.0),
        }
    }

    /// Bytes of one RGB frame.
    pub fn frame_len(&self) -> usize {
        self.width_px as usize * self.height_px as usize * 3
    }
}

type C3 = [f32; 3];

#[inline(always)]
fn mix(a: C3, b: C3, t: f32) -> C3 {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}
#[inline(always)]
fn mul(a: C3, b: C3) -> C3 {
    [a[0] * b[0], a[1] * b[1], a[2] * b[2]]
}
#[inline(always)]
fn scale(a: C3, k: f32) -> C3 {
    [a[0] * k, a[1] * k, a[2] * k]
}
#[inline(always)]
fn add(a: C3, b: C3) -> C3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

const SKY_ZENITH: C3 = [0.27, 0.45, 0.80];
const SKY_HORIZON: C3 = [0.76, 0.83, 0.91];
const SUN_RGB: C3 = [1.05, 0.98, 0.86];
const AMBIENT_RGB: C3 = [0.34, 0.38, 0.46];
const GLARE_RGB: C3 = [1.0, 0.92, 0.75];
/// Rays end here (m); distance haze is smoothstep(d / MAX_DIST_M), full at this range.
const MAX_DIST_M: f64 = 220.0;
/// Cosine of the sun disc's angular radius (0.9 deg).
const SUN_DISC_COS: f64 = 0.999_877;
/// Baked ground colour resolution (m per texel).
const GROUND_TEXEL_M: f64 = 0.5;
/// Ground shadow map resolution (m per texel).
const SHADOW_CELL_M: f64 = 1.0;

/// Per-frame precomputation.
struct Frame {
    pos: Vector3<f64>,
    /// Camera -> NED rotation (columns: forward, right, down of the camera).
    m: Matrix3<f64>,
    truck: TruckFrame,
    /// Sun visibility from the camera, 0..1.
    sun_vis: f32,
    /// Constant veiling glare added to every pixel.
    veil: C3,
}

/// The camera renderer. Cheap to share across threads (`Send + Sync`).
#[derive(Debug, Clone)]
pub struct Renderer {
    world: Arc<World>,
    cam: CameraConfig,
    focal_px: f64,
    sun: Vector3<f64>,
    shadow: Vec<u8>,
    shadow_n: usize,
    shadow_x0: f64,
    path_center: (f64, f64),
    path_radius_m: f64,
    /// f32 terrain copy for the per-frame ground profiles.
    hgrid: Arc<HeightGrid>,
    /// Horizontal sample distances of the ground profiles (m).
    samples: Arc<Vec<f32>>,
    /// Baked lit ground colour (fine texels, near the camera).
    gtex: Arc<GroundTex>,
    /// The same at coarser texels for distant ground (fewer cache misses, less aliasing).
    gtex_far: Arc<GroundTex>,
    /// The instruction set of the per-pixel loop.
    isa: RenderIsa,
}

/// The instruction set the per-pixel loop and the per-frame build (ground profiles,
/// primitive bins) run with. Both give the same frames, bit for bit
/// (tested): the choice changes the speed only.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RenderIsa {
    /// The build's baseline target (x86-64: SSE2).
    Baseline,
    /// x86-64 with AVX2, SSE4.1, SSE4.2 and POPCNT (no FMA), chosen at run time where the CPU
    /// has them.
    Avx2,
}

impl RenderIsa {
    /// The fastest one this CPU has.
    pub fn detect() -> RenderIsa {
        if RenderIsa::Avx2.available() {
            RenderIsa::Avx2
        } else {
            RenderIsa::Baseline
        }
    }

    /// Whether this CPU can run it.
    pub fn available(self) -> bool {
        match self {
            RenderIsa::Baseline => true,
            #[cfg(target_arch = "x86_64")]
            RenderIsa::Avx2 => {
                std::is_x86_feature_detected!("avx2")
                    && std::is_x86_feature_detected!("sse4.1")
                    && std::is_x86_feature_detected!("sse4.2")
                    && std::is_x86_feature_detected!("popcnt")
            }
            #[cfg(not(target_arch = "x86_64"))]
            RenderIsa::Avx2 => false,
        }
    }
}

impl std::fmt::Display for RenderIsa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            RenderIsa::Baseline => "baseline",
            RenderIsa::Avx2 => "avx2",
        })
    }
}

thread_local! {
    /// Per-thread reusable frame buffers of [`Renderer::render`].
    static SCRATCH: RefCell<Accel> = RefCell::new(Accel::default());
}

/// Result of [`bench_render`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderBench {
    /// Frames rendered.
    pub frames: usize,
    /// Image size.
    pub width_px: u32,
    /// Image size.
    pub height_px: u32,
    /// Wall time on one thread (s).
    pub single_thread_s: f64,
    /// Frames per second on one thread.
    pub single_thread_fps: f64,
    /// Frames per second with `render_par` on all cores (rayon).
    pub parallel_fps: f64,
    /// Rayon worker threads used for `parallel_fps`.
    pub threads: usize,
    /// The per-pixel loop's instruction set.
    pub isa: RenderIsa,
    /// FNV-1a 64 of every [`bench_poses`] frame, rendered once outside the timed loops: equal
    /// digests mean a change to the renderer changed its speed only, not one bit of its frames
    /// (on one machine: libm's trigonometry may differ in the last bit between machines).
    pub digest: u64,
}

impl std::fmt::Display for RenderBench {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "render {}x{} ({}): {:.1} frames/s on one core ({} frames in {:.3} s), {:.1} frames/s on {} threads, frame digest {:016x}",
            self.width_px, self.height_px, self.isa, self.single_thread_fps, self.frames, self.single_thread_s, self.parallel_fps, self.threads, self.digest
        )
    }
}

/// Attitude (body -> NED, zero roll) whose body x axis points from `from` to `to`.
pub fn look_at_attitude(from: &Vector3<f64>, to: &Vector3<f64>) -> UnitQuaternion<f64> {
    let d = to - from;
    let yaw = d.y.atan2(d.x);
    let pitch = (-d.z).atan2(d.x.hypot(d.y));
    UnitQuaternion::from_euler_angles(0.0, pitch, yaw)
}

impl Renderer {
    /// Builds a renderer for `world` (precomputes the ground shadow map, ~0.1 s).
    /// An out-of-range camera config is clamped (see [`CameraConfig::validate`]).
    pub fn new(world: Arc<World>, cam: CameraConfig) -> Renderer {
        if let Err(e) = cam.validate() {
            log::warn!("{e}; clamping");
        }
        let cam = cam.sanitized();
        let focal_px = 0.5 * cam.width_px as f64 / (0.5 * cam.hfov_deg.to_radians()).tan();
        let sun = world.config.sun_dir_ned();
        let half = world.config.half_extent_m + world.config.margin_m;
        let shadow_n = (2.0 * half / SHADOW_CELL_M).ceil() as usize + 1;
        let shadow_x0 = -half;
        let mut shadow = vec![255u8; shadow_n * shadow_n];
        let reach = (world.config.tree_height_max_m + world.config.relief_m * 2.0 + 5.0)
            / (-sun.z).max(0.05);
        for i in 0..shadow_n {
            for j in 0..shadow_n {
                let x = shadow_x0 + i as f64 * SHADOW_CELL_M;
                let y = shadow_x0 + j as f64 * SHADOW_CELL_M;
                let o = Vector3::new(x, y, -(world.ground_height_m(x, y) + 0.05));
                let blocked = world.trace_obstacles(&o, &sun, reach).map(|h| {
                    if h.kind == HitKind::Tree && h.part == 1 {
                        0.8
                    } else {
                        1.0
                    }
                });
                let terrain = world
                    .terrain
                    .raymarch(&(o - Vector3::new(0.0, 0.0, 0.1)), &sun, reach)
                    .is_some();
                let b: f64 = if terrain { 1.0 } else { blocked.unwrap_or(0.0) };
                shadow[i * shadow_n + j] = ((1.0 - b) * 255.0).round() as u8;
            }
        }
        let ((cn, ce), r) = world.truck_path();
        let hgrid = Arc::new(HeightGrid::from_world(&world));
        let mut r = Renderer {
            world,
            cam,
            focal_px,
            sun,
            shadow,
            shadow_n,
            shadow_x0,
            path_center: (cn, ce),
            path_radius_m: r,
            hgrid,
            samples: Arc::new(accel::profile_samples(MAX_DIST_M)),
            gtex: Arc::new(GroundTex::default()),
            gtex_far: Arc::new(GroundTex::default()),
            isa: RenderIsa::detect(),
        };
        let (x0, y0, ext) = {
            let t = &r.world.terrain;
            (t.x0, t.y0, t.n as f64 * t.cell_m)
        };
        r.gtex = Arc::new(GroundTex::bake(x0, y0, ext, GROUND_TEXEL_M, |x, y| {
            r.ground_lit(x, y)
        }));
        r.gtex_far = Arc::new(r.gtex.downsampled());
        r
    }

    /// Runs the per-pixel loop with `isa` (tests and benchmarks: the frames are the same bits
    /// either way). Returns false, and changes nothing, when this CPU lacks it.
    pub fn set_isa(&mut self, isa: RenderIsa) -> bool {
        if !isa.available() {
            return false;
        }
        self.isa = isa;
        true
    }

    /// The instruction set of the per-pixel loop.
    pub fn isa(&self) -> RenderIsa {
        self.isa
    }

    /// The camera configuration in use.
    pub fn camera(&self) -> &CameraConfig {
        &self.cam
    }

    /// The world rendered.
    pub fn world(&self) -> &Arc<World> {
        &self.world
    }

    fn camera_matrix(&self, att: &UnitQuaternion<f64>) -> Matrix3<f64> {
        let mount =
            UnitQuaternion::from_euler_angles(0.0, self.cam.mount_pitch_deg.to_radians(), 0.0);
        (att * mount).to_rotation_matrix().into_inner()
    }

    /// Normalized image coordinates (x = column, y = row, in [0, 1], origin top-left) of
    /// `point_ned` seen from a camera at `pos_ned` with attitude `att`; `None` when the point is
    /// behind the camera or outside the frame.
    pub fn project(
        &self,
        pos_ned: &Vector3<f64>,
        att: &UnitQuaternion<f64>,
        point_ned: &Vector3<f64>,
    ) -> Option<(f64, f64)> {
        let m = self.camera_matrix(att);
        let c = m.transpose() * (point_ned - pos_ned);
        if !(c.x > 1e-6) {
            return None;
        }
        let w = self.cam.width_px as f64;
        let h = self.cam.height_px as f64;
        let u = (0.5 * w + self.focal_px * c.y / c.x) / w;
        let v = (0.5 * h + self.focal_px * c.z / c.x) / h;
        ((0.0..=1.0).contains(&u) && (0.0..=1.0).contains(&v)).then_some((u, v))
    }

    fn frame(&self, pos: &Vector3<f64>, att: &UnitQuaternion<f64>, task: Task, t_s: f64) -> Frame {
        let m = self.camera_matrix(att);
        let truck = TruckFrame::new(&self.world.truck_pose(task, t_s));
        // Sun visibility: 5 rays over the disc.
        let (a, b) = orthonormal(&self.sun);
        let mut vis = 0.0;
        for (da, db) in [
            (0.0, 0.0),
            (0.006, 0.0),
            (-0.006, 0.0),
            (0.0, 0.006),
            (0.0, -0.006),
        ] {
            let d = (self.sun + a * da + b * db).normalize();
            if self.world.trace(pos, &d, MAX_DIST_M, &truck).is_none() {
                vis += 0.2;
            }
        }
        let facing = m.column(0).dot(&self.sun).max(0.0) as f32;
        let veil = scale(GLARE_RGB, vis * 0.22 * facing.powi(4));
        Frame {
            pos: *pos,
            m,
            truck,
            sun_vis: vis,
            veil,
        }
    }

    /// Renders one frame into `out_rgb` (width * height * 3 bytes, row-major, top row first) on
    /// the calling thread. Per-frame buffers are reused per thread, so steady-state rendering
    /// does not allocate. A short buffer is filled as far as it goes.
    pub fn render(
        &self,
        pos_ned: &Vector3<f64>,
        att: &UnitQuaternion<f64>,
        task: Task,
        t_s: f64,
        out_rgb: &mut [u8],
    ) {
        let f = self.frame(pos_ned, att, task, t_s);
        let mut go = |acc: &mut Accel| {
            self.build(acc, &self.view(&f));
            self.render_rows(&f, acc, out_rgb);
            self.flare(&f, out_rgb);
        };
        SCRATCH.with(|cell| match cell.try_borrow_mut() {
            Ok(mut acc) => go(&mut acc),
            // Re-entered on this thread (e.g. from a rayon job): use fresh buffers.
            Err(_) => go(&mut Accel::default()),
        });
    }

    /// Like [`Renderer::render`] but splits rows over rayon's thread pool.
    pub fn render_par(
        &self,
        pos_ned: &Vector3<f64>,
        att: &UnitQuaternion<f64>,
        task: Task,
        t_s: f64,
        out_rgb: &mut [u8],
    ) {
        use rayon::prelude::*;
        let f = self.frame(pos_ned, att, task, t_s);
        let mut acc = Accel::default();
        self.build(&mut acc, &self.view(&f));
        let row_len = self.cam.width_px as usize * 3;
        let n = self.cam.frame_len().min(out_rgb.len() / row_len * row_len);
        out_rgb[..n]
            .par_chunks_mut(row_len)
            .enumerate()
            .for_each(|(r, row)| self.render_row(&f, &acc, r, row));
        self.flare(&f, out_rgb);
    }

    fn view(&self, f: &Frame) -> View<'_> {
        View {
            world: &self.world,
            grid: &self.hgrid,
            samples: &self.samples,
            pos: f.pos,
            m: f.m,
            focal_px: self.focal_px,
            width_px: self.cam.width_px as usize,
            height_px: self.cam.height_px as usize,
            max_dist_m: MAX_DIST_M,
            truck: f.truck,
            avx2: self.isa == RenderIsa::Avx2,
        }
    }

    /// Renders one frame into a new image.
    pub fn render_image(
        &self,
        pos_ned: &Vector3<f64>,
        att: &UnitQuaternion<f64>,
        task: Task,
        t_s: f64,
    ) -> image::RgbImage {
        let mut buf = vec![0u8; self.cam.frame_len()];
        self.render(pos_ned, att, task, t_s, &mut buf);
        image::RgbImage::from_raw(self.cam.width_px, self.cam.height_px, buf)
            .unwrap_or_else(|| image::RgbImage::new(1, 1))
    }

    /// Renders the view from a start point at `altitude_m` above the ground, level, facing the
    /// start's heading (as `gril-sim render --start N` shows).
    pub fn render_start(&self, s: &StartPoint, altitude_m: f64, task: Task) -> image::RgbImage {
        let p = self.world.start_pose_ned(s) - Vector3::new(0.0, 0.0, altitude_m);
        let att = UnitQuaternion::from_euler_angles(0.0, 0.0, s.heading_rad);
        self.render_image(&p, &att, task, 0.0)
    }

    /// Every row of the frame, on the calling thread, with the instruction set chosen in
    /// [`Renderer::new`] (or [`Renderer::set_isa`]).
    fn render_rows(&self, f: &Frame, acc: &Accel, out_rgb: &mut [u8]) {
        let row_len = self.cam.width_px as usize * 3;
        for (r, row) in out_rgb
            .chunks_mut(row_len)
            .take(self.cam.height_px as usize)
            .enumerate()
        {
            self.render_row(f, acc, r, row);
        }
    }

    /// The per-frame acceleration structures ([`Accel::build`]) with the renderer's
    /// instruction set.
    fn build(&self, acc: &mut Accel, v: &View) {
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as in `render_row`.
            RenderIsa::Avx2 => unsafe { build_avx2(acc, v) },
            _ => acc.build(v),
        }
    }

    /// One row with the renderer's instruction set.
    fn render_row(&self, f: &Frame, acc: &Accel, r: usize, row: &mut [u8]) {
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `isa` is `Avx2` only where the CPU has every feature `render_row_avx2` is
            // compiled for (`RenderIsa::available`, checked by `detect` and `set_isa`).
            RenderIsa::Avx2 => unsafe { self.render_row_avx2(f, acc, r, row) },
            _ => self.render_row_body(f, acc, r, row),
        }
    }

    /// The row loop compiled for AVX2 and SSE4.1, without FMA: every operation rounds as in the
    /// baseline build (IEEE, no contraction), so the frame is the same bytes, and the
    /// conversions, floors and compares take fewer instructions.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,sse4.1,sse4.2,popcnt")]
    unsafe fn render_row_avx2(&self, f: &Frame, acc: &Accel, r: usize, row: &mut [u8]) {
        self.render_row_body(f, acc, r, row);
    }

    #[inline(always)]
    fn render_row_body(&self, f: &Frame, acc: &Accel, r: usize, row: &mut [u8]) {
        let w = self.cam.width_px as usize;
        let inv_f = 1.0 / self.focal_px;
        let yc = (r as f64 + 0.5 - 0.5 * self.cam.height_px as f64) * inv_f;
        let base = f.m.column(0) + f.m.column(2) * yc;
        let right = f.m.column(1) * inv_f;
        let x0 = 0.5 - 0.5 * w as f64;
        let mut hint = 0usize;
        // The pixel rays in blocks of ROW_BLOCK, computed first in straight-line loops that
        // vectorize (the same operations in the same order as `normalize`: the same bits).
        const ROW_BLOCK: usize = 16;
        let (mut dx, mut dy, mut dz) = ([0f64; ROW_BLOCK], [0f64; ROW_BLOCK], [0f64; ROW_BLOCK]);
        let len = 3 * w.min(row.len() / 3);
        for (b, block) in row[..len].chunks_mut(3 * ROW_BLOCK).enumerate() {
            let c0 = b * ROW_BLOCK;
            let n = block.len() / 3;
            for i in 0..ROW_BLOCK {
                let u = x0 + (c0 + i) as f64;
                let (x, y, z) = (
                    base.x + right.x * u,
                    base.y + right.y * u,
                    base.z + right.z * u,
                );
                let norm = (x * x + y * y + z * z).sqrt();
                dx[i] = x / norm;
                dy[i] = y / norm;
                dz[i] = z / norm;
            }
            for (i, px) in block.chunks_exact_mut(3).take(n).enumerate() {
                let d = Vector3::new(dx[i], dy[i], dz[i]);
                let col = add(self.shade(f, acc, &d, c0 + i, r, &mut hint), f.veil);
                px[0] = to_u8(col[0]);
                px[1] = to_u8(col[1]);
                px[2] = to_u8(col[2]);
            }
        }
    }

    #[inline(always)]
    fn sky(&self, d: &Vector3<f64>, disc: bool, vis: f32) -> C3 {
        let e = (-d.z).max(0.0) as f32;
        let mut col = mix(SKY_HORIZON, SKY_ZENITH, e.sqrt());
        let c = d.dot(&self.sun);
        if c > 0.0 {
            let c = c as f32;
            let c2 = c * c;
            let c4 = c2 * c2;
            let c8 = c4 * c4;
            let c64 = c8 * c8 * c8 * c8 * c8 * c8 * c8 * c8;
            col = add(col, scale(SUN_RGB, 0.22 * c8 + 0.45 * c64));
            if disc && c as f64 > SUN_DISC_COS {
                col = [3.0, 3.0, 2.8];
            }
            // Lens halo (glare), only when the sun is visible from the camera.
            let c32 = c8 * c8 * c8 * c8;
            col = add(col, scale(GLARE_RGB, vis * (0.5 * c32 + 0.12 * c4)));
        }
        col
    }

    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn shade(
        &self,
        f: &Frame,
        acc: &Accel,
        d: &Vector3<f64>,
        col: usize,
        row: usize,
        hint: &mut usize,
    ) -> C3 {
        let hit = accel::trace(
            acc,
            &self.world,
            &self.samples,
            &f.pos,
            d,
            col,
            row,
            MAX_DIST_M,
            hint,
        );
        let Some(hit) = hit else {
            if d.z > 0.0 {
                return self.sky(&Vector3::new(d.x, d.y, 0.0).normalize(), false, f.sun_vis);
            }
            return self.sky(d, true, f.sun_vis);
        };
        let p = f.pos + d * hit.t;
        let n = hit.normal;
        let lam = n.dot(&self.sun).max(0.0) as f32;
        let up = (-n.z) as f32;
        let amb = scale(AMBIENT_RGB, 0.7 + 0.3 * up);
        let col = match hit.kind {
            HitKind::Ground => {
                // Baked lit albedo (0.5 m texels) times the fine near-field grain.
                let fine = if hit.t < 45.0 {
                    vnoise2(p.x * 2.7, p.y * 2.7)
                } else {
                    0.5
                };
                let tex = if hit.t < 40.0 {
                    &self.gtex
                } else {
                    &self.gtex_far
                };
                scale(tex.sample(p.x, p.y), 0.72 + 0.56 * fine)
            }
            HitKind::Tree => {
                let t = &self.world.trees[hit.id as usize];
                if hit.part == 0 {
                    let k = vnoise3(p.x * 9.0, p.y * 9.0, p.z * 0.9) * 0.7
                        + vnoise3(p.x * 3.0, p.y * 3.0, p.z * 3.0) * 0.3;
                    let alb = scale([0.30, 0.22, 0.15], 0.55 + 0.7 * k);
                    mul(alb, add(scale(SUN_RGB, lam * 0.8), scale(amb, 0.8)))
                } else {
                    let tint = hash3(hit.id as i32, 17, 3);
                    let base = match t.kind {
                        TreeKind::Conifer => mix([0.08, 0.22, 0.10], [0.13, 0.27, 0.09], tint),
                        TreeKind::Broadleaf => mix([0.18, 0.34, 0.10], [0.28, 0.38, 0.12], tint),
                    };
                    let clump = vnoise3(p.x * 1.1, p.y * 1.1, p.z * 1.1);
                    let fine = if hit.t < 60.0 {
                        vnoise3(p.x * 4.5, p.y * 4.5, p.z * 4.5)
                    } else {
                        0.5
                    };
                    let k = 0.45 + 0.6 * clump + 0.45 * (fine - 0.5);
                    let k = if fine > 0.78 && clump < 0.5 {
                        k * 0.45
                    } else {
                        k
                    };
                    // Deeper canopy and the underside are darker.
                    let hfrac = (((-p.z) - t.canopy_bottom_m)
                        / (t.canopy_top_m - t.canopy_bottom_m))
                        .clamp(0.0, 1.0) as f32;
                    let occl = 0.6 + 0.4 * hfrac;
                    let wrap = (n.dot(&self.sun) as f32 * 0.7 + 0.3).max(0.0);
                    mul(
                        scale(base, k),
                        add(scale(SUN_RGB, wrap * 0.95 * occl), scale(amb, occl)),
                    )
                }
            }
            HitKind::Rock => {
                let k = vnoise3(p.x * 2.3, p.y * 2.3, p.z * 2.3) * 0.6
                    + vnoise3(p.x * 7.0, p.y * 7.0, p.z * 7.0) * 0.4;
                let mut alb = scale([0.50, 0.49, 0.46], 0.6 + 0.6 * k);
                if up > 0.75 && k > 0.45 {
                    alb = mix(alb, [0.22, 0.32, 0.12], 0.5);
                }
                let sh = 0.4 + 0.6 * self.shadow_at(p.x, p.y);
                mul(alb, add(scale(SUN_RGB, lam * sh), amb))
            }
            HitKind::Truck => {
                let alb = self.truck_albedo(f, &p, hit.id, &n);
                mul(alb, add(scale(SUN_RGB, lam * 0.75), [0.62, 0.63, 0.68]))
            }
        };
        // Distance haze towards the horizon colour (warmer towards the sun); reaches 1 at the
        // end of the ray range so misses blend seamlessly.
        let q = (hit.t / MAX_DIST_M).min(1.0) as f32;
        let fog = q * q * (3.0 - 2.0 * q);
        let c = d.dot(&self.sun);
        let cs = c.max(0.0) as f32;
        let cs2 = cs * cs;
        let cs4 = cs2 * cs2;
        let fog_col = add(SKY_HORIZON, scale(SUN_RGB, 0.22 * cs4 * cs4));
        let mut out = mix(col, fog_col, fog);
        if c > 0.0 && f.sun_vis > 0.0 {
            let c = c as f32;
            let c4 = c * c * c * c;
            let c32 = c4 * c4 * c4 * c4 * c4 * c4 * c4 * c4;
            out = add(out, scale(GLARE_RGB, f.sun_vis * (0.5 * c32 + 0.12 * c4)));
        }
        out
    }

    #[inline(always)]
    fn shadow_at(&self, x: f64, y: f64) -> f32 {
        let n = self.shadow_n;
        let gx = ((x - self.shadow_x0) / SHADOW_CELL_M).clamp(0.0, (n - 1) as f64 - 1e-9);
        let gy = ((y - self.shadow_x0) / SHADOW_CELL_M).clamp(0.0, (n - 1) as f64 - 1e-9);
        let i = index_f64(gx).min(n - 1);
        let j = index_f64(gy).min(n - 1);
        let s = (gx - i as f64) as f32;
        let r = (gy - j as f64) as f32;
        let i1 = (i + 1).min(n - 1);
        let j1 = (j + 1).min(n - 1);
        let v = |a: usize, b: usize| self.shadow[a * n + b] as f32;
        let top = v(i, j) + (v(i1, j) - v(i, j)) * s;
        let bot = v(i, j1) + (v(i1, j1) - v(i, j1)) * s;
        (top + (bot - top) * r) * (1.0 / 255.0)
    }

    #[inline(always)]
    /// Ground albedo without the fine grain (baked into [`GroundTex`]).
    fn ground_albedo(&self, x: f64, y: f64, up: f32) -> C3 {
        let big = vnoise2(x * 0.11, y * 0.11);
        let mid = vnoise2(x * 0.55 + 31.0, y * 0.55);
        let grass: C3 = [0.30, 0.39, 0.15];
        let dry: C3 = [0.47, 0.43, 0.25];
        let dirt: C3 = [0.40, 0.32, 0.21];
        let rock: C3 = [0.47, 0.46, 0.43];
        let mut c = mix(grass, dry, (big * 1.6 - 0.5).clamp(0.0, 1.0));
        c = mix(c, dirt, ((mid - 0.62) * 3.5).clamp(0.0, 1.0));
        let slope = 1.0 - up;
        let rocky = ((slope - 0.10) * 7.0 + (mid - 0.5) * 0.8).clamp(0.0, 1.0);
        c = mix(c, rock, rocky);
        // Dirt track along the truck's path.
        let (ex, ey) = (x - self.path_center.0, y - self.path_center.1);
        let rr = (ex * ex + ey * ey).sqrt();
        let track = (1.0 - ((rr - self.path_radius_m).abs() as f32 - 1.2) * 1.2).clamp(0.0, 1.0);
        c = mix(c, [0.50, 0.41, 0.28], track * 0.8);
        c
    }

    /// Lit ground colour at (x, y) without the fine grain: what [`GroundTex`] stores.
    fn ground_lit(&self, x: f64, y: f64) -> C3 {
        let n = self.world.ground_normal_ned(x, y);
        let lam = n.dot(&self.sun).max(0.0) as f32;
        let up = (-n.z) as f32;
        let amb = scale(AMBIENT_RGB, 0.7 + 0.3 * up);
        let alb = self.ground_albedo(x, y, up);
        let sh = self.shadow_at(x, y);
        mul(alb, add(scale(SUN_RGB, lam * sh), amb))
    }

    #[inline(always)]
    fn truck_albedo(&self, f: &Frame, p: &Vector3<f64>, part: u32, n: &Vector3<f64>) -> C3 {
        let l = f.truck.to_local(p);
        let ln = f.truck.dir_to_local(n);
        let elev = 1.5 - l[2]; // height above the wheels' ground contact
        let yellow: C3 = [0.98, 0.76, 0.04];
        match part {
            PART_CARGO => {
                let sx = (l[0] + 3.5) / 0.7;
                let seam = sx - noise::ffloor(sx);
                let edge = (ln[1].abs() > 0.5 && seam < 0.06) || (ln[2] > -0.5 && elev < 1.05);
                if edge {
                    scale(yellow, 0.72)
                } else {
                    yellow
                }
            }
            PART_CAB => {
                let front = ln[0] > 0.5;
                let side = ln[1].abs() > 0.5;
                let window = (elev > 1.75 && elev < 2.45)
                    && ((front && l[1].abs() < 1.05) || (side && l[0] > 1.85 && l[0] < 3.3));
                if window {
                    [0.07, 0.09, 0.12]
                } else if front && elev < 1.45 && l[1].abs() < 0.8 {
                    [0.12, 0.12, 0.12]
                } else {
                    scale(yellow, 0.95)
                }
            }
            PART_CHASSIS => {
                if ln[1].abs() > 0.5 {
                    for wx in [-2.5, -1.35, 2.55] {
                        let dd = ((l[0] - wx).powi(2) + (elev - 0.5).powi(2)).sqrt();
                        if dd < 0.2 {
                            return [0.40, 0.40, 0.38];
                        }
                        if dd < 0.5 {
                            return [0.035, 0.035, 0.035];
                        }
                    }
                }
                [0.13, 0.13, 0.13]
            }
            _ => yellow,
        }
    }

    /// Lens-flare ghosts mirrored through the image centre from the sun's image position.
    fn flare(&self, f: &Frame, out: &mut [u8]) {
        if f.sun_vis <= 0.0 {
            return;
        }
        let c = f.m.transpose() * self.sun;
        if c.x <= 0.05 {
            return;
        }
        let w = self.cam.width_px as f64;
        let h = self.cam.height_px as f64;
        let sx = 0.5 * w + self.focal_px * c.y / c.x;
        let sy = 0.5 * h + self.focal_px * c.z / c.x;
        // Fade out as the sun leaves the frame.
        let out_x = ((sx - 0.5 * w).abs() - 0.5 * w).max(0.0) / w;
        let out_y = ((sy - 0.5 * h).abs() - 0.5 * h).max(0.0) / h;
        let fade = (1.0 - 2.5 * (out_x + out_y)).max(0.0) as f32 * f.sun_vis;
        if fade <= 0.0 {
            return;
        }
        let (cx, cy) = (0.5 * w, 0.5 * h);
        let ghosts: [(f64, f64, C3); 4] = [
            (0.45, 0.05, [0.20, 0.18, 0.08]),
            (0.85, 0.025, [0.10, 0.16, 0.22]),
            (1.35, 0.09, [0.09, 0.12, 0.07]),
            (1.9, 0.05, [0.16, 0.09, 0.14]),
        ];
        let wi = self.cam.width_px as usize;
        let hi = self.cam.height_px as usize;
        for (k, rf, rgb) in ghosts {
            let gx = sx + (cx - sx) * k;
            let gy = sy + (cy - sy) * k;
            let rad = rf * w;
            let r0 = ((gy - rad).floor().max(0.0)) as usize;
            let r1 = ((gy + rad).ceil().min(h - 1.0)).max(0.0) as usize;
            let c0 = ((gx - rad).floor().max(0.0)) as usize;
            let c1 = ((gx + rad).ceil().min(w - 1.0)).max(0.0) as usize;
            if gx + rad < 0.0 || gy + rad < 0.0 || gx - rad > w || gy - rad > h {
                continue;
            }
            for r in r0..=r1.min(hi - 1) {
                for cc in c0..=c1.min(wi - 1) {
                    let dd = ((cc as f64 + 0.5 - gx).powi(2) + (r as f64 + 0.5 - gy).powi(2))
                        / (rad * rad);
                    if dd < 1.0 {
                        let a = (1.0 - dd as f32) * fade;
                        let i = (r * wi + cc) * 3;
                        if i + 2 < out.len() {
                            for ch in 0..3 {
                                let v = out[i + ch] as f32 / 255.0 + rgb[ch] * a;
                                out[i + ch] = to_u8(v);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// [`Accel::build`] compiled as `render_row_avx2` is (the same operations: the same bits).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,sse4.1,sse4.2,popcnt")]
unsafe fn build_avx2(acc: &mut Accel, v: &View) {
    acc.build(v);
}

#[inline(always)]
fn to_u8(v: f32) -> u8 {
    // max/min (not clamp): plain minss/maxss, NaN maps to 0 as before.
    // In [0.5, 255.5]: the one-instruction truncation gives what `as u8` does.
    index_f32(v.max(0.0).min(1.0) * 255.0 + 0.5) as u8
}

fn orthonormal(v: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let a = if v.z.abs() < 0.9 {
        Vector3::z()
    } else {
        Vector3::x()
    };
    let b = v.cross(&a).normalize();
    let c = v.cross(&b);
    (b, c)
}

/// Benchmark poses: every training start at 2.5 m, level, heading towards the truck with a
/// sweep of yaw offsets and mild roll/pitch, like a flight through the forest.
pub fn bench_poses(world: &World) -> Vec<(Vector3<f64>, UnitQuaternion<f64>)> {
    let target = world.truck_pose(Task::Stationary, 0.0).center_ned;
    let mut out = Vec::new();
    for (k, s) in world.train_starts().iter().enumerate() {
        let p = world.start_pose_ned(s) - Vector3::new(0.0, 0.0, 2.5);
        let yaw = (target.y - p.y).atan2(target.x - p.x);
        for (m, off) in [-1.2f64, -0.4, 0.0, 0.5, 1.5, 3.1].iter().enumerate() {
            let roll = 0.15 * ((k + m) as f64).sin();
            let pitch = -0.12 + 0.08 * ((k * 3 + m) as f64).cos();
            out.push((p, UnitQuaternion::from_euler_angles(roll, pitch, yaw + off)));
        }
    }
    out
}

/// Measures render speed: `frames` frames over [`bench_poses`] on the calling thread, then the
/// same with [`Renderer::render_par`].
pub fn bench_render(world: Arc<World>, cam: CameraConfig, frames: usize) -> RenderBench {
    bench_render_isa(world, cam, frames, RenderIsa::detect())
}

/// [`bench_render`] with the per-pixel loop on `isa` (the detected one where this CPU lacks it).
pub fn bench_render_isa(
    world: Arc<World>,
    cam: CameraConfig,
    frames: usize,
    isa: RenderIsa,
) -> RenderBench {
    let mut r = Renderer::new(world.clone(), cam);
    r.set_isa(isa);
    let poses = bench_poses(&world);
    let frames = frames.max(1);
    let mut buf = vec![0u8; r.camera().frame_len()];
    // Warm-up.
    r.render(&poses[0].0, &poses[0].1, Task::Stationary, 0.0, &mut buf);
    let t0 = Instant::now();
    for k in 0..frames {
        let (p, a) = &poses[k % poses.len()];
        r.render(p, a, Task::Stationary, 0.0, &mut buf);
    }
    let single = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    for k in 0..frames {
        let (p, a) = &poses[k % poses.len()];
        r.render_par(p, a, Task::Stationary, 0.0, &mut buf);
    }
    let par = t1.elapsed().as_secs_f64();
    let mut digest = FNV_OFFSET;
    for (p, a) in &poses {
        r.render(p, a, Task::Stationary, 0.0, &mut buf);
        digest = fnv1a(digest, &buf);
    }
    RenderBench {
        frames,
        width_px: r.camera().width_px,
        height_px: r.camera().height_px,
        single_thread_s: single,
        single_thread_fps: frames as f64 / single,
        parallel_fps: frames as f64 / par,
        threads: rayon::current_num_threads(),
        isa: r.isa(),
        digest,
    }
}

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

/// FNV-1a 64 of `bytes`, continued from `h`.
fn fnv1a(mut h: u64, bytes: &[u8]) -> u64 {
    for &b in bytes {
        h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

#[cfg(test)]
mod tests;
