use super::*;
use std::sync::OnceLock;

fn renderer() -> &'static Renderer {
    static R: OnceLock<Renderer> = OnceLock::new();
    R.get_or_init(|| Renderer::new(Arc::new(World::generate(7)), CameraConfig::default()))
}

fn is_yellow(p: &[u8]) -> bool {
    let (r, g, b) = (p[0] as i32, p[1] as i32, p[2] as i32);
    r > 130 && g > 100 && b < g / 2 + 10 && r >= b + 90
}

/// A pose on open ground `dist_m` from the truck, at `alt_m` above ground, with a clear line of
/// sight to the truck centre; searched over bearings deterministically.
fn pose_looking_at_truck(
    r: &Renderer,
    dist_m: f64,
) -> Option<(Vector3<f64>, UnitQuaternion<f64>, Vector3<f64>)> {
    let w = r.world();
    let pose = w.truck_pose(Task::Stationary, 0.0);
    let c = pose.center_ned;
    // Bearings from the truck, side views (cargo box facing the camera) first.
    let mut bearings: Vec<f64> = (0..72)
        .map(|k| k as f64 * std::f64::consts::TAU / 72.0)
        .collect();
    let side_off = |a: f64| {
        let rel = crate::world::wrap_pi(a - pose.heading_rad);
        (rel.abs() - std::f64::consts::FRAC_PI_2).abs()
    };
    bearings.sort_by(|x, y| side_off(*x).total_cmp(&side_off(*y)));
    for a in bearings {
        let (n, e) = (c.x + dist_m * a.cos(), c.y + dist_m * a.sin());
        let p = Vector3::new(n, e, -(w.ground_height_m(n, e) + 3.0));
        if w.collision(&p, 1.0, Task::Stationary, 0.0).is_some() {
            continue;
        }
        // Clear line of sight to the centre and to points around it on the truck.
        let side = Vector3::new(-a.sin(), a.cos(), 0.0);
        let ok = [(0.0, 0.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 0.6), (0.0, -0.6)]
            .iter()
            .all(|&(s, u)| {
                let q = c + side * s - Vector3::new(0.0, 0.0, u);
                let d = q - p;
                w.raycast(&p, &d, d.norm() + 5.0, Task::Stationary, 0.0)
                    .is_some_and(|h| h.kind == HitKind::Truck)
            });
        if ok {
            return Some((p, look_at_attitude(&p, &c), c));
        }
    }
    None
}

/// The run-time instruction set changes the speed only: every bench pose (trees, ground, sky,
/// the sun in view, rolled and pitched) renders to the same bytes with either, serial and
/// parallel, at the camera's size and at an odd one (partial tiles).
#[test]
fn the_avx2_row_loop_gives_the_baseline_bytes() {
    if !RenderIsa::Avx2.available() {
        eprintln!("skipped: this CPU has no AVX2 + SSE4.1 (only the baseline loop runs here)");
        return;
    }
    let w = renderer().world().clone();
    let poses = bench_poses(&w);
    let sun = w.config.sun_dir_ned();
    let p0 = poses[0].0;
    let into_sun = UnitQuaternion::from_euler_angles(0.1, 0.15, sun.y.atan2(sun.x));
    for cam in [
        CameraConfig::default(),
        CameraConfig {
            width_px: 97,
            height_px: 61,
            ..CameraConfig::default()
        },
    ] {
        let mut base = Renderer::new(w.clone(), cam.clone());
        assert!(base.set_isa(RenderIsa::Baseline));
        let mut fast = base.clone();
        assert!(fast.set_isa(RenderIsa::Avx2));
        assert_eq!(
            (base.isa(), fast.isa()),
            (RenderIsa::Baseline, RenderIsa::Avx2)
        );
        let mut a = vec![0u8; cam.frame_len()];
        let mut b = vec![1u8; cam.frame_len()];
        let mut c = vec![2u8; cam.frame_len()];
        let mut differing = 0;
        let picks = poses.iter().step_by(7).copied().chain([(p0, into_sun)]);
        for (k, (p, att)) in picks.enumerate() {
            base.render(&p, &att, Task::Moving, 3.0 * k as f64, &mut a);
            fast.render(&p, &att, Task::Moving, 3.0 * k as f64, &mut b);
            fast.render_par(&p, &att, Task::Moving, 3.0 * k as f64, &mut c);
            differing += (a != b) as usize + (a != c) as usize;
        }
        assert_eq!(
            differing, 0,
            "{}x{}: frames differ between the loops",
            cam.width_px, cam.height_px
        );
    }
}

