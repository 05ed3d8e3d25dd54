//! Normalized action -> physical attitude command -> SET_ATTITUDE_TARGET fields.
//!
//! docs/architecture.md "Actions to setpoints": roll, pitch x `max_tilt_deg`; yaw rate x
//! `max_yaw_rate_dps`; throttle -> thrust field. ArduPilot GUIDED_NOGPS reads the thrust field as
//! a climb-rate command by default (0.5 holds altitude, 1 climbs at WPNAV_SPEED_UP, 0 descends at
//! WPNAV_SPEED_DN), so thrust = 0.5 + 0.5 * throttle; with GUID_OPTIONS bit 3 it is raw thrust.
//! Raw thrust (and PX4) maps throttle -1 / 0 / +1 piecewise-linearly to 0 / hover_thrust / 1.

use nalgebra::{Quaternion, UnitQuaternion};
use crate::config::{MappingConfig, Profile, VerticalSetting};
use std::f64::consts::PI;

/// GUID_OPTIONS bit 3: "SetAttitudeTarget interprets Thrust As Thrust".
pub const GUID_OPTIONS_THRUST_AS_THRUST: u32 = 1 << 3;

/// SET_ATTITUDE_TARGET type_mask for ArduPilot: nothing ignored (it rejects a mix of rate bits);
/// body rates (0, 0, yaw_rate).
pub const TYPE_MASK_ARDUPILOT: u8 = 0;
/// SET_ATTITUDE_TARGET type_mask for PX4: ignore body roll rate (bit 0) and pitch rate (bit 1).
pub const TYPE_MASK_PX4: u8 = 0b11;

/// One model output in the contract's order: roll, pitch, yaw_rate, throttle, each in [-1, 1]
/// (stick convention: +roll right, +pitch forward/nose down, +yaw_rate clockwise from above,
/// +throttle up). Values outside [-1, 1] are clamped by the mapper; non-finite values pass
/// through to the safety gate, which replaces and reports them.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Action {
    /// Roll stick, +1 = full right.
    pub roll: f32,
    /// Pitch stick, +1 = full forward (nose down).
    pub pitch: f32,
    /// Yaw-rate stick, +1 = full clockwise seen from above.
    pub yaw_rate: f32,
    /// Throttle stick, +1 = full up, 0 = hold.
    pub throttle: f32,
}

impl Action {
    /// From the model's `action` output `[roll, pitch, yaw_rate, throttle]`.
    pub fn from_array(a: [f32; 4]) -> Action {
        Action {
            roll: a[0],
            pitch: a[1],
            yaw_rate: a[2],
            throttle: a[3],
        }
    }

    /// From a slice of at least 4 values (extra ignored); `None` if shorter.
    pub fn from_slice(s: &[f32]) -> Option<Action> {
        match s {
            [r, p, y, t, ..] => Some(Action {
                roll: *r,
                pitch: *p,
                yaw_rate: *y,
                throttle: *t,
            }),
            _ => None,
        }
    }

    /// `[roll, pitch, yaw_rate, throttle]`.
    pub fn to_array(&self) -> [f32; 4] {
        [self.roll, self.pitch, self.yaw_rate, self.throttle]
    }

    /// All four values finite.
    pub fn is_finite(&self) -> bool {
        self.to_array().iter().all(|v| v.is_finite())
    }
}

/// What the thrust field means to the flight stack.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VerticalMode {
    /// ArduPilot climb-rate command: 0.5 = hold altitude.
    ClimbRate,
    /// Raw collective thrust 0..1: `hover_thrust` = hover.
    Thrust,
}

impl VerticalMode {
    /// Short name for logs.
    pub fn as_str(self) -> &'static str {
        match self {
            VerticalMode::ClimbRate => "climb_rate",
            VerticalMode::Thrust => "thrust",
        }
    }
}

