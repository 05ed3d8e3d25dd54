//! A model of where the demonstrator looked, in normalized image coordinates.
//!
//! It reproduces the four gaze patterns that the GRIL paper reports in its human data
//! ("Gaze prediction results"):
//! - **motion leading**: while searching (truck not in view) gaze sits near the image side the pilot
//!   is about to yaw to;
//! - **target fixation**: during the approach gaze rests on the top of the truck;
//! - **saccades** between nearby obstacles when several stand between vehicle and truck;
//! - **obstacle fixation** on an obstacle the vehicle is close to.
//!
//! Dynamics follow eye-movement physiology: fixations of a few hundred milliseconds (gamma
//! distributed), saccades of 30-50 ms (main sequence: duration grows with amplitude) with a
//! smooth velocity profile, fixational drift (an Ornstein-Uhlenbeck process of a fraction of a
//! degree), eye-tracker noise of about one degree, and blinks that the tracker reports as (-1, -1)
//! like the GRIL reference data. The model runs in continuous time and is sampled at frame times,
//! so a frame can fall inside a saccade. It is pure: the caller supplies, per frame, the image
//! projections of what there is to look at (a [`GazeScene`]).

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::sticks::gauss;

/// Every parameter of the gaze model. Angles are in degrees of visual angle in the camera image
/// (the 224 px frame spans the camera's horizontal field of view).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GazeConfig {
    /// Camera horizontal field of view, degrees (to convert degrees to image units; default 90).
    pub hfov_deg: f64,
    /// Camera vertical field of view, degrees (default 90 for a square frame).
    pub vfov_deg: f64,
    /// Mean fixation duration when looking at the truck, s (default 0.40).
    pub fixation_target_mean_s: f64,
    /// Mean fixation duration on an obstacle close to the vehicle, s (default 0.35).
    pub fixation_obstacle_mean_s: f64,
    /// Mean fixation duration while switching between several obstacles, s (default 0.20).
    pub fixation_saccade_mean_s: f64,
    /// Mean fixation duration at the leading image side while searching, s (default 0.45).
    pub fixation_lead_mean_s: f64,
    /// Shortest fixation, s (default 0.10).
    pub fixation_min_s: f64,
    /// Gamma shape of fixation durations (larger = more regular; default 4).
    pub fixation_gamma_shape: f64,
    /// Saccade duration intercept, s (main sequence; default 0.025).
    pub saccade_base_s: f64,
    /// Saccade duration per degree of amplitude, s/deg (default 0.0022).
    pub saccade_per_deg_s: f64,
    /// Longest saccade, s (default 0.05).
    pub saccade_max_s: f64,
    /// Fixational drift standard deviation, degrees (default 0.25).
    pub drift_sigma_deg: f64,
    /// Fixational drift correlation time, s (default 0.3).
    pub drift_tau_s: f64,
    /// Eye-tracker measurement noise per sample, degrees (default 1.0).
    pub tracker_noise_deg: f64,
    /// Landing error of a saccade on its target, degrees (default 0.6).
    pub landing_error_deg: f64,
    /// Blink rate, blinks per second (default 0.2, i.e. 12 per minute).
    pub blink_rate_hz: f64,
    /// Blink (invalid-sample) duration range, s (default 0.10 to 0.20).
    pub blink_duration_s: [f64; 2],
    /// Where motion-leading fixations sit: distance of gaze from the image centre toward the
    /// leading side, normalized image units (default 0.28 to 0.42).
    pub lead_offset: [f64; 2],
    /// Image row of the horizon region searched while leading (default 0.47).
    pub lead_row: f64,
    /// Probability that a search fixation goes back to the image centre instead of leading.
    pub search_center_prob: f64,
    /// While approaching with a clear path: probability of a glance at an obstacle in view.
    pub approach_glance_prob: f64,
    /// Near an obstacle: probability of fixating it rather than the truck (default 0.75).
    pub obstacle_fixation_prob: f64,
    /// With several obstacles in the way: probability of fixating one of them rather than the
    /// truck (default 0.8).
    pub saccade_obstacle_prob: f64,
    /// Within this horizontal distance of the truck the final approach begins: gaze holds on the
    /// truck's top (default 15 m).
    pub final_approach_m: f64,
    /// Final approach: probability of a fixation on the truck (default 0.95).
    pub final_target_prob: f64,
    /// An obstacle nearer than this counts as close (obstacle fixation), m (default 6).
    pub obstacle_close_m: f64,
    /// Number of obstacles in the way that triggers the saccade pattern (default 2).
    pub saccade_min_obstacles: usize,
}

