//! The expert pilot loop for one camera tick: perceive, decide, move the sticks, map them to a
//! setpoint, and say where the eyes are.

use mavlink::dialects::ardupilotmega::{MavCmd, MavMessage, COMMAND_LONG_DATA};
use nalgebra::{UnitQuaternion, Vector3};
use rand::SeedableRng;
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
    /// The setpoint those sticks map to.
    pub setpoint: AttitudeSetpoint,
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
        let setpoint = self.mapper.map(sticks, percept.perception.yaw_rad, dt);
        let gaze = self.gaze.sample(&gaze_scene(
            &percept,
            decision.upcoming_yaw,
            decision.searching,
        ));
        ExpertTick {
            sticks,
            setpoint,
            decision,
            gaze,
            percept,
        }
    }
}
