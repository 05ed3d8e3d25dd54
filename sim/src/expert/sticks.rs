//! Stick commands: the normalized action the expert (and the learned policy) outputs, the human
//! hand that shapes it (reaction delay, tremor, smoothing, joystick dead-zone), and the mapping to a
//! MAVLink `SET_ATTITUDE_TARGET` exactly as docs/architecture.md "Actions to setpoints" specifies.

use mavlink::dialects::ardupilotmega::{
    AttitudeTargetTypemask, MavMessage, SET_ATTITUDE_TARGET_DATA,
};
use nalgebra::UnitQuaternion;
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Normalized stick command, every axis in [-1, 1], in the model contract's order and convention:
/// +roll = right, +pitch = forward (nose down), +yaw_rate = clockwise seen from above, +throttle = up.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Sticks {
    /// Lateral stick, +right.
    pub roll: f64,
    /// Longitudinal stick, +forward (nose down).
    pub pitch: f64,
    /// Yaw-rate stick, +clockwise seen from above.
    pub yaw_rate: f64,
    /// Vertical stick, +up (climb-rate semantics at the flight stack).
    pub throttle: f64,
}

impl std::ops::Add for Sticks {
    type Output = Sticks;

    /// Axis by axis (no clamping; [`SetpointMapper::map`] clamps).
    fn add(self, o: Sticks) -> Sticks {
        Sticks {
            roll: self.roll + o.roll,
            pitch: self.pitch + o.pitch,
            yaw_rate: self.yaw_rate + o.yaw_rate,
            throttle: self.throttle + o.throttle,
        }
    }
}

impl Sticks {
    /// The axes as an array in contract order (roll, pitch, yaw_rate, throttle).
    pub fn to_array(self) -> [f64; 4] {
        [self.roll, self.pitch, self.yaw_rate, self.throttle]
    }

    /// Builds sticks from an array in contract order.
    pub fn from_array(a: [f64; 4]) -> Self {
        Sticks {
            roll: a[0],
            pitch: a[1],
            yaw_rate: a[2],
            throttle: a[3],
        }
    }

    /// Every axis clamped to [-1, 1]; a non-finite axis becomes 0.
    pub fn clamped(self) -> Self {
        let c = |v: f64| {
            if v.is_finite() {
                v.clamp(-1.0, 1.0)
            } else {
                0.0
            }
        };
        Sticks {
            roll: c(self.roll),
            pitch: c(self.pitch),
            yaw_rate: c(self.yaw_rate),
            throttle: c(self.throttle),
        }
    }
}

/// Stick-to-setpoint mapping constants (the pilot's `[mapping]` defaults).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MappingConfig {
    /// Full roll / pitch stick = this tilt, degrees (default 20).
    pub max_tilt_deg: f64,
    /// Full yaw stick = this yaw rate, degrees per second (default 90).
    pub max_yaw_rate_dps: f64,
}

impl Default for MappingConfig {
    fn default() -> Self {
        MappingConfig {
            max_tilt_deg: 20.0,
            max_yaw_rate_dps: 90.0,
        }
    }
}

/// A physical attitude setpoint (ArduPilot GUIDED_NOGPS profile).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AttitudeSetpoint {
    /// Roll angle, rad (+ right wing down).
    pub roll_rad: f64,
    /// Pitch angle, rad (NED: + nose up, so forward stick gives a negative value).
    pub pitch_rad: f64,
    /// Integrated yaw target, rad, wrapped to (-pi, pi].
    pub yaw_target_rad: f64,
    /// Body yaw rate, rad/s.
    pub yaw_rate_rads: f64,
    /// Climb-rate thrust field: 0.5 hold, 1 full climb, 0 full descent.
    pub thrust: f64,
}

impl AttitudeSetpoint {
    /// Attitude quaternion body -> NED from (roll, pitch, yaw_target), ZYX Euler.
    pub fn quaternion(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_euler_angles(self.roll_rad, self.pitch_rad, self.yaw_target_rad)
    }

