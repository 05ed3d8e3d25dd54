//! The SITL world: a seeded procedural forest after the paper's AirSim scene.
//!
//! Uneven rocky terrain (bilinear heightfield), conifer and broadleaf trees (trunk cylinder plus a
//! cone or ellipsoid canopy), half-buried rocks, and the target: a yellow truck (cargo box + cab)
//! that either stands still ([`Task::Stationary`]) or drives a circle ([`Task::Moving`]).
//! 24 training and 10 evaluation start points lie 30-80 m from the truck, each in a clearing.
//! All queries (collision, ray casts, neighbourhood lookups) go through one uniform 2-D obstacle
//! grid that the renderer shares. Everything is a pure function of the seed and the config.

pub(crate) mod geom;
mod map;
pub(crate) mod terrain;

pub use map::{
    render_map, render_map_with, MapCanvas, EVAL_START_RGB, EXTRA_START_RGB, HOLDOUT_START_RGB,
    TRAIN_START_RGB,
};

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};
use std::fmt;
use std::str::FromStr;
use terrain::{dda2d, Terrain};

/// Truck overall length (m).
pub const TRUCK_LENGTH_M: f64 = 7.0;
/// Truck overall width (m).
pub const TRUCK_WIDTH_M: f64 = 2.5;
/// Truck overall height (m).
pub const TRUCK_HEIGHT_M: f64 = 3.0;

/// Truck parts as boxes in the truck frame (x forward, y right, z down, origin at the centre of
/// the bounding box; the ground is at z = +1.5). Order: chassis with wheels, cargo box, cab.
pub(crate) const TRUCK_PARTS: [([f64; 3], [f64; 3]); 3] = [
    ([-3.3, -1.15, 0.55], [3.3, 1.15, 1.5]),
    ([-3.5, -1.25, -1.5], [1.4, 1.25, 0.55]),
    ([1.6, -1.2, -1.1], [3.5, 1.2, 0.55]),
];
/// Index of the chassis part in [`TRUCK_PARTS`].
pub(crate) const PART_CHASSIS: u32 = 0;
/// Index of the cargo box part.
pub(crate) const PART_CARGO: u32 = 1;
/// Index of the cab part.
pub(crate) const PART_CAB: u32 = 2;

/// Which target task an episode runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Task {
    /// The truck stands at its fixed spot.
    Stationary,
    /// The truck drives a fixed circle at a fixed speed, starting from its fixed spot.
    Moving,
}

/// Error parsing a [`Task`] name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown task {0:?} (expected \"stationary\" or \"moving\")")]
pub struct ParseTaskError(pub String);

impl FromStr for Task {
    type Err = ParseTaskError;
    fn from_str(s: &str) -> Result<Task, ParseTaskError> {
        match s.trim().to_ascii_lowercase().as_str() {
            "stationary" | "static" => Ok(Task::Stationary),
            "moving" => Ok(Task::Moving),
            _ => Err(ParseTaskError(s.to_string())),
        }
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Task::Stationary => "stationary",
            Task::Moving => "moving",
        })
    }
}

/// An invalid [`WorldConfig`] field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("world config: {field} = {value} is outside {lo}..={hi}")]
pub struct WorldConfigError {
    /// Field name.
    pub field: &'static str,
    /// Offending value.
    pub value: f64,
    /// Lowest allowed value.
    pub lo: f64,
    /// Highest allowed value.
    pub hi: f64,
}

/// World generation parameters. `Default` is the built-in SITL world; ranges are checked by
/// [`WorldConfig::validate`] and enforced (clamped) by [`World::with_config`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct WorldConfig {
    /// Half side of the square task area centred on the origin (m). Default 100, range 60..=500.
    pub half_extent_m: f64,
    /// Forest band generated beyond the task area so the view never ends at a bare edge (m).
    /// Default 60, range 0..=200.
    pub margin_m: f64,
    /// Terrain grid spacing (m). Default 2, range 0.5..=10.
    pub terrain_cell_m: f64,
    /// Terrain relief: peak amplitude of the summed noise octaves (m). Default 3, range 0..=20.
    pub relief_m: f64,
    /// Ground area per tree (m^2), i.e. inverse density. Default 95, range 20..=10000.
    pub tree_area_m2: f64,
    /// Ground area per rock (m^2). Default 450, range 20..=100000.
    pub rock_area_m2: f64,
    /// Tree height range (m). Default 6..20, range 2..=40.
    pub tree_height_min_m: f64,
    /// See `tree_height_min_m`.
    pub tree_height_max_m: f64,
    /// Trunk radius range (m). Default 0.2..0.5, range 0.05..=2.
    pub trunk_radius_min_m: f64,
    /// See `trunk_radius_min_m`.
    pub trunk_radius_max_m: f64,
    /// Fraction of trees that are conifers (cone canopy); the rest are broadleaf (ellipsoid).
    /// Default 0.6, range 0..=1.
    pub conifer_fraction: f64,
    /// Truck's fixed spot, north (m). Default 0.
    pub truck_north_m: f64,
    /// Truck's fixed spot, east (m). Default 0.
    pub truck_east_m: f64,
    /// Truck heading at its fixed spot (deg, 0 = north, 90 = east). Default 35.
    pub truck_heading_deg: f64,
    /// Radius of the moving truck's circular path (m); the truck turns right. Default 12,
    /// range 5..=50.
    pub truck_path_radius_m: f64,
    /// Speed of the moving truck (m/s). Default 1.8, range 0..=10.
    pub truck_speed_mps: f64,
    /// Ground kept free of trees and rocks on each side of the truck's path, beyond the truck's
    /// half width (m). Default 4, range 0..=30.
    pub path_clearance_m: f64,
    /// Start points' distance from the truck (m). Default 30..80.
    pub start_min_dist_m: f64,
    /// See `start_min_dist_m`.
    pub start_max_dist_m: f64,
    /// Obstacle-free radius around every start point (m). Default 3, range 0.5..=20.
    pub start_clearance_m: f64,
    /// Number of training start points. Default 24, range 1..=200.
    pub train_starts: usize,
    /// Number of evaluation start points. Default 10, range 1..=200.
    pub eval_starts: usize,
    /// Number of extra training-region start points, for on-policy collection from more start
    /// geometries than the 24 training starts. They are placed after the trees and rocks (in
    /// clearings, on their own random stream), so adding them changes nothing else in the world.
    /// Default 48, range 0..=200.
    pub extra_starts: usize,
    /// Number of held-out training-region start points, placed like `extra_starts` (after them,
    /// apart from every other start): a learning choice made with the extra starts is judged on
    /// these, never on the evaluation starts. Default 24, range 0..=200.
    pub holdout_starts: usize,
    /// Success radius around the truck's centre (m). Default 5.
    pub reach_radius_m: f64,
    /// Episode time limit (s). Default 60.
    pub episode_timeout_s: f64,
    /// Vehicle collision radius (m). Default 0.3.
    pub vehicle_radius_m: f64,
    /// Sun azimuth (deg from north towards east). Default 120.
    pub sun_azimuth_deg: f64,
    /// Sun elevation above the horizon (deg). Default 22 (low: glare when flying towards it).
    pub sun_elevation_deg: f64,
    /// Cell size of the obstacle lookup grid (m). Default 4, range 1..=50.
    pub obstacle_cell_m: f64,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            half_extent_m: 100.0,
            margin_m: 60.0,
            terrain_cell_m: 2.0,
            relief_m: 3.0,
            tree_area_m2: 95.0,
            rock_area_m2: 450.0,
            tree_height_min_m: 6.0,
            tree_height_max_m: 20.0,
            trunk_radius_min_m: 0.2,
            trunk_radius_max_m: 0.5,
            conifer_fraction: 0.6,
            truck_north_m: 0.0,
            truck_east_m: 0.0,
            truck_heading_deg: 35.0,
            truck_path_radius_m: 12.0,
            truck_speed_mps: 1.8,
            path_clearance_m: 4.0,
            start_min_dist_m: 30.0,
            start_max_dist_m: 80.0,
            start_clearance_m: 3.0,
            train_starts: 24,
            eval_starts: 10,
            extra_starts: 48,
            holdout_starts: 24,
            reach_radius_m: 5.0,
            episode_timeout_s: 60.0,
            vehicle_radius_m: 0.3,
            sun_azimuth_deg: 120.0,
            sun_elevation_deg: 22.0,
            obstacle_cell_m: 4.0,
        }
    }
}