impl Default for GazeConfig {
    fn default() -> Self {
        GazeConfig {
            hfov_deg: 90.0,
            vfov_deg: 90.0,
            fixation_target_mean_s: 0.40,
            fixation_obstacle_mean_s: 0.35,
            fixation_saccade_mean_s: 0.20,
            fixation_lead_mean_s: 0.45,
            fixation_min_s: 0.10,
            fixation_gamma_shape: 4.0,
            saccade_base_s: 0.025,
            saccade_per_deg_s: 0.0022,
            saccade_max_s: 0.05,
            drift_sigma_deg: 0.25,
            drift_tau_s: 0.3,
            tracker_noise_deg: 1.0,
            landing_error_deg: 0.6,
            blink_rate_hz: 0.2,
            blink_duration_s: [0.10, 0.20],
            lead_offset: [0.28, 0.42],
            lead_row: 0.47,
            search_center_prob: 0.15,
            approach_glance_prob: 0.12,
            obstacle_fixation_prob: 0.75,
            saccade_obstacle_prob: 0.8,
            final_approach_m: 15.0,
            final_target_prob: 0.95,
            obstacle_close_m: 6.0,
            saccade_min_obstacles: 2,
        }
    }
}

/// An obstacle as the gaze model sees it this frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GazeObstacle {
    /// Stable identity (index in the world's obstacle list), so a fixation can follow it.
    pub id: u32,
    /// Projection of the point one would look at (trunk at eye height, rock top), normalized.
    pub image_xy: [f64; 2],
    /// Horizontal distance from the vehicle, m.
    pub dist_m: f64,
    /// Whether it stands between the vehicle and the truck (in the flight corridor).
    pub in_path: bool,
}

/// What there is to look at in one frame.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GazeScene {
    /// Frame time, s (must not decrease between calls).
    pub t_s: f64,
    /// Projection of the top of the truck when it is visible, normalized.
    pub truck_top_xy: Option<[f64; 2]>,
    /// Horizontal distance to the truck's centre, m.
    pub truck_dist_m: f64,
    /// Obstacles in view.
    pub obstacles: Vec<GazeObstacle>,
    /// The yaw the pilot has decided on but not yet (fully) executed, in [-1, 1]; its sign is the
    /// side to lead toward while searching.
    pub upcoming_yaw: f64,
    /// Whether the pilot is searching for the truck.
    pub searching: bool,
}

/// Which of the paper's patterns the current fixation belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GazePattern {
    /// Leading the upcoming yaw while searching.
    MotionLeading,
    /// Fixating the top of the truck.
    TargetFixation,
    /// Switching between several obstacles in the way.
    Saccade,
    /// Fixating a close obstacle.
    ObstacleFixation,
    /// Looking elsewhere (image centre, a glance).
    Free,
}

impl GazePattern {
    /// Short name used in the demonstration log.
    pub fn as_str(self) -> &'static str {
        match self {
            GazePattern::MotionLeading => "motion_leading",
            GazePattern::TargetFixation => "target_fixation",
            GazePattern::Saccade => "saccade",
            GazePattern::ObstacleFixation => "obstacle_fixation",
            GazePattern::Free => "free",
        }
    }
}

/// One gaze sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GazeSample {
    /// Normalized (x, y) in [0, 1], or (-1, -1) for an invalid sample (blink).
    pub xy: [f64; 2],
    /// Pattern of the fixation in progress (or being saccaded to).
    pub pattern: GazePattern,
    /// Whether the eye is in a saccade at this instant.
    pub in_saccade: bool,
    /// Whether the sample is invalid (blink).
    pub blink: bool,
}

