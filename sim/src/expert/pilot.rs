//! The expert pilot loop for one camera tick: perceive, decide, move the sticks, map them to a
//! setpoint, and say where the eyes are.

use mavlink::dialects::ardupilotmega::{MavCmd, MavMessage, COMMAND_LONG_DATA};
use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::brain::{Brain, Decision, ExpertConfig};
use super::gaze::{GazeConfig, GazeModel, GazeSample};
use super::perception::{gaze_scene, perceive, Percept, PerceptionConfig};
use super::route::{lookahead_point, RouteConfig, RouteMap};
use super::sticks::{AttitudeSetpoint, Hand, HandConfig, MappingConfig, SetpointMapper, Sticks};
use crate::render::Renderer;
use crate::world::{Task, World};
use std::sync::Arc;

/// Camera (and expert decision) rate, Hz: the demonstrations' frame rate.
pub const CAMERA_HZ: f64 = 15.0;

/// ArduCopter GUIDED_NOGPS custom mode number.
pub const MODE_GUIDED_NOGPS: u32 = 20;

/// MAVLink system id the expert's ground station uses.
pub const EXPERT_SYSID: u8 = 255;
/// MAVLink component id the expert's ground station uses (MAV_COMP_ID_MISSIONPLANNER).
pub const EXPERT_COMPID: u8 = 190;

/// Every setting of the expert demonstrator, recorded in each episode's `meta.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ExpertSettings {
    /// Decision behaviour.
    pub expert: ExpertConfig,
    /// The hand on the sticks.
    pub hand: HandConfig,
    /// Stick to setpoint mapping.
    pub mapping: MappingConfig,
    /// Gaze model.
    pub gaze: GazeConfig,
    /// Perception probes.
    pub perception: PerceptionConfig,
    /// Route through the forest.
    pub route: RouteConfig,
    /// Disturbances of the executed command (recovery data); the logged sticks stay the expert's.
    #[serde(default)]
    pub disturbance: DisturbanceConfig,
}

/// Disturbances injected into the *executed* command of a demonstration, never into its label.
///
/// A demonstrator that never errs shows a learner only the states on its own path, and a learned
/// policy that drifts off that path has seen nothing that brings it back (the compounding-error
/// problem of behaviour cloning; DART, Laskey et al. 2017). So, now and then, a burst of yaw (and a
/// little roll) stick is added to what the flight stack receives, as a gust or a slip of the thumb
/// would: the vehicle swings off its heading, and the frames that follow record how the expert
/// brings it back. The logged sticks are the expert's own (what it meant to do), not the sum.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DisturbanceConfig {
    /// Mean rate of bursts, per second of flight after `start_after_s` (default 0.12; 0 = none).
    pub rate_hz: f64,
    /// Burst duration range, s (default 0.5 to 1.2).
    pub duration_s: [f64; 2],
    /// Yaw stick added during a burst, magnitude range, random sign (default 0.25 to 0.55).
    pub yaw: [f64; 2],
    /// Roll stick added during a burst, magnitude range, random sign (default 0 to 0.2).
    pub roll: [f64; 2],
    /// No bursts before this time of the episode, s (take-off; default 4).
    pub start_after_s: f64,
}

impl Default for DisturbanceConfig {
    fn default() -> Self {
        DisturbanceConfig {
            rate_hz: 0.12,
            duration_s: [0.5, 1.2],
            yaw: [0.25, 0.55],
            roll: [0.0, 0.2],
            start_after_s: 4.0,
        }
    }
}

impl DisturbanceConfig {
    /// No disturbances (the clean expert, e.g. the evaluation's ceiling row).
    pub fn none() -> Self {
        DisturbanceConfig {
            rate_hz: 0.0,
            ..Default::default()
        }
    }
}

/// The burst generator: a Poisson process of bursts, each a constant stick offset.
#[derive(Clone, Debug)]
pub struct Disturbance {
    cfg: DisturbanceConfig,
    rng: ChaCha8Rng,
    /// (end time, offset) of the burst in progress.
    active: Option<(f64, Sticks)>,
}

impl Disturbance {
    /// A generator with its own random stream (so the expert's other choices do not depend on it).
    pub fn new(cfg: DisturbanceConfig, seed: u64) -> Self {
        Disturbance {
            cfg,
            rng: ChaCha8Rng::seed_from_u64(seed),
            active: None,
        }
    }

    /// The offset to add to the executed sticks at `t_s`, given `dt_s` since the last tick.
    pub fn offset(&mut self, t_s: f64, dt_s: f64) -> Sticks {
        if let Some((until, off)) = self.active {
            if t_s < until {
                return off;
            }
            self.active = None;
        }
        let rate = self.cfg.rate_hz.max(0.0);
        if rate == 0.0 || t_s < self.cfg.start_after_s || !(dt_s > 0.0) {
            return Sticks::default();
        }
        if self.rng.random::<f64>() >= 1.0 - (-rate * dt_s).exp() {
            return Sticks::default();
        }
        let draw = |rng: &mut ChaCha8Rng, r: [f64; 2]| {
            let (lo, hi) = (r[0].min(r[1]), r[0].max(r[1]));
            let m = lo + (hi - lo) * rng.random::<f64>();
            if rng.random::<bool>() {
                m
            } else {
                -m
            }
        };
        let d = self.cfg.duration_s;
        let dur = d[0].min(d[1]) + (d[0] - d[1]).abs() * self.rng.random::<f64>();
        let off = Sticks {
            yaw_rate: draw(&mut self.rng, self.cfg.yaw),
            roll: draw(&mut self.rng, self.cfg.roll),
            ..Default::default()
        };
        self.active = Some((t_s + dur, off));
        off
    }
}