/// Mapping could not be set up.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MappingError {
    /// `mapping.vertical = "auto"` with ArduPilot needs the GUID_OPTIONS parameter.
    #[error("mapping.vertical = \"auto\" needs GUID_OPTIONS from the flight controller, which could not be read; set mapping.vertical explicitly")]
    GuidOptionsUnknown,
    /// ArduPilot raw-thrust mode needs the vehicle's own hover thrust.
    #[error("raw-thrust mode (GUID_OPTIONS bit 3) needs the vehicle's hover thrust, and MOT_THST_HOVER {0}: refusing to fly (the configured mapping.hover_thrust is not the vehicle's, and a wrong one climbs or sinks at every \"hold\")")]
    HoverThrustUnknown(String),
}

/// The hover thrust the mapping and the safety gate use: ArduPilot in raw-thrust mode takes
/// the flight controller's MOT_THST_HOVER (`fc_hover`, read at start), which must be a finite
/// value in [0.1, 0.9] strictly inside the thrust limits; PX4 and climb-rate mode take
/// `mapping.hover_thrust`. `fc_hover` is `Err(reason)` when it could not be read.
pub fn resolve_hover_thrust(
    cfg: &MappingConfig,
    vertical: VerticalMode,
    fc_hover: Result<f64, String>,
    thrust_limits: (f64, f64),
) -> Result<f64, MappingError> {
    match (cfg.profile, vertical) {
        (Profile::Ardupilot, VerticalMode::Thrust) => {
            let v = fc_hover.map_err(|e| MappingError::HoverThrustUnknown(format!("could not be read ({e})")))?;
            let (lo, hi) = thrust_limits;
            if !(v.is_finite() && (0.1..=0.9).contains(&v) && lo < v && v < hi) {
                return Err(MappingError::HoverThrustUnknown(format!(
                    "= {v} is not a usable hover thrust (needs [0.1, 0.9], strictly inside [safety.thrust_min, safety.thrust_max] = [{lo}, {hi}])"
                )));
            }
            Ok(v)
        }
        _ => Ok(cfg.hover_thrust),
    }
}

/// Decides the thrust-field semantics: PX4 always raw thrust; ArduPilot per `mapping.vertical`,
/// `auto` reading GUID_OPTIONS bit 3 (`guid_options` = the parameter's integer value).
pub fn resolve_vertical(
    cfg: &MappingConfig,
    guid_options: Option<u32>,
) -> Result<VerticalMode, MappingError> {
    match (cfg.profile, cfg.vertical) {
        (Profile::Px4, _) => Ok(VerticalMode::Thrust),
        (Profile::Ardupilot, VerticalSetting::ClimbRate) => Ok(VerticalMode::ClimbRate),
        (Profile::Ardupilot, VerticalSetting::Thrust) => Ok(VerticalMode::Thrust),
        (Profile::Ardupilot, VerticalSetting::Auto) => match guid_options {
            Some(v) if v & GUID_OPTIONS_THRUST_AS_THRUST != 0 => Ok(VerticalMode::Thrust),
            Some(_) => Ok(VerticalMode::ClimbRate),
            None => Err(MappingError::GuidOptionsUnknown),
        },
    }
}

/// The thrust field that holds altitude: 0.5 (climb rate) or `hover_thrust` (raw thrust).
pub fn hold_thrust(vertical: VerticalMode, hover_thrust: f64) -> f64 {
    match vertical {
        VerticalMode::ClimbRate => 0.5,
        VerticalMode::Thrust => hover_thrust,
    }
}

/// Thrust field for a throttle in [-1, 1] (clamped; NaN passes through).
/// Climb rate: 0.5 + 0.5 * throttle. Raw thrust: -1 -> 0, 0 -> hover, +1 -> 1, linear between.
pub fn throttle_to_thrust(vertical: VerticalMode, hover_thrust: f64, throttle: f64) -> f64 {
    let t = throttle.clamp(-1.0, 1.0);
    match vertical {
        VerticalMode::ClimbRate => 0.5 + 0.5 * t,
        VerticalMode::Thrust => {
            if t >= 0.0 {
                hover_thrust + t * (1.0 - hover_thrust)
            } else {
                hover_thrust + t * hover_thrust
            }
        }
    }
}

