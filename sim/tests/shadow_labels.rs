//! The shadow expert (on-policy labels, `gril_sim::dataset::shadow`) gives sensible labels from
//! states its own flight never visits: facing away from the truck, 1 m from a tree, off its
//! course with the truck at the side of the image; and what it writes is a readable dataset
//! in the reference layout whose rows are its labels.

use std::path::PathBuf;
use std::sync::Arc;

use gril_sim::dataset::read_log;
use gril_sim::dataset::shadow::{
    update_turn_memory, write_collection_manifest, FrameImage, FrameSource, SearchRule, ShadowOptions, ShadowRecorder,
};
use gril_sim::episode::{Episode, EpisodeConfig};
use gril_sim::expert::{fly_expert, DisturbanceConfig, ExpertPilot, ExpertSettings, Phase};
use gril_sim::render::{CameraConfig, Renderer};
use gril_sim::vehicle::VehicleState;
use gril_sim::world::{wrap_pi, Task, World};
use nalgebra::{UnitQuaternion, Vector3};

fn settings() -> ExpertSettings {
    let mut s = ExpertSettings::default().for_camera(&CameraConfig::default());
    s.disturbance = DisturbanceConfig::none();
    s
}

fn tmp(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("shadow").join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// A state of the expert's own flight from training start 3: in its approach, the truck in view.
/// A shadow recorder's options for the episode `stationary_l0/fly0` under `dir`: beta 0, the
/// given takeover clearance, search rule and frames, the rest as the collection's defaults.
fn shadow_opts(dir: &std::path::Path, name: &str, takeover_clearance_m: f64, search_rule: SearchRule, frames: FrameSource) -> ShadowOptions {
    ShadowOptions {
        dir: dir.join("stationary_l0/fly0"),
        settings: settings(),
        seed: 11,
        beta: 0.0,
        takeover_clearance_m,
        drop_before_collision_s: 1.0,
        mix_after_agl_m: 0.0,
        search_rule,
        frames,
        meta: serde_json::json!({"test": name}),
    }
}

fn approach_state(world: &Arc<World>, renderer: &Renderer) -> VehicleState {
    let start = world.train_starts()[3];
    let s = settings();
    let map = Arc::new(ExpertPilot::route_map(world, &s));
    let mut ep = Episode::new(world.clone(), Task::Stationary, &start, start.heading_rad, EpisodeConfig::default());
    let mut pilot = ExpertPilot::new(s, 5).with_route_map(map);
    let mut found = None;
    let _ = fly_expert(&mut ep, &mut pilot, renderer, |r| -> Result<(), ()> {
        let p = &r.tick.percept.perception;
        if found.is_none() && r.tick.decision.phase == Phase::Approach && p.truck_visible && p.truck_dist_m < 30.0 {
            found = Some(*r.state);
            return Err(());
        }
        Ok(())
    });
    found.expect("the expert's approach from train:3 had the truck in view within 30 m")
}

fn with_yaw(s: &VehicleState, yaw_rad: f64) -> VehicleState {
    VehicleState { att: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_rad), vel_ned: Vector3::zeros(), ..*s }
}

/// Labels `frames` frames of a fixed state at 15 Hz; returns the rows (roll, pitch, yaw, throttle).
fn label(world: &Arc<World>, renderer: &Renderer, state: &VehicleState, frames: usize, name: &str) -> Vec<[f64; 4]> {
    label_with(world, renderer, state, frames, name, SearchRule::Human, None)
}

