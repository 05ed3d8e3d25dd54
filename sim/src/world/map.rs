//! Bird's-eye map of the world, like the paper's map figure: hill-shaded terrain, tree canopies,
//! rocks, the yellow truck (and its path for the moving task), training starts (magenta, numbered)
//! and evaluation starts (green, numbered), each with a tick along its initial heading; on request
//! also the extra (cyan) and held-out (orange) training-region starts.

use super::{StartPoint, Task, TreeKind, World, TRUCK_LENGTH_M, TRUCK_WIDTH_M};
use image::{Rgb, RgbImage};

/// Colour of the training starts (magenta, as in the paper's figure).
pub const TRAIN_START_RGB: [u8; 3] = [230, 30, 230];
/// Colour of the evaluation starts (green, as in the paper's figure).
pub const EVAL_START_RGB: [u8; 3] = [20, 210, 70];
/// Colour of the extra training-region starts ([`render_map_with`]): cyan.
pub const EXTRA_START_RGB: [u8; 3] = [0, 200, 255];
/// Colour of the held-out training-region starts ([`render_map_with`]): orange.
pub const HOLDOUT_START_RGB: [u8; 3] = [255, 140, 0];

const DIGITS: [[u8; 5]; 10] = [
    [0b111, 0b101, 0b101, 0b101, 0b111],
    [0b010, 0b110, 0b010, 0b010, 0b111],
    [0b111, 0b001, 0b111, 0b100, 0b111],
    [0b111, 0b001, 0b111, 0b001, 0b111],
    [0b101, 0b101, 0b111, 0b001, 0b001],
    [0b111, 0b100, 0b111, 0b001, 0b111],
    [0b111, 0b100, 0b111, 0b101, 0b111],
    [0b111, 0b001, 0b001, 0b001, 0b001],
    [0b111, 0b101, 0b111, 0b101, 0b111],
    [0b111, 0b101, 0b111, 0b001, 0b111],
];

/// A bird's-eye map ([`render_map`]) to draw on in world coordinates (trajectory figures).
pub struct MapCanvas {
    /// Side, px.
    px: u32,
    img: RgbImage,
    half_m: f64,
    m_per_px: f64,
}

