//! Builds the expert's [`Perception`] and the gaze model's [`GazeScene`] from the world.
//!
//! Truck visibility is what the camera shows: a truck point counts as seen when the renderer
//! projects it into the frame and a raycast from the camera reaches the truck before anything else.
//! Look-ahead clearances and nearby obstacles come from world raycasts and the obstacle grid
//! (privileged state, standing in for the depth a pilot perceives in the image).

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::brain::{fan_from_obstacles, NearObstacle, Perception};
use super::gaze::{GazeObstacle, GazeScene};
use crate::render::Renderer;
use crate::world::{HitKind, Task, TreeKind, World};

/// Perception parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PerceptionConfig {
    /// Half width of the look-ahead fan, deg (default 90).
    pub fan_half_deg: f64,
    /// Angular spacing of the fan's probes, deg (default 5).
    pub fan_step_deg: f64,
    /// Probe range, m (default 20).
    pub fan_range_m: f64,
    /// Obstacles are inflated by this much (vehicle radius plus a safety margin) before the fan's
    /// clearances are computed, m (default 0.85).
    pub inflate_m: f64,
    /// An obstacle's radius is its largest over this band below the vehicle, m (canopies widen
    /// downward; default 0.6).
    pub fan_low_offset_m: f64,
    /// ... and this band above it, m (canopy bottoms just overhead; default 0.6).
    pub fan_high_offset_m: f64,
    /// Range for nearby obstacles, m (default 22).
    pub obstacle_range_m: f64,
    /// Half width of the corridor toward the truck in which obstacles count as "in the way", m.
    pub corridor_half_m: f64,
    /// A canopy counts as overhead within this distance beyond its radius, m (default 1.5).
    pub ceiling_reach_m: f64,
    /// Distances ahead at which the terrain is read for height keeping, m.
    pub terrain_lookahead_m: [f64; 3],
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        PerceptionConfig {
            fan_half_deg: 90.0,
            fan_step_deg: 5.0,
            fan_range_m: 20.0,
            inflate_m: 0.85,
            fan_low_offset_m: 0.6,
            fan_high_offset_m: 0.6,
            obstacle_range_m: 22.0,
            corridor_half_m: 2.5,
            ceiling_reach_m: 1.5,
            terrain_lookahead_m: [2.0, 4.0, 7.0],
        }
    }
}

/// Points on the truck (truck frame: x forward, y right, z down, from the box centre) tested for
/// visibility: roof centre, cargo box ends, cab, chassis.
const TRUCK_PROBES: [[f64; 3]; 6] = [
    [0.0, 0.0, -1.3],
    [-2.8, 0.0, -1.0],
    [0.8, 0.0, -0.8],
    [2.5, 0.0, -0.6],
    [0.0, 0.0, 0.9],
    [-2.8, 0.0, 0.9],
];

/// Id offset that keeps rock ids apart from tree ids in gaze anchors.
pub const ROCK_ID_OFFSET: u32 = 1_000_000;

/// Radius (m) of a tree or rock at elevation `u_m` (up-positive), 0 where it has no extent.
pub fn obstacle_radius_at(world: &World, kind: HitKind, index: usize, u_m: f64) -> f64 {
    match kind {
        HitKind::Tree => {
            let Some(t) = world.trees.get(index) else {
                return 0.0;
            };
            let mut r: f64 = 0.0;
            if u_m > t.base_height_m - 0.5 && u_m < t.base_height_m + t.trunk_height_m {
                r = t.trunk_radius_m;
            }
            if u_m >= t.canopy_bottom_m && u_m <= t.canopy_top_m {
                let span = (t.canopy_top_m - t.canopy_bottom_m).max(1e-6);
                let c = match t.kind {
                    TreeKind::Conifer => t.canopy_radius_m * (t.canopy_top_m - u_m) / span,
                    TreeKind::Broadleaf => {
                        let z = (u_m - (t.canopy_bottom_m + 0.5 * span)) / (0.5 * span);
                        t.canopy_radius_m * (1.0 - z * z).max(0.0).sqrt()
                    }
                };
                r = r.max(c);
            }
            r
        }
        HitKind::Rock => {
            let Some(rk) = world.rocks.get(index) else {
                return 0.0;
            };
            let dz = u_m - (-rk.center_ned.z);
            (rk.radius_m * rk.radius_m - dz * dz).max(0.0).sqrt()
        }
        _ => 0.0,
    }
}

/// An obstacle's radius for the look-ahead fan of a vehicle at elevation `u_m`: the largest over
/// the band from `fan_low_offset_m` below to `fan_high_offset_m` above it.
fn fan_radius(world: &World, cfg: &PerceptionConfig, kind: HitKind, index: usize, u_m: f64) -> f64 {
    [u_m - cfg.fan_low_offset_m, u_m, u_m + cfg.fan_high_offset_m]
        .iter()
        .map(|&h| obstacle_radius_at(world, kind, index, h))
        .fold(0.0, f64::max)
}

