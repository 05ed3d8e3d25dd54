//! The expert's decisions: a pure function of a [`Perception`] (what a pilot watching the FPV view
//! knows, plus a little privileged world state for safety) and its own memory, producing the stick
//! *intent* that the [`super::sticks::Hand`] then delays, smooths and dead-zones.
//!
//! Behaviour after the paper's human demonstrator:
//! take off to a cruise height below the canopies; while the truck is not in view, search by
//! yawing in sweeps with pauses (hesitation), turning the short way round to where the pilot knows
//! the truck to be (`search_right_way_prob` can make the first turn wrong at times); if a full
//! turn finds nothing (the truck is hidden), fly a few seconds toward where it should be and
//! search again; once the truck is seen, approach it keeping it centred, steer around trees and
//! rocks by yawing toward a free gap and side-stepping when close, hold the height above terrain,
//! and slow down in the final approach.
//!
//! The defaults are chosen so that, as far as a scripted pilot can, the sticks are a function of
//! what the camera shows, since that is all a learned policy can imitate: the yaw stick is
//! proportional to the heading error with a 2-degree dead band and no hysteresis, there are no
//! random over-corrections, and while the truck is in view the pilot steers at it and around what
//! blocks the way ahead rather than along the planned route (`route_when_visible`). On the
//! demonstrations this raised the share of the expert's yaw that the truck's image position
//! explains (linear R^2, approach and final frames) from 0.08 to 0.28.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::sticks::{wrap_pi, Sticks};

/// One horizontal look-ahead probe: clearance along a direction relative to the heading.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FanRay {
    /// Direction relative to the current heading, rad (+ = right / clockwise).
    pub rel_rad: f64,
    /// Free distance along it (capped at the probe range), m.
    pub clear_m: f64,
}

/// An obstacle near the vehicle, in the vehicle's heading frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NearObstacle {
    /// Stable identity (for gaze fixations).
    pub id: u32,
    /// Distance ahead along the heading, m (negative = behind).
    pub ahead_m: f64,
    /// Lateral offset, m (+ = right of the heading line).
    pub lateral_m: f64,
    /// Obstacle radius at flight height, m.
    pub radius_m: f64,
    /// Horizontal distance from the vehicle to the obstacle's surface, m.
    pub dist_m: f64,
    /// Projection of the point one would look at, when in the image.
    pub image_xy: Option<[f64; 2]>,
    /// Whether it stands in the corridor between the vehicle and the truck.
    pub in_path: bool,
}

/// What the expert knows at a camera tick.
#[derive(Clone, Debug, PartialEq)]
pub struct Perception {
    /// Time, s.
    pub t_s: f64,
    /// Vehicle heading (yaw), rad.
    pub yaw_rad: f64,
    /// Velocity along the heading, m/s (+ forward).
    pub v_forward_mps: f64,
    /// Velocity across the heading, m/s (+ right).
    pub v_lateral_mps: f64,
    /// Climb rate, m/s (+ up).
    pub climb_mps: f64,
    /// Height above the ground below, m.
    pub agl_m: f64,
    /// Height above the highest ground within the next few metres along the flight path, m.
    pub agl_ahead_m: f64,
    /// Height above the ground below of the lowest canopy overhead or close by, m (infinite when
    /// none): the pilot ducks under it.
    pub ceiling_agl_m: f64,
    /// Whether the flight stack reports the vehicle on the ground.
    pub landed: bool,
    /// Whether any part of the truck is in the image and not hidden (renderer projection plus an
    /// occlusion raycast).
    pub truck_visible: bool,
    /// Projection of the truck's centre when visible, normalized image coords.
    pub truck_image_xy: Option<[f64; 2]>,
    /// Projection of the top of the truck when visible.
    pub truck_top_xy: Option<[f64; 2]>,
    /// Bearing of the truck relative to the heading, rad (+ right). Privileged: it stands for the
    /// demonstrator's memory of the map, used only to choose a search direction.
    pub truck_bearing_rel_rad: f64,
    /// Horizontal distance to the truck's centre, m.
    pub truck_dist_m: f64,
    /// The truck's ground speed, m/s (0 for the stationary task; a pilot sees it drive).
    pub truck_speed_mps: f64,
    /// Horizontal look-ahead probes (privileged, stand-in for what the pilot sees ahead).
    pub fan: Vec<FanRay>,
    /// Obstacles near the vehicle.
    pub obstacles: Vec<NearObstacle>,
    /// Bearing (rad, + right) of the route through the forest toward the truck, a few metres
    /// ahead, when a route is known (privileged: stands for the gaps the pilot sees).
    pub route_bearing_rel_rad: Option<f64>,
}

impl Default for Perception {
    /// Level, at rest on open ground, nothing in sight, no canopy overhead.
    fn default() -> Self {
        Perception {
            t_s: 0.0,
            yaw_rad: 0.0,
            v_forward_mps: 0.0,
            v_lateral_mps: 0.0,
            climb_mps: 0.0,
            agl_m: 0.0,
            agl_ahead_m: 0.0,
            ceiling_agl_m: f64::INFINITY,
            landed: false,
            truck_visible: false,
            truck_image_xy: None,
            truck_top_xy: None,
            truck_bearing_rel_rad: 0.0,
            truck_dist_m: 0.0,
            truck_speed_mps: 0.0,
            fan: Vec::new(),
            obstacles: Vec::new(),
            route_bearing_rel_rad: None,
        }
    }
}