#[test]
fn same_pose_gives_identical_bytes() {
    let r = renderer();
    let s = r.world().train_starts()[5];
    let p = r.world().start_pose_ned(&s) - Vector3::new(0.0, 0.0, 2.5);
    let att = UnitQuaternion::from_euler_angles(0.05, -0.1, s.heading_rad);
    let mut a = vec![0u8; r.camera().frame_len()];
    let mut b = vec![1u8; r.camera().frame_len()];
    r.render(&p, &att, Task::Stationary, 0.0, &mut a);
    r.render(&p, &att, Task::Stationary, 0.0, &mut b);
    assert_eq!(a, b);
    let mut c = vec![0u8; r.camera().frame_len()];
    r.render_par(&p, &att, Task::Stationary, 0.0, &mut c);
    assert_eq!(a, c, "parallel render differs");
    // A fresh renderer over a freshly generated world gives the same frame.
    let r2 = Renderer::new(Arc::new(World::generate(7)), CameraConfig::default());
    let mut d = vec![0u8; r.camera().frame_len()];
    r2.render(&p, &att, Task::Stationary, 0.0, &mut d);
    assert_eq!(a, d);
    // Frames are textured, not flat: many distinct colours.
    let distinct: std::collections::HashSet<[u8; 3]> =
        a.chunks(3).map(|p| [p[0], p[1], p[2]]).collect();
    assert!(distinct.len() > 2000, "{} colours", distinct.len());
}

#[test]
fn truck_in_view_gives_yellow_pixels_at_its_projection() {
    let r = renderer();
    let (w, h) = (r.camera().width_px as usize, r.camera().height_px as usize);
    for dist in [20.0, 40.0, 60.0] {
        let (p, att, c) = pose_looking_at_truck(r, dist).expect("no clear view of the truck");
        let (u, v) = r.project(&p, &att, &c).expect("truck centre not in frame");
        assert!((u - 0.5).abs() < 1e-6 && (v - 0.5).abs() < 1e-6);
        let img = r.render_image(&p, &att, Task::Stationary, 0.0);
        let (cx, cy) = ((u * w as f64) as i64, (v * h as f64) as i64);
        let mut yellow = 0;
        let mut total = 0;
        // Window: about a third of the truck's 3 m height in pixels, each side.
        let half = ((0.6 / dist) * r.focal_px).round().clamp(1.0, 4.0) as i64;
        for dy in -half..=half {
            for dx in -half..=half {
                let px = img.get_pixel((cx + dx) as u32, (cy + dy) as u32);
                total += 1;
                if is_yellow(&px.0) {
                    yellow += 1;
                }
            }
        }
        let centre: Vec<[u8; 3]> = (-half..=half)
            .flat_map(|dy| (-half..=half).map(move |dx| (dx, dy)))
            .map(|(dx, dy)| img.get_pixel((cx + dx) as u32, (cy + dy) as u32).0)
            .collect();
        assert!(yellow * 2 > total, "at {dist} m only {yellow}/{total} yellow around the truck centre ({centre:?} at {cx},{cy}; pose {p:?})");
        // And the rest of the frame is mostly not yellow (the truck is what is yellow).
        let all_yellow = img.pixels().filter(|p| is_yellow(&p.0)).count();
        assert!(all_yellow < w * h / 3, "{all_yellow} yellow pixels");
        // Looking away: no yellow in the frame centre.
        let away = look_at_attitude(&p, &(2.0 * p - c));
        let img = r.render_image(&p, &away, Task::Stationary, 0.0);
        assert!(!is_yellow(&img.get_pixel(cx as u32, cy as u32).0));
    }
}

#[test]
fn roll_tilts_the_horizon() {
    let r = renderer();
    let w = r.world();
    // High above the forest, camera level: the horizon runs across the middle of the frame.
    let p = Vector3::new(0.0, 0.0, -(w.ground_height_m(0.0, 0.0) + 60.0));
    let level = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.7);
    let rolled = UnitQuaternion::from_euler_angles(0.35, 0.0, 0.7);
    // Sky pixels (bright, blue-dominant) in the left and right thirds of the image.
    let sky_counts = |img: &image::RgbImage| -> (i64, i64) {
        let mut l = 0;
        let mut rr = 0;
        for (x, _, p) in img.enumerate_pixels() {
            let p = p.0;
            if p[2] as i32 > p[0] as i32 + 10 && p[2] > 150 {
                if x < 75 {
                    l += 1;
                } else if x >= 149 {
                    rr += 1;
                }
            }
        }
        (l, rr)
    };
    let (la, ra) = sky_counts(&r.render_image(&p, &level, Task::Stationary, 0.0));
    let (lb, rb) = sky_counts(&r.render_image(&p, &rolled, Task::Stationary, 0.0));
    assert!((la - ra).abs() < 1500, "level: sky left {la}, right {ra}");
    // Positive roll (right side down): the horizon rises on the right, so less sky there.
    assert!(lb - rb > 2500, "rolled: sky left {lb}, right {rb}");
}