/// The expert's look-ahead fan alone for a vehicle at `pos_ned` heading `yaw_rad`: the free
/// distance along each probe direction, exactly as [`perceive`] gives it to the expert. It is
/// the privileged depth that training may use as an auxiliary target (`gril-sim clearance`).
pub fn clearance_fan(world: &World, cfg: &PerceptionConfig, pos_ned: &Vector3<f64>, yaw_rad: f64) -> Vec<super::brain::FanRay> {
    let (sy, cy) = yaw_rad.sin_cos();
    let u = -pos_ned.z;
    let obstacles: Vec<NearObstacle> = world
        .obstacles_near(pos_ned, cfg.obstacle_range_m)
        .into_iter()
        .filter_map(|o| {
            let r = fan_radius(world, cfg, o.kind, o.index, u);
            let (dn, de) = (o.center_ned.x - pos_ned.x, o.center_ned.y - pos_ned.y);
            (r > 0.0).then(|| NearObstacle {
                id: o.index as u32,
                ahead_m: dn * cy + de * sy,
                lateral_m: -dn * sy + de * cy,
                radius_m: r,
                dist_m: dn.hypot(de) - r,
                image_xy: None,
                in_path: false,
            })
        })
        .collect();
    fan_from_obstacles(&obstacles, cfg.fan_half_deg, cfg.fan_step_deg, cfg.fan_range_m, cfg.inflate_m)
}

/// The truck as the camera sees it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TruckSighting {
    /// Any probe point visible.
    pub visible: bool,
    /// Projection of the truck's centre (or of the first visible probe when the centre is off
    /// frame), when visible.
    pub image_xy: Option<[f64; 2]>,
    /// Projection of the roof centre (or the highest visible probe), when visible.
    pub top_xy: Option<[f64; 2]>,
}

/// Whether the truck is visible from a camera at `pos_ned` with attitude `att`, and where.
pub fn sight_truck(
    world: &World,
    renderer: &Renderer,
    task: Task,
    t_s: f64,
    pos_ned: &Vector3<f64>,
    att: &UnitQuaternion<f64>,
) -> TruckSighting {
    let pose = world.truck_pose(task, t_s);
    let (s, c) = pose.heading_rad.sin_cos();
    let to_world = |l: &[f64; 3]| {
        pose.center_ned + Vector3::new(c * l[0] - s * l[1], s * l[0] + c * l[1], l[2])
    };
    let mut out = TruckSighting::default();
    let mut first_visible: Option<[f64; 2]> = None;
    for probe in TRUCK_PROBES.iter() {
        let p = to_world(probe);
        let Some((x, y)) = renderer.project(pos_ned, att, &p) else {
            continue;
        };
        let d = p - pos_ned;
        let dist = d.norm();
        let seen = match world.raycast(pos_ned, &d, dist + 2.0, task, t_s) {
            Some(hit) => hit.kind == HitKind::Truck,
            None => true,
        };
        if seen {
            out.visible = true;
            if first_visible.is_none() {
                first_visible = Some([x, y]);
            }
        }
    }
    if out.visible {
        let centre = renderer
            .project(pos_ned, att, &pose.center_ned)
            .map(|(x, y)| [x, y]);
        let top = renderer
            .project(pos_ned, att, &world.truck_top_ned(task, t_s))
            .map(|(x, y)| [x, y]);
        out.image_xy = centre.or(first_visible);
        out.top_xy = top.or(first_visible);
    }
    out
}

/// Everything perceived at one camera tick.
#[derive(Clone, Debug, Default)]
pub struct Percept {
    /// The expert's view.
    pub perception: Perception,
    /// Obstacles for the gaze model (those in the image).
    pub gaze_obstacles: Vec<GazeObstacle>,
}