    /// The `SET_ATTITUDE_TARGET` message: type_mask 0, q, body rates (0, 0, yaw_rate), thrust.
    pub fn to_mavlink(
        &self,
        time_boot_ms: u32,
        target_system: u8,
        target_component: u8,
    ) -> MavMessage {
        let q = self.quaternion();
        let q = q.quaternion();
        MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
            time_boot_ms,
            q: [q.w as f32, q.i as f32, q.j as f32, q.k as f32],
            body_roll_rate: 0.0,
            body_pitch_rate: 0.0,
            body_yaw_rate: self.yaw_rate_rads as f32,
            thrust: self.thrust as f32,
            target_system,
            target_component,
            type_mask: AttitudeTargetTypemask::empty(),
        })
    }
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_pi(a: f64) -> f64 {
    let mut x = (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    if x <= -std::f64::consts::PI {
        x += std::f64::consts::TAU;
    }
    x
}

/// Maps normalized sticks to setpoints the way the onboard pilot does, integrating the yaw target
/// from the yaw-rate stick.
#[derive(Clone, Debug)]
pub struct SetpointMapper {
    cfg: MappingConfig,
    yaw_target_rad: Option<f64>,
}

impl SetpointMapper {
    /// A mapper whose yaw target starts at the vehicle's yaw on the first call.
    pub fn new(cfg: MappingConfig) -> Self {
        SetpointMapper {
            cfg,
            yaw_target_rad: None,
        }
    }

    /// Current integrated yaw target, if started.
    pub fn yaw_target_rad(&self) -> Option<f64> {
        self.yaw_target_rad
    }

    /// Maps `sticks` (clamped first) to a setpoint; `vehicle_yaw_rad` seeds the yaw target on the
    /// first call, `dt_s` is the time since the previous call (the yaw target advances by
    /// yaw_rate * dt_s).
    pub fn map(&mut self, sticks: Sticks, vehicle_yaw_rad: f64, dt_s: f64) -> AttitudeSetpoint {
        let s = sticks.clamped();
        let tilt = self.cfg.max_tilt_deg.to_radians();
        let yaw_rate_rads = s.yaw_rate * self.cfg.max_yaw_rate_dps.to_radians();
        let yaw_target = match self.yaw_target_rad {
            None => vehicle_yaw_rad,
            Some(y) => y + yaw_rate_rads * dt_s.max(0.0),
        };
        let yaw_target = wrap_pi(yaw_target);
        self.yaw_target_rad = Some(yaw_target);
        AttitudeSetpoint {
            roll_rad: s.roll * tilt,
            // +pitch stick = forward = nose down = negative NED pitch angle.
            pitch_rad: -s.pitch * tilt,
            yaw_target_rad: yaw_target,
            yaw_rate_rads,
            thrust: 0.5 + 0.5 * s.throttle,
        }
    }
}

/// How a person's hand turns an intended stick position into the joystick reading.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct HandConfig {
    /// Reaction delay between deciding and moving the stick, s (0 to 0.5; default 0.2).
    pub reaction_delay_s: f64,
    /// Time constant of the thumb's first-order smoothing, s (0 to 1; default 0.12).
    pub smoothing_tau_s: f64,
    /// Tremor noise added to the intent per tick, per axis (roll, pitch, yaw, throttle), stick units.
    pub noise_sigma: [f64; 4],
    /// Joystick dead-zone per axis: readings with |v| below it are exactly 0, the rest rescaled.
    pub deadzone: [f64; 4],
}

impl Default for HandConfig {
    fn default() -> Self {
        HandConfig {
            reaction_delay_s: 0.2,
            smoothing_tau_s: 0.12,
            noise_sigma: [0.03, 0.03, 0.02, 0.03],
            deadzone: [0.06, 0.06, 0.10, 0.06],
        }
    }
}

/// Joystick dead-zone: |v| < dz gives exactly 0, the remainder is rescaled to reach +-1 at +-1.
pub fn apply_deadzone(v: f64, dz: f64) -> f64 {
    if !v.is_finite() {
        return 0.0;
    }
    let dz = dz.clamp(0.0, 0.99);
    let a = v.abs();
    if a < dz {
        0.0
    } else {
        (v.signum() * (a - dz) / (1.0 - dz)).clamp(-1.0, 1.0)
    }
}

/// Inverse of [`apply_deadzone`] outside the dead-zone: the raw stick that reads `v`.
pub fn undo_deadzone(v: f64, dz: f64) -> f64 {
    if v == 0.0 {
        0.0
    } else {
        v.signum() * (dz + v.abs() * (1.0 - dz))
    }
}