impl MapCanvas {
    /// [`render_map`]'s picture of `world` for `task`, `px` x `px`.
    pub fn new(world: &World, task: Task, px: u32) -> MapCanvas {
        let img = render_map(world, task, px);
        let half_m = world.config.half_extent_m;
        let m_per_px = 2.0 * half_m / img.width() as f64;
        MapCanvas { px: img.width(), img, half_m, m_per_px }
    }
    /// The picture.
    pub fn into_image(self) -> RgbImage {
        self.img
    }
    /// (north, east) -> pixel (col, row) as floats.
    pub fn to_px(&self, n: f64, e: f64) -> (f64, f64) {
        (
            (e + self.half_m) / self.m_per_px,
            (self.half_m - n) / self.m_per_px,
        )
    }
    fn put(&mut self, c: i64, r: i64, rgb: [u8; 3]) {
        if c >= 0 && r >= 0 && (c as u32) < self.img.width() && (r as u32) < self.img.height() {
            self.img.put_pixel(c as u32, r as u32, Rgb(rgb));
        }
    }
    fn blend(&mut self, c: i64, r: i64, rgb: [u8; 3], a: f64) {
        if c >= 0 && r >= 0 && (c as u32) < self.img.width() && (r as u32) < self.img.height() {
            let p = self.img.get_pixel_mut(c as u32, r as u32);
            for k in 0..3 {
                p.0[k] = (p.0[k] as f64 * (1.0 - a) + rgb[k] as f64 * a).round() as u8;
            }
        }
    }
    /// A filled disc of radius `rad` px at pixel (cx, cy), with a 1.2 px `outline` if given.
    pub fn disc(&mut self, cx: f64, cy: f64, rad: f64, rgb: [u8; 3], outline: Option<[u8; 3]>) {
        let r0 = (cy - rad - 1.0).floor() as i64;
        let r1 = (cy + rad + 1.0).ceil() as i64;
        let c0 = (cx - rad - 1.0).floor() as i64;
        let c1 = (cx + rad + 1.0).ceil() as i64;
        for r in r0..=r1 {
            for c in c0..=c1 {
                let d = ((c as f64 + 0.5 - cx).powi(2) + (r as f64 + 0.5 - cy).powi(2)).sqrt();
                if d <= rad {
                    let col = match outline {
                        Some(o) if d > rad - 1.2 => o,
                        _ => rgb,
                    };
                    self.put(c, r, col);
                }
            }
        }
    }
    /// A line `w` px wide between two pixel positions.
    pub fn line(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, w: f64, rgb: [u8; 3]) {
        let len = (x1 - x0).hypot(y1 - y0);
        let steps = (len * 2.0).ceil().max(1.0) as usize;
        for k in 0..=steps {
            let t = k as f64 / steps as f64;
            let x = x0 + (x1 - x0) * t;
            let y = y0 + (y1 - y0) * t;
            if w <= 1.0 {
                self.put(x.floor() as i64, y.floor() as i64, rgb);
            } else {
                self.disc(x, y, 0.5 * w, rgb, None);
            }
        }
    }
    fn text(&mut self, x: i64, y: i64, s: &str, scale: i64, rgb: [u8; 3]) {
        let mut cx = x;
        for ch in s.chars() {
            if let Some(dg) = ch.to_digit(10) {
                for (row, bits) in DIGITS[dg as usize].iter().enumerate() {
                    for col in 0..3 {
                        if bits & (0b100 >> col) != 0 {
                            for a in 0..scale {
                                for b in 0..scale {
                                    self.put(cx + col * scale + a, y + row as i64 * scale + b, rgb);
                                }
                            }
                        }
                    }
                }
            }
            cx += 4 * scale;
        }
    }
    fn label(&mut self, x: i64, y: i64, s: &str, scale: i64) {
        for (dx, dy) in [(-1, 0), (1, 0), (0, -1), (0, 1), (1, 1)] {
            self.text(x + dx, y + dy, s, scale, [0, 0, 0]);
        }
        self.text(x, y, s, scale, [255, 255, 255]);
    }
}

/// Renders a `px` x `px` north-up bird's-eye map of the task area (east to the right).
/// Truck: yellow (the 5 m reach circle as a thin yellow ring); moving task: its circular path
/// dashed in orange; training starts: magenta discs; evaluation starts: green discs; every start
/// is numbered by its index and has a white tick along its initial heading.
pub fn render_map(world: &World, task: Task, px: u32) -> RgbImage {
    render_map_with(world, task, px, false)
}

/// [`render_map`], and with `clearing_starts` also the extra and held-out training-region start
/// points (smaller discs, [`EXTRA_START_RGB`] and [`HOLDOUT_START_RGB`], labelled by index).
pub fn render_map_with(world: &World, task: Task, px: u32, clearing_starts: bool) -> RgbImage {
    let px = px.clamp(64, 8192);
    let half = world.config.half_extent_m;
    let mut cv = MapCanvas {
        img: RgbImage::new(px, px),
        half_m: half,
        m_per_px: 2.0 * half / px as f64,
        px,
    };
    draw_terrain(&mut cv, world);
    draw_rocks(&mut cv, world);
    draw_trees(&mut cv, world);
    draw_truck(&mut cv, world, task);
    if clearing_starts {
        draw_clearing_starts(&mut cv, world);
    }
    draw_starts(&mut cv, world);
    draw_scale_bar(&mut cv);
    cv.img
}

/// Hill-shaded terrain, lit from the north-west, tinted by height.
fn draw_terrain(cv: &mut MapCanvas, world: &World) {
    let half = cv.half_m;
    let light = nalgebra::Vector3::new(0.5, -0.5, -0.7071).normalize(); // from the north-west, up
    let (hmin, hmax) = (
        world.terrain.min_h,
        world.terrain.max_h.max(world.terrain.min_h + 1e-6),
    );
    for r in 0..cv.px {
        for c in 0..cv.px {
            let e = -half + (c as f64 + 0.5) * cv.m_per_px;
            let n = half - (r as f64 + 0.5) * cv.m_per_px;
            let h = world.ground_height_m(n, e);
            let nn = world.ground_normal_ned(n, e);
            let shade = 0.55 + 0.6 * nn.dot(&light).max(0.0) - 0.25;
            let k = (h - hmin) / (hmax - hmin);
            let base = [120.0 + 60.0 * k, 140.0 + 30.0 * k, 80.0 + 30.0 * k];
            let rgb = base.map(|v| (v * shade).clamp(0.0, 255.0) as u8);
            cv.img.put_pixel(c, r, Rgb(rgb));
        }
    }
}

