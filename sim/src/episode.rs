//! One episode in process: the flight stack at a start point, stepped at [`PHYSICS_HZ`], with the
//! world's outcome rules (reached, collision, timeout) checked after every physics step. Shared by
//! the demonstration writer (the expert flies it) and the SITL server (a pilot over MAVLink does).

use std::sync::Arc;

use mavlink::dialects::ardupilotmega::{MavMessage, MavSeverity};
use mavlink::MavHeader;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::fc::{mode, FlightStack};
use crate::vehicle::{Terrain, VehicleState, PHYSICS_HZ};
use crate::world::{HitKind, Outcome, StartPoint, Task, World};

impl Terrain for World {
    fn ground_height_m(&self, north_m: f64, east_m: f64) -> f64 {
        World::ground_height_m(self, north_m, east_m)
    }
}

/// Episode rules.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct EpisodeConfig {
    /// Time limit, s (default 60, the paper's).
    pub max_time_s: f64,
    /// Success: 3-D distance from the truck's centre below this, m (default 5).
    pub reach_radius_m: f64,
    /// Radius of the vehicle's collision sphere, m (default 0.3, the world's vehicle radius).
    pub collision_radius_m: f64,
    /// Ground contact is ignored until the vehicle has first climbed this high above the ground
    /// (take-off from the start pad, and sitting armed or disarmed before it), m (default 1).
    pub takeoff_clear_agl_m: f64,
    /// Ground contact in LAND mode (a controlled landing) is not a collision (default true).
    pub land_mode_ground_ok: bool,
    /// Ground contact slower than this (m/s, descending) is a touchdown, not a collision, in any
    /// mode (default 0: off). For an external flight controller whose mode the episode does not
    /// see (ArduPilot SITL through the JSON backend), in place of `land_mode_ground_ok`.
    pub touchdown_ok_mps: f64,
    /// MAVLink system id of the vehicle (default 1).
    pub sysid: u8,
    /// Trajectory sampling rate, Hz (default 10).
    pub trajectory_hz: f64,
}

impl Default for EpisodeConfig {
    fn default() -> Self {
        EpisodeConfig {
            max_time_s: 60.0,
            reach_radius_m: 5.0,
            collision_radius_m: 0.3,
            takeoff_clear_agl_m: 1.0,
            land_mode_ground_ok: true,
            touchdown_ok_mps: 0.0,
            sysid: 1,
            trajectory_hz: 10.0,
        }
    }
}

/// One trajectory sample.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrajectorySample {
    /// Time, s.
    pub t_s: f64,
    /// Vehicle position, NED m.
    pub pos_ned: [f64; 3],
    /// Vehicle yaw, rad.
    pub yaw_rad: f64,
    /// Truck centre, NED m.
    pub truck_ned: [f64; 3],
}

/// A running episode.
pub struct Episode {
    world: Arc<World>,
    task: Task,
    start: StartPoint,
    heading_rad: f64,
    cfg: EpisodeConfig,
    fc: FlightStack,
    steps: u64,
    /// Step rate, Hz: [`PHYSICS_HZ`], or the external flight controller's frame rate.
    step_hz: f64,
    traj_every: u64,
    outcome: Option<Outcome>,
    airborne: bool,
    trajectory: Vec<TrajectorySample>,
    path_length_m: f64,
    min_truck_dist_m: f64,
}

impl Episode {
    /// A new episode: the flight stack disarmed on the ground at `start`, heading `heading_rad`.
    pub fn new(
        world: Arc<World>,
        task: Task,
        start: &StartPoint,
        heading_rad: f64,
        cfg: EpisodeConfig,
    ) -> Self {
        let pos = world.start_pose_ned(start);
        let ground = world.ground_height_m(pos.x, pos.y);
        let fc = FlightStack::new(cfg.sysid, pos, heading_rad, ground);
        let hz = if cfg.trajectory_hz.is_finite() && cfg.trajectory_hz > 0.0 {
            cfg.trajectory_hz
        } else {
            10.0
        };
        let traj_every = ((PHYSICS_HZ / hz).round() as u64).max(1);
        let mut ep = Episode {
            world,
            task,
            start: *start,
            heading_rad,
            cfg,
            fc,
            steps: 0,
            step_hz: PHYSICS_HZ,
            traj_every,
            outcome: None,
            airborne: false,
            trajectory: Vec::new(),
            path_length_m: 0.0,
            min_truck_dist_m: f64::INFINITY,
        };
        ep.sample();
        ep
    }