/// Expert pilot behaviour parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExpertConfig {
    /// Camera horizontal field of view, degrees (image x to bearing).
    pub hfov_deg: f64,
    /// Cruise height above terrain, m (below the canopies, so trees are obstacles; default 3).
    pub cruise_agl_m: f64,
    /// Lowest height the pilot flies at when ducking under canopies, m (default 1.0).
    pub min_agl_m: f64,
    /// Distance kept below a canopy's lowest point (vehicle half height + margin), m (0.6).
    pub canopy_clearance_m: f64,
    /// Cruise speed, m/s (default 4).
    pub cruise_speed_mps: f64,
    /// Speed when arriving at the truck, m/s (default 1.5).
    pub arrive_speed_mps: f64,
    /// Distance at which the final-approach slow-down starts, m (default 14).
    pub final_approach_m: f64,
    /// Heading error that makes the pilot start a yaw correction, deg (default 2). Equal to
    /// `yaw_stop_deg` by default: no hysteresis, so the yaw stick is a function of what the image
    /// shows (the heading error), not of the pilot's hidden state; a learned policy can only
    /// imitate the former.
    pub yaw_start_deg: f64,
    /// Heading error below which the pilot releases the yaw stick, deg (default 2).
    pub yaw_stop_deg: f64,
    /// Yaw stick per degree of heading error beyond `yaw_stop_deg` (default 1/50).
    pub yaw_gain_per_deg: f64,
    /// Smallest deliberate yaw stick (at `yaw_stop_deg`): just past the joystick's yaw dead-zone,
    /// so the joystick reading grows continuously from 0 with the heading error (default 0.11).
    pub yaw_min: f64,
    /// Largest yaw stick while approaching (default 0.7).
    pub yaw_max: f64,
    /// Search yaw stick range (a sweep draws its speed from it; default 0.45 to 0.7).
    pub search_yaw: [f64; 2],
    /// Search sweep duration range, s (default 0.9 to 2.4).
    pub search_sweep_s: [f64; 2],
    /// Pause between sweeps, s (hesitation; default 0.3 to 0.9).
    pub search_pause_s: [f64; 2],
    /// Probability that the first search turn goes the right way, the short way round to the
    /// truck (default 1.0: the demonstrator knows the map, and a wrong first turn is a choice
    /// the image cannot explain).
    pub search_right_way_prob: f64,
    /// After this much turning without a sighting, fly toward the remembered truck, deg (default 380).
    pub search_give_up_deg: f64,
    /// Duration of such an exploration leg, s (default 8).
    pub explore_s: f64,
    /// While searching, facing within this angle of the remembered truck direction without seeing
    /// the truck sends the pilot that way (it is hidden), deg (default 20).
    pub hidden_facing_deg: f64,
    /// How long the truck is remembered after losing sight of it, s (default 2).
    pub memory_s: f64,
    /// Look-ahead distance for choosing a free direction, m (default 8).
    pub lookahead_m: f64,
    /// Whether the route through the forest (privileged, planned on the map) also steers while
    /// the truck is in view. Default false: in view, the pilot steers at the truck and around
    /// what blocks the way ahead (the look-ahead fan), which is what the image shows; the route
    /// is followed only while the truck is hidden (explore) or no direction near it is free.
    pub route_when_visible: bool,
    /// Clearance the pilot wants from an obstacle's surface when passing, m (default 1.2).
    pub pass_margin_m: f64,
    /// Side-step: an obstacle this close ahead (surface, m) and near the flight line triggers roll.
    pub sidestep_ahead_m: f64,
    /// Side-step roll stick (default 0.35).
    pub sidestep_roll: f64,
    /// Pitch stick per m/s of speed error (default 0.25).
    pub speed_gain: f64,
    /// Pitch stick needed per m/s of steady speed (drag feed-forward; default 0.06).
    pub speed_ff_per_mps: f64,
    /// Largest forward pitch stick (default 0.8).
    pub pitch_max: f64,
    /// Roll stick per m/s of lateral velocity (sideslip damping; default 0.2).
    pub lateral_gain: f64,
    /// Climb rate per m of height error, 1/s (default 1.0).
    pub height_gain: f64,
    /// Climb rate at full throttle, m/s (WPNAV_SPEED_UP, default 2.5).
    pub climb_max_mps: f64,
    /// Descent rate at zero throttle, m/s (WPNAV_SPEED_DN, default 1.5).
    pub descent_max_mps: f64,
    /// Reflex braking: reaction time counted before braking takes hold, s (default 0.35).
    pub reflex_reaction_s: f64,
    /// Reflex braking: deceleration assumed, m/s^2 (default 2.5).
    pub reflex_decel_mps2: f64,
    /// Reflex braking: obstacles inflated by the vehicle radius plus this margin, m (0.55).
    pub reflex_inflate_m: f64,
    /// Reflex braking: stick per m/s of velocity opposed (default 0.35).
    pub reflex_gain: f64,
    /// Rate of occasional over-corrections (a yaw nudge that is then corrected), per second
    /// (default 0: such nudges are label noise that no image explains; recovery data comes from
    /// the demonstrations' disturbances instead, see `DisturbanceConfig`).
    pub correction_rate_hz: f64,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        ExpertConfig {
            hfov_deg: 90.0,
            cruise_agl_m: 2.0,
            min_agl_m: 1.0,
            canopy_clearance_m: 0.6,
            cruise_speed_mps: 4.0,
            arrive_speed_mps: 1.5,
            final_approach_m: 14.0,
            yaw_start_deg: 2.0,
            yaw_stop_deg: 2.0,
            yaw_gain_per_deg: 1.0 / 50.0,
            yaw_min: 0.11,
            yaw_max: 0.7,
            search_yaw: [0.45, 0.7],
            search_sweep_s: [0.9, 2.4],
            search_pause_s: [0.3, 0.9],
            search_right_way_prob: 1.0,
            search_give_up_deg: 380.0,
            explore_s: 8.0,
            hidden_facing_deg: 20.0,
            memory_s: 2.0,
            lookahead_m: 8.0,
            route_when_visible: false,
            pass_margin_m: 1.2,
            sidestep_ahead_m: 4.0,
            sidestep_roll: 0.35,
            speed_gain: 0.25,
            speed_ff_per_mps: 0.06,
            pitch_max: 0.8,
            lateral_gain: 0.35,
            height_gain: 1.0,
            climb_max_mps: 2.5,
            descent_max_mps: 1.5,
            reflex_reaction_s: 0.35,
            reflex_decel_mps2: 2.5,
            reflex_inflate_m: 0.55,
            reflex_gain: 0.35,
            correction_rate_hz: 0.0,
        }
    }
}

/// What the expert is doing.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Climbing to cruise height.
    Takeoff,
    /// Yawing to find the truck.
    Search,
    /// Flying toward where the truck should be (it is hidden).
    Explore,
    /// Flying to the truck.
    Approach,
    /// Slowing down close to the truck.
    Final,
}

impl Phase {
    /// Short name used in the demonstration log.
    pub fn as_str(self) -> &'static str {
        match self {
            Phase::Takeoff => "takeoff",
            Phase::Search => "search",
            Phase::Explore => "explore",
            Phase::Approach => "approach",
            Phase::Final => "final",
        }
    }
}

/// The intent of one tick plus what the gaze model needs to know about it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Decision {
    /// Stick intent before the hand (delay, tremor, smoothing, dead-zone).
    pub intent: Sticks,
    /// What the pilot is doing.
    pub phase: Phase,
    /// Whether the pilot is searching (truck not in view).
    pub searching: bool,
    /// The yaw the pilot is about to make (sign = side), for motion-leading gaze.
    pub upcoming_yaw: f64,
}