/// Rocks: grey discs.
fn draw_rocks(cv: &mut MapCanvas, world: &World) {
    for rk in &world.rocks {
        let (x, y) = cv.to_px(rk.center_ned.x, rk.center_ned.y);
        let rad = (rk.radius_m / cv.m_per_px).max(0.8);
        cv.disc(x, y, rad, [150, 148, 142], Some([95, 95, 90]));
    }
}

/// Trees from the lowest canopy to the highest: lit crowns, dark rims, trunks.
fn draw_trees(cv: &mut MapCanvas, world: &World) {
    let mut order: Vec<usize> = (0..world.trees.len()).collect();
    order.sort_by(|&a, &b| {
        world.trees[a]
            .canopy_top_m
            .total_cmp(&world.trees[b].canopy_top_m)
    });
    for &k in &order {
        let t = &world.trees[k];
        let (x, y) = cv.to_px(t.north_m, t.east_m);
        let rad = t.canopy_radius_m / cv.m_per_px;
        if x < -rad || y < -rad || x > cv.px as f64 + rad || y > cv.px as f64 + rad {
            continue;
        }
        let base = match t.kind {
            TreeKind::Conifer => [28.0, 78.0, 38.0],
            TreeKind::Broadleaf => [62.0, 112.0, 40.0],
        };
        let r0 = (y - rad - 1.0).floor() as i64;
        let r1 = (y + rad + 1.0).ceil() as i64;
        let c0 = (x - rad - 1.0).floor() as i64;
        let c1 = (x + rad + 1.0).ceil() as i64;
        for rr in r0..=r1 {
            for cc in c0..=c1 {
                let dx = cc as f64 + 0.5 - x;
                let dy = rr as f64 + 0.5 - y;
                let d = (dx * dx + dy * dy).sqrt();
                if d <= rad {
                    // Lit from the north-west: brighter towards the upper-left.
                    let lit = 1.0 + 0.35 * (-(dx + dy) / (rad * 1.414 + 1e-9))
                        - 0.25 * (d / (rad + 1e-9)).powi(2);
                    let rgb = base.map(|v| (v * lit).clamp(0.0, 255.0) as u8);
                    let edge = if d > rad - 1.0 { [15, 45, 20] } else { rgb };
                    cv.put(cc, rr, edge);
                }
            }
        }
        cv.disc(
            x,
            y,
            (t.trunk_radius_m / cv.m_per_px).max(0.7),
            [90, 60, 35],
            None,
        );
    }
}