/// As [`label`], with a search rule and the pilot's yaw rate answer to every frame.
fn label_with(
    world: &Arc<World>,
    renderer: &Renderer,
    state: &VehicleState,
    frames: usize,
    name: &str,
    search_rule: SearchRule,
    pilot_yaw_rate_rads: Option<f64>,
) -> Vec<[f64; 4]> {
    let s = settings();
    let map = Arc::new(ExpertPilot::route_map(world, &s));
    let dir = tmp(name);
    let opts = shadow_opts(&dir, name, 0.0, search_rule, FrameSource::Render);
    let mut rec = ShadowRecorder::new(opts, map).unwrap();
    let cam = CameraConfig::default();
    let mut rgb = vec![0u8; cam.frame_len()];
    for k in 0..frames {
        let t = 10.0 + k as f64 / 15.0;
        renderer.render(&state.pos_ned, &state.att, Task::Stationary, t, &mut rgb);
        let frame = FrameImage { rgb: &rgb, jpeg: &[], width: cam.width_px, height: cam.height_px };
        let exec = rec.on_frame(world, renderer, Task::Stationary, t, state, &frame, 1).unwrap();
        assert!(exec.is_none(), "beta 0 and no takeover: the pilot flies every frame");
        if let Some(y) = pilot_yaw_rate_rads {
            rec.on_pilot_yaw_rate(y);
        }
    }
    let ep = rec.finish(None, 10.0 + frames as f64 / 15.0, serde_json::json!({})).unwrap();
    assert_eq!(ep.frames, frames);
    let id = write_collection_manifest(&dir, &[ep], serde_json::json!({"test": name})).unwrap();
    assert_eq!(id.len(), 64);
    let rows = read_log(&dir.join("stationary_l0/fly0/log.csv")).unwrap();
    assert_eq!(rows.len(), frames);
    for (k, r) in rows.iter().enumerate() {
        assert!(dir.join("stationary_l0/fly0").join(&r.rgb_addr).is_file(), "frame {k} written");
    }
    rows.iter().map(|r| [r.act[0], r.act[1], r.act[2], r.act[3]]).collect()
}

fn truck_bearing_rel(world: &World, s: &VehicleState) -> f64 {
    let c = world.truck_pose(Task::Stationary, 10.0).center_ned;
    let b = (c.y - s.pos_ned.y).atan2(c.x - s.pos_ned.x);
    wrap_pi(b - s.euler_rad().2)
}

#[test]
fn shadow_labels_turn_toward_the_truck_when_facing_away_and_steer_at_it_off_course() {
    let world = Arc::new(World::generate(7));
    let renderer = Renderer::new(world.clone(), CameraConfig::default());
    let s0 = approach_state(&world, &renderer);
    let yaw0 = s0.euler_rad().2 + truck_bearing_rel(&world, &s0); // facing the truck
    // Facing away, the truck 150 degrees to the left: after the search's first hesitation the
    // labels turn left, never right.
    let away = with_yaw(&s0, yaw0 + 150f64.to_radians());
    assert!(truck_bearing_rel(&world, &away) < -2.0);
    let rows = label(&world, &renderer, &away, 30, "away_left");
    assert!(rows.iter().all(|a| a[2] <= 0.05), "yaw labels {:?}", rows.iter().map(|a| a[2]).collect::<Vec<_>>());
    assert!(rows.iter().any(|a| a[2] < -0.3), "the labels turn left: {:?}", rows.iter().map(|a| a[2]).collect::<Vec<_>>());
    // Mirrored: the truck 150 degrees to the right.
    let away = with_yaw(&s0, yaw0 - 150f64.to_radians());
    let rows = label(&world, &renderer, &away, 30, "away_right");
    assert!(rows.iter().all(|a| a[2] >= -0.05) && rows.iter().any(|a| a[2] > 0.3), "{rows:?}");
    // Off course, the truck 20 degrees right of the nose and in view: steer right at it.
    let off = with_yaw(&s0, yaw0 - 20f64.to_radians());
    let rows = label(&world, &renderer, &off, 10, "off_course");
    assert!(rows[3..].iter().all(|a| a[2] > 0.05), "yaw labels {:?}", rows.iter().map(|a| a[2]).collect::<Vec<_>>());
}