#[derive(Clone, Copy, Debug)]
enum SearchStep {
    Sweep { until_s: f64, yaw: f64 },
    Pause { until_s: f64 },
}

/// The expert's decision state.
#[derive(Clone, Debug)]
pub struct Brain {
    cfg: ExpertConfig,
    phase: Phase,
    search_dir: f64,
    search_step: Option<SearchStep>,
    search_turned_rad: f64,
    explore_until_s: f64,
    last_yaw_rad: Option<f64>,
    /// World bearing of the truck when last seen, and the time.
    last_seen: Option<(f64, f64)>,
    yaw_active: bool,
    correction: Option<(f64, f64)>,
    dir_chosen: bool,
    last_dir_world: Option<f64>,
    /// Search rule of a shadow expert labelling a learned pilot's flight: `Some(m)` makes the
    /// search a steady turn at the middle of `search_yaw`, in the direction of the pilot's own turn
    /// memory `m` (-1, 0, +1: the sign of its last strong yaw, what the pilot's `turn_memory`
    /// context input carries), the expert's believed direction while `m` is 0. `None`: the
    /// demonstrations' human search (sweeps and pauses, the short way round).
    turn_memory: Option<f64>,
    /// Detour rule of a shadow expert: `Some(m)` with `m` = +-1 (the pilot's turn memory) makes a
    /// detour around what blocks the goal prefer the side `m` (costing the other side
    /// [`DETOUR_SIDE_PENALTY_RAD`] more) instead of the expert's own earlier choice, which no
    /// frame shows: the left/right tie of a trunk straight ahead, which the mirrored data turns
    /// into "straight on" for a regressor, is then broken by what the student receives.
    detour_memory: Option<f64>,
}

/// How much a detour against the pilot's turn memory costs more (rad of direction error) in the
/// detour rule: a tie goes the memory's way, a clearly better other side still wins.
pub const DETOUR_SIDE_PENALTY_RAD: f64 = 0.4;

impl Brain {
    /// A fresh pilot on the ground.
    pub fn new(cfg: ExpertConfig) -> Self {
        Brain {
            cfg,
            phase: Phase::Takeoff,
            search_dir: 1.0,
            search_step: None,
            search_turned_rad: 0.0,
            explore_until_s: 0.0,
            last_yaw_rad: None,
            last_seen: None,
            yaw_active: false,
            correction: None,
            dir_chosen: false,
            last_dir_world: None,
            turn_memory: None,
            detour_memory: None,
        }
    }

    /// Sets the search rule (see the `turn_memory` field): `Some(memory)` before each tick of a
    /// shadow expert that follows the learned pilot's turn memory, `None` for the human search.
    pub fn set_turn_memory(&mut self, memory: Option<f64>) {
        self.turn_memory = memory.map(|m| if m > 0.0 { 1.0 } else if m < 0.0 { -1.0 } else { 0.0 });
    }

    /// Sets the detour rule (see the `detour_memory` field): `Some(memory)` before each tick of a
    /// shadow expert whose detours follow the pilot's turn memory, `None` for the expert's own.
    pub fn set_detour_memory(&mut self, memory: Option<f64>) {
        self.detour_memory = memory.map(|m| if m > 0.0 { 1.0 } else if m < 0.0 { -1.0 } else { 0.0 });
    }

    /// The steady search yaw stick of the memory rule: the middle of `search_yaw`.
    pub fn steady_search_yaw(&self) -> f64 {
        0.5 * (self.cfg.search_yaw[0] + self.cfg.search_yaw[1])
    }

    /// The configuration.
    pub fn config(&self) -> &ExpertConfig {
        &self.cfg
    }

    /// Current phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Bearing (rad, + right) of an image column, through the pinhole model.
    pub fn image_x_to_bearing(&self, x: f64) -> f64 {
        ((x - 0.5) * 2.0 * (self.cfg.hfov_deg.to_radians() * 0.5).tan()).atan()
    }

    /// Throttle stick for a wanted height above terrain (climb-rate semantics).
    pub fn height_throttle(&self, p: &Perception, target_agl_m: f64) -> f64 {
        let agl = p.agl_m.min(p.agl_ahead_m);
        let climb = (self.cfg.height_gain * (target_agl_m - agl))
            .clamp(-self.cfg.descent_max_mps, self.cfg.climb_max_mps);
        if climb >= 0.0 {
            climb / self.cfg.climb_max_mps
        } else {
            climb / self.cfg.descent_max_mps
        }
    }

    /// Pitch stick for a wanted forward speed (P on the error plus drag feed-forward).
    pub fn speed_pitch(&self, p: &Perception, v_des_mps: f64) -> f64 {
        let u = self.cfg.speed_gain * (v_des_mps - p.v_forward_mps)
            + self.cfg.speed_ff_per_mps * v_des_mps;
        u.clamp(-0.6, self.cfg.pitch_max)
    }

    /// Yaw stick for a heading error: errors inside the dead band are left alone (exact zero),
    /// larger ones get `yaw_min` plus a proportional part, up to `yaw_max`. With
    /// `yaw_start_deg > yaw_stop_deg` the pilot also has start/stop hysteresis.
    pub fn heading_yaw(&mut self, err_rad: f64) -> f64 {
        let e = err_rad.to_degrees();
        if self.yaw_active {
            if e.abs() < self.cfg.yaw_stop_deg {
                self.yaw_active = false;
            }
        } else if e.abs() > self.cfg.yaw_start_deg {
            self.yaw_active = true;
        }
        if !self.yaw_active {
            return 0.0;
        }
        // A deliberate stick deflection: at least clear of the joystick dead-zone, then
        // proportional, so the reading after the dead-zone starts near 0 at the band's edge.
        let over = (e.abs() - self.cfg.yaw_stop_deg).max(0.0);
        let mag = (self.cfg.yaw_min + over * self.cfg.yaw_gain_per_deg)
            .min(self.cfg.yaw_max)
            .max(0.0);
        mag * e.signum()
    }

    /// Chooses the direction to fly (relative to heading) among the fan's probes: close to the
    /// goal bearing, with enough clearance, preferring to keep the current heading.
    pub fn choose_direction(&self, p: &Perception, goal_rel_rad: f64) -> f64 {
        self.choose_direction_from(p, goal_rel_rad, None)
    }