impl WorldConfig {
    fn ranges(&mut self) -> Vec<(&'static str, &mut f64, f64, f64)> {
        vec![
            ("half_extent_m", &mut self.half_extent_m, 60.0, 500.0),
            ("margin_m", &mut self.margin_m, 0.0, 200.0),
            ("terrain_cell_m", &mut self.terrain_cell_m, 0.5, 10.0),
            ("relief_m", &mut self.relief_m, 0.0, 20.0),
            ("tree_area_m2", &mut self.tree_area_m2, 20.0, 10000.0),
            ("rock_area_m2", &mut self.rock_area_m2, 20.0, 100000.0),
            ("tree_height_min_m", &mut self.tree_height_min_m, 2.0, 40.0),
            ("tree_height_max_m", &mut self.tree_height_max_m, 2.0, 40.0),
            (
                "trunk_radius_min_m",
                &mut self.trunk_radius_min_m,
                0.05,
                2.0,
            ),
            (
                "trunk_radius_max_m",
                &mut self.trunk_radius_max_m,
                0.05,
                2.0,
            ),
            ("conifer_fraction", &mut self.conifer_fraction, 0.0, 1.0),
            ("truck_north_m", &mut self.truck_north_m, -400.0, 400.0),
            ("truck_east_m", &mut self.truck_east_m, -400.0, 400.0),
            (
                "truck_heading_deg",
                &mut self.truck_heading_deg,
                -360.0,
                360.0,
            ),
            (
                "truck_path_radius_m",
                &mut self.truck_path_radius_m,
                5.0,
                50.0,
            ),
            ("truck_speed_mps", &mut self.truck_speed_mps, 0.0, 10.0),
            ("path_clearance_m", &mut self.path_clearance_m, 0.0, 30.0),
            ("start_min_dist_m", &mut self.start_min_dist_m, 5.0, 400.0),
            ("start_max_dist_m", &mut self.start_max_dist_m, 5.0, 400.0),
            ("start_clearance_m", &mut self.start_clearance_m, 0.5, 20.0),
            ("reach_radius_m", &mut self.reach_radius_m, 0.5, 50.0),
            (
                "episode_timeout_s",
                &mut self.episode_timeout_s,
                1.0,
                3600.0,
            ),
            ("vehicle_radius_m", &mut self.vehicle_radius_m, 0.01, 3.0),
            ("sun_azimuth_deg", &mut self.sun_azimuth_deg, -360.0, 360.0),
            ("sun_elevation_deg", &mut self.sun_elevation_deg, 1.0, 90.0),
            ("obstacle_cell_m", &mut self.obstacle_cell_m, 1.0, 50.0),
        ]
    }

    /// Checks every field against its documented range (and min <= max pairs).
    pub fn validate(&self) -> Result<(), WorldConfigError> {
        let mut c = self.clone();
        for (field, v, lo, hi) in c.ranges() {
            if !(v.is_finite() && *v >= lo && *v <= hi) {
                return Err(WorldConfigError {
                    field,
                    value: *v,
                    lo,
                    hi,
                });
            }
        }
        let counts = [
            ("train_starts", self.train_starts),
            ("eval_starts", self.eval_starts),
        ];
        for (field, n) in counts {
            if !(1..=200).contains(&n) {
                return Err(WorldConfigError {
                    field,
                    value: n as f64,
                    lo: 1.0,
                    hi: 200.0,
                });
            }
        }
        for (field, n) in [("extra_starts", self.extra_starts), ("holdout_starts", self.holdout_starts)] {
            if n > 200 {
                return Err(WorldConfigError {
                    field,
                    value: n as f64,
                    lo: 0.0,
                    hi: 200.0,
                });
            }
        }
        let pairs = [
            (
                "tree_height_max_m",
                self.tree_height_min_m,
                self.tree_height_max_m,
            ),
            (
                "trunk_radius_max_m",
                self.trunk_radius_min_m,
                self.trunk_radius_max_m,
            ),
            (
                "start_max_dist_m",
                self.start_min_dist_m,
                self.start_max_dist_m,
            ),
        ];
        for (field, lo, hi) in pairs {
            if hi < lo {
                return Err(WorldConfigError {
                    field,
                    value: hi,
                    lo,
                    hi: f64::INFINITY,
                });
            }
        }
        Ok(())
    }

    /// A copy with every field forced into its range (non-finite values take the default).
    pub fn sanitized(&self) -> WorldConfig {
        let def = WorldConfig::default();
        let mut d = def.clone();
        let defaults: Vec<f64> = d.ranges().into_iter().map(|(_, v, _, _)| *v).collect();
        let mut c = self.clone();
        for ((_, v, lo, hi), dv) in c.ranges().into_iter().zip(defaults) {
            *v = if v.is_finite() { v.clamp(lo, hi) } else { dv };
        }
        c.train_starts = c.train_starts.clamp(1, 200);
        c.eval_starts = c.eval_starts.clamp(1, 200);
        c.extra_starts = c.extra_starts.min(200);
        c.holdout_starts = c.holdout_starts.min(200);
        c.tree_height_max_m = c.tree_height_max_m.max(c.tree_height_min_m);
        c.trunk_radius_max_m = c.trunk_radius_max_m.max(c.trunk_radius_min_m);
        c.start_max_dist_m = c.start_max_dist_m.max(c.start_min_dist_m);
        c
    }

    /// Unit vector towards the sun (NED).
    pub fn sun_dir_ned(&self) -> Vector3<f64> {
        let az = self.sun_azimuth_deg.to_radians();
        let el = self.sun_elevation_deg.to_radians();
        Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), -el.sin())
    }
}

/// Canopy shape of a tree.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum TreeKind {
    /// Cone canopy from `canopy_bottom_m` to `canopy_top_m`.
    Conifer,
    /// Ellipsoid canopy spanning `canopy_bottom_m` to `canopy_top_m`.
    Broadleaf,
}

/// A tree: vertical trunk cylinder plus a canopy. Elevations are up-positive metres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tree {
    /// Trunk axis, north (m).
    pub north_m: f64,
    /// Trunk axis, east (m).
    pub east_m: f64,
    /// Ground elevation at the trunk (m); the trunk reaches 0.5 m below it.
    pub base_height_m: f64,
    /// Trunk radius (m).
    pub trunk_radius_m: f64,
    /// Trunk length above `base_height_m` (m); its upper part is hidden in the canopy.
    pub trunk_height_m: f64,
    /// Canopy horizontal radius (m).
    pub canopy_radius_m: f64,
    /// Elevation of the canopy's lowest point (m).
    pub canopy_bottom_m: f64,
    /// Elevation of the tree top (m).
    pub canopy_top_m: f64,
    /// Canopy shape.
    pub kind: TreeKind,
}

/// A rock: a sphere, partly buried in the ground.
#[derive(Debug, Clone, PartialEq)]
pub struct Rock {
    /// Centre (NED, m).
    pub center_ned: Vector3<f64>,
    /// Radius (m).
    pub radius_m: f64,
}

/// A start point on the ground.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StartPoint {
    /// Index within its set (training or evaluation).
    pub index: usize,
    /// North (m).
    pub north_m: f64,
    /// East (m).
    pub east_m: f64,
    /// Initial heading (rad, 0 = north, clockwise from above), drawn from the seed.
    pub heading_rad: f64,
}

/// A start's geometry ([`World::start_geometry`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StartGeometry {
    /// Horizontal distance to the stationary truck's centre, m.
    pub truck_dist_m: f64,
    /// Bearing of the truck minus the heading, rad in [-pi, pi) (0: ahead, positive: right).
    pub truck_off_heading_rad: f64,
    /// Sun azimuth minus the heading, rad in [-pi, pi) (0: flying into the sun).
    pub sun_off_heading_rad: f64,
}