/// A physical attitude command, MAVLink conventions (FRD body, NED world).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeCommand {
    /// Roll angle, rad, + = right wing down.
    pub roll_rad: f64,
    /// Pitch angle, rad, + = nose up (so "forward" is negative).
    pub pitch_rad: f64,
    /// Yaw rate, rad/s, + = clockwise seen from above.
    pub yaw_rate_rads: f64,
    /// SET_ATTITUDE_TARGET.thrust field value, 0..1, meaning per `vertical`.
    pub thrust: f64,
    /// Meaning of `thrust`.
    pub vertical: VerticalMode,
}

impl AttitudeCommand {
    /// Level, zero yaw rate, hold altitude.
    pub fn level(vertical: VerticalMode, hover_thrust: f64) -> AttitudeCommand {
        AttitudeCommand {
            roll_rad: 0.0,
            pitch_rad: 0.0,
            yaw_rate_rads: 0.0,
            thrust: hold_thrust(vertical, hover_thrust),
            vertical,
        }
    }
}

/// Action -> [`AttitudeCommand`] for a configured mapping.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mapper {
    profile: Profile,
    vertical: VerticalMode,
    max_tilt_rad: f64,
    max_yaw_rate_rads: f64,
    hover_thrust: f64,
}

impl Mapper {
    /// From `[mapping]` and the resolved vertical mode (see [`resolve_vertical`]).
    pub fn new(cfg: &MappingConfig, vertical: VerticalMode) -> Mapper {
        Mapper {
            profile: cfg.profile,
            vertical,
            max_tilt_rad: cfg.max_tilt_deg.to_radians(),
            max_yaw_rate_rads: cfg.max_yaw_rate_dps.to_radians(),
            hover_thrust: cfg.hover_thrust,
        }
    }

    /// Flight stack profile.
    pub fn profile(&self) -> Profile {
        self.profile
    }

    /// Thrust-field semantics.
    pub fn vertical(&self) -> VerticalMode {
        self.vertical
    }

    /// Hover thrust (raw-thrust mode).
    pub fn hover_thrust(&self) -> f64 {
        self.hover_thrust
    }

    /// Level hover command for this mapping.
    pub fn level(&self) -> AttitudeCommand {
        AttitudeCommand::level(self.vertical, self.hover_thrust)
    }

    /// Maps one action. Finite inputs are clamped to [-1, 1]; non-finite ones stay non-finite
    /// (the safety gate replaces and reports them).
    pub fn map(&self, a: &Action) -> AttitudeCommand {
        let c = |v: f32| -> f64 {
            let v = f64::from(v);
            if v.is_finite() {
                v.clamp(-1.0, 1.0)
            } else {
                v
            }
        };
        AttitudeCommand {
            roll_rad: c(a.roll) * self.max_tilt_rad,
            // Stick forward (+pitch) = nose down = negative MAVLink pitch angle.
            pitch_rad: -c(a.pitch) * self.max_tilt_rad,
            yaw_rate_rads: c(a.yaw_rate) * self.max_yaw_rate_rads,
            thrust: if a.throttle.is_finite() {
                throttle_to_thrust(self.vertical, self.hover_thrust, f64::from(a.throttle))
            } else {
                f64::NAN
            },
            vertical: self.vertical,
        }
    }
}

/// Wraps an angle to (-pi, pi]. Non-finite input gives 0.
pub fn wrap_pi(a: f64) -> f64 {
    if !a.is_finite() {
        return 0.0;
    }
    let w = (a + PI).rem_euclid(2.0 * PI) - PI;
    if w <= -PI {
        PI
    } else {
        w
    }
}

/// Integrates the commanded yaw rate into the yaw target of the attitude quaternion.
///
/// Anchor it to the measured yaw (ATTITUDE.yaw) whenever commanding (re)starts, so the first
/// setpoint does not yank the heading; while unanchored, `step` leaves the target unchanged.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct YawIntegrator {
    target_rad: f64,
    anchored: bool,
}

impl YawIntegrator {
    /// Unanchored, target 0.
    pub fn new() -> Self {
        Self::default()
    }

    /// Sets the target to the measured yaw (rad, NED, ignored if non-finite) and starts
    /// integrating.
    pub fn anchor(&mut self, measured_yaw_rad: f64) {
        if measured_yaw_rad.is_finite() {
            self.target_rad = wrap_pi(measured_yaw_rad);
            self.anchored = true;
        }
    }