    fn sample(&mut self) {
        let t = self.t_s();
        let s = self.fc.state();
        let truck = self.world.truck_pose(self.task, t).center_ned;
        self.min_truck_dist_m = self.min_truck_dist_m.min((s.pos_ned - truck).norm());
        if self.steps.is_multiple_of(self.traj_every) {
            let (_, _, yaw) = s.att.euler_angles();
            self.trajectory.push(TrajectorySample {
                t_s: t,
                pos_ned: [s.pos_ned.x, s.pos_ned.y, s.pos_ned.z],
                yaw_rad: yaw,
                truck_ned: [truck.x, truck.y, truck.z],
            });
        }
    }

    /// Simulated time since the start, s (physics steps / the step rate, [`PHYSICS_HZ`] unless
    /// [`Episode::set_step_hz`] changed it).
    pub fn t_s(&self) -> f64 {
        self.steps as f64 / self.step_hz
    }

    /// Steps at `hz` instead of [`PHYSICS_HZ`] (an external flight controller's frame rate,
    /// e.g. ArduPilot SITL's 1200 Hz, one step per frame). Only before the first step; returns
    /// whether it was applied (`hz` in 50..=20000).
    pub fn set_step_hz(&mut self, hz: f64) -> bool {
        if self.steps != 0 || !(50.0..=20_000.0).contains(&hz) {
            return false;
        }
        let traj_hz = PHYSICS_HZ / self.traj_every as f64;
        self.step_hz = hz;
        self.traj_every = ((hz / traj_hz).round() as u64).max(1);
        true
    }

    /// Physics steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The world.
    pub fn world(&self) -> &Arc<World> {
        &self.world
    }

    /// The task.
    pub fn task(&self) -> Task {
        self.task
    }

    /// The start point.
    pub fn start(&self) -> &StartPoint {
        &self.start
    }

    /// The initial heading, rad.
    pub fn heading_rad(&self) -> f64 {
        self.heading_rad
    }

    /// The rules.
    pub fn config(&self) -> &EpisodeConfig {
        &self.cfg
    }

    /// Vehicle state.
    pub fn state(&self) -> &VehicleState {
        self.fc.state()
    }

    /// How the episode ended, once it has.
    pub fn outcome(&self) -> Option<Outcome> {
        self.outcome
    }

    /// Whether the vehicle has left the start pad (climbed above `takeoff_clear_agl_m`).
    pub fn airborne(&self) -> bool {
        self.airborne
    }

    /// Trajectory samples at `trajectory_hz` (plus the final state once the episode ends).
    pub fn trajectory(&self) -> &[TrajectorySample] {
        &self.trajectory
    }

    /// Horizontal path length flown so far, m.
    pub fn path_length_m(&self) -> f64 {
        self.path_length_m
    }

    /// Smallest 3-D distance to the truck's centre so far, m.
    pub fn min_truck_dist_m(&self) -> f64 {
        self.min_truck_dist_m
    }

    /// The flight stack.
    pub fn flight_stack(&self) -> &FlightStack {
        &self.fc
    }

    /// The flight stack, mutable (parameters, faults).
    pub fn flight_stack_mut(&mut self) -> &mut FlightStack {
        &mut self.fc
    }

    /// Hands a received MAVLink message to the flight stack at the current time.
    pub fn handle(&mut self, header: &MavHeader, msg: &MavMessage) {
        let t = self.t_s();
        self.fc.handle(header, msg, t);
    }

    /// Everything the flight stack has queued for sending.
    pub fn drain_outgoing(&mut self) -> Vec<MavMessage> {
        self.fc.drain_outgoing()
    }

    /// One physics step (1 / [`PHYSICS_HZ`] s), then the outcome rules. Does nothing once the
    /// episode has ended; returns the outcome when there is one.
    pub fn step_physics(&mut self) -> Option<Outcome> {
        self.step_with(None)
    }

    /// One step (1 / the step rate) with the motors commanded by an external flight controller
    /// (normalized thrust 0..1, ArduPilot motor order; [`FlightStack::step_external`]), then the
    /// outcome rules, as [`Episode::step_physics`].
    pub fn step_motors(&mut self, motor_cmd: &[f64; 4]) -> Option<Outcome> {
        self.step_with(Some(motor_cmd))
    }