#[test]
fn turn_memory_search_rule_keeps_turning_the_way_the_pilot_turns_at_a_steady_rate() {
    let world = Arc::new(World::generate(7));
    let renderer = Renderer::new(world.clone(), CameraConfig::default());
    let s0 = approach_state(&world, &renderer);
    let yaw0 = s0.euler_rad().2 + truck_bearing_rel(&world, &s0);
    // Facing away, the truck 150 degrees to the left (the short way is left).
    let away = with_yaw(&s0, yaw0 + 150f64.to_radians());
    let rule = SearchRule::TurnMemory { threshold: 0.25, full_scale_dps: 90.0, detour: false };
    let yaws = |rows: &[[f64; 4]]| rows.iter().map(|a| a[2]).collect::<Vec<_>>();
    // The pilot turns right (45 deg/s = action 0.5 > 0.25; its memory is set from its answer to
    // the first frame): after the hand's delay the labels turn right, at a steady rate (no
    // pauses), although the short way is left.
    let rows = label_with(&world, &renderer, &away, 40, "memory_right", rule, Some(45f64.to_radians()));
    assert!(rows[6..].iter().all(|a| a[2] > 0.2), "{:?}", yaws(&rows));
    let late = &rows[20..];
    let (lo, hi) = late.iter().fold((f64::MAX, f64::MIN), |(lo, hi), a| (lo.min(a[2]), hi.max(a[2])));
    assert!(lo > 0.45 && hi - lo < 0.1, "steady right turn: {:?}", yaws(&rows));
    // Turning left: left, steadily.
    let rows = label_with(&world, &renderer, &away, 40, "memory_left", rule, Some(-45f64.to_radians()));
    assert!(rows[20..].iter().all(|a| a[2] < -0.45), "{:?}", yaws(&rows));
    // No memory yet (the pilot's yaw below the threshold): the short way, left.
    let rows = label_with(&world, &renderer, &away, 40, "memory_none", rule, Some(10f64.to_radians()));
    assert!(rows[20..].iter().all(|a| a[2] < -0.45), "{:?}", yaws(&rows));
    // In view, the rule changes nothing: off course with the truck 20 degrees right, steer right
    // even while the pilot's memory says left.
    let off = with_yaw(&s0, yaw0 - 20f64.to_radians());
    let rows = label_with(&world, &renderer, &off, 10, "memory_in_view", rule, Some(-45f64.to_radians()));
    assert!(rows[3..].iter().all(|a| a[2] > 0.05), "{:?}", yaws(&rows));
}

#[test]
fn turn_memory_is_the_sign_of_the_last_yaw_beyond_the_threshold() {
    let mut m = 0.0;
    for (yaw, want) in [(0.1, 0.0), (0.3, 1.0), (0.0, 1.0), (-0.25, 1.0), (-0.26, -1.0), (f64::NAN, -1.0), (0.9, 1.0)] {
        m = update_turn_memory(m, yaw, 0.25);
        assert_eq!(m, want, "after yaw {yaw}");
    }
}

#[test]
fn shadow_labels_do_not_fly_on_into_a_tree_one_metre_ahead() {
    let world = Arc::new(World::generate(7));
    let renderer = Renderer::new(world.clone(), CameraConfig::default());
    let s0 = approach_state(&world, &renderer);
    // The tree nearest the approach state; the vehicle 1 m from its trunk at 2 m above the
    // ground, flying at it at 1.5 m/s.
    let p = s0.pos_ned;
    let tree = world
        .trees
        .iter()
        .min_by(|a, b| {
            let da = (a.north_m - p.x).hypot(a.east_m - p.y);
            let db = (b.north_m - p.x).hypot(b.east_m - p.y);
            da.total_cmp(&db)
        })
        .unwrap();
    let away = (p.x - tree.north_m).atan2(p.y - tree.east_m); // angle in the (east, north) plane
    let r = tree.trunk_radius_m + 1.0;
    let (n, e) = (tree.north_m + r * away.sin(), tree.east_m + r * away.cos());
    let z = -(world.ground_height_m(n, e) + 2.0);
    let yaw_at_tree = (tree.east_m - e).atan2(tree.north_m - n);
    let state = VehicleState {
        pos_ned: Vector3::new(n, e, z),
        vel_ned: Vector3::new(1.5 * yaw_at_tree.cos(), 1.5 * yaw_at_tree.sin(), 0.0),
        ..VehicleState::at_rest(Vector3::new(n, e, z), yaw_at_tree)
    };
    let rows = label(&world, &renderer, &state, 12, "tree");
    assert!(rows.iter().all(|a| a[1] <= 0.05), "pitch labels must not fly on at the tree: {rows:?}");
    assert!(
        rows.iter().any(|a| a[1] < -0.05 || a[0].abs() > 0.1 || a[2].abs() > 0.1),
        "the labels brake or steer away: {rows:?}"
    );
}