    /// Stops integrating until the next [`anchor`](Self::anchor) (call when commanding stops).
    pub fn release(&mut self) {
        self.anchored = false;
    }

    /// Whether anchored.
    pub fn is_anchored(&self) -> bool {
        self.anchored
    }

    /// yaw_target += yaw_rate * dt, wrapped to (-pi, pi]; non-finite or negative inputs and an
    /// unanchored integrator leave it unchanged. Returns the target.
    pub fn step(&mut self, yaw_rate_rads: f64, dt_s: f64) -> f64 {
        if self.anchored && yaw_rate_rads.is_finite() && dt_s.is_finite() && dt_s > 0.0 {
            let next = self.target_rad + yaw_rate_rads * dt_s;
            if next.is_finite() {
                self.target_rad = wrap_pi(next);
            }
        }
        self.target_rad
    }

    /// Current yaw target, rad, in (-pi, pi].
    pub fn target_rad(&self) -> f64 {
        self.target_rad
    }
}

/// SET_ATTITUDE_TARGET field values (the link adds target ids and sends it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    /// Attitude quaternion body->NED, (w, x, y, z), unit norm.
    pub q: [f32; 4],
    /// Body yaw rate, rad/s (roll and pitch body rates are 0).
    pub body_yaw_rate_rads: f32,
    /// Thrust field, 0..1.
    pub thrust: f32,
    /// type_mask bits ([`TYPE_MASK_ARDUPILOT`] or [`TYPE_MASK_PX4`]).
    pub type_mask: u8,
    /// time_boot_ms stamp (in lockstep: the answered frame's capture time).
    pub time_boot_ms: u32,
}

/// Quaternion (w, x, y, z) of ZYX Euler angles (roll, pitch, yaw), body->NED, as MAVLink uses
/// (nalgebra's `UnitQuaternion::from_euler_angles`: the same half-angle products).
pub fn quaternion_from_euler(roll_rad: f64, pitch_rad: f64, yaw_rad: f64) -> [f64; 4] {
    let q = UnitQuaternion::from_euler_angles(roll_rad, pitch_rad, yaw_rad);
    [q.w, q.i, q.j, q.k]
}

/// ZYX Euler angles (roll, pitch, yaw) of a quaternion (w, x, y, z), like MAVLink ATTITUDE
/// (normalized first).
pub fn euler_from_quaternion(q: [f64; 4]) -> (f64, f64, f64) {
    let [w, x, y, z] = q;
    UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)).euler_angles()
}