    fn step_with(&mut self, motor_cmd: Option<&[f64; 4]>) -> Option<Outcome> {
        if self.outcome.is_some() {
            return self.outcome;
        }
        let p0 = self.fc.state().pos_ned;
        self.steps += 1;
        let t = self.t_s();
        match motor_cmd {
            Some(m) => self.fc.step_external(m, &*self.world, t, 1.0 / self.step_hz),
            None => self.fc.step(1.0 / PHYSICS_HZ, &*self.world, t),
        }
        let p = self.fc.state().pos_ned;
        self.path_length_m += (p.x - p0.x).hypot(p.y - p0.y);
        let agl = -p.z - self.world.ground_height_m(p.x, p.y);
        if agl.is_finite() && agl > self.cfg.takeoff_clear_agl_m {
            self.airborne = true;
        }
        let outcome = self.check(&p, t);
        self.sample();
        if let Some(o) = outcome {
            self.finish(o);
        }
        outcome
    }

    fn check(&self, p: &Vector3<f64>, t: f64) -> Option<Outcome> {
        if !p.iter().all(|v| v.is_finite()) {
            return Some(Outcome::Collision(HitKind::Ground));
        }
        let descent_mps = self.fc.state().vel_ned.z;
        let ground_ok = !self.airborne
            || (self.cfg.land_mode_ground_ok && self.fc.mode() == mode::LAND)
            || (self.cfg.touchdown_ok_mps > 0.0 && descent_mps < self.cfg.touchdown_ok_mps);
        let r = self.cfg.collision_radius_m;
        let mut hit = self.world.collision(p, r, self.task, t);
        if hit == Some(HitKind::Ground) && ground_ok {
            // The sphere touches the ground, which is allowed here: test the obstacles with the
            // sphere just clear of the ground (it sits on the pad, which is kept free of them).
            let mut q = *p;
            q.z = q.z.min(-(self.world.ground_height_m(p.x, p.y) + r + 0.01));
            hit = self.world.collision(&q, r, self.task, t);
        }
        match hit {
            Some(k @ (HitKind::Tree | HitKind::Rock)) => return Some(Outcome::Collision(k)),
            Some(HitKind::Ground) if !ground_ok => {
                return Some(Outcome::Collision(HitKind::Ground))
            }
            _ => {}
        }
        if (p - self.world.truck_pose(self.task, t).center_ned).norm() < self.cfg.reach_radius_m {
            return Some(Outcome::Reached);
        }
        if hit == Some(HitKind::Truck) {
            return Some(Outcome::Collision(HitKind::Truck));
        }
        // Written so that a NaN time limit also ends the episode.
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(t < self.cfg.max_time_s) {
            return Some(Outcome::Timeout);
        }
        None
    }

    /// Ends the episode now with `o`, unless it has ended already (a fault injection: the JSON
    /// backend's `crash_after_s` makes a wreck without a tree, so the crash branch of a real
    /// firmware's flight can be tested on purpose).
    pub fn end_with(&mut self, o: Outcome) {
        if self.outcome.is_none() {
            self.finish(o);
        }
    }

