use super::*;
use std::sync::OnceLock;

fn world() -> &'static World {
    static W: OnceLock<World> = OnceLock::new();
    W.get_or_init(|| World::generate(7))
}

#[test]
fn generation_is_deterministic_and_seed_dependent() {
    let a = World::generate(7);
    let b = world();
    assert_eq!(a.trees, b.trees);
    assert_eq!(a.rocks, b.rocks);
    assert_eq!(a.train_starts(), b.train_starts());
    assert_eq!(a.eval_starts(), b.eval_starts());
    assert_eq!(
        a.ground_height_m(12.3, -40.1),
        b.ground_height_m(12.3, -40.1)
    );
    let c = World::generate(8);
    assert_ne!(a.trees, c.trees);
    assert_ne!(a.train_starts(), c.train_starts());
    assert_ne!(
        a.ground_height_m(12.3, -40.1),
        c.ground_height_m(12.3, -40.1)
    );
}

#[test]
fn forest_has_relief_and_density() {
    let w = world();
    let cfg = &w.config;
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for i in -50..=50 {
        for j in -50..=50 {
            let h = w.ground_height_m(i as f64 * 2.0, j as f64 * 2.0);
            lo = lo.min(h);
            hi = hi.max(h);
        }
    }
    assert!(hi - lo > 1.5 && hi - lo < 12.0, "relief {}", hi - lo);
    let area = (2.0 * (cfg.half_extent_m + cfg.margin_m)).powi(2);
    let per_tree = area / w.trees.len() as f64;
    assert!((80.0..170.0).contains(&per_tree), "{per_tree} m^2 per tree");
    for t in &w.trees {
        assert!((0.2..=0.5).contains(&t.trunk_radius_m));
        let h = t.canopy_top_m - t.base_height_m;
        assert!((6.0..=20.0).contains(&h), "height {h}");
        assert!(t.canopy_bottom_m < t.canopy_top_m && t.canopy_bottom_m > t.base_height_m);
    }
    assert!(w.rocks.len() > 50);
}

#[test]
fn starts_are_clear_distinct_and_in_range() {
    let w = world();
    assert_eq!(w.train_starts().len(), 24);
    assert_eq!(w.eval_starts().len(), 10);
    let truck = w.truck_pose(Task::Stationary, 0.0).center_ned;
    let mut sectors = std::collections::HashSet::new();
    for s in w.train_starts().iter().chain(w.eval_starts()) {
        let d = (s.north_m - truck.x).hypot(s.east_m - truck.y);
        assert!((30.0..=80.0).contains(&d), "start {} at {d} m", s.index);
        assert!((0.0..TAU).contains(&s.heading_rad));
        let p = w.start_pose_ned(s);
        // Column above the start: free of trees/rocks within the clearance radius.
        for k in 0..12 {
            let q = p - Vector3::new(0.0, 0.0, 0.5 + 0.5 * k as f64);
            assert_eq!(
                w.static_hit(&q, w.config.start_clearance_m),
                None,
                "start {} blocked",
                s.index
            );
        }
        assert!(w
            .collision(
                &(p - Vector3::new(0.0, 0.0, 1.0)),
                0.3,
                Task::Stationary,
                0.0
            )
            .is_none());
        sectors
            .insert(((s.east_m - truck.y).atan2(s.north_m - truck.x) / (PI / 2.0)).floor() as i32);
    }
    assert_eq!(sectors.len(), 4, "starts should surround the truck");
    for e in w.eval_starts() {
        for t in w.train_starts() {
            assert!((e.north_m - t.north_m).hypot(e.east_m - t.east_m) > 2.0);
        }
    }
    let hs: Vec<f64> = w.eval_starts().iter().map(|s| s.heading_rad).collect();
    assert!(hs.windows(2).all(|p| p[0] != p[1]));
}

#[test]
fn ground_collision_and_takeoff_exemption() {
    let w = world();
    let s = w.train_starts()[0];
    let p = w.start_pose_ned(&s);
    assert_eq!(
        w.collision(&p, 0.3, Task::Stationary, 0.0),
        Some(HitKind::Ground)
    );
    assert_eq!(
        w.classify(&p, Task::Stationary, 0.0, false),
        Some(Outcome::Collision(HitKind::Ground))
    );
    assert_eq!(w.classify(&p, Task::Stationary, 0.0, true), None);
    let up = p - Vector3::new(0.0, 0.0, 2.0);
    assert_eq!(w.classify(&up, Task::Stationary, 0.0, false), None);
    assert_eq!(
        w.collision(
            &Vector3::new(f64::NAN, 0.0, 0.0),
            0.3,
            Task::Stationary,
            0.0
        ),
        Some(HitKind::Ground)
    );
}