#[test]
fn projection_matches_camera_geometry() {
    let r = renderer();
    let p = Vector3::new(0.0, 0.0, -10.0);
    let att = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.0);
    // Straight ahead -> centre; 45 deg right (edge of a 90 deg hfov) -> x = 1.
    let (u, v) = r
        .project(&p, &att, &Vector3::new(10.0, 0.0, -10.0))
        .unwrap();
    assert!((u - 0.5).abs() < 1e-12 && (v - 0.5).abs() < 1e-12);
    let (u, _) = r
        .project(&p, &att, &Vector3::new(10.0, 9.99, -10.0))
        .unwrap();
    assert!((u - 0.9995).abs() < 1e-3);
    // Below -> lower in the image (y down).
    let (_, v) = r.project(&p, &att, &Vector3::new(10.0, 0.0, -8.0)).unwrap();
    assert!(v > 0.5);
    assert!(r
        .project(&p, &att, &Vector3::new(-10.0, 0.0, -10.0))
        .is_none());
    // Mount pitch tilts the camera up: a level point ahead drops below the centre.
    let tilted = Renderer::new(
        r.world().clone(),
        CameraConfig {
            mount_pitch_deg: 20.0,
            ..CameraConfig::default()
        },
    );
    let (_, v) = tilted
        .project(&p, &att, &Vector3::new(10.0, 0.0, -10.0))
        .unwrap();
    assert!(v > 0.6);
}

#[test]
fn facing_the_sun_brightens_the_frame() {
    let r = renderer();
    let w = r.world();
    let p = Vector3::new(0.0, 0.0, -(w.ground_height_m(0.0, 0.0) + 40.0));
    let sun = w.config.sun_dir_ned();
    let az = sun.y.atan2(sun.x);
    let toward = UnitQuaternion::from_euler_angles(0.0, 0.15, az);
    let away = UnitQuaternion::from_euler_angles(0.0, 0.15, az + std::f64::consts::PI);
    let mean = |img: &image::RgbImage| {
        img.pixels()
            .map(|p| p.0.iter().map(|&v| v as f64).sum::<f64>())
            .sum::<f64>()
            / img.len() as f64
    };
    let a = r.render_image(&p, &toward, Task::Stationary, 0.0);
    let b = r.render_image(&p, &away, Task::Stationary, 0.0);
    assert!(mean(&a) > mean(&b) + 20.0, "{} vs {}", mean(&a), mean(&b));
    // The sun disc saturates to white where it projects.
    let (u, v) = r.project(&p, &toward, &(p + sun * 1000.0)).unwrap();
    let px = a.get_pixel((u * 224.0) as u32, (v * 224.0) as u32).0;
    assert!(px.iter().all(|&c| c > 245), "{px:?}");
}

#[test]
fn config_checks() {
    assert!(CameraConfig::default().validate().is_ok());
    let bad = CameraConfig {
        hfov_deg: 0.0,
        ..CameraConfig::default()
    };
    assert_eq!(bad.validate().unwrap_err().field, "hfov_deg");
    assert_eq!(bad.sanitized().hfov_deg, 10.0);
    // A short output buffer is filled partially, no panic.
    let r = renderer();
    let mut small = vec![0u8; 100];
    r.render(
        &Vector3::new(0.0, 0.0, -5.0),
        &UnitQuaternion::identity(),
        Task::Moving,
        3.0,
        &mut small,
    );
}