    fn finish(&mut self, o: Outcome) {
        self.outcome = Some(o);
        let (sev, text) = match o {
            Outcome::Reached => (MavSeverity::MAV_SEVERITY_INFO, "Target reached".to_string()),
            Outcome::Collision(k) => (
                MavSeverity::MAV_SEVERITY_CRITICAL,
                format!("Collision: {k}"),
            ),
            Outcome::Timeout => (MavSeverity::MAV_SEVERITY_WARNING, "Timeout".to_string()),
        };
        self.fc.statustext(sev, &text);
        // Always keep the final state in the trajectory.
        if !self.steps.is_multiple_of(self.traj_every) {
            let t = self.t_s();
            let s = self.fc.state();
            let (_, _, yaw) = s.att.euler_angles();
            let truck = self.world.truck_pose(self.task, t).center_ned;
            self.trajectory.push(TrajectorySample {
                t_s: t,
                pos_ned: [s.pos_ned.x, s.pos_ned.y, s.pos_ned.z],
                yaw_rad: yaw,
                truck_ned: [truck.x, truck.y, truck.z],
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::{MavCmd, COMMAND_LONG_DATA};

    fn header() -> MavHeader {
        MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        }
    }

    fn world() -> Arc<World> {
        Arc::new(World::generate(1))
    }

    #[test]
    fn sitting_on_the_pad_is_no_collision_and_times_out() {
        let w = world();
        let start = w.train_starts()[0];
        let cfg = EpisodeConfig {
            max_time_s: 2.0,
            ..Default::default()
        };
        let mut ep = Episode::new(w, Task::Stationary, &start, 0.3, cfg);
        assert!(ep.state().landed);
        let mut out = None;
        for _ in 0..(3.0 * PHYSICS_HZ) as usize {
            out = ep.step_physics();
            if out.is_some() {
                break;
            }
        }
        assert_eq!(out, Some(Outcome::Timeout));
        assert!((ep.t_s() - 2.0).abs() < 1e-9);
        let texts: Vec<String> = ep
            .drain_outgoing()
            .into_iter()
            .filter_map(|m| match m {
                MavMessage::STATUSTEXT(s) => Some(s.text.to_str().unwrap_or_default().to_string()),
                _ => None,
            })
            .collect();
        assert!(texts.iter().any(|t| t == "Timeout"), "{texts:?}");
        // 10 Hz trajectory over 2 s: 21 samples (t = 0 .. 2).
        assert_eq!(ep.trajectory().len(), 21);
        // No more stepping after the end.
        assert_eq!(ep.step_physics(), Some(Outcome::Timeout));
        assert!((ep.t_s() - 2.0).abs() < 1e-9);
    }

    #[test]
    fn climbing_then_dropping_to_the_ground_is_a_ground_collision() {
        let w = world();
        let start = w.train_starts()[1];
        let mut ep = Episode::new(w, Task::Stationary, &start, 0.0, EpisodeConfig::default());
        for m in crate::expert::ExpertPilot::preflight_messages(1, 1) {
            ep.handle(&header(), &m);
        }
        assert_eq!(ep.flight_stack().mode(), mode::GUIDED_NOGPS);
        assert!(ep.flight_stack().armed());
        let sp = |thrust: f32| {
            MavMessage::SET_ATTITUDE_TARGET(
                mavlink::dialects::ardupilotmega::SET_ATTITUDE_TARGET_DATA {
                    q: [1.0, 0.0, 0.0, 0.0],
                    thrust,
                    target_system: 1,
                    target_component: 1,
                    type_mask: mavlink::dialects::ardupilotmega::AttitudeTargetTypemask::empty(),
                    ..mavlink::dialects::ardupilotmega::SET_ATTITUDE_TARGET_DATA::DEFAULT
                },
            )
        };
        // Climb at full rate for 3 s: clears 1 m, no outcome.
        for i in 0..(3.0 * PHYSICS_HZ) as usize {
            if i % 27 == 0 {
                ep.handle(&header(), &sp(1.0));
            }
            assert_eq!(ep.step_physics(), None);
        }
        assert!(
            ep.airborne(),
            "reject {:?} mode {} armed {} agl {}",
            ep.flight_stack().last_setpoint_reject(),
            ep.flight_stack().mode(),
            ep.flight_stack().armed(),
            -ep.state().pos_ned.z
                - ep.world()
                    .ground_height_m(ep.state().pos_ned.x, ep.state().pos_ned.y)
        );
        // Cut to full descent rate: the ground is now a collision.
        let mut out = None;
        for i in 0..(6.0 * PHYSICS_HZ) as usize {
            if i % 27 == 0 {
                ep.handle(&header(), &sp(0.0));
            }
            out = ep.step_physics();
            if out.is_some() {
                break;
            }
        }
        assert_eq!(out, Some(Outcome::Collision(HitKind::Ground)));
        // The same descent in LAND mode is a landing, not a collision.
        let w = world();
        let mut ep = Episode::new(
            w,
            Task::Stationary,
            &start,
            0.0,
            EpisodeConfig {
                max_time_s: 12.0,
                ..Default::default()
            },
        );
        for m in crate::expert::ExpertPilot::preflight_messages(1, 1) {
            ep.handle(&header(), &m);
        }
        for i in 0..(3.0 * PHYSICS_HZ) as usize {
            if i % 27 == 0 {
                ep.handle(&header(), &sp(1.0));
            }
            ep.step_physics();
        }
        assert!(ep.airborne());
        let land = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: 1.0,
            param2: mode::LAND as f32,
            command: MavCmd::MAV_CMD_DO_SET_MODE,
            target_system: 1,
            target_component: 1,
            ..COMMAND_LONG_DATA::DEFAULT
        });
        ep.handle(&header(), &land);
        assert_eq!(ep.flight_stack().mode(), mode::LAND);
        let mut out = None;
        for _ in 0..(12.0 * PHYSICS_HZ) as usize {
            out = ep.step_physics();
            if out.is_some() {
                break;
            }
        }
        assert_eq!(out, Some(Outcome::Timeout));
    }
}