/// Pose of the truck: centre of its bounding box and heading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruckPose {
    /// Centre of the truck's 7 x 2.5 x 3 m bounding box (NED, m).
    pub center_ned: Vector3<f64>,
    /// Heading (rad, 0 = north, clockwise from above).
    pub heading_rad: f64,
}

/// What a collision or ray hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HitKind {
    /// Terrain.
    Ground,
    /// Tree trunk or canopy.
    Tree,
    /// Rock.
    Rock,
    /// The target truck.
    Truck,
}

impl fmt::Display for HitKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            HitKind::Ground => "ground",
            HitKind::Tree => "tree",
            HitKind::Rock => "rock",
            HitKind::Truck => "truck",
        })
    }
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Outcome {
    /// Within the reach radius of the truck's centre.
    Reached,
    /// Contact with an obstacle, the truck or (outside take-off/landing) the ground.
    Collision(HitKind),
    /// The time limit passed.
    Timeout,
}

impl fmt::Display for Outcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Outcome::Reached => f.write_str("reached"),
            Outcome::Collision(k) => write!(f, "collision:{k}"),
            Outcome::Timeout => f.write_str("timeout"),
        }
    }
}

/// An obstacle summarised for avoidance and gaze logic.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Obstacle {
    /// Tree or rock.
    pub kind: HitKind,
    /// Index into `World::trees` or `World::rocks`.
    pub index: usize,
    /// Tree: on the trunk axis, half way between ground and top; rock: sphere centre (NED).
    pub center_ned: Vector3<f64>,
    /// Horizontal radius (tree: canopy radius; rock: radius) (m).
    pub radius_m: f64,
    /// Half of the vertical extent (tree: half its height; rock: radius) (m).
    pub half_height_m: f64,
}

/// A ray-cast result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayHit {
    /// Distance along the (normalised) ray (m).
    pub distance_m: f64,
    /// What was hit.
    pub kind: HitKind,
    /// Hit point (NED).
    pub point_ned: Vector3<f64>,
    /// Unit surface normal at the hit (NED).
    pub normal_ned: Vector3<f64>,
}

/// Detailed hit for the renderer: `id` is the tree/rock index or truck part; `part` is 0 for a
/// trunk, 1 for a canopy.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SurfHit {
    pub t: f64,
    pub kind: HitKind,
    pub id: u32,
    pub part: u8,
    pub normal: Vector3<f64>,
}

/// Truck pose prepared for fast local-frame transforms.
#[derive(Debug, Clone, Copy)]
pub(crate) struct TruckFrame {
    pub center: Vector3<f64>,
    pub cos: f64,
    pub sin: f64,
}

impl TruckFrame {
    pub fn new(p: &TruckPose) -> TruckFrame {
        TruckFrame {
            center: p.center_ned,
            cos: p.heading_rad.cos(),
            sin: p.heading_rad.sin(),
        }
    }
    #[inline(always)]
    pub fn dir_to_local(&self, v: &Vector3<f64>) -> [f64; 3] {
        [
            self.cos * v.x + self.sin * v.y,
            -self.sin * v.x + self.cos * v.y,
            v.z,
        ]
    }
    #[inline(always)]
    pub fn to_local(&self, p: &Vector3<f64>) -> [f64; 3] {
        self.dir_to_local(&(p - self.center))
    }
    #[inline(always)]
    pub fn dir_to_world(&self, l: &[f64; 3]) -> Vector3<f64> {
        Vector3::new(
            self.cos * l[0] - self.sin * l[1],
            self.sin * l[0] + self.cos * l[1],
            l[2],
        )
    }
}

/// Uniform 2-D grid of obstacle ids (trees first, then rocks at `id - n_trees`).
#[derive(Debug, Clone)]
pub(crate) struct ObstacleGrid {
    pub x0: f64,
    pub y0: f64,
    pub cell_m: f64,
    pub n: usize,
    start: Vec<u32>,
    items: Vec<u32>,
    /// Highest obstacle elevation in each cell (m, up-positive).
    top: Vec<f64>,
}

impl ObstacleGrid {
    #[inline(always)]
    fn cell(&self, i: usize, j: usize) -> &[u32] {
        let k = i * self.n + j;
        &self.items[self.start[k] as usize..self.start[k + 1] as usize]
    }
    /// Cell index range overlapping the square `[x - r, x + r] x [y - r, y + r]`.
    fn range(&self, x: f64, y: f64, r: f64) -> Option<(usize, usize, usize, usize)> {
        let inv = 1.0 / self.cell_m;
        let lo_i = ((x - r - self.x0) * inv).floor();
        let hi_i = ((x + r - self.x0) * inv).floor();
        let lo_j = ((y - r - self.y0) * inv).floor();
        let hi_j = ((y + r - self.y0) * inv).floor();
        let n = self.n as f64;
        if !(lo_i.is_finite() && hi_i.is_finite() && lo_j.is_finite() && hi_j.is_finite()) {
            return None;
        }
        if hi_i < 0.0 || hi_j < 0.0 || lo_i >= n || lo_j >= n {
            return None;
        }
        Some((
            lo_i.max(0.0) as usize,
            hi_i.min(n - 1.0) as usize,
            lo_j.max(0.0) as usize,
            hi_j.min(n - 1.0) as usize,
        ))
    }
}

/// The generated world. Immutable after generation; share it with `Arc`.
#[derive(Debug, Clone)]
pub struct World {
    /// Generation seed.
    pub seed: u64,
    /// The (sanitized) configuration it was generated with.
    pub config: WorldConfig,
    /// Trees.
    pub trees: Vec<Tree>,
    /// Rocks.
    pub rocks: Vec<Rock>,
    train: Vec<StartPoint>,
    eval: Vec<StartPoint>,
    extra: Vec<StartPoint>,
    holdout: Vec<StartPoint>,
    pub(crate) terrain: Terrain,
    pub(crate) grid: ObstacleGrid,
    truck_base_h: f64,
    path_center: (f64, f64),
    max_top_h: f64,
    min_obstacle_h: f64,
}

/// Smoothstep value noise on a random lattice (for terrain generation).
struct Lattice {
    n: usize,
    spacing: f64,
    x0: f64,
    v: Vec<f64>,
}

impl Lattice {
    fn new(rng: &mut ChaCha8Rng, x0: f64, extent: f64, spacing: f64) -> Lattice {
        let n = (extent / spacing).ceil() as usize + 2;
        let v = (0..n * n)
            .map(|_| rng.random::<f64>() * 2.0 - 1.0)
            .collect();
        Lattice { n, spacing, x0, v }
    }
    fn sample(&self, x: f64, y: f64) -> f64 {
        let gx = ((x - self.x0) / self.spacing).max(0.0);
        let gy = ((y - self.x0) / self.spacing).max(0.0);
        let i = (gx.floor() as usize).min(self.n - 2);
        let j = (gy.floor() as usize).min(self.n - 2);
        let s = gx - i as f64;
        let r = gy - j as f64;
        let s = s * s * (3.0 - 2.0 * s);
        let r = r * r * (3.0 - 2.0 * r);
        let at = |a: usize, b: usize| self.v[a * self.n + b];
        let a = at(i, j) + (at(i + 1, j) - at(i, j)) * s;
        let b = at(i, j + 1) + (at(i + 1, j + 1) - at(i, j + 1)) * s;
        a + (b - a) * r
    }
}

/// The geometry every generation phase shares: the world's square and the truck's path.
struct Layout {
    /// South-west corner (north = east = x0), m.
    x0: f64,
    world_half: f64,
    /// Terrain nodes per side minus one, and their spacing, m.
    n: usize,
    cell: f64,
    /// The truck's start (north, east), m, and its circular path (centre, radius).
    tn: f64,
    te: f64,
    path_center: (f64, f64),
    radius: f64,
}