/// Builds the perception for a vehicle at `pos_ned` / `vel_ned` / `att`.
#[allow(clippy::too_many_arguments)]
pub fn perceive(
    world: &World,
    renderer: &Renderer,
    cfg: &PerceptionConfig,
    task: Task,
    t_s: f64,
    pos_ned: &Vector3<f64>,
    vel_ned: &Vector3<f64>,
    att: &UnitQuaternion<f64>,
    landed: bool,
) -> Percept {
    let (_, _, yaw) = att.euler_angles();
    let (sy, cy) = yaw.sin_cos();
    let fwd = Vector3::new(cy, sy, 0.0);
    let right = Vector3::new(-sy, cy, 0.0);
    let ground = world.ground_height_m(pos_ned.x, pos_ned.y);
    let u = -pos_ned.z;
    let agl = u - ground;

    // Terrain ahead, along the horizontal velocity (heading when slow).
    let vh = Vector3::new(vel_ned.x, vel_ned.y, 0.0);
    let dir = if vh.norm() > 0.8 { vh.normalize() } else { fwd };
    let mut agl_ahead = agl;
    for d in cfg.terrain_lookahead_m {
        let q = pos_ned + dir * d;
        agl_ahead = agl_ahead.min(u - world.ground_height_m(q.x, q.y));
    }

    // Truck.
    let pose = world.truck_pose(task, t_s);
    let to_truck = pose.center_ned - pos_ned;
    let truck_dist = to_truck.x.hypot(to_truck.y);
    let ahead = world.truck_pose(task, t_s + 0.1).center_ned - pose.center_ned;
    let truck_speed = ahead.x.hypot(ahead.y) / 0.1;
    let truck_bearing_rel = super::sticks::wrap_pi(to_truck.y.atan2(to_truck.x) - yaw);
    let sighting = sight_truck(world, renderer, task, t_s, pos_ned, att);

    // Nearby obstacles at flight height.
    let mut obstacles = Vec::new();
    let mut gaze_obstacles = Vec::new();
    let truck_dir = if truck_dist > 1e-6 {
        Vector3::new(to_truck.x, to_truck.y, 0.0) / truck_dist
    } else {
        fwd
    };
    let mut ceiling_agl = f64::INFINITY;
    for o in world.obstacles_near(pos_ned, cfg.obstacle_range_m) {
        if o.kind == HitKind::Tree {
            if let Some(t) = world.trees.get(o.index) {
                let dh = (t.north_m - pos_ned.x).hypot(t.east_m - pos_ned.y);
                if dh < t.canopy_radius_m + cfg.ceiling_reach_m && t.canopy_bottom_m > u - 0.3 {
                    ceiling_agl = ceiling_agl.min(t.canopy_bottom_m - ground);
                }
            }
        }
        let r = fan_radius(world, cfg, o.kind, o.index, u);
        if r <= 0.0 {
            continue;
        }
        let rel = Vector3::new(o.center_ned.x - pos_ned.x, o.center_ned.y - pos_ned.y, 0.0);
        let ahead = rel.dot(&fwd);
        let lateral = rel.dot(&right);
        let dist = rel.norm() - r;
        let along = rel.dot(&truck_dir);
        let across = (rel - truck_dir * along).norm();
        let in_path = along > 0.0 && along < truck_dist - 2.0 && across < r + cfg.corridor_half_m;
        // Where one looks: the trunk (or rock) at eye height.
        let look_z = match o.kind {
            HitKind::Rock => (o.center_ned.z - 0.8 * o.half_height_m).max(pos_ned.z),
            _ => pos_ned.z,
        };
        let look = Vector3::new(o.center_ned.x, o.center_ned.y, look_z);
        let image_xy = renderer.project(pos_ned, att, &look).map(|(x, y)| [x, y]);
        let id = match o.kind {
            HitKind::Rock => ROCK_ID_OFFSET + o.index as u32,
            _ => o.index as u32,
        };
        obstacles.push(NearObstacle {
            id,
            ahead_m: ahead,
            lateral_m: lateral,
            radius_m: r,
            dist_m: dist,
            image_xy,
            in_path,
        });
        if let Some(xy) = image_xy {
            gaze_obstacles.push(GazeObstacle {
                id,
                image_xy: xy,
                dist_m: dist.max(0.0),
                in_path,
            });
        }
    }

    // Look-ahead fan over the obstacles inflated by the vehicle's radius and a margin.
    let fan = fan_from_obstacles(
        &obstacles,
        cfg.fan_half_deg,
        cfg.fan_step_deg,
        cfg.fan_range_m,
        cfg.inflate_m,
    );

    let perception = Perception {
        t_s,
        yaw_rad: yaw,
        v_forward_mps: vel_ned.dot(&fwd),
        v_lateral_mps: vel_ned.dot(&right),
        climb_mps: -vel_ned.z,
        agl_m: agl,
        agl_ahead_m: agl_ahead,
        ceiling_agl_m: ceiling_agl,
        landed,
        truck_visible: sighting.visible,
        truck_image_xy: sighting.image_xy,
        truck_top_xy: sighting.top_xy,
        truck_bearing_rel_rad: truck_bearing_rel,
        truck_dist_m: truck_dist,
        truck_speed_mps: truck_speed,
        fan,
        obstacles,
        route_bearing_rel_rad: None,
    };
    Percept {
        perception,
        gaze_obstacles,
    }
}

/// The gaze scene for a frame, from the percept and the pilot's decision.
pub fn gaze_scene(p: &Percept, upcoming_yaw: f64, searching: bool) -> GazeScene {
    GazeScene {
        t_s: p.perception.t_s,
        truck_top_xy: if p.perception.truck_visible {
            p.perception.truck_top_xy
        } else {
            None
        },
        truck_dist_m: p.perception.truck_dist_m,
        obstacles: p.gaze_obstacles.clone(),
        upcoming_yaw,
        searching,
    }
}
