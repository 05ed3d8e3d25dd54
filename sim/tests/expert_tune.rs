//! Temporary tuning harness (direct vehicle, no flight stack) — replaced by expert_flight.rs.
use gril_sim::expert::pilot::{ExpertPilot, ExpertSettings, VehicleView, CAMERA_HZ};
use gril_sim::render::{CameraConfig, Renderer};
use gril_sim::vehicle::{AttitudeTarget, QuadParams, Quadrotor, VerticalCommand};
use gril_sim::world::{Task, World};
use std::sync::Arc;

#[test]
#[ignore]
fn tune() {
    let world = Arc::new(World::generate(1));
    let renderer = Renderer::new(world.clone(), CameraConfig::default());
    let n_eps: usize = std::env::var("EPS").ok().and_then(|s| s.parse().ok()).unwrap_or(24);
    let verbose = std::env::var("VERBOSE").is_ok();
    let tv: f64 = std::env::var("TV").ok().and_then(|s| s.parse().ok()).unwrap_or(1e9);
    let mut ok = 0;
    let mut zero_yaw = 0usize;
    let mut frames = 0usize;
    let only: Option<usize> = std::env::var("EP").ok().and_then(|s| s.parse().ok());
    for ep in 0..n_eps {
        if only.is_some_and(|o| o != ep) { continue; }
        let start = world.train_starts()[ep % 24];
        let heading = (ep as f64 * 2.399963).rem_euclid(std::f64::consts::TAU);
        let pos0 = world.start_pose_ned(&start);
        let mut quad = Quadrotor::new(QuadParams::default(), pos0, heading).unwrap();
        let mut pilot = ExpertPilot::new(ExpertSettings::default(), ep as u64);
        let mut t = 0.0;
        let mut k = 0u64;
        let mut n = 0u64;
        let mut airborne = false;
        let mut target = AttitudeTarget::level(heading, VerticalCommand::GroundIdle);
        let outcome;
        loop {
            let next_frame = ((k as f64) * 400.0 / CAMERA_HZ).ceil() as u64;
            if n == next_frame {
                let s = quad.state;
                let tick = pilot.tick(&world, &renderer, Task::Stationary, t, &VehicleView { pos_ned: s.pos_ned, vel_ned: s.vel_ned, att: s.att, landed: s.landed });
                let sp = tick.setpoint;
                let c = (sp.thrust - 0.5) * 2.0;
                let climb = if c >= 0.0 { c * 2.5 } else { c * 1.5 };
                target = AttitudeTarget { roll_rad: sp.roll_rad, pitch_rad: sp.pitch_rad, yaw_rad: sp.yaw_target_rad, yaw_rate_rads: sp.yaw_rate_rads, body_rates_rads: None, vertical: VerticalCommand::ClimbRate { climb_mps: climb } };
                frames += 1;
                zero_yaw += (tick.sticks.yaw_rate == 0.0) as usize;
                if verbose && (k % 5 == 0 || t > tv) {
                    let p = &tick.percept.perception;
                    for o in p.obstacles.iter().filter(|o| o.dist_m < 5.0) { eprintln!("    obs {} ahead {:.1} lat {:.1} r {:.2} dist {:.2}", o.id, o.ahead_m, o.lateral_m, o.radius_m, o.dist_m); }
                    eprintln!("t={t:5.1} ph={:?} agl={:4.1} v={:4.1} vis={} dist={:5.1} brg={:6.1} st=[{:5.2} {:5.2} {:5.2} {:5.2}] gaze=({:.2},{:.2}) {:?} clear0={:.1}", tick.decision.phase, p.agl_m, p.v_forward_mps, p.truck_visible, p.truck_dist_m, p.truck_bearing_rel_rad.to_degrees(), tick.sticks.roll, tick.sticks.pitch, tick.sticks.yaw_rate, tick.sticks.throttle, tick.gaze.xy[0], tick.gaze.xy[1], tick.gaze.pattern, gril_sim::expert::brain::clearance_at(&p.fan, 0.0).unwrap_or(-1.0));
                }
                k += 1;
            }
            let g = world.ground_height_m(quad.state.pos_ned.x, quad.state.pos_ned.y);
            quad.step(1.0 / 400.0, &target, g);
            n += 1;
            t = n as f64 / 400.0;
            if quad.state.height_above_m(g) > 1.0 { airborne = true; }
            if let Some(o) = world.classify(&quad.state.pos_ned, Task::Stationary, t, !airborne) {
                outcome = o;
                break;
            }
        }
        if verbose {
            let p = quad.state.pos_ned;
            let g = world.ground_height_m(p.x, p.y);
            eprintln!("end pos {:.1} {:.1} agl {:.2} vel {:?}", p.x, p.y, -p.z - g, quad.state.vel_ned);
            for o in world.obstacles_near(&p, 3.0) {
                if let gril_sim::world::HitKind::Tree = o.kind {
                    let t = &world.trees[o.index];
                    eprintln!("  tree {} d {:.2} trunk r {:.2} h {:.1} canopy {:?} bottom agl {:.2} top {:.1} r {:.2}", o.index, (t.north_m - p.x).hypot(t.east_m - p.y), t.trunk_radius_m, t.trunk_height_m, t.kind, t.canopy_bottom_m - g, t.canopy_top_m - g, t.canopy_radius_m);
                } else { eprintln!("  rock {:?}", o); }
            }
        }
        let success = outcome == gril_sim::world::Outcome::Reached;
        ok += success as usize;
        eprintln!("ep {ep} start {} heading {:.0} -> {outcome} at {t:.1}s", start.index, heading.to_degrees());
    }
    eprintln!("success {ok}/{n_eps}, zero-yaw share {:.3}, frames {frames}", zero_yaw as f64 / frames as f64);
}

