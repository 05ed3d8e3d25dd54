//! The expert demonstrator flying the SITL world through the real flight stack (no rendering):
//! success from several training starts, target fixation in the final approach, motion-leading
//! gaze ahead of the yaw, and the zero-yaw share.

use std::sync::Arc;

use gril_sim::episode::{Episode, EpisodeConfig};
use gril_sim::expert::{fly_expert, ExpertPilot, ExpertSettings, GazePattern, Phase};
use gril_sim::render::{CameraConfig, Renderer};
use gril_sim::world::{Outcome, Task, World};

struct Frame {
    phase: Phase,
    pattern: GazePattern,
    in_saccade: bool,
    blink: bool,
    gaze: [f64; 2],
    truck_top: Option<[f64; 2]>,
    yaw: f64,
}

#[test]
fn expert_flies_to_the_truck_with_human_like_gaze() {
    let world = Arc::new(World::generate(0));
    let renderer = Renderer::new(world.clone(), CameraConfig::default());
    let settings = ExpertSettings::default();
    let map = Arc::new(ExpertPilot::route_map(&world, &settings));
    let starts = [0usize, 4, 8, 12, 16, 20];
    let mut reached = 0;
    let mut episodes: Vec<Vec<Frame>> = Vec::new();
    for (k, &si) in starts.iter().enumerate() {
        let start = world.train_starts()[si];
        let heading = (k as f64 * 1.9).rem_euclid(std::f64::consts::TAU);
        let mut ep = Episode::new(
            world.clone(),
            Task::Stationary,
            &start,
            heading,
            EpisodeConfig::default(),
        );
        let mut pilot =
            ExpertPilot::new(settings.clone(), 100 + k as u64).with_route_map(map.clone());
        let mut frames = Vec::new();
        let run = fly_expert(&mut ep, &mut pilot, &renderer, |r| -> Result<(), ()> {
            let p = &r.tick.percept.perception;
            frames.push(Frame {
                phase: r.tick.decision.phase,
                pattern: r.tick.gaze.pattern,
                in_saccade: r.tick.gaze.in_saccade,
                blink: r.tick.gaze.blink,
                gaze: r.tick.gaze.xy,
                truck_top: if p.truck_visible {
                    p.truck_top_xy
                } else {
                    None
                },
                yaw: r.tick.sticks.yaw_rate,
            });
            Ok(())
        })
        .unwrap();
        eprintln!(
            "start {si}: {} at {:.1} s, {} frames, path {:.0} m",
            run.outcome, run.t_s, run.frames, run.path_length_m
        );
        // The flight really went through the flight stack: it is armed in GUIDED_NOGPS.
        assert_eq!(ep.flight_stack().mode(), gril_sim::fc::mode::GUIDED_NOGPS);
        reached += (run.outcome == Outcome::Reached) as usize;
        episodes.push(frames);
    }
    let all: Vec<&Frame> = episodes.iter().flatten().collect();
    let zero = all.iter().filter(|f| f.yaw == 0.0).count();
    let zero_share = zero as f64 / all.len() as f64;
    eprintln!(
        "expert: reached {reached}/{}; zero-yaw share {zero_share:.3} of {} frames",
        starts.len(),
        all.len()
    );
    assert_eq!(
        reached,
        starts.len(),
        "the expert reaches the truck from every tested start"
    );
    assert!(
        zero_share > 0.3,
        "most steps fly straight (zero yaw): {zero_share:.3}"
    );

    // Target fixation: in the final approach with the truck in view, gaze is on the truck's top
    // (within 4 degrees: landing error + drift + 1 degree tracker noise) in most frames.
    let fin: Vec<&&Frame> = all
        .iter()
        .filter(|f| f.phase == Phase::Final && f.truck_top.is_some() && !f.blink)
        .collect();
    let on = fin
        .iter()
        .filter(|f| {
            let t = f.truck_top.unwrap_or([9.0, 9.0]);
            ((f.gaze[0] - t[0]).powi(2) + (f.gaze[1] - t[1]).powi(2)).sqrt() < 4.0 / 90.0
        })
        .count();
    let share = on as f64 / fin.len().max(1) as f64;
    eprintln!(
        "final approach: gaze on the truck in {on}/{} frames ({share:.2})",
        fin.len()
    );
    assert!(
        fin.len() > 30,
        "enough final-approach frames ({})",
        fin.len()
    );
    assert!(share > 0.7, "target fixation share {share:.2}");

    // Motion leading: a leading fixation's side matches the next yaw the pilot makes (the first
    // non-zero yaw stick within the following second).
    let (mut agree, mut total) = (0, 0);
    for frames in &episodes {
        for (i, f) in frames.iter().enumerate() {
            if f.pattern != GazePattern::MotionLeading || f.in_saccade || f.blink {
                continue;
            }
            let Some(next) = frames[i..frames.len().min(i + 15)]
                .iter()
                .map(|g| g.yaw)
                .find(|&y| y != 0.0)
            else {
                continue;
            };
            total += 1;
            agree += ((f.gaze[0] - 0.5).signum() == next.signum()) as usize;
        }
    }
    let share = agree as f64 / total.max(1) as f64;
    eprintln!(
        "motion leading: side matches the upcoming yaw in {agree}/{total} frames ({share:.2})"
    );
    assert!(total > 30, "enough motion-leading frames ({total})");
    assert!(share > 0.8, "motion-leading sign agreement {share:.2}");
}