    /// [`Brain::choose_direction`] with a preference for the previously chosen direction
    /// `prev_rel_rad` (relative to the current heading), so the pilot commits to one side.
    pub fn choose_direction_from(
        &self,
        p: &Perception,
        goal_rel_rad: f64,
        prev_rel_rad: Option<f64>,
    ) -> f64 {
        self.choose_direction_sided(p, goal_rel_rad, prev_rel_rad, None)
    }

    /// [`Brain::choose_direction_from`] with a preferred detour side `side` (+1 right, -1 left):
    /// a direction that passes the goal on the other side costs [`DETOUR_SIDE_PENALTY_RAD`] more.
    pub fn choose_direction_sided(
        &self,
        p: &Perception,
        goal_rel_rad: f64,
        prev_rel_rad: Option<f64>,
        side: Option<f64>,
    ) -> f64 {
        if p.fan.is_empty() {
            return goal_rel_rad;
        }
        let need = self.need_clear_m(p);
        let mut best = (f64::INFINITY, goal_rel_rad);
        for r in &p.fan {
            let block = ((need - r.clear_m) / need).max(0.0);
            let stick = prev_rel_rad.map_or(0.0, |q| 0.5 * (r.rel_rad - q).abs());
            let against = side.map_or(0.0, |m| if (r.rel_rad - goal_rel_rad) * m < -1e-9 { DETOUR_SIDE_PENALTY_RAD } else { 0.0 });
            let cost = (r.rel_rad - goal_rel_rad).abs() + 0.3 * r.rel_rad.abs() + stick + against + 6.0 * block;
            if cost < best.0 {
                best = (cost, r.rel_rad);
            }
        }
        // A goal inside the fan's free part needs no detour: fly at the goal itself, not the probe.
        let goal_clear = clearance_at(&p.fan, goal_rel_rad);
        if goal_clear.is_none_or(|c| c >= need) {
            goal_rel_rad
        } else {
            best.1
        }
    }

    /// Clearance a direction needs to count as free: the look-ahead distance, shorter near the truck.
    fn need_clear_m(&self, p: &Perception) -> f64 {
        self.cfg.lookahead_m.min((p.truck_dist_m - 3.0).max(3.0))
    }

    /// Whether some fan direction within 60 degrees of `goal_rel_rad` is clear for the look-ahead
    /// distance (so steering around what blocks the goal needs no map).
    fn free_near(&self, p: &Perception, goal_rel_rad: f64) -> bool {
        let need = self.need_clear_m(p);
        p.fan
            .iter()
            .any(|r| (r.rel_rad - goal_rel_rad).abs() <= 60f64.to_radians() && r.clear_m >= need)
    }

    /// Side-step roll away from an obstacle close ahead and near the flight line (0 if none).
    pub fn sidestep_roll(&self, p: &Perception) -> f64 {
        let mut roll: f64 = 0.0;
        let mut nearest = f64::INFINITY;
        for o in &p.obstacles {
            let edge = o.lateral_m.abs() - o.radius_m;
            if o.ahead_m > -0.5
                && o.dist_m < self.cfg.sidestep_ahead_m
                && edge < self.cfg.pass_margin_m + 0.4
            {
                if o.dist_m < nearest {
                    nearest = o.dist_m;
                    let away = if o.lateral_m > 0.0 { -1.0 } else { 1.0 };
                    roll = away * self.cfg.sidestep_roll;
                }
            }
        }
        roll
    }

    /// The pilot's reflex: when the current velocity would carry the vehicle into an obstacle
    /// (inflated by the vehicle radius and a margin) within reaction plus braking distance, brake
    /// against the velocity and push away from the obstacle. Returns (roll, pitch) sticks.
    pub fn reflex_brake(&self, p: &Perception) -> Option<(f64, f64)> {
        let (vf, vl) = (p.v_forward_mps, p.v_lateral_mps);
        let speed = vf.hypot(vl);
        if speed < 0.3 {
            return None;
        }
        let (ux, uy) = (vf / speed, vl / speed);
        let reach = speed * self.cfg.reflex_reaction_s
            + speed * speed / (2.0 * self.cfg.reflex_decel_mps2)
            + 0.3;
        let mut worst: Option<(f64, f64, f64)> = None;
        for o in &p.obstacles {
            let r = o.radius_m + self.cfg.reflex_inflate_m;
            let b = o.ahead_m * ux + o.lateral_m * uy;
            let c = o.ahead_m * o.ahead_m + o.lateral_m * o.lateral_m - r * r;
            let hit = if c <= 0.0 {
                (b > 0.0).then_some(0.0)
            } else {
                let disc = b * b - c;
                (b > 0.0 && disc >= 0.0).then(|| b - disc.sqrt())
            };
            if let Some(d) = hit {
                if d < reach && worst.is_none_or(|w| d < w.0) {
                    worst = Some((d, o.ahead_m, o.lateral_m));
                }
            }
        }
        let (_, a, l) = worst?;
        let n = a.hypot(l).max(1e-6);
        let k = self.cfg.reflex_gain;
        let pitch = (-k * vf - 0.25 * a / n).clamp(-0.9, 0.5);
        let roll = (-k * vl - 0.25 * l / n).clamp(-0.7, 0.7);
        Some((roll, pitch))
    }

    /// One camera tick: the stick intent and its context.
    pub fn decide(&mut self, p: &Perception, rng: &mut ChaCha8Rng) -> Decision {
        let remembered = self.observe(p);
        self.transition(p, remembered, rng);
        // Duck under low canopies nearby, never below the minimum height.
        let target_agl = self
            .cfg
            .cruise_agl_m
            .min(p.ceiling_agl_m - self.cfg.canopy_clearance_m)
            .max(self.cfg.min_agl_m);
        let hold = self.height_throttle(p, target_agl);
        match self.phase {
            Phase::Takeoff => self.takeoff(p, hold, rng),
            Phase::Search => self.search(p, hold, rng),
            Phase::Explore | Phase::Approach | Phase::Final => self.steer(p, remembered, hold, rng),
        }
    }

    /// Bookkeeping of what the pilot sees: the search's turn so far, where the truck was last
    /// seen; returns the remembered truck bearing (relative, rad) while it is remembered.
    fn observe(&mut self, p: &Perception) -> Option<f64> {
        if let Some(prev) = self.last_yaw_rad {
            if self.phase == Phase::Search {
                self.search_turned_rad += wrap_pi(p.yaw_rad - prev).abs();
            }
        }
        self.last_yaw_rad = Some(p.yaw_rad);

        if p.truck_visible {
            if let Some(xy) = p.truck_image_xy {
                let world_bearing = wrap_pi(p.yaw_rad + self.image_x_to_bearing(xy[0]));
                self.last_seen = Some((world_bearing, p.t_s));
            }
        }
        self
            .last_seen
            .filter(|&(_, t)| p.t_s - t <= self.cfg.memory_s)
            .map(|(b, _)| wrap_pi(b - p.yaw_rad))
    }