/// What a fixation is anchored to; re-resolved every frame so the eye follows moving content.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Anchor {
    Truck,
    Obstacle(u32),
    /// A fixed image point (search, glances).
    Image([f64; 2]),
}

#[derive(Clone, Copy, Debug)]
struct Fixation {
    anchor: Anchor,
    pattern: GazePattern,
    /// Landing error relative to the anchor, normalized image units.
    offset: [f64; 2],
    start_s: f64,
    end_s: f64,
    /// Saccade into this fixation: start point and duration.
    saccade_from: [f64; 2],
    saccade_s: f64,
}

/// The gaze generator. Seeded; call [`GazeModel::sample`] once per frame with increasing times.
#[derive(Clone, Debug)]
pub struct GazeModel {
    cfg: GazeConfig,
    rng: ChaCha8Rng,
    fix: Option<Fixation>,
    /// Last resolved anchor position of the current fixation (used when the anchor vanishes).
    last_anchor_xy: [f64; 2],
    drift: [f64; 2],
    last_t_s: f64,
    next_blink_s: f64,
    blink_end_s: f64,
    /// Round-robin memory for the saccade pattern: the last obstacle fixated.
    last_obstacle: Option<u32>,
}

impl GazeModel {
    /// A model with its own RNG stream from `seed`.
    pub fn new(cfg: GazeConfig, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6761_7a65_5f6d_6f64);
        let first_blink = exp_sample(&mut rng, cfg.blink_rate_hz);
        GazeModel {
            cfg,
            rng,
            fix: None,
            last_anchor_xy: [0.5, 0.5],
            drift: [0.0; 2],
            last_t_s: 0.0,
            next_blink_s: first_blink,
            blink_end_s: f64::NEG_INFINITY,
            last_obstacle: None,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &GazeConfig {
        &self.cfg
    }

    fn deg_to_img(&self) -> [f64; 2] {
        [
            1.0 / self.cfg.hfov_deg.max(1.0),
            1.0 / self.cfg.vfov_deg.max(1.0),
        ]
    }

    fn resolve(&self, anchor: Anchor, scene: &GazeScene) -> Option<[f64; 2]> {
        match anchor {
            Anchor::Truck => scene.truck_top_xy,
            Anchor::Obstacle(id) => scene
                .obstacles
                .iter()
                .find(|o| o.id == id)
                .map(|o| o.image_xy),
            Anchor::Image(p) => Some(p),
        }
    }

    fn fixation_mean_s(&self, pattern: GazePattern) -> f64 {
        match pattern {
            GazePattern::TargetFixation => self.cfg.fixation_target_mean_s,
            GazePattern::ObstacleFixation => self.cfg.fixation_obstacle_mean_s,
            GazePattern::Saccade => self.cfg.fixation_saccade_mean_s,
            GazePattern::MotionLeading => self.cfg.fixation_lead_mean_s,
            GazePattern::Free => self.cfg.fixation_saccade_mean_s,
        }
    }

    /// Chooses what to look at next, given the scene (the attention policy).
    fn choose(&mut self, scene: &GazeScene) -> (Anchor, GazePattern) {
        let cfg = &self.cfg;
        let in_view = |p: &[f64; 2]| p[0] > 0.02 && p[0] < 0.98 && p[1] > 0.02 && p[1] < 0.98;
        let close: Option<GazeObstacle> = scene
            .obstacles
            .iter()
            .filter(|o| o.dist_m < cfg.obstacle_close_m && in_view(&o.image_xy))
            .min_by(|a, b| a.dist_m.total_cmp(&b.dist_m))
            .copied();
        let in_path: Vec<GazeObstacle> = scene
            .obstacles
            .iter()
            .filter(|o| o.in_path && in_view(&o.image_xy))
            .copied()
            .collect();
        let truck = scene.truck_top_xy.filter(in_view);
        let u: f64 = self.rng.random();

        if truck.is_none() || scene.searching {
            if let Some(o) = close {
                if u < 0.35 {
                    return (Anchor::Obstacle(o.id), GazePattern::ObstacleFixation);
                }
            }
            if truck.is_some() && u < 0.5 {
                return (Anchor::Truck, GazePattern::TargetFixation);
            }
            if self.rng.random::<f64>() < cfg.search_center_prob {
                let p = [
                    0.5 + 0.05 * gauss(&mut self.rng),
                    cfg.lead_row + 0.04 * gauss(&mut self.rng),
                ];
                return (Anchor::Image(clamp01(p)), GazePattern::Free);
            }
            let side = if scene.upcoming_yaw > 0.0 {
                1.0
            } else if scene.upcoming_yaw < 0.0 {
                -1.0
            } else if self.rng.random::<bool>() {
                1.0
            } else {
                -1.0
            };
            let off = self
                .rng
                .random_range(cfg.lead_offset[0]..=cfg.lead_offset[1]);
            let p = [0.5 + side * off, cfg.lead_row + 0.05 * gauss(&mut self.rng)];
            return (Anchor::Image(clamp01(p)), GazePattern::MotionLeading);
        }

        if scene.truck_dist_m < cfg.final_approach_m {
            if u < cfg.final_target_prob || close.is_none() {
                return (Anchor::Truck, GazePattern::TargetFixation);
            }
            let o = close.map(|o| o.id).unwrap_or(0);
            return (Anchor::Obstacle(o), GazePattern::ObstacleFixation);
        }
        if let Some(o) = close {
            if u < cfg.obstacle_fixation_prob {
                self.last_obstacle = Some(o.id);
                return (Anchor::Obstacle(o.id), GazePattern::ObstacleFixation);
            }
            return (Anchor::Truck, GazePattern::TargetFixation);
        }
        if in_path.len() >= cfg.saccade_min_obstacles {
            if u < cfg.saccade_obstacle_prob {
                // Switch to a different obstacle from the last one (nearest few first).
                let mut cands: Vec<&GazeObstacle> = in_path.iter().collect();
                cands.sort_by(|a, b| a.dist_m.total_cmp(&b.dist_m));
                cands.truncate(4);
                let others: Vec<&&GazeObstacle> = cands
                    .iter()
                    .filter(|o| Some(o.id) != self.last_obstacle)
                    .collect();
                let pick = if others.is_empty() {
                    cands[0].id
                } else {
                    others[self.rng.random_range(0..others.len())].id
                };
                self.last_obstacle = Some(pick);
                return (Anchor::Obstacle(pick), GazePattern::Saccade);
            }
            return (Anchor::Truck, GazePattern::TargetFixation);
        }
        if u < cfg.approach_glance_prob {
            let near = scene
                .obstacles
                .iter()
                .filter(|o| in_view(&o.image_xy))
                .min_by(|a, b| a.dist_m.total_cmp(&b.dist_m));
            if let Some(o) = near {
                return (Anchor::Obstacle(o.id), GazePattern::ObstacleFixation);
            }
        }
        (Anchor::Truck, GazePattern::TargetFixation)
    }

    fn start_fixation(&mut self, at_s: f64, from: [f64; 2], scene: &GazeScene) {
        let (anchor, pattern) = self.choose(scene);
        let to = self.resolve(anchor, scene).unwrap_or(from);
        let d2i = self.deg_to_img();
        let amp_deg =
            (((to[0] - from[0]) / d2i[0]).powi(2) + ((to[1] - from[1]) / d2i[1]).powi(2)).sqrt();
        let saccade_s = (self.cfg.saccade_base_s + self.cfg.saccade_per_deg_s * amp_deg)
            .min(self.cfg.saccade_max_s);
        let mean = self.fixation_mean_s(pattern);
        let dur = gamma_sample(
            &mut self.rng,
            self.cfg.fixation_gamma_shape,
            mean / self.cfg.fixation_gamma_shape,
        )
        .max(self.cfg.fixation_min_s);
        let le = self.cfg.landing_error_deg;
        let offset = [
            le * d2i[0] * gauss(&mut self.rng),
            le * d2i[1] * gauss(&mut self.rng),
        ];
        self.fix = Some(Fixation {
            anchor,
            pattern,
            offset,
            start_s: at_s,
            end_s: at_s + saccade_s + dur,
            saccade_from: from,
            saccade_s,
        });
        self.last_anchor_xy = to;
    }

    /// Eye position (before tracker noise) at time `t` within the current fixation.
    fn eye_at(&mut self, t: f64, scene: &GazeScene) -> ([f64; 2], bool) {
        let Some(f) = self.fix else {
            return ([0.5, 0.5], false);
        };
        if let Some(p) = self.resolve(f.anchor, scene) {
            self.last_anchor_xy = p;
        }
        let target = [
            self.last_anchor_xy[0] + f.offset[0],
            self.last_anchor_xy[1] + f.offset[1],
        ];
        let s = if f.saccade_s > 0.0 {
            ((t - f.start_s) / f.saccade_s).clamp(0.0, 1.0)
        } else {
            1.0
        };
        if s < 1.0 {
            // Smooth (minimum-jerk) position profile of a saccade.
            let k = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s);
            let p = [
                f.saccade_from[0] + k * (target[0] - f.saccade_from[0]),
                f.saccade_from[1] + k * (target[1] - f.saccade_from[1]),
            ];
            (p, true)
        } else {
            (
                [target[0] + self.drift[0], target[1] + self.drift[1]],
                false,
            )
        }
    }