#[test]
fn tree_and_rock_collisions() {
    let w = world();
    let t = w
        .trees
        .iter()
        .find(|t| t.north_m.abs() < 90.0 && t.east_m.abs() < 90.0)
        .unwrap();
    // Against the trunk at 1 m above ground, from the side.
    let p = Vector3::new(
        t.north_m + t.trunk_radius_m + 0.2,
        t.east_m,
        -(t.base_height_m + 1.0),
    );
    assert_eq!(
        w.collision(&p, 0.3, Task::Stationary, 0.0),
        Some(HitKind::Tree)
    );
    assert_eq!(
        w.classify(&p, Task::Stationary, 0.0, false),
        Some(Outcome::Collision(HitKind::Tree))
    );
    // Inside the canopy, half way up it.
    let mid = 0.5 * (t.canopy_bottom_m + t.canopy_top_m);
    let q = Vector3::new(t.north_m + 0.3 * t.canopy_radius_m, t.east_m, -mid);
    assert_eq!(
        w.collision(&q, 0.1, Task::Stationary, 0.0),
        Some(HitKind::Tree)
    );
    // Above the tree top: free.
    let q = Vector3::new(t.north_m, t.east_m, -(t.canopy_top_m + 1.0));
    assert_ne!(
        w.collision(&q, 0.3, Task::Stationary, 0.0),
        Some(HitKind::Tree)
    );
    let r = w
        .rocks
        .iter()
        .find(|r| {
            let clear = w.trees.iter().all(|t| {
                (t.north_m - r.center_ned.x).hypot(t.east_m - r.center_ned.y)
                    > t.canopy_radius_m + r.radius_m + 1.0
            });
            clear
                && r.radius_m > 0.8
                && -r.center_ned.z + r.radius_m
                    > w.ground_height_m(r.center_ned.x, r.center_ned.y) + 0.5
        })
        .unwrap();
    let top = r.center_ned - Vector3::new(0.0, 0.0, r.radius_m + 0.1);
    assert_eq!(
        w.collision(&top, 0.3, Task::Stationary, 0.0),
        Some(HitKind::Rock)
    );
    let ray = w
        .raycast(
            &(top - Vector3::new(0.0, 0.0, 5.0)),
            &Vector3::new(0.0, 0.0, 1.0),
            20.0,
            Task::Stationary,
            0.0,
        )
        .unwrap();
    assert_eq!(ray.kind, HitKind::Rock);
    assert!((ray.distance_m - 5.1).abs() < 1e-6, "{}", ray.distance_m);
}

#[test]
fn truck_collision_and_reach_rules() {
    let w = world();
    let pose = w.truck_pose(Task::Stationary, 0.0);
    let c = pose.center_ned;
    // Touching the cargo box side: a collision, but within 5 m of the centre -> reached first.
    let right = Vector3::new(-pose.heading_rad.sin(), pose.heading_rad.cos(), 0.0);
    let side = c + right * 1.4;
    assert_eq!(
        w.collision(&side, 0.3, Task::Stationary, 0.0),
        Some(HitKind::Truck)
    );
    assert_eq!(
        w.classify(&side, Task::Stationary, 0.0, false),
        Some(Outcome::Reached)
    );
    // 4.9 m out: reached; 5.1 m out: not yet.
    assert_eq!(
        w.classify(&(c + right * 4.9), Task::Stationary, 10.0, false),
        Some(Outcome::Reached)
    );
    assert_eq!(
        w.classify(&(c + right * 5.1), Task::Stationary, 10.0, false),
        None
    );
    // Vertical distance counts too (3-D).
    assert_eq!(
        w.classify(
            &(c - Vector3::new(0.0, 0.0, 5.1)),
            Task::Stationary,
            0.0,
            false
        ),
        None
    );
    // Timeout at 60 s.
    let free = c + right * 8.0 - Vector3::new(0.0, 0.0, 1.0);
    assert_eq!(w.classify(&free, Task::Stationary, 59.9, false), None);
    assert_eq!(
        w.classify(&free, Task::Stationary, 60.0, false),
        Some(Outcome::Timeout)
    );
    // A ray from the side hits the truck.
    let hit = w
        .raycast(&(c + right * 20.0), &(-right), 50.0, Task::Stationary, 0.0)
        .unwrap();
    assert_eq!(hit.kind, HitKind::Truck);
    assert!((hit.distance_m - 18.75).abs() < 1e-6, "{}", hit.distance_m);
    assert!(hit.normal_ned.dot(&right) > 0.99);
    // The roof centre is 1.5 m above the box centre.
    assert!(
        (w.truck_top_ned(Task::Stationary, 0.0) - (c - Vector3::new(0.0, 0.0, 1.5))).norm() < 1e-12
    );
}