#[test]
#[ignore]
fn views() {
    let world = Arc::new(World::generate(1));
    let renderer = Renderer::new(world.clone(), CameraConfig::default());
    for (i, agl) in [(15usize, 3.0), (15, 2.0), (16, 3.0), (3, 3.0)] {
        let s = world.train_starts()[i];
        let mut p = world.start_pose_ned(&s);
        p.z -= agl;
        let t = world.truck_pose(Task::Stationary, 0.0).center_ned;
        let yaw = (t.y - p.y).atan2(t.x - p.x);
        let att = nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
        let img = renderer.render_image(&p, &att, Task::Stationary, 0.0);
        img.save(format!("/tmp/view_{i}_{agl}.png")).unwrap();
        let sight = gril_sim::expert::perception::sight_truck(&world, &renderer, Task::Stationary, 0.0, &p, &att);
        eprintln!("start {i} agl {agl}: dist {:.1} sight {:?}", (t - p).norm(), sight);
    }
}

#[test]
#[ignore]
fn visibility() {
    let world = Arc::new(World::generate(1));
    let renderer = Renderer::new(world.clone(), CameraConfig::default());
    for agl in [1.2, 1.5, 2.0, 2.5, 3.0, 4.0] {
        let mut vis = 0;
        for s in world.train_starts() {
            let mut p = world.start_pose_ned(s);
            p.z -= agl;
            let t = world.truck_pose(Task::Stationary, 0.0).center_ned;
            let yaw = (t.y - p.y).atan2(t.x - p.x);
            let att = nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
            vis += gril_sim::expert::perception::sight_truck(&world, &renderer, Task::Stationary, 0.0, &p, &att).visible as usize;
        }
        let low = world.trees.iter().filter(|t| t.canopy_bottom_m - t.base_height_m < agl + 0.5).count();
        eprintln!("agl {agl}: visible from {vis}/24 starts; trees with canopy bottom below agl+0.5: {low}/{}", world.trees.len());
    }
}
