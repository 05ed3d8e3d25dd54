//! Development harness (ignored): the expert through the real flight stack over many episodes.
//! `EPS=240 WORLD=0 cargo test --release -p gril-sim --test expert_tune -- --ignored --nocapture`
use gril_sim::episode::{Episode, EpisodeConfig};
use gril_sim::expert::{fly_expert, ExpertPilot, ExpertSettings};
use gril_sim::render::{CameraConfig, Renderer};
use gril_sim::world::{Outcome, Task, World};
use std::sync::Arc;

fn env<T: std::str::FromStr>(k: &str, d: T) -> T {
    std::env::var(k)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(d)
}

#[test]
#[ignore]
fn tune() {
    let world = Arc::new(World::generate(env("WORLD", 0u64)));
    let renderer = Renderer::new(world.clone(), CameraConfig::default());
    let settings = ExpertSettings::default();
    let map = Arc::new(ExpertPilot::route_map(&world, &settings));
    let n_eps: usize = env("EPS", 48);
    let only: Option<usize> = std::env::var("EP").ok().and_then(|s| s.parse().ok());
    let tv: f64 = env("TV", 1e9);
    let (mut ok, mut zero, mut frames) = (0, 0, 0);
    let mut runs = 0;
    for ep in 0..n_eps {
        if only.is_some_and(|o| o != ep) {
            continue;
        }
        let start = world.train_starts()[ep % world.train_starts().len()];
        let heading = (ep as f64 * 2.399963).rem_euclid(std::f64::consts::TAU);
        let task: Task = std::env::var("TASK")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(Task::Stationary);
        let mut e = Episode::new(
            world.clone(),
            task,
            &start,
            heading,
            EpisodeConfig::default(),
        );
        let mut pilot = ExpertPilot::new(settings.clone(), ep as u64).with_route_map(map.clone());
        let run = fly_expert(&mut e, &mut pilot, &renderer, |r| -> Result<(), ()> {
            if r.t_s > tv || (only.is_some() && r.index % 5 == 0) {
                let p = &r.tick.percept.perception;
                eprintln!("t={:5.1} {:?} agl={:4.1} v={:4.1} vis={} d={:5.1} brg={:6.1} st=[{:5.2} {:5.2} {:5.2} {:5.2}] gaze=({:.2},{:.2}) {:?}", r.t_s, r.tick.decision.phase, p.agl_m, p.v_forward_mps, p.truck_visible, p.truck_dist_m, p.truck_bearing_rel_rad.to_degrees(), r.tick.sticks.roll, r.tick.sticks.pitch, r.tick.sticks.yaw_rate, r.tick.sticks.throttle, r.tick.gaze.xy[0], r.tick.gaze.xy[1], r.tick.gaze.pattern);
            }
            Ok(())
        })
        .unwrap();
        runs += 1;
        ok += (run.outcome == Outcome::Reached) as usize;
        zero += run.zero_yaw_frames;
        frames += run.frames;
        if run.outcome != Outcome::Reached || only.is_some() {
            eprintln!(
                "ep {ep} start {} heading {:.0} -> {} at {:.1}s",
                start.index,
                heading.to_degrees(),
                run.outcome,
                run.t_s
            );
        }
    }
    eprintln!(
        "success {ok}/{runs}, zero-yaw share {:.3}, frames {frames}",
        zero as f64 / frames.max(1) as f64
    );
}

#[test]
#[ignore]
fn costs() {
    use std::time::Instant;
    let world = Arc::new(World::generate(0));
    let renderer = Renderer::new(world.clone(), CameraConfig::default());
    let s = world.train_starts()[3];
    let mut p = world.start_pose_ned(&s);
    p.z -= 2.0;
    let mut buf = vec![0u8; 224 * 224 * 3];
    let n = 100;
    let t0 = Instant::now();
    for i in 0..n {
        let att = nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, i as f64 * 0.05);
        renderer.render(&p, &att, Task::Stationary, 0.0, &mut buf);
    }
    let tr = t0.elapsed().as_secs_f64() / n as f64;
    let t0 = Instant::now();
    let mut bytes = 0;
    for _ in 0..n {
        bytes += gril_sim::dataset::encode_png(&buf, 224, 224).unwrap().len();
    }
    let te = t0.elapsed().as_secs_f64() / n as f64;
    let t0 = Instant::now();
    let settings = ExpertSettings::default();
    for i in 0..n {
        let att = nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, i as f64 * 0.05);
        let _ = gril_sim::expert::perception::perceive(
            &world,
            &renderer,
            &settings.perception,
            Task::Stationary,
            0.0,
            &p,
            &nalgebra::Vector3::zeros(),
            &att,
            false,
        );
    }
    let tp = t0.elapsed().as_secs_f64() / n as f64;
    eprintln!(
        "render {:.2} ms, png {:.2} ms ({} B), perceive {:.3} ms",
        tr * 1e3,
        te * 1e3,
        bytes / n,
        tp * 1e3
    );
}