    /// The gaze sample at the scene's frame time.
    pub fn sample(&mut self, scene: &GazeScene) -> GazeSample {
        let t = scene.t_s.max(self.last_t_s);
        let dt = (t - self.last_t_s).max(0.0);
        self.last_t_s = t;

        // Fixational drift: Ornstein-Uhlenbeck, exact discretization.
        let d2i = self.deg_to_img();
        let a = (-dt / self.cfg.drift_tau_s.max(1e-3)).exp();
        let sd = self.cfg.drift_sigma_deg * (1.0 - a * a).sqrt();
        for i in 0..2 {
            self.drift[i] = a * self.drift[i] + sd * d2i[i] * gauss(&mut self.rng);
        }

        // Advance the fixation sequence up to t (several may end between two frames).
        if self.fix.is_none() {
            self.start_fixation(t, [0.5, 0.5], scene);
        }
        let mut guard = 0;
        while let Some(f) = self.fix {
            let anchor_lost =
                self.resolve(f.anchor, scene).is_none() && t > f.start_s + f.saccade_s;
            if f.end_s > t && !anchor_lost {
                break;
            }
            let end = if anchor_lost { t } else { f.end_s };
            let (from, _) = self.eye_at(end.min(t), scene);
            self.start_fixation(end, from, scene);
            guard += 1;
            if guard > 64 {
                break;
            }
        }
        let (eye, in_saccade) = self.eye_at(t, scene);
        let pattern = self.fix.map(|f| f.pattern).unwrap_or(GazePattern::Free);

        // Blinks: Poisson onsets, each hiding the eye for a while.
        while self.next_blink_s <= t {
            let d = self.rng.random_range(
                self.cfg.blink_duration_s[0]
                    ..=self.cfg.blink_duration_s[1].max(self.cfg.blink_duration_s[0]),
            );
            self.blink_end_s = self.next_blink_s + d;
            self.next_blink_s += d + exp_sample(&mut self.rng, self.cfg.blink_rate_hz);
        }
        let blink = t < self.blink_end_s;
        let noise = [
            self.cfg.tracker_noise_deg * d2i[0] * gauss(&mut self.rng),
            self.cfg.tracker_noise_deg * d2i[1] * gauss(&mut self.rng),
        ];
        if blink {
            return GazeSample {
                xy: [-1.0, -1.0],
                pattern,
                in_saccade,
                blink,
            };
        }
        GazeSample {
            xy: clamp01([eye[0] + noise[0], eye[1] + noise[1]]),
            pattern,
            in_saccade,
            blink,
        }
    }
}