/// Writes the map and a few views to /tmp/world_*.png and prints render speed
/// (`cargo test --release -p gril-sim write_pictures -- --ignored --nocapture`).
#[test]
#[ignore]
fn write_pictures() {
    let r = renderer();
    let w = r.world();
    crate::world::render_map(w, Task::Stationary, 800)
        .save("/tmp/world_map.png")
        .unwrap();
    crate::world::render_map(w, Task::Moving, 800)
        .save("/tmp/world_map_moving.png")
        .unwrap();
    for k in [0usize, 5, 11, 17] {
        r.render_start(&w.train_starts()[k], 2.5, Task::Stationary)
            .save(format!("/tmp/world_start{k}.png"))
            .unwrap();
    }
    for d in [20.0, 60.0] {
        if let Some((p, att, _)) = pose_looking_at_truck(r, d) {
            let img = r.render_image(&p, &att, Task::Stationary, 0.0);
            img.save(format!("/tmp/world_truck{d}.png")).unwrap();
            let crop = image::imageops::crop_imm(&img, 80, 80, 64, 64).to_image();
            image::imageops::resize(&crop, 256, 256, image::imageops::FilterType::Nearest)
                .save(format!("/tmp/world_truck{d}_zoom.png"))
                .unwrap();
        }
    }
    let sun = w.config.sun_dir_ned();
    let s = w.train_starts()[2];
    let p = w.start_pose_ned(&s) - Vector3::new(0.0, 0.0, 3.0);
    let att = UnitQuaternion::from_euler_angles(0.2, 0.1, sun.y.atan2(sun.x));
    r.render_image(&p, &att, Task::Stationary, 0.0)
        .save("/tmp/world_sun.png")
        .unwrap();
    let b = bench_render(w.clone(), CameraConfig::default(), 200);
    println!("{b}");
}

