//! The expert flying an [`Episode`]: GUIDED_NOGPS and arm through COMMAND_LONG, then one
//! SET_ATTITUDE_TARGET per camera frame, everything through the flight stack's MAVLink input.

use mavlink::MavHeader;

use super::pilot::{ExpertPilot, ExpertTick, VehicleView, CAMERA_HZ, EXPERT_COMPID, EXPERT_SYSID};
use crate::episode::{Episode, TrajectorySample};
use crate::fc::{FlightStack, COMPONENT_ID};
use crate::render::Renderer;
use crate::vehicle::{VehicleState, PHYSICS_HZ};
use crate::world::Outcome;

/// One camera frame of an expert episode, as handed to the frame callback.
pub struct FrameRecord<'a> {
    /// Frame index from 0.
    pub index: usize,
    /// Frame (capture) time, s.
    pub t_s: f64,
    /// What the expert saw and did.
    pub tick: &'a ExpertTick,
    /// Vehicle state at the frame.
    pub state: &'a VehicleState,
}

/// Summary of an expert episode.
#[derive(Clone, Debug)]
pub struct ExpertRun {
    /// How it ended.
    pub outcome: Outcome,
    /// End time, s.
    pub t_s: f64,
    /// Camera frames (= actions) recorded.
    pub frames: usize,
    /// Frames whose yaw stick was exactly zero.
    pub zero_yaw_frames: usize,
    /// Frames with the truck visible.
    pub visible_frames: usize,
    /// Horizontal path length, m.
    pub path_length_m: f64,
    /// Closest 3-D approach to the truck's centre, m.
    pub min_truck_dist_m: f64,
    /// Trajectory samples.
    pub trajectory: Vec<TrajectorySample>,
}

/// Physics step index of camera frame `k` (frames at k / CAMERA_HZ, rounded up to a step).
pub fn frame_step(k: u64) -> u64 {
    let ph = PHYSICS_HZ.round() as u64;
    let cam = CAMERA_HZ.round() as u64;
    (k * ph).div_ceil(cam)
}

/// Flies `episode` with `pilot` to its end, calling `on_frame` at every camera frame (before the
/// frame's setpoint takes effect). An error from the callback stops the flight and is returned.
pub fn fly_expert<E>(
    episode: &mut Episode,
    pilot: &mut ExpertPilot,
    renderer: &Renderer,
    mut on_frame: impl FnMut(&FrameRecord) -> Result<(), E>,
) -> Result<ExpertRun, E> {
    let sysid = episode.flight_stack().sysid();
    let mut seq: u8 = 0;
    let mut header = || {
        seq = seq.wrapping_add(1);
        MavHeader {
            system_id: EXPERT_SYSID as u32,
            component_id: EXPERT_COMPID,
            sequence: seq,
        }
    };
    for m in ExpertPilot::preflight_messages(sysid, COMPONENT_ID) {
        episode.handle(&header(), &m);
    }
    let world = episode.world().clone();
    let task = episode.task();
    let mut k: u64 = 0;
    let mut zero_yaw = 0usize;
    let mut visible = 0usize;
    let outcome = loop {
        if episode.steps() == frame_step(k) {
            let t = episode.t_s();
            let s = *episode.state();
            let view = VehicleView {
                pos_ned: s.pos_ned,
                vel_ned: s.vel_ned,
                att: s.att,
                landed: s.landed,
            };
            let tick = pilot.tick(&world, renderer, task, t, &view);
            let msg = tick
                .setpoint
                .to_mavlink(FlightStack::time_boot_ms(t), sysid, COMPONENT_ID);
            episode.handle(&header(), &msg);
            zero_yaw += (tick.sticks.yaw_rate == 0.0) as usize;
            visible += tick.percept.perception.truck_visible as usize;
            on_frame(&FrameRecord {
                index: k as usize,
                t_s: t,
                tick: &tick,
                state: &s,
            })?;
            k += 1;
        }
        let out = episode.step_physics();
        // Replies and telemetry are not needed in process; keep the queue short.
        let _ = episode.drain_outgoing();
        if let Some(o) = out {
            break o;
        }
    };
    Ok(ExpertRun {
        outcome,
        t_s: episode.t_s(),
        frames: k as usize,
        zero_yaw_frames: zero_yaw,
        visible_frames: visible,
        path_length_m: episode.path_length_m(),
        min_truck_dist_m: episode.min_truck_dist_m(),
        trajectory: episode.trajectory().to_vec(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_fall_on_physics_steps_at_15_hz() {
        assert_eq!(frame_step(0), 0);
        assert_eq!(frame_step(1), 27); // 26.67 rounded up
        assert_eq!(frame_step(3), 80);
        assert_eq!(frame_step(15), 400);
        for k in 1..100 {
            let gap = frame_step(k) - frame_step(k - 1);
            assert!(gap == 26 || gap == 27);
        }
    }
}