fn clamp01(p: [f64; 2]) -> [f64; 2] {
    [p[0].clamp(0.0, 1.0), p[1].clamp(0.0, 1.0)]
}

/// Exponential waiting time with rate `rate_hz` (infinite for a zero rate).
fn exp_sample<R: Rng + ?Sized>(rng: &mut R, rate_hz: f64) -> f64 {
    if rate_hz <= 0.0 {
        return f64::INFINITY;
    }
    let u: f64 = rng.random::<f64>().max(1e-300);
    -u.ln() / rate_hz
}

/// Gamma(shape, scale) sample (Marsaglia-Tsang; shape >= 1 assumed, smaller shapes boosted).
fn gamma_sample<R: Rng + ?Sized>(rng: &mut R, shape: f64, scale: f64) -> f64 {
    if shape < 1.0 {
        let u: f64 = rng.random::<f64>().max(1e-300);
        return gamma_sample(rng, shape + 1.0, scale) * u.powf(1.0 / shape.max(1e-3));
    }
    let d = shape - 1.0 / 3.0;
    let c = 1.0 / (9.0 * d).sqrt();
    loop {
        let x = gauss(rng);
        let v = (1.0 + c * x).powi(3);
        if v <= 0.0 {
            continue;
        }
        let u: f64 = rng.random::<f64>().max(1e-300);
        if u.ln() < 0.5 * x * x + d - d * v + d * v.ln() {
            return d * v * scale;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 1.0 / 15.0;

    fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
    }

    #[test]
    fn final_approach_fixates_truck_top() {
        let mut g = GazeModel::new(GazeConfig::default(), 7);
        let truck = [0.55, 0.6];
        let mut on = 0;
        let mut valid = 0;
        for k in 0..300 {
            let scene = GazeScene {
                t_s: k as f64 * DT,
                truck_top_xy: Some(truck),
                truck_dist_m: 10.0,
                obstacles: vec![GazeObstacle {
                    id: 3,
                    image_xy: [0.2, 0.5],
                    dist_m: 5.0,
                    in_path: false,
                }],
                ..Default::default()
            };
            let s = g.sample(&scene);
            if s.blink {
                assert_eq!(s.xy, [-1.0, -1.0]);
                continue;
            }
            valid += 1;
            // 3 degrees at 90 deg over the frame.
            if dist(s.xy, truck) < 3.0 / 90.0 {
                on += 1;
            }
        }
        assert!(on as f64 > 0.8 * valid as f64, "on target {on}/{valid}");
    }

    #[test]
    fn motion_leading_goes_to_the_upcoming_yaw_side() {
        for (yaw, side) in [(0.6, 1.0), (-0.6, -1.0)] {
            let mut g = GazeModel::new(GazeConfig::default(), 11);
            let mut lead = 0;
            let mut agree = 0;
            for k in 0..300 {
                let scene = GazeScene {
                    t_s: k as f64 * DT,
                    upcoming_yaw: yaw,
                    searching: true,
                    ..Default::default()
                };
                let s = g.sample(&scene);
                if s.pattern == GazePattern::MotionLeading && !s.in_saccade && !s.blink {
                    lead += 1;
                    if (s.xy[0] - 0.5) * side > 0.15 {
                        agree += 1;
                    }
                }
            }
            assert!(lead > 150, "mostly leading ({lead})");
            assert!(agree as f64 > 0.95 * lead as f64, "{agree}/{lead}");
        }
    }

    #[test]
    fn several_obstacles_in_path_give_saccades_between_them() {
        let mut g = GazeModel::new(GazeConfig::default(), 5);
        let obs = vec![
            GazeObstacle {
                id: 1,
                image_xy: [0.3, 0.5],
                dist_m: 10.0,
                in_path: true,
            },
            GazeObstacle {
                id: 2,
                image_xy: [0.6, 0.45],
                dist_m: 14.0,
                in_path: true,
            },
            GazeObstacle {
                id: 4,
                image_xy: [0.75, 0.5],
                dist_m: 18.0,
                in_path: true,
            },
        ];
        let mut targets = Vec::new();
        let mut n_saccade_frames = 0;
        for k in 0..450 {
            let scene = GazeScene {
                t_s: k as f64 * DT,
                truck_top_xy: Some([0.5, 0.48]),
                truck_dist_m: 40.0,
                obstacles: obs.clone(),
                ..Default::default()
            };
            let s = g.sample(&scene);
            n_saccade_frames += s.in_saccade as usize;
            if s.pattern == GazePattern::Saccade && !s.blink && !s.in_saccade {
                let nearest = obs
                    .iter()
                    .min_by(|a, b| dist(a.image_xy, s.xy).total_cmp(&dist(b.image_xy, s.xy)))
                    .unwrap();
                if targets.last() != Some(&nearest.id) {
                    targets.push(nearest.id);
                }
            }
        }
        // 30 s at ~0.2 s fixations: many switches, all three obstacles visited.
        assert!(targets.len() > 40, "switches {}", targets.len());
        for id in [1, 2, 4] {
            assert!(targets.contains(&id));
        }
        // Saccades are short: a small share of frames catches the eye moving.
        let share = n_saccade_frames as f64 / 450.0;
        assert!(share > 0.02 && share < 0.4, "saccade frame share {share}");
    }

    #[test]
    fn close_obstacle_is_fixated() {
        let mut g = GazeModel::new(GazeConfig::default(), 9);
        let mut on_obs = 0;
        let mut valid = 0;
        for k in 0..300 {
            let scene = GazeScene {
                t_s: k as f64 * DT,
                truck_top_xy: Some([0.5, 0.48]),
                truck_dist_m: 40.0,
                obstacles: vec![GazeObstacle {
                    id: 8,
                    image_xy: [0.35, 0.55],
                    dist_m: 3.0,
                    in_path: true,
                }],
                ..Default::default()
            };
            let s = g.sample(&scene);
            if !s.blink {
                valid += 1;
                on_obs += (s.pattern == GazePattern::ObstacleFixation) as usize;
            }
        }
        assert!(on_obs as f64 > 0.55 * valid as f64, "{on_obs}/{valid}");
    }

    #[test]
    fn jitter_blinks_and_determinism() {
        let run = |seed| {
            let mut g = GazeModel::new(GazeConfig::default(), seed);
            (0..900)
                .map(|k| {
                    g.sample(&GazeScene {
                        t_s: k as f64 * DT,
                        truck_top_xy: Some([0.5, 0.5]),
                        truck_dist_m: 8.0,
                        ..Default::default()
                    })
                })
                .collect::<Vec<_>>()
        };
        let a = run(3);
        assert_eq!(a, run(3), "same seed, same gaze");
        assert_ne!(a, run(4));
        let blinks = a.iter().filter(|s| s.blink).count();
        // 60 s at 0.2 blinks/s x 0.15 s: about 2% of samples.
        assert!(blinks > 3 && blinks < 60, "blinks {blinks}");
        let valid: Vec<[f64; 2]> = a.iter().filter(|s| !s.blink).map(|s| s.xy).collect();
        let mean_x = valid.iter().map(|p| p[0]).sum::<f64>() / valid.len() as f64;
        let sd_x = (valid.iter().map(|p| (p[0] - mean_x).powi(2)).sum::<f64>()
            / valid.len() as f64)
            .sqrt();
        // Tracker noise 1 deg + drift + landing error: about 1.2 deg = 0.013; never zero.
        assert!(sd_x > 0.006 && sd_x < 0.04, "jitter sd {sd_x}");
    }

    #[test]
    fn fixation_durations_are_a_few_hundred_ms() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let n = 4000;
        let xs: Vec<f64> = (0..n).map(|_| gamma_sample(&mut rng, 4.0, 0.1)).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        assert!((mean - 0.4).abs() < 0.02, "gamma mean {mean}");
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!((var - 0.04).abs() < 0.006, "gamma var {var}");
    }
}