impl ExpertSettings {
    /// These settings with the expert's and the gaze model's fields of view set to `camera`'s
    /// (horizontal from the camera, vertical from its aspect ratio).
    pub fn for_camera(&self, camera: &crate::render::CameraConfig) -> ExpertSettings {
        let mut s = self.clone();
        s.expert.hfov_deg = camera.hfov_deg;
        s.gaze.hfov_deg = camera.hfov_deg;
        s.gaze.vfov_deg = 2.0
            * ((camera.hfov_deg.to_radians() * 0.5).tan() * camera.height_px as f64
                / camera.width_px as f64)
                .atan()
                .to_degrees();
        s
    }
}

/// The vehicle state the expert reads (from telemetry / the simulator).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VehicleView {
    /// Position, NED m.
    pub pos_ned: Vector3<f64>,
    /// Velocity, NED m/s.
    pub vel_ned: Vector3<f64>,
    /// Attitude body -> NED.
    pub att: UnitQuaternion<f64>,
    /// On the ground.
    pub landed: bool,
}

/// Everything the expert produced at one tick.
#[derive(Clone, Debug)]
pub struct ExpertTick {
    /// The stick command applied at this frame (after the hand).
    pub sticks: Sticks,
    /// The setpoint sent to the flight stack: what the sticks plus any disturbance map to.
    pub setpoint: AttitudeSetpoint,
    /// The disturbance added to the sticks for this tick's setpoint (zero when none).
    pub disturbance: Sticks,
    /// The decision (intent, phase).
    pub decision: Decision,
    /// The gaze sample for this frame.
    pub gaze: GazeSample,
    /// What was perceived.
    pub percept: Percept,
}

/// The expert demonstrator flying one episode.
#[derive(Clone, Debug)]
pub struct ExpertPilot {
    settings: ExpertSettings,
    brain: Brain,
    hand: Hand,
    mapper: SetpointMapper,
    gaze: GazeModel,
    rng: ChaCha8Rng,
    last_t_s: Option<f64>,
    route_map: Option<Arc<RouteMap>>,
    route: Option<Vec<(f64, f64)>>,
    next_plan_s: f64,
    disturbance: Disturbance,
}

impl ExpertPilot {
    /// A pilot for one episode; `seed` drives every random choice (hand tremor, search, gaze).
    pub fn new(settings: ExpertSettings, seed: u64) -> Self {
        let dt = 1.0 / CAMERA_HZ;
        ExpertPilot {
            brain: Brain::new(settings.expert.clone()),
            hand: Hand::new(settings.hand, dt),
            mapper: SetpointMapper::new(settings.mapping),
            gaze: GazeModel::new(
                settings.gaze.clone(),
                seed.wrapping_add(0x9e37_79b9_7f4a_7c15),
            ),
            rng: ChaCha8Rng::seed_from_u64(seed),
            disturbance: Disturbance::new(settings.disturbance, seed ^ 0xd157_0b0a_5eed_0001),
            settings,
            last_t_s: None,
            route_map: None,
            route: None,
            next_plan_s: 0.0,
        }
    }

    /// Lets the pilot thread through the forest along routes on `map` (build it once per world
    /// with [`ExpertPilot::route_map`] and share it between episodes).
    pub fn with_route_map(mut self, map: Arc<RouteMap>) -> Self {
        self.route_map = Some(map);
        self
    }

    /// The route map for `world` at these settings' cruise height.
    pub fn route_map(world: &World, settings: &ExpertSettings) -> RouteMap {
        RouteMap::build(world, settings.expert.cruise_agl_m, settings.route.clone())
    }

    /// The detour rule for the next ticks (see [`super::brain::Brain::set_detour_memory`]).
    pub fn set_detour_memory(&mut self, memory: Option<f64>) {
        self.brain.set_detour_memory(memory);
    }

    /// The search rule for the next ticks (see [`super::brain::Brain::set_turn_memory`]).
    pub fn set_turn_memory(&mut self, memory: Option<f64>) {
        self.brain.set_turn_memory(memory);
    }

    /// The settings.
    pub fn settings(&self) -> &ExpertSettings {
        &self.settings
    }