impl Layout {
    fn new(cfg: &WorldConfig) -> Layout {
        let world_half = cfg.half_extent_m + cfg.margin_m;
        let n = ((2.0 * world_half) / cfg.terrain_cell_m).ceil() as usize;
        let heading = cfg.truck_heading_deg.to_radians();
        let (tn, te) = (cfg.truck_north_m, cfg.truck_east_m);
        let radius = cfg.truck_path_radius_m;
        Layout {
            x0: -world_half,
            world_half,
            n,
            cell: 2.0 * world_half / n as f64,
            tn,
            te,
            // Path centre to the truck's right (it turns right).
            path_center: (tn - radius * heading.sin(), te + radius * heading.cos()),
            radius,
        }
    }

    fn area_m2(&self) -> f64 {
        (2.0 * self.world_half).powi(2)
    }

    /// Distance from (x, y) to the truck's path circle, m.
    fn path_dist(&self, x: f64, y: f64) -> f64 {
        ((x - self.path_center.0).hypot(y - self.path_center.1) - self.radius).abs()
    }
}

/// Distance from (x, y) to the nearest start point, m.
fn nearest_start_m(starts: &[(f64, f64)], x: f64, y: f64) -> f64 {
    starts.iter().map(|&(ax, ay)| (ax - x).hypot(ay - y)).fold(f64::INFINITY, f64::min)
}

/// Terrain (random stream 1): four octaves of value noise scaled by `relief_m`, flattened
/// around the truck's path.
fn generate_terrain(seed: u64, cfg: &WorldConfig, lay: &Layout) -> Terrain {
    let mut rng = stream_rng(seed, 1);
    let octaves = [(45.0, 0.50), (18.0, 0.27), (7.0, 0.15), (3.0, 0.08)];
    let lattices: Vec<(Lattice, f64)> = octaves
        .iter()
        .map(|&(sp, amp)| {
            (
                Lattice::new(&mut rng, lay.x0 - sp, 2.0 * lay.world_half + 2.0 * sp, sp),
                amp,
            )
        })
        .collect();
    let natural = |x: f64, y: f64| -> f64 {
        cfg.relief_m
            * lattices
                .iter()
                .map(|(l, a)| a * l.sample(x, y))
                .sum::<f64>()
    };
    let flat_h = natural(lay.path_center.0, lay.path_center.1);
    let flat_r = lay.radius + TRUCK_WIDTH_M + cfg.path_clearance_m;
    let mut h = Vec::with_capacity((lay.n + 1) * (lay.n + 1));
    for i in 0..=lay.n {
        for j in 0..=lay.n {
            let x = lay.x0 + i as f64 * lay.cell;
            let y = lay.x0 + j as f64 * lay.cell;
            let r = ((x - lay.path_center.0).powi(2) + (y - lay.path_center.1).powi(2)).sqrt();
            let w = ((r - flat_r) / 12.0).clamp(0.0, 1.0);
            let w = w * w * (3.0 - 2.0 * w);
            h.push(flat_h + (natural(x, y) - flat_h) * w);
        }
    }
    Terrain::from_nodes(lay.x0, lay.x0, lay.cell, lay.n, h)
}

/// Start points (random stream 2): the training, then the evaluation set, each spread around
/// the truck between `start_min_dist_m` and `start_max_dist_m`, away from the path and each
/// other, on moderate slopes. Returns (train, eval, every start's position).
fn place_starts(
    seed: u64,
    cfg: &WorldConfig,
    lay: &Layout,
    terrain: &Terrain,
) -> (Vec<StartPoint>, Vec<StartPoint>, Vec<(f64, f64)>) {
    let mut rng = stream_rng(seed, 2);
    let lim = cfg.half_extent_m - cfg.start_clearance_m;
    let path_excl = lay.radius + TRUCK_WIDTH_M + cfg.path_clearance_m + cfg.start_clearance_m;
    let mut all: Vec<(f64, f64)> = Vec::new();
    let make_set = |count: usize, rng: &mut ChaCha8Rng, all: &mut Vec<(f64, f64)>| {
        let offset = rng.random::<f64>() * TAU;
        let mut out = Vec::with_capacity(count);
        for k in 0..count {
            let mut chosen = None;
            for attempt in 0..4000 {
                let frac = if attempt < 2000 {
                    0.1 + 0.8 * rng.random::<f64>()
                } else {
                    rng.random::<f64>() * count as f64
                };
                let ang = offset + TAU * (k as f64 + frac) / count as f64;
                let (d2lo, d2hi) = (cfg.start_min_dist_m.powi(2), cfg.start_max_dist_m.powi(2));
                let dist = (d2lo + (d2hi - d2lo) * rng.random::<f64>()).sqrt();
                let (x, y) = (lay.tn + dist * ang.cos(), lay.te + dist * ang.sin());
                if x.abs() > lim || y.abs() > lim {
                    continue;
                }
                if ((x - lay.path_center.0).powi(2) + (y - lay.path_center.1).powi(2)).sqrt()
                    < path_excl
                {
                    continue;
                }
                let spacing = if attempt < 3000 {
                    8.0
                } else {
                    2.0 * cfg.start_clearance_m
                };
                if all.iter().any(|&(ax, ay)| (ax - x).hypot(ay - y) < spacing) {
                    continue;
                }
                // Moderate slope for take-off.
                if takeoff_relief_m(terrain, x, y, cfg.start_clearance_m) > 1.2 && attempt < 3500 {
                    continue;
                }
                chosen = Some((x, y));
                break;
            }
            let (x, y) = chosen.unwrap_or_else(|| {
                // Unreachable in practice: fall back to a deterministic ring point.
                let ang = offset + TAU * k as f64 / count as f64;
                let dist = 0.5 * (cfg.start_min_dist_m + cfg.start_max_dist_m);
                (lay.tn + dist * ang.cos(), lay.te + dist * ang.sin())
            });
            all.push((x, y));
            out.push(StartPoint {
                index: k,
                north_m: x,
                east_m: y,
                heading_rad: rng.random::<f64>() * TAU,
            });
        }
        out
    };
    let train = make_set(cfg.train_starts, &mut rng, &mut all);
    let eval = make_set(cfg.eval_starts, &mut rng, &mut all);
    (train, eval, all)
}

/// Height difference (m) between the highest and lowest of the four ground points `c` m north,
/// south, east and west of (x, y): a start's take-off slope.
/// A distance test `exact` (on the horizontal distance `hypot(dx, dy)` against about `lim_m`)
/// decided by the squared distance where it is far from the limit, and by `exact` itself within
/// a relative 1e-9 of it: the same answer as `exact` (whose hypot and rounding are far inside
/// that margin), for a multiply-add instead of a libm call on most points.
#[inline(always)]
fn within(dx: f64, dy: f64, lim_m: f64, exact: impl FnOnce() -> bool) -> bool {
    let d2 = dx * dx + dy * dy;
    let l2 = lim_m * lim_m;
    if !(d2.is_finite() && l2.is_finite()) {
        return exact();
    }
    if d2 < l2 * (1.0 - 1e-9) {
        true
    } else if d2 > l2 * (1.0 + 1e-9) {
        false
    } else {
        exact()
    }
}

fn takeoff_relief_m(terrain: &Terrain, x: f64, y: f64, c: f64) -> f64 {
    let hs = [
        terrain.height(x + c, y),
        terrain.height(x - c, y),
        terrain.height(x, y + c),
        terrain.height(x, y - c),
    ];
    let (lo, hi) = hs
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| (l.min(v), h.max(v)));
    hi - lo
}