/// Standard normal sample (Box-Muller), deterministic for the RNG state.
pub fn gauss<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// The human hand: a delay line of intents, tremor, first-order smoothing and a dead-zone.
#[derive(Clone, Debug)]
pub struct Hand {
    cfg: HandConfig,
    dt_s: f64,
    delay: VecDeque<Sticks>,
    delay_ticks: usize,
    smoothed: [f64; 4],
}

impl Hand {
    /// A hand ticking every `dt_s` seconds, starting at rest.
    pub fn new(cfg: HandConfig, dt_s: f64) -> Self {
        let delay_ticks = (cfg.reaction_delay_s.max(0.0) / dt_s).round() as usize;
        Hand {
            cfg,
            dt_s,
            delay: VecDeque::with_capacity(delay_ticks + 1),
            delay_ticks,
            smoothed: [0.0; 4],
        }
    }

    /// The delay in whole ticks.
    pub fn delay_ticks(&self) -> usize {
        self.delay_ticks
    }

    /// Feeds this tick's intent and returns the joystick reading applied this tick.
    pub fn step<R: Rng + ?Sized>(&mut self, intent: Sticks, rng: &mut R) -> Sticks {
        self.delay.push_back(intent.clamped());
        let delayed = if self.delay.len() > self.delay_ticks {
            self.delay.pop_front().unwrap_or_default()
        } else {
            Sticks::default()
        };
        let alpha = if self.cfg.smoothing_tau_s <= 0.0 {
            1.0
        } else {
            1.0 - (-self.dt_s / self.cfg.smoothing_tau_s).exp()
        };
        let target = delayed.to_array();
        let mut out = [0.0; 4];
        for i in 0..4 {
            // Tremor rides on the intent only while the thumb is off centre: a stick left at rest
            // springs back to exactly zero, as a gamepad's does.
            let noise = if target[i] != 0.0 {
                self.cfg.noise_sigma[i] * gauss(rng)
            } else {
                0.0
            };
            self.smoothed[i] += alpha * (target[i] + noise - self.smoothed[i]);
            out[i] = apply_deadzone(self.smoothed[i], self.cfg.deadzone[i]);
        }
        Sticks::from_array(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn forward_stick_is_nose_down() {
        let mut m = SetpointMapper::new(MappingConfig::default());
        let sp = m.map(
            Sticks {
                pitch: 1.0,
                ..Default::default()
            },
            0.3,
            1.0 / 15.0,
        );
        assert!((sp.pitch_rad + 20f64.to_radians()).abs() < 1e-12);
        let (r, p, y) = sp.quaternion().euler_angles();
        assert!(r.abs() < 1e-9 && (p + 20f64.to_radians()).abs() < 1e-9 && (y - 0.3).abs() < 1e-9);
        // Nose down: body +x points below the horizon (NED +z).
        let fwd = sp.quaternion() * nalgebra::Vector3::x();
        assert!(fwd.z > 0.3);
    }

    #[test]
    fn right_stick_is_right_wing_down_and_thrust_mapping() {
        let mut m = SetpointMapper::new(MappingConfig::default());
        let sp = m.map(
            Sticks {
                roll: 0.5,
                throttle: -1.0,
                ..Default::default()
            },
            0.0,
            0.1,
        );
        assert!((sp.roll_rad - 10f64.to_radians()).abs() < 1e-12);
        assert_eq!(sp.thrust, 0.0);
        let sp = m.map(
            Sticks {
                throttle: 1.0,
                ..Default::default()
            },
            0.0,
            0.1,
        );
        assert_eq!(sp.thrust, 1.0);
        let sp = m.map(Sticks::default(), 0.0, 0.1);
        assert_eq!(sp.thrust, 0.5);
        // Body +y (right wing) points down for positive roll.
        let sp = m.map(
            Sticks {
                roll: 1.0,
                ..Default::default()
            },
            0.0,
            0.1,
        );
        assert!((sp.quaternion() * nalgebra::Vector3::y()).z > 0.3);
    }

    #[test]
    fn yaw_target_integrates_and_wraps() {
        let mut m = SetpointMapper::new(MappingConfig::default());
        let sp = m.map(
            Sticks {
                yaw_rate: 1.0,
                ..Default::default()
            },
            3.0,
            0.5,
        );
        assert_eq!(
            sp.yaw_target_rad, 3.0,
            "first call seeds from the vehicle yaw"
        );
        assert!((sp.yaw_rate_rads - 90f64.to_radians()).abs() < 1e-12);
        let sp = m.map(
            Sticks {
                yaw_rate: 1.0,
                ..Default::default()
            },
            3.0,
            0.5,
        );
        let expect = wrap_pi(3.0 + 45f64.to_radians());
        assert!((sp.yaw_target_rad - expect).abs() < 1e-12);
        assert!(sp.yaw_target_rad < 0.0, "wrapped past pi");
    }

    #[test]
    fn mavlink_message_has_type_mask_zero_and_unit_q() {
        let mut m = SetpointMapper::new(MappingConfig::default());
        let sp = m.map(
            Sticks {
                roll: 0.3,
                pitch: 0.7,
                yaw_rate: -0.4,
                throttle: 0.2,
            },
            1.0,
            0.1,
        );
        match sp.to_mavlink(1234, 1, 1) {
            MavMessage::SET_ATTITUDE_TARGET(d) => {
                assert!(d.type_mask.is_empty());
                let n: f32 = d.q.iter().map(|v| v * v).sum::<f32>().sqrt();
                assert!((n - 1.0).abs() < 1e-5);
                assert!((d.body_yaw_rate as f64 + 0.4 * 90f64.to_radians()).abs() < 1e-5);
                assert_eq!(d.body_roll_rate, 0.0);
                assert!((d.thrust - 0.6).abs() < 1e-6);
                assert_eq!(d.time_boot_ms, 1234);
            }
            other => panic!("unexpected {other:?}"),
        }
    }

    #[test]
    fn non_finite_sticks_are_neutral() {
        let s = Sticks {
            roll: f64::NAN,
            pitch: f64::INFINITY,
            yaw_rate: 3.0,
            throttle: -7.0,
        }
        .clamped();
        assert_eq!(
            s,
            Sticks {
                roll: 0.0,
                pitch: 0.0,
                yaw_rate: 1.0,
                throttle: -1.0
            }
        );
    }

    #[test]
    fn deadzone_gives_exact_zero_and_rescales() {
        assert_eq!(apply_deadzone(0.05, 0.1), 0.0);
        assert_eq!(apply_deadzone(-0.099, 0.1), 0.0);
        assert!((apply_deadzone(1.0, 0.1) - 1.0).abs() < 1e-12);
        assert!((apply_deadzone(-0.55, 0.1) + 0.5).abs() < 1e-12);
        for v in [-0.9, -0.3, 0.2, 0.8] {
            assert!((apply_deadzone(undo_deadzone(v, 0.1), 0.1) - v).abs() < 1e-12);
        }
    }

    #[test]
    fn hand_delays_and_smooths() {
        let cfg = HandConfig {
            noise_sigma: [0.0; 4],
            ..Default::default()
        };
        let mut hand = Hand::new(cfg, 1.0 / 15.0);
        assert_eq!(hand.delay_ticks(), 3);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let step = Sticks {
            yaw_rate: 1.0,
            ..Default::default()
        };
        let mut outs = Vec::new();
        for _ in 0..20 {
            outs.push(hand.step(step, &mut rng).yaw_rate);
        }
        assert_eq!(
            &outs[..3],
            &[0.0, 0.0, 0.0],
            "nothing moves during the reaction delay"
        );
        assert!(
            outs[3] > 0.0 && outs[3] < 0.6,
            "smoothing: no instant jump ({})",
            outs[3]
        );
        assert!(outs.windows(2).all(|w| w[1] >= w[0]), "monotone rise");
        assert!(outs[19] > 0.97);
    }

    #[test]
    fn hand_at_rest_reads_exact_zero_despite_tremor() {
        let mut hand = Hand::new(HandConfig::default(), 1.0 / 15.0);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for _ in 0..50 {
            let s = hand.step(Sticks::default(), &mut rng);
            assert_eq!(s, Sticks::default());
        }
        // Held off-centre, tremor makes readings vary.
        let intent = Sticks {
            roll: 0.4,
            pitch: 0.5,
            yaw_rate: 0.0,
            throttle: 0.3,
        };
        let mut prev = hand.step(intent, &mut rng);
        let mut varied = false;
        for _ in 0..30 {
            let s = hand.step(intent, &mut rng);
            varied |= s.pitch != prev.pitch;
            assert_eq!(s.yaw_rate, 0.0);
            prev = s;
        }
        assert!(varied);
    }
}