/// Builds the SET_ATTITUDE_TARGET fields from a gated command and the yaw target.
///
/// `cmd` should come from [`SafetyGate::apply`](crate::control::SafetyGate::apply) (always
/// finite); as a last resort any non-finite angle or rate becomes 0 and a non-finite thrust 0.5.
/// ArduPilot: q = (roll, pitch, yaw_target), body rates (0, 0, yaw_rate), type_mask 0.
/// PX4: same q and yaw rate, type_mask 3 (roll/pitch rates ignored).
pub fn to_setpoint(
    cmd: &AttitudeCommand,
    yaw_target_rad: f64,
    profile: Profile,
    time_boot_ms: u32,
) -> Setpoint {
    let fin = |v: f64, safe: f64| if v.is_finite() { v } else { safe };
    let q = quaternion_from_euler(
        fin(cmd.roll_rad, 0.0),
        fin(cmd.pitch_rad, 0.0),
        fin(yaw_target_rad, 0.0),
    );
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let q = [
        (q[0] / n) as f32,
        (q[1] / n) as f32,
        (q[2] / n) as f32,
        (q[3] / n) as f32,
    ];
    Setpoint {
        q,
        body_yaw_rate_rads: fin(cmd.yaw_rate_rads, 0.0) as f32,
        thrust: fin(cmd.thrust, 0.5).clamp(0.0, 1.0) as f32,
        type_mask: match profile {
            Profile::Ardupilot => TYPE_MASK_ARDUPILOT,
            Profile::Px4 => TYPE_MASK_PX4,
        },
        time_boot_ms,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mapper(profile: Profile, vertical: VerticalMode) -> Mapper {
        Mapper::new(
            &MappingConfig {
                profile,
                ..Default::default()
            },
            vertical,
        )
    }

    fn act(roll: f32, pitch: f32, yaw_rate: f32, throttle: f32) -> Action {
        Action {
            roll,
            pitch,
            yaw_rate,
            throttle,
        }
    }

    const EPS: f64 = 1e-12;

    #[test]
    fn roll_sign_right_is_positive() {
        let m = mapper(Profile::Ardupilot, VerticalMode::ClimbRate);
        let c = m.map(&act(1.0, 0.0, 0.0, 0.0));
        assert!((c.roll_rad - 20f64.to_radians()).abs() < EPS);
        let c = m.map(&act(-0.5, 0.0, 0.0, 0.0));
        assert!((c.roll_rad + 10f64.to_radians()).abs() < EPS);
    }

    #[test]
    fn pitch_forward_is_nose_down_negative_pitch() {
        let m = mapper(Profile::Ardupilot, VerticalMode::ClimbRate);
        let c = m.map(&act(0.0, 1.0, 0.0, 0.0));
        assert!(
            (c.pitch_rad + 20f64.to_radians()).abs() < EPS,
            "{}",
            c.pitch_rad
        );
        // And the quaternion really is nose-down: body +x (forward) points below the horizon
        // (positive NED z component).
        let sp = to_setpoint(&c, 0.0, Profile::Ardupilot, 0);
        let [w, x, y, z] = sp.q.map(f64::from);
        // Third row, first column of the body->NED rotation matrix: world z of body x axis.
        let fwd_down = 2.0 * (x * z - w * y);
        assert!(fwd_down > 0.3, "forward axis z component {fwd_down}");
        let (_, pitch, _) = euler_from_quaternion([w, x, y, z]);
        assert!((pitch + 20f64.to_radians()).abs() < 1e-6);
    }

    #[test]
    fn yaw_rate_clockwise_is_positive() {
        let m = mapper(Profile::Ardupilot, VerticalMode::ClimbRate);
        let c = m.map(&act(0.0, 0.0, 1.0, 0.0));
        assert!((c.yaw_rate_rads - 90f64.to_radians()).abs() < EPS);
        let mut yi = YawIntegrator::new();
        yi.anchor(0.0);
        let y = yi.step(c.yaw_rate_rads, 0.1);
        // Clockwise from above = heading increasing from north towards east = positive NED yaw.
        assert!((y - 9f64.to_radians()).abs() < 1e-12);
    }

    #[test]
    fn roll_right_quaternion_dips_right_wing() {
        let m = mapper(Profile::Ardupilot, VerticalMode::ClimbRate);
        let sp = to_setpoint(&m.map(&act(1.0, 0.0, 0.0, 0.0)), 0.0, Profile::Ardupilot, 0);
        let [w, x, y, z] = sp.q.map(f64::from);
        // World z (down) component of the body y (right) axis: R[2][1] = 2(yz + wx) > 0.
        assert!(2.0 * (y * z + w * x) > 0.3);
    }

    #[test]
    fn climb_rate_thrust_semantics() {
        let m = mapper(Profile::Ardupilot, VerticalMode::ClimbRate);
        for (t, want) in [
            (0.0, 0.5),
            (1.0, 1.0),
            (-1.0, 0.0),
            (0.5, 0.75),
            (-0.2, 0.4),
            (7.0, 1.0),
            (-3.0, 0.0),
        ] {
            let c = m.map(&act(0.0, 0.0, 0.0, t));
            assert!((c.thrust - want).abs() < 1e-6, "throttle {t}: {}", c.thrust);
            assert_eq!(c.vertical, VerticalMode::ClimbRate);
        }
    }

    #[test]
    fn raw_thrust_and_px4_around_hover() {
        let cfg = MappingConfig {
            hover_thrust: 0.4,
            ..Default::default()
        };
        let m = Mapper::new(&cfg, VerticalMode::Thrust);
        for (t, want) in [(0.0, 0.4), (1.0, 1.0), (-1.0, 0.0), (0.5, 0.7), (-0.5, 0.2)] {
            let c = m.map(&act(0.0, 0.0, 0.0, t));
            assert!((c.thrust - want).abs() < 1e-6, "throttle {t}: {}", c.thrust);
        }
        let px4 = MappingConfig {
            profile: Profile::Px4,
            hover_thrust: 0.4,
            ..Default::default()
        };
        let v = resolve_vertical(&px4, None).unwrap();
        assert_eq!(v, VerticalMode::Thrust);
        assert!((Mapper::new(&px4, v).map(&act(0.0, 0.0, 0.0, 0.0)).thrust - 0.4).abs() < EPS);
    }

    #[test]
    fn guid_options_bit3_selects_raw_thrust() {
        let cfg = MappingConfig::default();
        assert_eq!(resolve_vertical(&cfg, Some(0)), Ok(VerticalMode::ClimbRate));
        assert_eq!(resolve_vertical(&cfg, Some(8)), Ok(VerticalMode::Thrust));
        assert_eq!(
            resolve_vertical(&cfg, Some(8 | 1 | 64)),
            Ok(VerticalMode::Thrust)
        );
        assert_eq!(resolve_vertical(&cfg, Some(7)), Ok(VerticalMode::ClimbRate));
        assert_eq!(
            resolve_vertical(&cfg, None),
            Err(MappingError::GuidOptionsUnknown)
        );
        let forced = MappingConfig {
            vertical: VerticalSetting::ClimbRate,
            ..Default::default()
        };
        assert_eq!(
            resolve_vertical(&forced, Some(8)),
            Ok(VerticalMode::ClimbRate)
        );
        let forced = MappingConfig {
            vertical: VerticalSetting::Thrust,
            ..Default::default()
        };
        assert_eq!(resolve_vertical(&forced, None), Ok(VerticalMode::Thrust));
    }

    #[test]
    fn ardupilot_raw_thrust_takes_the_vehicles_hover_thrust_or_refuses() {
        let cfg = MappingConfig::default(); // hover_thrust 0.5
        let lim = (0.1, 0.9);
        let t = VerticalMode::Thrust;
        assert_eq!(resolve_hover_thrust(&cfg, t, Ok(0.39), lim), Ok(0.39));
        for bad in [Err("timeout".to_string()), Ok(f64::NAN), Ok(0.05), Ok(0.95)] {
            assert!(
                matches!(resolve_hover_thrust(&cfg, t, bad.clone(), lim), Err(MappingError::HoverThrustUnknown(_))),
                "{bad:?}"
            );
        }
        // Outside the gate's thrust range: refused too (hold would be clamped).
        assert!(resolve_hover_thrust(&cfg, t, Ok(0.3), (0.3, 0.9)).is_err());
        // Climb-rate mode and PX4 use the config (nothing to read).
        assert_eq!(resolve_hover_thrust(&cfg, VerticalMode::ClimbRate, Err("n/a".into()), lim), Ok(0.5));
        let px4 = MappingConfig { profile: Profile::Px4, hover_thrust: 0.45, ..Default::default() };
        assert_eq!(resolve_hover_thrust(&px4, t, Ok(0.39), lim), Ok(0.45));
    }

    #[test]
    fn out_of_range_actions_are_clamped_and_nan_passes_to_gate() {
        let m = mapper(Profile::Ardupilot, VerticalMode::ClimbRate);
        let c = m.map(&act(5.0, -5.0, 1e30, 0.0));
        assert!((c.roll_rad - 20f64.to_radians()).abs() < EPS);
        assert!((c.pitch_rad - 20f64.to_radians()).abs() < EPS);
        assert!((c.yaw_rate_rads - 90f64.to_radians()).abs() < EPS);
        let c = m.map(&act(f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::NAN));
        assert!(
            c.roll_rad.is_nan()
                && !c.pitch_rad.is_finite()
                && !c.yaw_rate_rads.is_finite()
                && c.thrust.is_nan()
        );
    }

    #[test]
    fn setpoint_type_masks_and_rates() {
        let m = mapper(Profile::Ardupilot, VerticalMode::ClimbRate);
        let c = m.map(&act(0.1, 0.2, -0.5, 0.3));
        let a = to_setpoint(&c, 1.0, Profile::Ardupilot, 1234);
        assert_eq!(a.type_mask, 0);
        assert_eq!(a.time_boot_ms, 1234);
        assert!((f64::from(a.body_yaw_rate_rads) + 45f64.to_radians()).abs() < 1e-6);
        assert!((f64::from(a.thrust) - 0.65).abs() < 1e-6);
        let p = to_setpoint(&c, 1.0, Profile::Px4, 0);
        assert_eq!(p.type_mask, 3);
        let (r, pi, y) = euler_from_quaternion(a.q.map(f64::from));
        assert!(
            (r - c.roll_rad).abs() < 1e-6
                && (pi - c.pitch_rad).abs() < 1e-6
                && (y - 1.0).abs() < 1e-6
        );
    }

    #[test]
    fn quaternion_identity_and_unit_norm() {
        let sp = to_setpoint(
            &AttitudeCommand::level(VerticalMode::ClimbRate, 0.5),
            0.0,
            Profile::Ardupilot,
            0,
        );
        assert_eq!(sp.q, [1.0, 0.0, 0.0, 0.0]);
        assert_eq!(sp.thrust, 0.5);
        let bad = AttitudeCommand {
            roll_rad: f64::NAN,
            pitch_rad: f64::INFINITY,
            yaw_rate_rads: f64::NAN,
            thrust: f64::NAN,
            vertical: VerticalMode::ClimbRate,
        };
        let sp = to_setpoint(&bad, f64::NAN, Profile::Ardupilot, 0);
        assert_eq!(sp.q, [1.0, 0.0, 0.0, 0.0]);
        assert_eq!((sp.body_yaw_rate_rads, sp.thrust), (0.0, 0.5));
    }

    #[test]
    fn yaw_integrator_wraps_and_anchors() {
        let mut yi = YawIntegrator::new();
        assert_eq!(yi.step(1.0, 1.0), 0.0, "unanchored does not integrate");
        yi.anchor(3.0);
        let y = yi.step(0.5, 1.0); // 3.5 -> 3.5 - 2pi
        assert!((y - (3.5 - 2.0 * PI)).abs() < 1e-12);
        let y = yi.step(-1.0, 1.0);
        assert!((y - 2.5).abs() < 1e-12, "-2.78 - 1 wraps to 2.5");
        yi.step(f64::NAN, 1.0);
        yi.step(1.0, f64::INFINITY);
        yi.step(1.0, -1.0);
        assert!((yi.target_rad() - 2.5).abs() < 1e-12);
        yi.anchor(-7.0); // re-anchor to a measured yaw outside (-pi, pi]
        assert!((yi.target_rad() - (-7.0 + 2.0 * PI)).abs() < 1e-12);
        yi.anchor(f64::NAN);
        assert!((yi.target_rad() - (-7.0 + 2.0 * PI)).abs() < 1e-12);
        yi.release();
        assert!(!yi.is_anchored());
        assert_eq!(wrap_pi(PI), PI);
        assert_eq!(wrap_pi(-PI), PI);
        assert!((wrap_pi(3.0 * PI) - PI).abs() < 1e-9);
        for k in -1000..1000 {
            let w = wrap_pi(k as f64 * 0.37);
            assert!(w > -PI && w <= PI);
        }
    }

    #[test]
    fn action_from_slice() {
        assert_eq!(
            Action::from_slice(&[0.1, 0.2, 0.3, 0.4]),
            Some(act(0.1, 0.2, 0.3, 0.4))
        );
        assert_eq!(Action::from_slice(&[0.1, 0.2, 0.3]), None);
        assert!(!act(0.0, f32::NAN, 0.0, 0.0).is_finite());
        assert_eq!(
            Action::from_array([1.0, 2.0, 3.0, 4.0]).to_array(),
            [1.0, 2.0, 3.0, 4.0]
        );
    }
}