/// `--takeover-clearance-m 0` means the pilot flies every frame, even where the nearest
/// obstacle's surface distance is negative (the vehicle inside a trunk's or canopy's radius):
/// before this was fixed the expert flew such frames of a "pure" measurement flight
/// (reports/2026-12-22-weight-ema). With a clearance > 0 the expert does take over there.
#[test]
fn no_takeover_means_the_pilot_flies_even_inside_an_obstacle_radius() {
    let world = Arc::new(World::generate(7));
    let renderer = Renderer::new(world.clone(), CameraConfig::default());
    let p = approach_state(&world, &renderer).pos_ned;
    let tree = world
        .trees
        .iter()
        .min_by(|a, b| (a.north_m - p.x).hypot(a.east_m - p.y).total_cmp(&(b.north_m - p.x).hypot(b.east_m - p.y)))
        .unwrap();
    // 0.05 m from the trunk's axis, 2 m above the ground: the surface distance is negative.
    let (n, e) = (tree.north_m + 0.05, tree.east_m);
    let z = -(world.ground_height_m(n, e) + 2.0);
    let state = VehicleState::at_rest(Vector3::new(n, e, z), 0.3);
    // takeover 0 (label_with asserts that no frame is the expert's).
    let rows = label_with(&world, &renderer, &state, 3, "inside_no_takeover", SearchRule::Human, None);
    assert_eq!(rows.len(), 3);
    // takeover 0.5 m: the expert flies.
    let s = settings();
    let map = Arc::new(ExpertPilot::route_map(&world, &s));
    let dir = tmp("inside_takeover");
    let opts = shadow_opts(&dir, "inside_takeover", 0.5, SearchRule::Human, FrameSource::Render);
    let mut rec = ShadowRecorder::new(opts, map).unwrap();
    let cam = CameraConfig::default();
    let mut rgb = vec![0u8; cam.frame_len()];
    renderer.render(&state.pos_ned, &state.att, Task::Stationary, 10.0, &mut rgb);
    let frame = FrameImage { rgb: &rgb, jpeg: &[], width: cam.width_px, height: cam.height_px };
    let exec = rec.on_frame(&world, &renderer, Task::Stationary, 10.0, &state, &frame, 1).unwrap();
    assert!(exec.is_some(), "takeover 0.5 m: the expert flies inside an obstacle's radius");
}

/// With `FrameSource::Served` the episode keeps the bytes it is given as the frame (`.jpg`),
/// and a frame the camera did not serve is a clear error, not a silent gap or a re-encoding.
#[test]
fn served_frames_are_kept_byte_for_byte_and_a_missing_one_is_refused() {
    let world = Arc::new(World::generate(7));
    let renderer = Renderer::new(world.clone(), CameraConfig::default());
    let state = approach_state(&world, &renderer);
    let s = settings();
    let map = Arc::new(ExpertPilot::route_map(&world, &s));
    let dir = tmp("served_frames");
    let opts = shadow_opts(&dir, "served_frames", 0.0, SearchRule::Human, FrameSource::Served);
    let mut rec = ShadowRecorder::new(opts, map).unwrap();
    let cam = CameraConfig::default();
    let rgb = vec![0u8; cam.frame_len()];
    let jpeg = b"\xff\xd8 not really a jpeg, kept as given \xff\xd9".to_vec();
    let frame = FrameImage { rgb: &rgb, jpeg: &jpeg, width: cam.width_px, height: cam.height_px };
    rec.on_frame(&world, &renderer, Task::Stationary, 10.0, &state, &frame, 1).unwrap();
    let none = FrameImage { jpeg: &[], ..frame };
    let err = rec.on_frame(&world, &renderer, Task::Stationary, 10.1, &state, &none, 1).unwrap_err();
    assert!(err.to_string().contains("served no JPEG"), "{err}");
    let ep = rec.finish(None, 10.2, serde_json::json!({})).unwrap();
    assert_eq!(ep.frames, 1);
    let rows = read_log(&dir.join("stationary_l0/fly0/log.csv")).unwrap();
    assert_eq!(rows.len(), 1);
    let log = std::fs::read_to_string(dir.join("stationary_l0/fly0/log.csv")).unwrap();
    let rel = log.lines().nth(1).unwrap().split(',').next().unwrap().to_string();
    assert_eq!(rel, "rgb/rgb_0.jpg");
    assert_eq!(std::fs::read(dir.join("stationary_l0/fly0").join(&rel)).unwrap(), jpeg);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("stationary_l0/fly0/meta.json")).unwrap()).unwrap();
    assert_eq!(meta["collection"]["frames"], "served");
}