#[test]
fn moving_truck_path_is_closed_tangent_and_clear() {
    let w = world();
    let lap = w.truck_lap_s();
    assert!(lap > 20.0 && lap < 120.0);
    let p0 = w.truck_pose(Task::Moving, 0.0);
    let s0 = w.truck_pose(Task::Stationary, 0.0);
    assert!((p0.center_ned - s0.center_ned).norm() < 1e-9);
    let p1 = w.truck_pose(Task::Moving, lap);
    assert!(
        (p1.center_ned - p0.center_ned).norm() < 1e-6,
        "path not closed"
    );
    let mut t = 0.0;
    while t < lap {
        let a = w.truck_pose(Task::Moving, t);
        let b = w.truck_pose(Task::Moving, t + 0.01);
        let v = (b.center_ned - a.center_ned) / 0.01;
        assert!((v.norm() - w.config.truck_speed_mps).abs() < 1e-2);
        let fwd = Vector3::new(a.heading_rad.cos(), a.heading_rad.sin(), 0.0);
        assert!(
            v.normalize().dot(&fwd) > 0.999,
            "heading not tangent at t={t}"
        );
        // Truck footprint and a margin clear of trees and rocks.
        let f = TruckFrame::new(&a);
        for lx in [-3.5, -1.75, 0.0, 1.75, 3.5] {
            for ly in [-1.25, 0.0, 1.25] {
                let p = a.center_ned + f.dir_to_world(&[lx, ly, 0.0]);
                assert_eq!(w.static_hit(&p, 1.0), None, "path blocked at t={t}");
            }
        }
        // Ground stays under the truck's wheels.
        let g = w.ground_height_m(a.center_ned.x, a.center_ned.y);
        assert!((-a.center_ned.z - 1.5 - g).abs() < 1e-6);
        t += 0.5;
    }
}

#[test]
fn raycast_hits_ground_and_trees() {
    let w = world();
    let s = w.train_starts()[3];
    let p = w.start_pose_ned(&s) - Vector3::new(0.0, 0.0, 3.0);
    let down = w
        .raycast(
            &p,
            &Vector3::new(0.3, 0.0, 1.0),
            100.0,
            Task::Stationary,
            0.0,
        )
        .unwrap();
    assert_eq!(down.kind, HitKind::Ground);
    let g = w.ground_height_m(down.point_ned.x, down.point_ned.y);
    assert!((-down.point_ned.z - g).abs() < 1e-6);
    assert!(down.normal_ned.z < -0.8);
    // Horizontal rays from the start mostly hit trees within 100 m (dense forest).
    let mut trees = 0;
    for k in 0..36 {
        let a = k as f64 * TAU / 36.0;
        if let Some(h) = w.raycast(
            &p,
            &Vector3::new(a.cos(), a.sin(), 0.0),
            100.0,
            Task::Stationary,
            0.0,
        ) {
            if h.kind == HitKind::Tree {
                trees += 1;
                assert!(
                    w.collision(&h.point_ned, 0.05, Task::Stationary, 0.0) == Some(HitKind::Tree)
                );
            }
        }
    }
    assert!(trees > 18, "only {trees}/36 horizontal rays hit trees");
    assert!(w
        .raycast(&p, &Vector3::zeros(), 10.0, Task::Stationary, 0.0)
        .is_none());
}

#[test]
fn straight_lines_to_the_truck_often_blocked() {
    let w = world();
    let c = w.truck_pose(Task::Stationary, 0.0).center_ned;
    let mut blocked = 0;
    for s in w.train_starts() {
        let p = w.start_pose_ned(s) - Vector3::new(0.0, 0.0, 2.5);
        let d = c - p;
        if let Some(h) = w.raycast(&p, &d, d.norm(), Task::Stationary, 0.0) {
            if h.kind != HitKind::Truck {
                blocked += 1;
            }
        }
    }
    assert!(blocked >= 6, "only {blocked}/24 lines of sight blocked");
}