/// `count` start points in the finished world (trees and rocks placed), spread around the truck
/// like [`place_starts`]' sets (one per sector of `count` equal sectors, same distance range, off
/// the path, on moderate slopes), at least 8 m from every point in `taken` (which they join), and
/// in a clearing: no tree or rock footprint within `start_clearance_m` + 0.5 m, the margin
/// [`plant_trees`] keeps around the other starts.
fn place_clearing_starts(
    w: &World,
    lay: &Layout,
    count: usize,
    rng: &mut ChaCha8Rng,
    taken: &mut Vec<(f64, f64)>,
) -> Vec<StartPoint> {
    let cfg = &w.config;
    let lim = cfg.half_extent_m - cfg.start_clearance_m;
    let path_excl = lay.radius + TRUCK_WIDTH_M + cfg.path_clearance_m + cfg.start_clearance_m;
    let offset = rng.random::<f64>() * TAU;
    let (d2lo, d2hi) = (cfg.start_min_dist_m.powi(2), cfg.start_max_dist_m.powi(2));
    let mut out = Vec::with_capacity(count);
    for k in 0..count {
        let mut chosen = None;
        for attempt in 0..20_000 {
            // Within the point's own sector first, then anywhere on the ring.
            let frac = if attempt < 10_000 {
                0.1 + 0.8 * rng.random::<f64>()
            } else {
                rng.random::<f64>() * count as f64
            };
            let ang = offset + TAU * (k as f64 + frac) / count as f64;
            let dist = (d2lo + (d2hi - d2lo) * rng.random::<f64>()).sqrt();
            let (x, y) = (lay.tn + dist * ang.cos(), lay.te + dist * ang.sin());
            if x.abs() > lim
                || y.abs() > lim
                || (x - lay.path_center.0).hypot(y - lay.path_center.1) < path_excl
                || taken.iter().any(|&(ax, ay)| within(ax - x, ay - y, 8.0, || (ax - x).hypot(ay - y) < 8.0))
            {
                continue;
            }
            let c = cfg.start_clearance_m;
            if takeoff_relief_m(&w.terrain, x, y, c) > 1.2 {
                continue;
            }
            let ground = Vector3::new(x, y, -w.ground_height_m(x, y));
            if w.any_obstacle_near(&ground, c + 0.5) {
                continue;
            }
            chosen = Some((x, y));
            break;
        }
        // A dense forest may have no clearing left: the set is then shorter than `count`.
        let Some((x, y)) = chosen else {
            log::warn!("only {} of {count} clearing start points found", out.len());
            break;
        };
        taken.push((x, y));
        out.push(StartPoint {
            index: out.len(),
            north_m: x,
            east_m: y,
            heading_rad: rng.random::<f64>() * TAU,
        });
    }
    out
}

/// Trees (random stream 3): conifers and broadleaves at `tree_area_m2` per tree, off the truck's
/// path and the start points, trunks apart.
fn plant_trees(seed: u64, cfg: &WorldConfig, lay: &Layout, terrain: &Terrain, starts: &[(f64, f64)]) -> Vec<Tree> {
    let mut rng = stream_rng(seed, 3);
    let target = (lay.area_m2() / cfg.tree_area_m2).round() as usize;
    let path_keep = 0.5 * TRUCK_WIDTH_M + cfg.path_clearance_m;
    let mut trees: Vec<Tree> = Vec::with_capacity(target);
    let mut tries = 0;
    while trees.len() < target && tries < target * 30 {
        tries += 1;
        let x = lay.x0 + rng.random::<f64>() * 2.0 * lay.world_half;
        let y = lay.x0 + rng.random::<f64>() * 2.0 * lay.world_half;
        let u: f64 = rng.random();
        let hgt = cfg.tree_height_min_m
            + (cfg.tree_height_max_m - cfg.tree_height_min_m) * u.powf(0.8);
        let conifer = rng.random::<f64>() < cfg.conifer_fraction;
        let size = (hgt - cfg.tree_height_min_m)
            / (cfg.tree_height_max_m - cfg.tree_height_min_m).max(1e-9);
        let trunk_r = cfg.trunk_radius_min_m
            + (cfg.trunk_radius_max_m - cfg.trunk_radius_min_m)
                * (0.25 + 0.75 * size)
                * rng.random_range(0.75..1.0);
        let (canopy_r, bottom_frac) = if conifer {
            (
                hgt * rng.random_range(0.17..0.24),
                rng.random_range(0.05..0.22),
            )
        } else {
            (
                hgt * rng.random_range(0.22..0.30),
                rng.random_range(0.25..0.45),
            )
        };
        let foot = canopy_r.max(trunk_r);
        if lay.path_dist(x, y) < path_keep + foot
            || nearest_start_m(starts, x, y) < cfg.start_clearance_m + foot + 0.5
        {
            continue;
        }
        if trees
            .iter()
            .any(|t| (t.north_m - x).hypot(t.east_m - y) < t.trunk_radius_m + trunk_r + 1.8)
        {
            continue;
        }
        let base = terrain.height(x, y);
        let trunk_h = if conifer {
            0.75 * hgt
        } else {
            hgt * (bottom_frac + 0.5 * (1.0 - bottom_frac))
        };
        trees.push(Tree {
            north_m: x,
            east_m: y,
            base_height_m: base,
            trunk_radius_m: trunk_r,
            trunk_height_m: trunk_h,
            canopy_radius_m: canopy_r,
            canopy_bottom_m: base + hgt * bottom_frac,
            canopy_top_m: base + hgt,
            kind: if conifer {
                TreeKind::Conifer
            } else {
                TreeKind::Broadleaf
            },
        });
    }
    trees
}

/// Rocks (random stream 4): partly buried spheres at `rock_area_m2` per rock, off the path, the
/// starts, the trunks and each other.
fn place_rocks(
    seed: u64,
    cfg: &WorldConfig,
    lay: &Layout,
    terrain: &Terrain,
    starts: &[(f64, f64)],
    trees: &[Tree],
) -> Vec<Rock> {
    let mut rng = stream_rng(seed, 4);
    let target = (lay.area_m2() / cfg.rock_area_m2).round() as usize;
    let path_keep = 0.5 * TRUCK_WIDTH_M + cfg.path_clearance_m;
    let mut rocks: Vec<Rock> = Vec::with_capacity(target);
    let mut tries = 0;
    while rocks.len() < target && tries < target * 30 {
        tries += 1;
        let x = lay.x0 + rng.random::<f64>() * 2.0 * lay.world_half;
        let y = lay.x0 + rng.random::<f64>() * 2.0 * lay.world_half;
        let u: f64 = rng.random();
        let r = 0.3 + 1.3 * u * u;
        let bury = rng.random_range(-0.45..0.15);
        if lay.path_dist(x, y) < path_keep + r || nearest_start_m(starts, x, y) < cfg.start_clearance_m + r + 0.5
        {
            continue;
        }
        if trees
            .iter()
            .any(|t| (t.north_m - x).hypot(t.east_m - y) < t.trunk_radius_m + r + 0.3)
        {
            continue;
        }
        if rocks
            .iter()
            .any(|k| (k.center_ned.x - x).hypot(k.center_ned.y - y) < k.radius_m + r)
        {
            continue;
        }
        let elev = terrain.height(x, y) + bury * r;
        rocks.push(Rock {
            center_ned: Vector3::new(x, y, -elev),
            radius_m: r,
        });
    }
    rocks
}