/// CPU time of the calling thread (s), so timings hold up on a loaded machine.
fn thread_cpu_s() -> f64 {
    #[repr(C)]
    struct Timespec {
        sec: i64,
        nsec: i64,
    }
    extern "C" {
        fn clock_gettime(clk: i32, ts: *mut Timespec) -> i32;
    }
    const CLOCK_THREAD_CPUTIME_ID: i32 = 3;
    let mut ts = Timespec { sec: 0, nsec: 0 };
    // SAFETY: valid pointer to a properly laid out timespec (Linux x86-64 / aarch64).
    let rc = unsafe { clock_gettime(CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    assert_eq!(rc, 0);
    ts.sec as f64 + ts.nsec as f64 * 1e-9
}

fn pixel_dirs(r: &Renderer, att: &UnitQuaternion<f64>) -> Vec<Vector3<f64>> {
    let cam = r.camera();
    let m = r.camera_matrix(att);
    let mut v = Vec::new();
    for row in 0..cam.height_px {
        for col in 0..cam.width_px {
            let c = Vector3::new(
                r.focal_px,
                col as f64 + 0.5 - 0.5 * cam.width_px as f64,
                row as f64 + 0.5 - 0.5 * cam.height_px as f64,
            );
            v.push((m * c).normalize());
        }
    }
    v
}

fn ds_len(all: &[(Vector3<f64>, UnitQuaternion<f64>, Vec<Vector3<f64>>)]) -> f64 {
    all[0].2.len() as f64
}

#[test]
fn accelerated_trace_matches_world_trace() {
    let r = renderer();
    let w = r.world();
    let truck = TruckFrame::new(&w.truck_pose(Task::Stationary, 0.0));
    let poses = bench_poses(w);
    let (mut same_kind, mut total, mut far_off) = (0usize, 0usize, 0usize);
    let mut acc = Accel::default();
    for (p, a) in poses.iter().step_by(7) {
        let f = r.frame(p, a, Task::Stationary, 0.0);
        acc.build(&r.view(&f));
        let w_px = r.camera().width_px as usize;
        for (k, d) in pixel_dirs(r, a).iter().enumerate() {
            let fast = accel::trace(
                &acc,
                w,
                &r.samples,
                p,
                d,
                k % w_px,
                k / w_px,
                MAX_DIST_M,
                &mut 0,
            );
            let exact = w.trace(p, d, MAX_DIST_M, &truck);
            total += 1;
            match (fast, exact) {
                (None, None) => same_kind += 1,
                (Some(x), Some(y)) => {
                    if x.kind == y.kind && x.id == y.id {
                        same_kind += 1;
                    }
                    if (x.t - y.t).abs() > 0.02 * y.t + 0.05 {
                        far_off += 1;
                    }
                }
                _ => {}
            }
        }
    }
    // Obstacles are exact; ground hits come from azimuth profiles (sub-pixel azimuth error).
    assert!(
        same_kind as f64 > 0.995 * total as f64,
        "{same_kind}/{total} agree"
    );
    assert!(
        (far_off as f64) < 0.01 * total as f64,
        "{far_off}/{total} off in distance"
    );
}

/// Time breakdown of a frame on one thread, in thread CPU time
/// (`-- --ignored --nocapture profile_trace`).
#[test]
#[ignore]
fn profile_trace() {
    let r = renderer();
    let w = r.world();
    let poses = bench_poses(w);
    let n = poses.len();
    let cam = r.camera();
    let w_px = cam.width_px as usize;
    let all: Vec<_> = poses
        .iter()
        .map(|(p, a)| (*p, *a, pixel_dirs(r, a)))
        .collect();
    let mut acc = Accel::default();
    let ms = |t: f64| t * 1e3 / n as f64;
    let t = thread_cpu_s();
    for (p, a, _) in &all {
        let f = r.frame(p, a, Task::Stationary, 0.0);
        std::hint::black_box(&f);
    }
    let t_frame = thread_cpu_s() - t;
    let t = thread_cpu_s();
    for (p, a, _) in &all {
        let f = r.frame(p, a, Task::Stationary, 0.0);
        acc.build(&r.view(&f));
    }
    let t_build = thread_cpu_s() - t - t_frame;
    let mut k = 0usize;
    let mut kinds = [0usize; 5];
    let t = thread_cpu_s();
    for (p, a, ds) in &all {
        let f = r.frame(p, a, Task::Stationary, 0.0);
        acc.build(&r.view(&f));
        let mut hint = 0;
        for (i, d) in ds.iter().enumerate() {
            match acc.ground(&r.samples, d, MAX_DIST_M, &mut hint) {
                accel::Ground::Hit(_) => k += 1,
                accel::Ground::Miss => {}
                accel::Ground::Exact => {
                    k += w.terrain.raymarch(p, d, MAX_DIST_M).is_some() as usize
                }
            }
            std::hint::black_box(i);
        }
    }
    let t_ground = thread_cpu_s() - t - t_frame - t_build;
    let t = thread_cpu_s();
    for (p, a, ds) in &all {
        let f = r.frame(p, a, Task::Stationary, 0.0);
        acc.build(&r.view(&f));
        for (i, d) in ds.iter().enumerate() {
            let h = accel::trace(
                &acc,
                w,
                &r.samples,
                p,
                d,
                i % w_px,
                i / w_px,
                MAX_DIST_M,
                &mut 0,
            );
            let kk = h.map_or(4, |h| match h.kind {
                HitKind::Ground => 0,
                HitKind::Tree => 1,
                HitKind::Rock => 2,
                HitKind::Truck => 3,
            });
            kinds[kk] += 1;
        }
    }
    let t_trace = thread_cpu_s() - t - t_frame - t_build;
    let mut st = [0usize; 4];
    for (p, a, ds) in all.iter().take(20) {
        let f = r.frame(p, a, Task::Stationary, 0.0);
        acc.build(&r.view(&f));
        for (i, d) in ds.iter().enumerate() {
            let h = accel::trace(
                &acc,
                w,
                &r.samples,
                p,
                d,
                i % w_px,
                i / w_px,
                MAX_DIST_M,
                &mut 0,
            );
            let s = acc.stats(i % w_px, i / w_px, h.map_or(MAX_DIST_M, |h| h.t));
            st[2] += s.2;
            st[3] += s.3;
        }
        st[0] += acc.stats(0, 0, 0.0).0;
        st[1] += acc.stats(0, 0, 0.0).1;
    }
    let np = 20.0 * ds_len(&all);
    println!(
        "prims/frame {:.0}, tile entries/frame {:.0}, rect checks/px {:.2}, exact tests/px {:.2}",
        st[0] as f64 / 20.0,
        st[1] as f64 / 20.0,
        st[2] as f64 / np,
        st[3] as f64 / np
    );
    // The world's general-purpose trace (grid DDA + terrain pyramid) over the same rays.
    let truck = TruckFrame::new(&w.truck_pose(Task::Stationary, 0.0));
    let t = thread_cpu_s();
    for (p, _, ds) in all.iter().step_by(4) {
        for d in ds {
            k += w.trace(p, d, MAX_DIST_M, &truck).is_some() as usize;
        }
    }
    let t_world = (thread_cpu_s() - t) * 4.0;
    println!("world trace (reference) {:.3} ms/frame", ms(t_world));
    let mut buf = vec![0u8; cam.frame_len()];
    let t = thread_cpu_s();
    for (p, a, _) in &all {
        r.render(p, a, Task::Stationary, 0.0, &mut buf);
    }
    let t_render = thread_cpu_s() - t;
    println!(
        "per frame (thread CPU ms) over {n} poses: frame setup {:.3}, accel build {:.3}, ground {:.3}, \
         full trace {:.3}, shading+rest {:.3}, render {:.3} => {:.0} frames/s; \
         pixels ground/tree/rock/truck/sky {kinds:?} ({k})",
        ms(t_frame),
        ms(t_build),
        ms(t_ground),
        ms(t_trace),
        ms(t_render - t_trace - t_build - t_frame),
        ms(t_render),
        n as f64 / t_render
    );
}