    /// The phase transitions (take-off done, truck seen or lost, exploration over, a search
    /// that found nothing or faces the hidden truck).
    fn transition(&mut self, p: &Perception, remembered: Option<f64>, rng: &mut ChaCha8Rng) {
        let cruise = self.cfg.cruise_agl_m;
        if self.phase == Phase::Takeoff {
            if p.agl_m > cruise - 0.8 {
                if remembered.is_some() {
                    self.phase = Phase::Approach;
                } else {
                    let dir = self.believed_dir(p, rng);
                    self.begin_search(p.t_s, dir, rng);
                }
            }
        } else if remembered.is_some() {
            if self.phase == Phase::Search || self.phase == Phase::Explore {
                self.search_step = None;
                self.search_turned_rad = 0.0;
            }
            self.phase = if p.truck_dist_m < self.cfg.final_approach_m {
                Phase::Final
            } else {
                Phase::Approach
            };
        } else if self.phase == Phase::Approach || self.phase == Phase::Final {
            // Lost it: search again, first toward where it was last seen.
            let dir = match self.last_seen {
                Some((b, _)) if wrap_pi(b - p.yaw_rad) < 0.0 => -1.0,
                Some(_) => 1.0,
                None => self.search_dir,
            };
            self.begin_search(p.t_s, dir, rng);
        } else if self.phase == Phase::Explore && p.t_s >= self.explore_until_s {
            let dir = if p.truck_bearing_rel_rad < 0.0 {
                -1.0
            } else {
                1.0
            };
            self.begin_search(p.t_s, dir, rng);
        } else if self.phase == Phase::Search
            && (self.search_turned_rad.to_degrees() > self.cfg.search_give_up_deg
                || (p.truck_bearing_rel_rad.abs() < self.cfg.hidden_facing_deg.to_radians()
                    && !matches!(self.search_step, Some(SearchStep::Pause { until_s }) if p.t_s < until_s)))
        {
            // Facing where the truck should be without seeing it (hidden behind trees), or a
            // full turn found nothing: go that way and keep looking.
            self.phase = Phase::Explore;
            self.explore_until_s = p.t_s + self.cfg.explore_s;
        }
    }

    /// Take-off: straight up; a person eases the climb as the height comes up.
    fn takeoff(&mut self, p: &Perception, hold: f64, rng: &mut ChaCha8Rng) -> Decision {
        let cruise = self.cfg.cruise_agl_m;
        // Straight up; a person eases the climb as the height comes up.
        let throttle = if p.agl_m < cruise - 1.5 {
            0.75
        } else {
            hold.max(0.3)
        };
        Decision {
            intent: Sticks {
                throttle,
                ..Default::default()
            },
            phase: Phase::Takeoff,
            searching: !p.truck_visible,
            upcoming_yaw: if p.truck_visible {
                0.0
            } else {
                self.believed_dir(p, rng) * self.cfg.search_yaw[0]
            },
        }
    }

    /// Search: turn (the search rule) while hovering in place.
    fn search(&mut self, p: &Perception, hold: f64, rng: &mut ChaCha8Rng) -> Decision {
        let (yaw, upcoming) = self.search_tick(p.t_s, rng);
        // Hover in place while looking around: damp drift.
        let pitch = self.speed_pitch(p, 0.0).clamp(-0.4, 0.4);
        let roll = (-self.cfg.lateral_gain * p.v_lateral_mps).clamp(-0.3, 0.3);
        Decision {
            intent: Sticks {
                roll,
                pitch,
                yaw_rate: yaw,
                throttle: hold,
            },
            phase: Phase::Search,
            searching: true,
            upcoming_yaw: upcoming,
        }
    }

    /// Explore, approach, final: steer at the truck (or along the gaps, the route) at a speed
    /// for what is ahead, side-step, reflex-brake.
    fn steer(&mut self, p: &Perception, remembered: Option<f64>, hold: f64, rng: &mut ChaCha8Rng) -> Decision {
        let truck_goal = match (self.phase, remembered) {
            (Phase::Explore, _) => p.truck_bearing_rel_rad,
            (_, Some(b)) => b,
            (_, None) => p.truck_bearing_rel_rad,
        };
        // Straight at the truck while that way is open; otherwise along the gaps.
        let need = self.need_clear_m(p);
        let open = clearance_at(&p.fan, truck_goal).is_some_and(|c| c >= need);
        let in_view = remembered.is_some() && self.phase != Phase::Explore;
        let goal = if open {
            truck_goal
        } else if in_view && !self.cfg.route_when_visible && self.free_near(p, truck_goal)
        {
            truck_goal
        } else {
            p.route_bearing_rel_rad.unwrap_or(truck_goal)
        };
        // The detour rule replaces the expert's commitment to its earlier side (not in any
        // frame) by the pilot's turn memory (in its context input), when it has one.
        let side = self.detour_memory.filter(|m| *m != 0.0);
        let prev = if side.is_some() { None } else { self.last_dir_world.map(|d| wrap_pi(d - p.yaw_rad)) };
        let dir = self.choose_direction_sided(p, goal, prev, side);
        self.last_dir_world = Some(wrap_pi(p.yaw_rad + dir));
        let mut yaw = self.heading_yaw(dir);
        // Occasional over-correction: a short extra nudge the pilot then takes back.
        if self.correction.is_none()
            && yaw != 0.0
            && rng.random::<f64>() < self.cfg.correction_rate_hz / 15.0 * 4.0
        {
            self.correction =
                Some((p.t_s + rng.random_range(0.2..0.45), yaw.signum() * 0.25));
        }
        if let Some((until, extra)) = self.correction {
            if p.t_s < until {
                yaw = (yaw + extra).clamp(-1.0, 1.0);
            } else {
                self.correction = None;
            }
        }
        let clear_ahead = p
            .fan
            .iter()
            .filter(|r| (r.rel_rad - dir).abs() <= 10f64.to_radians())
            .map(|r| r.clear_m)
            .fold(self.cfg.lookahead_m, f64::min);
        let mut v = self.cfg.cruise_speed_mps;
        if self.phase == Phase::Final {
            let span = (self.cfg.final_approach_m - 5.0).max(1.0);
            let f = ((p.truck_dist_m - 5.0) / span).clamp(0.0, 1.0);
            // Arrive slowly relative to the truck: a driving truck has to be caught up with.
            let arrive = self.cfg.arrive_speed_mps + p.truck_speed_mps;
            let cruise = self.cfg.cruise_speed_mps.max(arrive);
            v = arrive + f * (cruise - arrive);
        } else if self.phase == Phase::Explore {
            v = 0.7 * self.cfg.cruise_speed_mps;
        }
        // Slow for obstacles ahead and for large turns (turn first, then go).
        v = v.min((0.45 * (clear_ahead - 1.0)).max(0.0));
        let turn = dir.abs().to_degrees();
        if turn > 25.0 {
            v *= (1.0 - (turn - 25.0) / 40.0).clamp(0.0, 1.0);
        }
        let mut pitch = self.speed_pitch(p, v);
        let mut roll = (self.sidestep_roll(p) - self.cfg.lateral_gain * p.v_lateral_mps)
            .clamp(-0.6, 0.6);
        if let Some((r, q)) = self.reflex_brake(p) {
            roll = r;
            pitch = q;
        }
        Decision {
            intent: Sticks {
                roll,
                pitch,
                yaw_rate: yaw,
                throttle: hold,
            },
            phase: self.phase,
            searching: self.phase == Phase::Explore,
            upcoming_yaw: yaw,
        }
    }