/// The obstacle grid: per cell, the trees and rocks whose footprint overlaps it (exact circle /
/// cell test) and the highest obstacle top.
fn build_obstacle_grid(cfg: &WorldConfig, lay: &Layout, trees: &[Tree], rocks: &[Rock]) -> ObstacleGrid {
    let (x0, world_half) = (lay.x0, lay.world_half);
    let gn = ((2.0 * world_half) / cfg.obstacle_cell_m).ceil() as usize;
    let gcell = 2.0 * world_half / gn as f64;
    let mut lists: Vec<Vec<u32>> = vec![Vec::new(); gn * gn];
    let mut top = vec![f64::NEG_INFINITY; gn * gn];
    let mut grid = ObstacleGrid {
        x0,
        y0: x0,
        cell_m: gcell,
        n: gn,
        start: Vec::new(),
        items: Vec::new(),
        top: Vec::new(),
    };
    let mut insert = |id: u32, x: f64, y: f64, r: f64, top_h: f64, grid: &ObstacleGrid| {
        if let Some((i0, i1, j0, j1)) = grid.range(x, y, r) {
            for i in i0..=i1 {
                for j in j0..=j1 {
                    // Exact circle / cell overlap.
                    let cx = (x).clamp(x0 + i as f64 * gcell, x0 + (i + 1) as f64 * gcell);
                    let cy = (y).clamp(x0 + j as f64 * gcell, x0 + (j + 1) as f64 * gcell);
                    if (cx - x).hypot(cy - y) <= r {
                        lists[i * gn + j].push(id);
                        top[i * gn + j] = top[i * gn + j].max(top_h);
                    }
                }
            }
        }
    };
    for (k, t) in trees.iter().enumerate() {
        insert(
            k as u32,
            t.north_m,
            t.east_m,
            t.canopy_radius_m.max(t.trunk_radius_m),
            t.canopy_top_m,
            &grid,
        );
    }
    let nt = trees.len() as u32;
    for (k, r) in rocks.iter().enumerate() {
        insert(
            nt + k as u32,
            r.center_ned.x,
            r.center_ned.y,
            r.radius_m,
            -r.center_ned.z + r.radius_m,
            &grid,
        );
    }
    let mut start = Vec::with_capacity(gn * gn + 1);
    let mut items = Vec::new();
    for l in &lists {
        start.push(items.len() as u32);
        items.extend_from_slice(l);
    }
    start.push(items.len() as u32);
    grid.start = start;
    grid.items = items;
    grid.top = top;
    grid
}

fn stream_rng(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(stream);
    r
}

impl World {
    /// Generates the default world for `seed`.
    pub fn generate(seed: u64) -> World {
        World::with_config(seed, WorldConfig::default())
    }

    /// Generates a world for `seed` with `cfg`. Out-of-range fields are clamped (see
    /// [`WorldConfig::validate`] to reject them instead). The phases run in order, each on its
    /// own random stream of `seed` (so a phase's change leaves the others' draws alone): terrain,
    /// start points, trees, rocks, the obstacle grid over trees and rocks, then the extra and
    /// held-out start points in the clearings that are left.
    pub fn with_config(seed: u64, cfg: WorldConfig) -> World {
        if let Err(e) = cfg.validate() {
            log::warn!("{e}; clamping");
        }
        let cfg = cfg.sanitized();
        let lay = Layout::new(&cfg);
        let terrain = generate_terrain(seed, &cfg, &lay);
        let (train, eval, starts) = place_starts(seed, &cfg, &lay, &terrain);
        let trees = plant_trees(seed, &cfg, &lay, &terrain, &starts);
        let rocks = place_rocks(seed, &cfg, &lay, &terrain, &starts, &trees);
        let grid = build_obstacle_grid(&cfg, &lay, &trees, &rocks);
        let max_top_h = grid.top.iter().cloned().fold(terrain.max_h, f64::max);
        let min_obstacle_h = trees
            .iter()
            .map(|t| t.base_height_m - 0.5)
            .chain(rocks.iter().map(|r| -r.center_ned.z - r.radius_m))
            .fold(terrain.min_h, f64::min)
            - 0.01;

        let truck_base_h = terrain.height(lay.tn, lay.te);
        let mut w = World {
            seed,
            config: cfg,
            trees,
            rocks,
            train,
            eval,
            extra: Vec::new(),
            holdout: Vec::new(),
            terrain,
            grid,
            truck_base_h,
            path_center: lay.path_center,
            max_top_h,
            min_obstacle_h,
        };
        // Extra and held-out starts (random stream 5), in the clearings of the finished world.
        let mut rng = stream_rng(seed, 5);
        let mut taken = starts;
        w.extra = place_clearing_starts(&w, &lay, w.config.extra_starts, &mut rng, &mut taken);
        w.holdout = place_clearing_starts(&w, &lay, w.config.holdout_starts, &mut rng, &mut taken);
        w
    }

    /// Terrain elevation (up-positive, m) at (north, east); the ground is at NED z = -this.
    pub fn ground_height_m(&self, north_m: f64, east_m: f64) -> f64 {
        self.terrain.height(north_m, east_m)
    }

    /// Unit terrain normal (NED, pointing up) at (north, east).
    pub fn ground_normal_ned(&self, north_m: f64, east_m: f64) -> Vector3<f64> {
        self.terrain.normal_ned(north_m, east_m)
    }

    /// Centre of the moving truck's circular path (north, east) and its radius (m).
    pub fn truck_path(&self) -> ((f64, f64), f64) {
        (self.path_center, self.config.truck_path_radius_m)
    }

    /// Time for the moving truck to drive one lap (s); infinite when its speed is 0.
    pub fn truck_lap_s(&self) -> f64 {
        TAU * self.config.truck_path_radius_m / self.config.truck_speed_mps
    }

    /// The truck's pose at time `t_s` of an episode.
    pub fn truck_pose(&self, task: Task, t_s: f64) -> TruckPose {
        let h0 = self.config.truck_heading_deg.to_radians();
        let up = self.truck_base_h + 0.5 * TRUCK_HEIGHT_M;
        match task {
            Task::Stationary => TruckPose {
                center_ned: Vector3::new(self.config.truck_north_m, self.config.truck_east_m, -up),
                heading_rad: h0.rem_euclid(TAU),
            },
            Task::Moving => {
                let t = if t_s.is_finite() { t_s.max(0.0) } else { 0.0 };
                let r = self.config.truck_path_radius_m;
                let psi = h0 + self.config.truck_speed_mps / r * t;
                let (c_n, c_e) = self.path_center;
                // Position = centre - r * right(psi), right(psi) = (-sin, cos).
                TruckPose {
                    center_ned: Vector3::new(c_n + r * psi.sin(), c_e - r * psi.cos(), -up),
                    heading_rad: psi.rem_euclid(TAU),
                }
            }
        }
    }

    /// Centre of the truck's roof (NED): the natural gaze target.
    pub fn truck_top_ned(&self, task: Task, t_s: f64) -> Vector3<f64> {
        self.truck_pose(task, t_s).center_ned - Vector3::new(0.0, 0.0, 0.5 * TRUCK_HEIGHT_M)
    }

    /// Training start points.
    pub fn train_starts(&self) -> &[StartPoint] {
        &self.train
    }

    /// Evaluation start points (distinct from the training ones).
    pub fn eval_starts(&self) -> &[StartPoint] {
        &self.eval
    }

    /// Extra training-region start points (`extra_starts`, in clearings, apart from every other
    /// start): more start geometries for on-policy collection.
    pub fn extra_starts(&self) -> &[StartPoint] {
        &self.extra
    }

    /// Held-out training-region start points (`holdout_starts`, placed like the extra ones):
    /// what a choice made with the extra starts is judged on.
    pub fn holdout_starts(&self) -> &[StartPoint] {
        &self.holdout
    }

    /// Where the stationary truck and the sun lie as seen from start `s` at `heading_rad`
    /// (the start's own heading, or a rollout's): the diagnostics of a start's difficulty.
    pub fn start_geometry(&self, s: &StartPoint, heading_rad: f64) -> StartGeometry {
        let c = self.truck_pose(Task::Stationary, 0.0).center_ned;
        let (dn, de) = (c.x - s.north_m, c.y - s.east_m);
        let wrap = |a: f64| (a + PI).rem_euclid(TAU) - PI;
        StartGeometry {
            truck_dist_m: dn.hypot(de),
            truck_off_heading_rad: wrap(de.atan2(dn) - heading_rad),
            sun_off_heading_rad: wrap(self.config.sun_azimuth_deg.to_radians() - heading_rad),
        }
    }

    /// The start point's position on the ground (NED).
    pub fn start_pose_ned(&self, s: &StartPoint) -> Vector3<f64> {
        Vector3::new(
            s.north_m,
            s.east_m,
            -self.ground_height_m(s.north_m, s.east_m),
        )
    }