/// The truck: its dashed circular path (moving task), the reach ring, the body.
fn draw_truck(cv: &mut MapCanvas, world: &World, task: Task) {
    let half = cv.half_m;
    // Truck path and reach ring.
    let pose = world.truck_pose(task, 0.0);
    if task == Task::Moving {
        let ((cn, ce), rad) = world.truck_path();
        let steps = 180;
        for k in 0..steps {
            if k % 2 == 1 {
                continue;
            }
            let a0 = std::f64::consts::TAU * k as f64 / steps as f64;
            let a1 = std::f64::consts::TAU * (k + 1) as f64 / steps as f64;
            let (x0, y0) = cv.to_px(cn + rad * a0.cos(), ce + rad * a0.sin());
            let (x1, y1) = cv.to_px(cn + rad * a1.cos(), ce + rad * a1.sin());
            cv.line(x0, y0, x1, y1, (cv.px as f64 / 400.0).max(1.0), [250, 150, 20]);
        }
    }
    let (tx, ty) = cv.to_px(pose.center_ned.x, pose.center_ned.y);
    let ring = world.config.reach_radius_m / cv.m_per_px;
    for k in 0..360 {
        let a = (k as f64).to_radians();
        cv.blend(
            (tx + ring * a.cos()).floor() as i64,
            (ty + ring * a.sin()).floor() as i64,
            [255, 230, 0],
            0.9,
        );
    }
    let (ch, sh) = (pose.heading_rad.cos(), pose.heading_rad.sin());
    let ext = 0.5 * TRUCK_LENGTH_M.hypot(TRUCK_WIDTH_M) / cv.m_per_px + 2.0;
    for rr in (ty - ext).floor() as i64..=(ty + ext).ceil() as i64 {
        for cc in (tx - ext).floor() as i64..=(tx + ext).ceil() as i64 {
            let e = -half + (cc as f64 + 0.5) * cv.m_per_px - pose.center_ned.y;
            let n = half - (rr as f64 + 0.5) * cv.m_per_px - pose.center_ned.x;
            let lx = ch * n + sh * e;
            let ly = -sh * n + ch * e;
            let (hl, hw) = (0.5 * TRUCK_LENGTH_M, 0.5 * TRUCK_WIDTH_M);
            if lx.abs() <= hl && ly.abs() <= hw {
                let border = hl - lx.abs() < cv.m_per_px || hw - ly.abs() < cv.m_per_px;
                let rgb = if border {
                    [40, 30, 0]
                } else if lx > 1.6 {
                    [235, 175, 0]
                } else {
                    [255, 215, 0]
                };
                cv.put(cc, rr, rgb);
            }
        }
    }
}

/// Training and evaluation start points: discs, heading ticks, index labels.
fn draw_starts(cv: &mut MapCanvas, world: &World) {
    let dot = (cv.px as f64 / 140.0).max(3.0);
    draw_start_set(cv, world.train_starts(), TRAIN_START_RGB, dot, true);
    draw_start_set(cv, world.eval_starts(), EVAL_START_RGB, dot, true);
}

/// Extra and held-out start points: smaller discs with their index, no heading ticks.
fn draw_clearing_starts(cv: &mut MapCanvas, world: &World) {
    let dot = (cv.px as f64 / 200.0).max(2.0);
    draw_start_set(cv, world.extra_starts(), EXTRA_START_RGB, dot, false);
    draw_start_set(cv, world.holdout_starts(), HOLDOUT_START_RGB, dot, false);
}

/// One set of start points: discs of radius `dot` px in `rgb`, index labels, and with
/// `heading_ticks` a tick along each start's heading.
fn draw_start_set(cv: &mut MapCanvas, set: &[StartPoint], rgb: [u8; 3], dot: f64, heading_ticks: bool) {
    let scale = ((cv.px as f64) / 420.0).round().max(1.0) as i64;
    for s in set {
        let (x, y) = cv.to_px(s.north_m, s.east_m);
        if heading_ticks {
            let tick = dot * 2.6;
            let (hx, hy) = (s.heading_rad.sin() * tick, -s.heading_rad.cos() * tick);
            cv.line(x, y, x + hx, y + hy, (dot * 0.45).max(1.0), [255, 255, 255]);
        }
        cv.disc(x, y, dot, rgb, Some([0, 0, 0]));
        cv.label(
            (x + dot + 1.0) as i64,
            (y - dot - 5.0 * scale as f64) as i64,
            &s.index.to_string(),
            scale,
        );
    }
}

/// A 20 m scale bar, bottom left.
fn draw_scale_bar(cv: &mut MapCanvas) {
    let scale = ((cv.px as f64) / 420.0).round().max(1.0) as i64;
    let bar = 20.0 / cv.m_per_px;
    let (bx, by) = (10.0, cv.px as f64 - 12.0);
    cv.line(bx, by, bx + bar, by, 3.0, [0, 0, 0]);
    cv.line(bx, by, bx + bar, by, 1.0, [255, 255, 255]);
    cv.label(
        (bx + bar + 4.0) as i64,
        (by - 2.5 * scale as f64) as i64,
        "20",
        scale,
    );
}