    /// The way the pilot believes the truck to be, decided once per episode: right with
    /// probability `search_right_way_prob`.
    fn believed_dir(&mut self, p: &Perception, rng: &mut ChaCha8Rng) -> f64 {
        if !self.dir_chosen {
            let right_way = if p.truck_bearing_rel_rad >= 0.0 {
                1.0
            } else {
                -1.0
            };
            self.search_dir = if rng.random::<f64>() < self.cfg.search_right_way_prob {
                right_way
            } else {
                -right_way
            };
            self.dir_chosen = true;
        }
        self.search_dir
    }

    /// Starts a search turning toward `dir`, with an initial hesitation.
    fn begin_search(&mut self, t_s: f64, dir: f64, rng: &mut ChaCha8Rng) {
        self.phase = Phase::Search;
        self.search_dir = dir;
        self.search_turned_rad = 0.0;
        if let Some(m) = self.turn_memory {
            // The memory rule: no hesitation, the pilot's own turn direction when it has one.
            if m != 0.0 {
                self.search_dir = m;
            }
            self.search_step = None;
            return;
        }
        let pause = rng.random_range(self.cfg.search_pause_s[0]..=self.cfg.search_pause_s[1]);
        self.search_step = Some(SearchStep::Pause {
            until_s: t_s + pause,
        });
    }

    /// Advances the sweep/pause pattern; returns (yaw intent now, upcoming yaw for gaze).
    fn search_tick(&mut self, t_s: f64, rng: &mut ChaCha8Rng) -> (f64, f64) {
        if let Some(m) = self.turn_memory {
            if m != 0.0 {
                self.search_dir = m;
            }
            let yaw = self.search_dir * self.steady_search_yaw();
            return (yaw, yaw);
        }
        let step = match self.search_step {
            Some(SearchStep::Sweep { until_s, .. }) | Some(SearchStep::Pause { until_s })
                if t_s >= until_s =>
            {
                match self.search_step {
                    Some(SearchStep::Sweep { .. }) => {
                        let d = rng
                            .random_range(self.cfg.search_pause_s[0]..=self.cfg.search_pause_s[1]);
                        SearchStep::Pause { until_s: t_s + d }
                    }
                    _ => self.new_sweep(t_s, rng),
                }
            }
            Some(s) => s,
            None => self.new_sweep(t_s, rng),
        };
        self.search_step = Some(step);
        match step {
            SearchStep::Sweep { yaw, .. } => (yaw, yaw),
            // Hesitating: the eyes already lead toward the next sweep's side.
            SearchStep::Pause { .. } => (0.0, self.search_dir * self.cfg.search_yaw[0]),
        }
    }

    fn new_sweep(&mut self, t_s: f64, rng: &mut ChaCha8Rng) -> SearchStep {
        let d = rng.random_range(self.cfg.search_sweep_s[0]..=self.cfg.search_sweep_s[1]);
        let mag = rng.random_range(self.cfg.search_yaw[0]..=self.cfg.search_yaw[1]);
        SearchStep::Sweep {
            until_s: t_s + d,
            yaw: self.search_dir * mag,
        }
    }
}

/// The fan of clearances over `obstacles` inflated by `inflate_m`: for each direction from
/// -half_deg to +half_deg (relative to the heading) in steps of `step_deg`, the free distance
/// before the vehicle's path enters an inflated obstacle circle, capped at `range_m`. A direction
/// leaving a circle the vehicle is already inside counts as free; one entering it as blocked.
pub fn fan_from_obstacles(
    obstacles: &[NearObstacle],
    half_deg: f64,
    step_deg: f64,
    range_m: f64,
    inflate_m: f64,
) -> Vec<FanRay> {
    let n = (half_deg / step_deg.max(0.5)).round() as i32;
    (-n..=n)
        .map(|i| {
            let a = (i as f64 * step_deg).to_radians();
            let (dy, dx) = a.sin_cos();
            let mut clear = range_m;
            for o in obstacles {
                let r = o.radius_m + inflate_m;
                // Ray (dx, dy) from the origin vs circle at (ahead, lateral).
                let b = o.ahead_m * dx + o.lateral_m * dy;
                let c = o.ahead_m * o.ahead_m + o.lateral_m * o.lateral_m - r * r;
                if c <= 0.0 {
                    // Inside: blocked when heading toward the centre.
                    if b > 0.0 {
                        clear = 0.0;
                    }
                    continue;
                }
                let disc = b * b - c;
                if b > 0.0 && disc >= 0.0 {
                    clear = clear.min(b - disc.sqrt());
                }
            }
            FanRay {
                rel_rad: a,
                clear_m: clear.max(0.0),
            }
        })
        .collect()
}