    /// Sphere of `radius_m` at `pos` vs trees and rocks.
    fn static_hit(&self, p: &Vector3<f64>, r: f64) -> Option<HitKind> {
        let (i0, i1, j0, j1) = self.grid.range(p.x, p.y, r)?;
        let u = -p.z;
        let nt = self.trees.len() as u32;
        for i in i0..=i1 {
            for j in j0..=j1 {
                if u - r > self.grid.top[i * self.grid.n + j] {
                    continue;
                }
                for &id in self.grid.cell(i, j) {
                    if id < nt {
                        if tree_sphere(&self.trees[id as usize], p, r) {
                            return Some(HitKind::Tree);
                        }
                    } else {
                        let rk = &self.rocks[(id - nt) as usize];
                        if (p - rk.center_ned).norm() < rk.radius_m + r {
                            return Some(HitKind::Rock);
                        }
                    }
                }
            }
        }
        None
    }

    fn truck_hit(&self, p: &Vector3<f64>, r: f64, task: Task, t_s: f64) -> bool {
        let f = TruckFrame::new(&self.truck_pose(task, t_s));
        let l = f.to_local(p);
        TRUCK_PARTS
            .iter()
            .any(|(lo, hi)| geom::point_box_dist(&l, lo, hi) < r)
    }

    /// Contact of a sphere (`radius_m` at `pos_ned`) with the ground, a tree, a rock or the truck.
    pub fn collision(
        &self,
        pos_ned: &Vector3<f64>,
        radius_m: f64,
        task: Task,
        t_s: f64,
    ) -> Option<HitKind> {
        if !(pos_ned.iter().all(|v| v.is_finite()) && radius_m.is_finite()) {
            return Some(HitKind::Ground);
        }
        let r = radius_m.max(0.0);
        if -pos_ned.z - r < self.ground_height_m(pos_ned.x, pos_ned.y) {
            return Some(HitKind::Ground);
        }
        if let Some(k) = self.static_hit(pos_ned, r) {
            return Some(k);
        }
        if self.truck_hit(pos_ned, r, task, t_s) {
            return Some(HitKind::Truck);
        }
        None
    }

    /// Per-step outcome for a vehicle at `pos_ned` (radius `config.vehicle_radius_m`) at `t_s`.
    /// Order: tree/rock contact, ground contact (ignored while `takeoff_or_landing`), reached
    /// (3-D distance to the truck centre below `reach_radius_m`), truck contact, timeout.
    pub fn classify(
        &self,
        pos_ned: &Vector3<f64>,
        task: Task,
        t_s: f64,
        takeoff_or_landing: bool,
    ) -> Option<Outcome> {
        let r = self.config.vehicle_radius_m;
        if !pos_ned.iter().all(|v| v.is_finite()) {
            return Some(Outcome::Collision(HitKind::Ground));
        }
        if let Some(k) = self.static_hit(pos_ned, r) {
            return Some(Outcome::Collision(k));
        }
        if !takeoff_or_landing && -pos_ned.z - r < self.ground_height_m(pos_ned.x, pos_ned.y) {
            return Some(Outcome::Collision(HitKind::Ground));
        }
        if (pos_ned - self.truck_pose(task, t_s).center_ned).norm() < self.config.reach_radius_m {
            return Some(Outcome::Reached);
        }
        if self.truck_hit(pos_ned, r, task, t_s) {
            return Some(Outcome::Collision(HitKind::Truck));
        }
        if !(t_s < self.config.episode_timeout_s) {
            return Some(Outcome::Timeout);
        }
        None
    }

    /// Trees and rocks whose footprint comes within `range_m` (horizontally) of `pos_ned`,
    /// trees first, each kind by index.
    pub fn obstacles_near(&self, pos_ned: &Vector3<f64>, range_m: f64) -> Vec<Obstacle> {
        let mut out = Vec::new();
        self.visit_obstacles_near(pos_ned, range_m, |o| {
            out.push(o);
            false
        });
        // The grid lists an obstacle in every cell its footprint overlaps: sorted, then once.
        out.sort_by_key(|o| (o.kind == HitKind::Rock, o.index));
        out.dedup_by_key(|o| (o.kind == HitKind::Rock, o.index));
        out
    }

    /// Whether [`World::obstacles_near`] would list any obstacle (stops at the first).
    pub fn any_obstacle_near(&self, pos_ned: &Vector3<f64>, range_m: f64) -> bool {
        self.visit_obstacles_near(pos_ned, range_m, |_| true)
    }

    /// Calls `f` with every obstacle of the grid cells around `pos_ned` whose footprint comes
    /// within `range_m`, an obstacle once per cell that lists it, until `f` returns true;
    /// returns whether it did.
    fn visit_obstacles_near(&self, pos_ned: &Vector3<f64>, range_m: f64, mut f: impl FnMut(Obstacle) -> bool) -> bool {
        let range = if range_m.is_finite() {
            range_m.max(0.0)
        } else {
            return false;
        };
        let max_r = 6.0_f64.max(self.config.tree_height_max_m * 0.3);
        let Some((i0, i1, j0, j1)) = self.grid.range(pos_ned.x, pos_ned.y, range + max_r) else {
            return false;
        };
        let nt = self.trees.len() as u32;
        for i in i0..=i1 {
            for j in j0..=j1 {
                for &id in self.grid.cell(i, j) {
                    let o = if id < nt {
                        let t = &self.trees[id as usize];
                        let half = 0.5 * (t.canopy_top_m - t.base_height_m);
                        Obstacle {
                            kind: HitKind::Tree,
                            index: id as usize,
                            center_ned: Vector3::new(
                                t.north_m,
                                t.east_m,
                                -(t.base_height_m + half),
                            ),
                            radius_m: t.canopy_radius_m.max(t.trunk_radius_m),
                            half_height_m: half,
                        }
                    } else {
                        let r = &self.rocks[(id - nt) as usize];
                        Obstacle {
                            kind: HitKind::Rock,
                            index: (id - nt) as usize,
                            center_ned: r.center_ned,
                            radius_m: r.radius_m,
                            half_height_m: r.radius_m,
                        }
                    };
                    let (dx, dy) = (o.center_ned.x - pos_ned.x, o.center_ned.y - pos_ned.y);
                    if within(dx, dy, range + o.radius_m, || dx.hypot(dy) - o.radius_m <= range) && f(o) {
                        return true;
                    }
                }
            }
        }
        false
    }

    /// Casts a ray from `origin` along `dir` (any length) up to `max_m`; first hit of ground,
    /// tree, rock or truck.
    pub fn raycast(
        &self,
        origin: &Vector3<f64>,
        dir: &Vector3<f64>,
        max_m: f64,
        task: Task,
        t_s: f64,
    ) -> Option<RayHit> {
        let n = dir.norm();
        if !(n > 1e-12 && n.is_finite() && origin.iter().all(|v| v.is_finite()) && max_m > 0.0) {
            return None;
        }
        let d = dir / n;
        let truck = TruckFrame::new(&self.truck_pose(task, t_s));
        let h = self.trace(origin, &d, max_m.min(1e6), &truck)?;
        Some(RayHit {
            distance_m: h.t,
            kind: h.kind,
            point_ned: origin + d * h.t,
            normal_ned: h.normal,
        })
    }

    /// Ray vs truck boxes.
    #[inline]
    pub(crate) fn trace_truck(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        t_max: f64,
        truck: &TruckFrame,
    ) -> Option<SurfHit> {
        // Bounding-sphere reject (half diagonal of 7 x 2.5 x 3 is 4.0 m).
        let oc = o - truck.center;
        let b = oc.dot(d);
        let c = oc.norm_squared() - 16.5;
        if c > 0.0 && (b > 0.0 || b * b < c) {
            return None;
        }
        let lo = truck.to_local(o);
        let ld = truck.dir_to_local(d);
        let mut best: Option<(f64, [f64; 3], u32)> = None;
        for (k, (a, z)) in TRUCK_PARTS.iter().enumerate() {
            let lim = best.map_or(t_max, |b| b.0);
            if let Some((t, n)) = geom::ray_box(&lo, &ld, a, z, lim) {
                if best.is_none_or(|b| t < b.0) {
                    best = Some((t, n, k as u32));
                }
            }
        }
        best.map(|(t, n, k)| SurfHit {
            t,
            kind: HitKind::Truck,
            id: k,
            part: 0,
            normal: truck.dir_to_world(&n),
        })
    }