/// `obstacles_near` lists exactly the trees and rocks whose footprint comes within the range
/// (a brute-force pass over all of them, with the exact hypot test), each once, trees first and
/// by index; `any_obstacle_near` agrees with it. Points on the limit itself are included, so
/// the squared-distance shortcut is checked where it matters.
#[test]
fn obstacles_near_lists_each_obstacle_in_range_once_as_brute_force_does() {
    let w = world();
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut uniform = move || {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let all: Vec<(HitKind, usize, Vector3<f64>, f64)> = w
        .trees
        .iter()
        .enumerate()
        .map(|(k, t)| (HitKind::Tree, k, Vector3::new(t.north_m, t.east_m, 0.0), t.canopy_radius_m.max(t.trunk_radius_m)))
        .chain(w.rocks.iter().enumerate().map(|(k, r)| (HitKind::Rock, k, r.center_ned, r.radius_m)))
        .collect();
    let (mut hits, mut empty) = (0usize, 0usize);
    for q in 0..600 {
        let range = [0.0, 0.5, 3.0, 22.0][q % 4];
        let h = 0.9 * w.config.half_extent_m;
        let mut p = Vector3::new((2.0 * uniform() - 1.0) * h, (2.0 * uniform() - 1.0) * h, -3.0);
        if q % 3 == 0 {
            // Exactly on an obstacle's limit, in a random direction.
            let (_, _, c, r) = all[(uniform() * all.len() as f64) as usize];
            let a = uniform() * std::f64::consts::TAU;
            p.x = c.x + (range + r) * a.cos();
            p.y = c.y + (range + r) * a.sin();
        }
        let want: Vec<(HitKind, usize)> = all
            .iter()
            .filter(|(_, _, c, r)| (c.x - p.x).hypot(c.y - p.y) - r <= range)
            .map(|&(k, i, _, _)| (k, i))
            .collect();
        let got: Vec<(HitKind, usize)> = w.obstacles_near(&p, range).iter().map(|o| (o.kind, o.index)).collect();
        assert_eq!(got, want, "at {p:?}, range {range}");
        assert_eq!(w.any_obstacle_near(&p, range), !want.is_empty());
        hits += want.len();
        empty += want.is_empty() as usize;
    }
    assert!(hits > 1000 && empty > 50, "{hits} listed, {empty} empty queries");
}

#[test]
fn obstacles_near_and_task_parsing() {
    let w = world();
    let t = &w.trees[10];
    let p = Vector3::new(t.north_m + 2.0, t.east_m, -(t.base_height_m + 2.0));
    let near = w.obstacles_near(&p, 3.0);
    assert!(near
        .iter()
        .any(|o| o.kind == HitKind::Tree && o.index == 10));
    for o in &near {
        let dh = (o.center_ned.x - p.x).hypot(o.center_ned.y - p.y);
        assert!(dh - o.radius_m <= 3.0);
    }
    assert_eq!("moving".parse::<Task>().unwrap(), Task::Moving);
    assert_eq!("Stationary".parse::<Task>().unwrap(), Task::Stationary);
    assert!("flying".parse::<Task>().is_err());
    assert_eq!(Task::Moving.to_string(), "moving");
    assert_eq!(
        Outcome::Collision(HitKind::Rock).to_string(),
        "collision:rock"
    );
}

#[test]
fn config_validation() {
    assert!(WorldConfig::default().validate().is_ok());
    let bad = WorldConfig {
        tree_area_m2: -1.0,
        ..WorldConfig::default()
    };
    assert_eq!(bad.validate().unwrap_err().field, "tree_area_m2");
    let nan = WorldConfig {
        relief_m: f64::NAN,
        ..WorldConfig::default()
    };
    assert!(nan.validate().is_err());
    assert_eq!(nan.sanitized().relief_m, 3.0);
    let small = WorldConfig {
        half_extent_m: 60.0,
        margin_m: 10.0,
        tree_area_m2: 400.0,
        ..WorldConfig::default()
    };
    let w = World::with_config(3, small);
    assert_eq!(w.train_starts().len(), 24);
}

#[test]
fn map_renders_truck_and_starts() {
    let w = world();
    let img = render_map(w, Task::Moving, 400);
    assert_eq!(img.dimensions(), (400, 400));
    let count = |rgb: [u8; 3]| img.pixels().filter(|p| p.0 == rgb).count();
    assert!(count(map::TRAIN_START_RGB) > 24 * 10);
    assert!(count(map::EVAL_START_RGB) > 10 * 10);
    assert!(count([255, 215, 0]) > 10);
    assert_eq!(count(map::EXTRA_START_RGB), 0);
    let all = render_map_with(w, Task::Moving, 400, true);
    let count_all = |rgb: [u8; 3]| all.pixels().filter(|p| p.0 == rgb).count();
    assert!(count_all(map::EXTRA_START_RGB) > 48);
    assert!(count_all(map::HOLDOUT_START_RGB) > 24);
}

#[test]
fn extra_and_holdout_starts_are_clear_apart_and_leave_the_world_alone() {
    let w = world();
    assert_eq!(w.extra_starts().len(), 48);
    assert_eq!(w.holdout_starts().len(), 24);
    let truck = w.truck_pose(Task::Stationary, 0.0).center_ned;
    let all: Vec<&StartPoint> = w
        .train_starts()
        .iter()
        .chain(w.eval_starts())
        .chain(w.extra_starts())
        .chain(w.holdout_starts())
        .collect();
    let mut sectors = std::collections::HashSet::new();
    for (set, list) in [("extra", w.extra_starts()), ("holdout", w.holdout_starts())] {
        for (i, s) in list.iter().enumerate() {
            assert_eq!(s.index, i);
            let d = (s.north_m - truck.x).hypot(s.east_m - truck.y);
            assert!((30.0..=80.0).contains(&d), "{set} {i} at {d} m");
            let p = w.start_pose_ned(s);
            for k in 0..12 {
                let q = p - Vector3::new(0.0, 0.0, 0.5 + 0.5 * k as f64);
                assert_eq!(w.static_hit(&q, w.config.start_clearance_m), None, "{set} {i} blocked");
            }
            // At least 8 m from every other start of any set.
            for o in &all {
                if std::ptr::eq(*o, s) {
                    continue;
                }
                let gap = (o.north_m - s.north_m).hypot(o.east_m - s.east_m);
                assert!(gap >= 8.0, "{set} {i} is {gap} m from another start");
            }
            sectors.insert(((s.east_m - truck.y).atan2(s.north_m - truck.x) / (PI / 4.0)).floor() as i32);
        }
    }
    assert_eq!(sectors.len(), 8, "extra starts should surround the truck");
    // Placed last, on their own stream: without them the world is the same.
    let none = World::with_config(
        7,
        WorldConfig {
            extra_starts: 0,
            holdout_starts: 0,
            ..WorldConfig::default()
        },
    );
    assert!(none.extra_starts().is_empty() && none.holdout_starts().is_empty());
    assert_eq!(none.train_starts(), w.train_starts());
    assert_eq!(none.eval_starts(), w.eval_starts());
    assert_eq!(none.trees, w.trees);
    assert_eq!(none.rocks, w.rocks);
    // Deterministic, and a start reference finds them.
    let again = World::generate(7);
    assert_eq!(again.extra_starts(), w.extra_starts());
    assert_eq!(again.holdout_starts(), w.holdout_starts());
    let r: crate::server::StartRef = "holdout:3".parse().unwrap();
    assert_eq!(r.resolve(w).unwrap(), w.holdout_starts()[3]);
    assert_eq!(r.to_string(), "holdout:3");
    assert!("extra:48".parse::<crate::server::StartRef>().unwrap().resolve(w).is_err());
    let bad = WorldConfig {
        extra_starts: 201,
        ..WorldConfig::default()
    };
    assert_eq!(bad.validate().unwrap_err().field, "extra_starts");
}

#[test]
fn start_geometry_gives_distance_and_bearings_off_the_heading() {
    let w = world();
    let c = w.truck_pose(Task::Stationary, 0.0).center_ned;
    // A start 40 m south of the truck, facing north: the truck dead ahead.
    let s = StartPoint { index: 0, north_m: c.x - 40.0, east_m: c.y, heading_rad: 0.0 };
    let g = w.start_geometry(&s, 0.0);
    assert!((g.truck_dist_m - 40.0).abs() < 1e-9);
    assert!(g.truck_off_heading_rad.abs() < 1e-9);
    // The sun (azimuth 120 deg) is 120 deg to the right of north.
    assert!((g.sun_off_heading_rad.to_degrees() - 120.0).abs() < 1e-9);
    // Facing east: the truck 90 deg to the left, the sun 30 deg to the right.
    let g = w.start_geometry(&s, PI / 2.0);
    assert!((g.truck_off_heading_rad.to_degrees() + 90.0).abs() < 1e-9);
    assert!((g.sun_off_heading_rad.to_degrees() - 30.0).abs() < 1e-9);
    // Facing south: the truck behind, wrapped into [-pi, pi).
    let g = w.start_geometry(&s, PI);
    assert!((g.truck_off_heading_rad.abs() - PI).abs() < 1e-9);
    assert!((-PI..PI).contains(&g.truck_off_heading_rad));
}