    /// The messages a ground station sends before flying: GUIDED_NOGPS, then arm.
    pub fn preflight_messages(target_system: u8, target_component: u8) -> [MavMessage; 2] {
        let mode = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: 1.0, // MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            param2: MODE_GUIDED_NOGPS as f32,
            command: MavCmd::MAV_CMD_DO_SET_MODE,
            target_system,
            target_component,
            ..COMMAND_LONG_DATA::DEFAULT
        });
        let arm = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: 1.0,
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            target_system,
            target_component,
            ..COMMAND_LONG_DATA::DEFAULT
        });
        [mode, arm]
    }

    /// One camera tick at `t_s`.
    pub fn tick(
        &mut self,
        world: &World,
        renderer: &Renderer,
        task: Task,
        t_s: f64,
        v: &VehicleView,
    ) -> ExpertTick {
        let percept = perceive(
            world,
            renderer,
            &self.settings.perception,
            task,
            t_s,
            &v.pos_ned,
            &v.vel_ned,
            &v.att,
            v.landed,
        );
        let mut percept = percept;
        if let Some(map) = &self.route_map {
            if t_s >= self.next_plan_s {
                self.next_plan_s = t_s + self.settings.route.replan_s;
                let goal = world.truck_pose(task, t_s).center_ned;
                let reach = (world.config.reach_radius_m - 1.5).max(1.0);
                self.route = map.plan((v.pos_ned.x, v.pos_ned.y), (goal.x, goal.y), reach);
            }
            if let Some(path) = &self.route {
                let pos = (v.pos_ned.x, v.pos_ned.y);
                if let Some(q) = lookahead_point(path, pos, self.settings.route.lookahead_m) {
                    let b = (q.1 - pos.1).atan2(q.0 - pos.0);
                    percept.perception.route_bearing_rel_rad =
                        Some(super::sticks::wrap_pi(b - percept.perception.yaw_rad));
                }
            }
        }
        let decision = self.brain.decide(&percept.perception, &mut self.rng);
        let sticks = self.hand.step(decision.intent, &mut self.rng);
        let dt = self.last_t_s.map(|t0| t_s - t0).unwrap_or(0.0);
        self.last_t_s = Some(t_s);
        let disturbance = if decision.phase == super::brain::Phase::Takeoff {
            Sticks::default()
        } else {
            self.disturbance.offset(t_s, dt)
        };
        let setpoint = self.mapper.map(sticks + disturbance, percept.perception.yaw_rad, dt);
        let gaze = self.gaze.sample(&gaze_scene(
            &percept,
            decision.upcoming_yaw,
            decision.searching,
        ));
        ExpertTick {
            sticks,
            setpoint,
            disturbance,
            decision,
            gaze,
            percept,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn disturbance_bursts_are_bounded_and_at_about_the_configured_rate() {
        let cfg = DisturbanceConfig::default();
        let mut d = Disturbance::new(cfg, 3);
        let dt = 1.0 / CAMERA_HZ;
        let (mut bursts, mut on, mut prev) = (0usize, 0usize, Sticks::default());
        let n = (2000.0 * CAMERA_HZ) as usize;
        for k in 0..n {
            let t = k as f64 * dt;
            let o = d.offset(t, dt);
            if t < cfg.start_after_s {
                assert_eq!(o, Sticks::default(), "none during take-off");
            }
            if o != Sticks::default() {
                on += 1;
                assert!(o.yaw_rate.abs() >= cfg.yaw[0] && o.yaw_rate.abs() <= cfg.yaw[1]);
                assert!(o.roll.abs() <= cfg.roll[1]);
                assert_eq!((o.pitch, o.throttle), (0.0, 0.0));
                if o != prev {
                    bursts += 1;
                }
            }
            prev = o;
        }
        // A Poisson process of rate r (0.12/s) whose bursts last D = 0.85 s on average, no new
        // burst while one runs: r / (1 + r D) bursts per second (about 220 in ~2000 s), on for
        // r D / (1 + r D) of the time (about 9 %).
        let (r, dur) = (cfg.rate_hz, 0.5 * (cfg.duration_s[0] + cfg.duration_s[1]));
        let t_total = n as f64 * dt - cfg.start_after_s;
        let expect = t_total * r / (1.0 + r * dur);
        assert!((bursts as f64 - expect).abs() < 0.2 * expect, "{bursts} bursts, expected about {expect:.0}");
        let frac = on as f64 / n as f64;
        let expect_frac = r * dur / (1.0 + r * dur);
        assert!((frac - expect_frac).abs() < 0.25 * expect_frac, "{frac}, expected about {expect_frac:.3}");
    }

    #[test]
    fn no_disturbance_when_off_and_same_stream_for_same_seed() {
        let mut d = Disturbance::new(DisturbanceConfig::none(), 1);
        for k in 0..5000 {
            assert_eq!(d.offset(k as f64 / 15.0, 1.0 / 15.0), Sticks::default());
        }
        let mut a = Disturbance::new(DisturbanceConfig::default(), 9);
        let mut b = Disturbance::new(DisturbanceConfig::default(), 9);
        for k in 0..3000 {
            let t = k as f64 / 15.0;
            assert_eq!(a.offset(t, 1.0 / 15.0), b.offset(t, 1.0 / 15.0));
        }
    }
}