    /// Nearest hit among trees and rocks in `[0, t_max]` (grid DDA).
    #[inline]
    pub(crate) fn trace_obstacles(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        t_max: f64,
    ) -> Option<SurfHit> {
        let u0 = -o.z;
        let du = -d.z;
        let mut t0 = 0.0;
        let mut t1 = t_max;
        let lo = self.min_obstacle_h;
        if u0 > self.max_top_h {
            if du >= 0.0 {
                return None;
            }
            t0 = (u0 - self.max_top_h) / -du;
        } else if du > 0.0 {
            t1 = t1.min((self.max_top_h - u0) / du);
        }
        // Nothing lies below the lowest obstacle bottom.
        if u0 < lo {
            if du <= 0.0 {
                return None;
            }
            t0 = t0.max((lo - u0) / du);
        } else if du < 0.0 {
            t1 = t1.min((u0 - lo) / -du);
        }
        if !(t0 < t1) {
            return None;
        }
        let mut best: Option<SurfHit> = None;
        let mut best_t = t1;
        let g = &self.grid;
        let nt = self.trees.len() as u32;
        // Mailbox of recently tested ids: an obstacle spans several cells along a ray.
        let mut recent = [u32::MAX; 8];
        let mut slot = 0;
        dda2d(
            o.x,
            o.y,
            d.x,
            d.y,
            g.x0,
            g.y0,
            g.cell_m,
            g.n,
            g.n,
            t0,
            t1,
            |i, j, ta, tb| {
                let k = i * g.n + j;
                let umin = (u0 + du * ta).min(u0 + du * tb);
                if umin <= g.top[k] {
                    for &id in g.cell(i, j) {
                        if recent.contains(&id) {
                            continue;
                        }
                        recent[slot] = id;
                        slot = (slot + 1) & 7;
                        if id < nt {
                            if let Some(h) = ray_tree(&self.trees[id as usize], o, d, best_t) {
                                best_t = h.0;
                                best = Some(SurfHit {
                                    t: h.0,
                                    kind: HitKind::Tree,
                                    id,
                                    part: h.2,
                                    normal: h.1,
                                });
                            }
                        } else {
                            let rk = &self.rocks[(id - nt) as usize];
                            if let Some((t, n)) =
                                geom::ray_sphere(o, d, &rk.center_ned, rk.radius_m, best_t)
                            {
                                best_t = t;
                                best = Some(SurfHit {
                                    t,
                                    kind: HitKind::Rock,
                                    id: id - nt,
                                    part: 0,
                                    normal: n,
                                });
                            }
                        }
                    }
                }
                best.is_some() && best_t <= tb
            },
        );
        best
    }

    /// Full trace: the truck, then trees/rocks before it, then the ground before those.
    #[inline]
    pub(crate) fn trace(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        t_max: f64,
        truck: &TruckFrame,
    ) -> Option<SurfHit> {
        let mut best = self.trace_truck(o, d, t_max, truck);
        let lim = best.map_or(t_max, |b| b.t);
        if let Some(h) = self.trace_obstacles(o, d, lim) {
            best = Some(h);
        }
        let lim = best.map_or(t_max, |b| b.t);
        if let Some((t, n)) = self.terrain.raymarch(o, d, lim) {
            best = Some(SurfHit {
                t,
                kind: HitKind::Ground,
                id: 0,
                part: 0,
                normal: n,
            });
        }
        best
    }
}

/// Sphere (centre `p`, radius `r`) vs tree trunk and canopy (canopy test slightly conservative).
fn tree_sphere(t: &Tree, p: &Vector3<f64>, r: f64) -> bool {
    let u = -p.z;
    let dh = (p.x - t.north_m).hypot(p.y - t.east_m);
    // Trunk.
    if dh < t.trunk_radius_m + r
        && u > t.base_height_m - 0.5 - r
        && u < t.base_height_m + t.trunk_height_m + r
    {
        return true;
    }
    match t.kind {
        TreeKind::Conifer => {
            if u < t.canopy_bottom_m - r || u > t.canopy_top_m + r {
                return false;
            }
            let k = t.canopy_radius_m / (t.canopy_top_m - t.canopy_bottom_m);
            let w = (t.canopy_top_m - u).clamp(0.0, t.canopy_top_m - t.canopy_bottom_m);
            // Distance from the axis to the slanted side, measured perpendicular to it.
            let rad_here = k * w;
            let perp = (dh - rad_here) / (1.0 + k * k).sqrt();
            dh < rad_here || perp < r
        }
        TreeKind::Broadleaf => {
            let rv = 0.5 * (t.canopy_top_m - t.canopy_bottom_m);
            let cu = t.canopy_bottom_m + rv;
            let a = t.canopy_radius_m + r;
            let b = rv + r;
            (dh / a).powi(2) + ((u - cu) / b).powi(2) < 1.0
        }
    }
}

/// Ray vs tree: `(t, normal, part)` with part 0 = trunk, 1 = canopy.
#[inline(always)]
fn ray_tree(
    t: &Tree,
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    t_max: f64,
) -> Option<(f64, Vector3<f64>, u8)> {
    // Horizontal geometry of the ray relative to the trunk axis: perpendicular distance and the
    // parameter of closest approach decide which parts can be hit at all.
    let px = t.north_m - o.x;
    let py = t.east_m - o.y;
    let a = d.x * d.x + d.y * d.y;
    let rc2 = t.canopy_radius_m * t.canopy_radius_m;
    let rt2 = t.trunk_radius_m * t.trunk_radius_m;
    let (cross2, tc, inv_a) = if a > 1e-12 {
        let cross = px * d.y - py * d.x;
        let inv_a = 1.0 / a;
        (cross * cross * inv_a, (px * d.x + py * d.y) * inv_a, inv_a)
    } else {
        (px * px + py * py, 0.0, 0.0)
    };
    if cross2 > rc2 && cross2 > rt2 {
        return None;
    }
    let mut best = None;
    if cross2 <= rt2 {
        best = geom::ray_cylinder(
            o,
            d,
            t.north_m,
            t.east_m,
            t.trunk_radius_m,
            t.base_height_m - 0.5,
            t.base_height_m + t.trunk_height_m,
            t_max,
        )
        .map(|(tt, n)| (tt, n, 0u8));
    }
    if cross2 <= rc2 {
        // Elevation range of the ray while inside the canopy's vertical cylinder.
        if a > 1e-12 {
            let hl = ((rc2 - cross2) * inv_a).sqrt();
            let u_a = -o.z - d.z * (tc - hl);
            let u_b = -o.z - d.z * (tc + hl);
            if u_a.max(u_b) < t.canopy_bottom_m || u_a.min(u_b) > t.canopy_top_m || tc + hl < 0.0 {
                return best;
            }
        }
        let lim = best.map_or(t_max, |b: (f64, Vector3<f64>, u8)| b.0);
        let canopy = match t.kind {
            TreeKind::Conifer => geom::ray_cone(
                o,
                d,
                t.north_m,
                t.east_m,
                t.canopy_bottom_m,
                t.canopy_top_m,
                t.canopy_radius_m,
                lim,
            ),
            TreeKind::Broadleaf => {
                let rv = 0.5 * (t.canopy_top_m - t.canopy_bottom_m);
                geom::ray_ellipsoid(
                    o,
                    d,
                    t.north_m,
                    t.east_m,
                    t.canopy_bottom_m + rv,
                    t.canopy_radius_m,
                    rv,
                    lim,
                )
            }
        };
        if let Some((tt, n)) = canopy {
            best = Some((tt, n, 1));
        }
    }
    best
}

/// Angle wrapped to (-pi, pi].
pub fn wrap_pi(a: f64) -> f64 {
    let w = (a + PI).rem_euclid(TAU) - PI;
    if w == -PI {
        PI
    } else {
        w
    }
}

#[cfg(test)]
mod tests;