/// Clearance along `rel_rad`, interpolated from the nearest two probes (None outside the fan).
pub fn clearance_at(fan: &[FanRay], rel_rad: f64) -> Option<f64> {
    if fan.is_empty() {
        return None;
    }
    let first = fan.first()?;
    let last = fan.last()?;
    if rel_rad < first.rel_rad - 1e-9 || rel_rad > last.rel_rad + 1e-9 {
        return None;
    }
    for w in fan.windows(2) {
        if rel_rad >= w[0].rel_rad && rel_rad <= w[1].rel_rad {
            // A conservative reading: the smaller of the two neighbours.
            return Some(w[0].clear_m.min(w[1].clear_m));
        }
    }
    Some(first.clear_m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn fan(clear: impl Fn(f64) -> f64) -> Vec<FanRay> {
        (-12..=12)
            .map(|i| {
                let a = (i as f64 * 5.0).to_radians();
                FanRay {
                    rel_rad: a,
                    clear_m: clear(a),
                }
            })
            .collect()
    }

    fn cruising() -> Perception {
        Perception {
            agl_m: 3.0,
            agl_ahead_m: 3.0,
            truck_visible: true,
            truck_image_xy: Some([0.5, 0.55]),
            truck_top_xy: Some([0.5, 0.5]),
            truck_dist_m: 40.0,
            fan: fan(|_| 20.0),
            ..Default::default()
        }
    }

    #[test]
    fn image_column_to_bearing() {
        let b = Brain::new(ExpertConfig::default());
        assert!(b.image_x_to_bearing(0.5).abs() < 1e-12);
        assert!((b.image_x_to_bearing(1.0) - 45f64.to_radians()).abs() < 1e-12);
        assert!((b.image_x_to_bearing(0.0) + 45f64.to_radians()).abs() < 1e-12);
    }

    #[test]
    fn height_hold_throttle_signs() {
        let b = Brain::new(ExpertConfig::default());
        let mut p = cruising();
        assert_eq!(b.height_throttle(&p, 3.0), 0.0);
        p.agl_m = 1.0;
        assert!(b.height_throttle(&p, 3.0) > 0.5);
        p.agl_m = 6.0;
        p.agl_ahead_m = 6.0;
        assert!(b.height_throttle(&p, 3.0) < -0.9);
        // Rising ground ahead: climb before reaching it.
        p.agl_m = 3.0;
        p.agl_ahead_m = 1.5;
        assert!(b.height_throttle(&p, 3.0) > 0.4);
    }

    #[test]
    fn heading_yaw_is_a_function_of_the_error_with_a_small_dead_band() {
        let mut b = Brain::new(ExpertConfig::default());
        assert_eq!(b.heading_yaw(1.5f64.to_radians()), 0.0, "inside the dead band");
        let y20 = b.heading_yaw(20f64.to_radians());
        assert!(y20 > 0.4 && y20 < 0.55, "{y20}");
        // No hidden state: the same error gives the same stick, whatever came before.
        let y5 = b.heading_yaw(5f64.to_radians());
        let mut fresh = Brain::new(ExpertConfig::default());
        assert_eq!(fresh.heading_yaw(5f64.to_radians()), y5);
        assert!(y5 > 0.11 && y5 < y20);
        // Just past the band the stick sits just past the joystick dead-zone (0.10), so the
        // reading after the dead-zone is continuous in the error.
        let edge = b.heading_yaw(2.01f64.to_radians());
        assert!(edge > 0.10 && edge < 0.115, "{edge}");
        assert!(b.heading_yaw(-30f64.to_radians()) < -0.6);
        assert_eq!(b.heading_yaw(-90f64.to_radians()), -0.7, "capped at yaw_max");
    }

    #[test]
    fn heading_hysteresis_when_configured() {
        let mut b = Brain::new(ExpertConfig {
            yaw_start_deg: 7.0,
            yaw_stop_deg: 3.0,
            ..Default::default()
        });
        assert_eq!(b.heading_yaw(5f64.to_radians()), 0.0);
        assert!(b.heading_yaw(20f64.to_radians()) > 0.3);
        // Once correcting, keep going until nearly aligned.
        assert!(b.heading_yaw(5f64.to_radians()) > 0.0);
        assert_eq!(b.heading_yaw(2f64.to_radians()), 0.0);
    }

    #[test]
    fn steers_around_a_blocked_centre_toward_the_goal_side() {
        let b = Brain::new(ExpertConfig::default());
        let mut p = cruising();
        // A tree dead ahead at 6 m blocks +-10 degrees; the goal is slightly right.
        p.fan = fan(|a| {
            if a.abs() < 11f64.to_radians() {
                6.0
            } else {
                20.0
            }
        });
        let d = b.choose_direction(&p, 3f64.to_radians());
        assert!(
            d > 10f64.to_radians() && d < 25f64.to_radians(),
            "{}",
            d.to_degrees()
        );
        let d = b.choose_direction(&p, -3f64.to_radians());
        assert!(d < -10f64.to_radians(), "{}", d.to_degrees());
        // Free path: fly at the goal.
        p.fan = fan(|_| 20.0);
        assert!((b.choose_direction(&p, 0.1) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn the_detour_rule_passes_a_centred_trunk_on_the_side_of_the_turn_memory() {
        let b = Brain::new(ExpertConfig::default());
        let mut p = cruising();
        // A trunk dead ahead on the goal line: both sides equally free.
        p.fan = fan(|a| if a.abs() < 11f64.to_radians() { 6.0 } else { 20.0 });
        let right = b.choose_direction_sided(&p, 0.0, None, Some(1.0));
        let left = b.choose_direction_sided(&p, 0.0, None, Some(-1.0));
        assert!(right > 10f64.to_radians() && right < 25f64.to_radians(), "{}", right.to_degrees());
        assert!((left + right).abs() < 1e-12, "mirror-symmetric: {} vs {}", left.to_degrees(), right.to_degrees());
        // Even with the goal a little left, memory "right" passes right (a tie, broken by memory)...
        assert!(b.choose_direction_sided(&p, -3f64.to_radians(), None, Some(1.0)) > 0.0);
        // ...but a clearly better left (the right side blocked wide) still wins.
        p.fan = fan(|a| if a > -11f64.to_radians() && a < 60f64.to_radians() { 5.0 } else { 20.0 });
        assert!(b.choose_direction_sided(&p, 0.0, None, Some(1.0)) < 0.0);
        // A free goal needs no detour whatever the memory.
        p.fan = fan(|_| 20.0);
        assert_eq!(b.choose_direction_sided(&p, 0.05, None, Some(-1.0)), 0.05);
    }

    #[test]
    fn sidestep_away_from_close_obstacle() {
        let b = Brain::new(ExpertConfig::default());
        let mut p = cruising();
        p.obstacles = vec![NearObstacle {
            id: 1,
            ahead_m: 2.5,
            lateral_m: 0.6,
            radius_m: 0.3,
            dist_m: 2.3,
            image_xy: None,
            in_path: true,
        }];
        assert!(
            b.sidestep_roll(&p) < 0.0,
            "obstacle right of the line: roll left"
        );
        p.obstacles[0].lateral_m = -0.6;
        assert!(b.sidestep_roll(&p) > 0.0);
        p.obstacles[0].lateral_m = 4.0;
        assert_eq!(b.sidestep_roll(&p), 0.0, "well clear: no side-step");
    }

    #[test]
    fn final_approach_is_slower_than_cruise() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut b = Brain::new(ExpertConfig::default());
        let mut p = cruising();
        p.v_forward_mps = 4.0;
        let far = b.decide(&p, &mut rng);
        assert_eq!(far.phase, Phase::Approach);
        p.truck_dist_m = 7.0;
        p.t_s = 0.1;
        let near = b.decide(&p, &mut rng);
        assert_eq!(near.phase, Phase::Final);
        assert!(
            near.intent.pitch < far.intent.pitch - 0.2,
            "{} vs {}",
            near.intent.pitch,
            far.intent.pitch
        );
        assert!(near.intent.pitch < 0.0, "braking from 4 m/s");
    }

    #[test]
    fn search_sweeps_with_pauses_in_the_believed_direction() {
        let cfg = ExpertConfig {
            search_right_way_prob: 1.0,
            ..Default::default()
        };
        let mut b = Brain::new(cfg);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut p = Perception {
            agl_m: 3.0,
            agl_ahead_m: 3.0,
            truck_bearing_rel_rad: -2.0,
            truck_dist_m: 50.0,
            ..Default::default()
        };
        let mut yaws = Vec::new();
        let mut leads = Vec::new();
        for k in 0..150 {
            p.t_s = k as f64 / 15.0;
            let d = b.decide(&p, &mut rng);
            assert_eq!(d.phase, Phase::Search);
            yaws.push(d.intent.yaw_rate);
            leads.push(d.upcoming_yaw);
        }
        assert!(yaws.iter().all(|&y| y <= 0.0), "left toward the truck");
        let zero = yaws.iter().filter(|&&y| y == 0.0).count();
        assert!(zero > 10 && zero < 100, "pauses: {zero}/150");
        assert!(leads.iter().all(|&l| l < 0.0), "gaze leads left throughout");
    }

    #[test]
    fn ducks_under_a_low_canopy() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut b = Brain::new(ExpertConfig::default());
        let mut p = cruising();
        p.agl_m = 2.0;
        p.agl_ahead_m = 2.0;
        let level = b.decide(&p, &mut rng);
        assert_eq!(level.intent.throttle, 0.0, "at cruise height");
        p.ceiling_agl_m = 2.2;
        let duck = b.decide(&p, &mut rng);
        assert!(duck.intent.throttle < -0.2, "{}", duck.intent.throttle);
        // Never below the minimum height.
        p.ceiling_agl_m = 0.5;
        p.agl_m = 1.0;
        p.agl_ahead_m = 1.0;
        assert_eq!(b.decide(&p, &mut rng).intent.throttle, 0.0);
    }

    #[test]
    fn reflex_brakes_before_an_obstacle_in_the_velocity_path() {
        let b = Brain::new(ExpertConfig::default());
        let mut p = cruising();
        let trunk = |ahead_m: f64, lateral_m: f64| NearObstacle {
            id: 1,
            ahead_m,
            lateral_m,
            radius_m: 0.3,
            dist_m: ahead_m.hypot(lateral_m) - 0.3,
            image_xy: None,
            in_path: false,
        };
        // Sliding right at 3 m/s toward a trunk 2 m to the right: roll left, hard.
        p.v_lateral_mps = 3.0;
        p.obstacles = vec![trunk(0.0, 2.0)];
        let (roll, _) = b.reflex_brake(&p).expect("brakes");
        assert!(roll < -0.5, "{roll}");
        // Flying forward at 4 m/s with the trunk 3 m ahead: pitch back.
        p.v_lateral_mps = 0.0;
        p.v_forward_mps = 4.0;
        p.obstacles = vec![trunk(3.0, 0.1)];
        let (_, pitch) = b.reflex_brake(&p).expect("brakes");
        assert!(pitch < -0.9 + 1e-9, "{pitch}");
        // The same trunk well to the side of the path: no reflex.
        p.obstacles = vec![trunk(3.0, 2.5)];
        assert!(b.reflex_brake(&p).is_none());
    }

    #[test]
    fn fan_sees_inflated_obstacles() {
        let obs = |ahead_m: f64, lateral_m: f64, radius_m: f64| NearObstacle {
            id: 0,
            ahead_m,
            lateral_m,
            radius_m,
            dist_m: 0.0,
            image_xy: None,
            in_path: false,
        };
        // A trunk 10 m ahead, slightly right: the centre ray stops short of it, wide rays are free.
        let f = fan_from_obstacles(&[obs(10.0, 0.3, 0.3)], 60.0, 5.0, 20.0, 0.8);
        assert_eq!(f.len(), 25);
        let centre = clearance_at(&f, 0.0).unwrap();
        assert!(centre > 8.5 && centre < 10.0, "{centre}");
        assert_eq!(clearance_at(&f, 30f64.to_radians()), Some(20.0));
        // Two canopies leaving a 1.2 m gap: too narrow once inflated.
        let f = fan_from_obstacles(
            &[obs(5.0, 1.6, 1.0), obs(5.0, -1.6, 1.0)],
            60.0,
            5.0,
            20.0,
            0.8,
        );
        assert!(clearance_at(&f, 0.0).unwrap() < 5.0);
        // Inside an inflated circle: moving away is free, toward is blocked.
        let f = fan_from_obstacles(&[obs(0.8, 0.0, 0.3)], 60.0, 5.0, 20.0, 0.8);
        assert_eq!(clearance_at(&f, 0.0), Some(0.0));
        let f = fan_from_obstacles(&[obs(-0.8, 0.0, 0.3)], 60.0, 5.0, 20.0, 0.8);
        assert_eq!(clearance_at(&f, 0.0), Some(20.0));
    }

    #[test]
    fn clearance_interpolation_is_conservative() {
        let f = fan(|a| if a > 0.0 { 5.0 } else { 10.0 });
        assert_eq!(clearance_at(&f, -0.5), Some(10.0));
        assert_eq!(clearance_at(&f, 0.01), Some(5.0));
        assert_eq!(clearance_at(&f, 2.0), None);
    }
}
