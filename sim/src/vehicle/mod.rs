//! Quadrotor vehicle: rigid-body dynamics ([`dynamics`]) and an ArduCopter-like control cascade
//! ([`control`]) behind one type, [`Quadrotor`], stepped at [`PHYSICS_HZ`].
//!
//! Frames follow the crate conventions: NED world, FRD body, `att` rotates body vectors to NED.

pub mod control;
pub mod dynamics;

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

pub use control::{AltitudeController, AttitudeController, ControlParams, MixerOutput};
pub use dynamics::{AirframeParams, StepInfo, GRAVITY_MPS2, PHYSICS_HZ};

/// Errors from vehicle configuration.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum VehicleError {
    /// A parameter is outside its allowed range (or not finite).
    #[error("vehicle parameter {name} = {value} is outside [{min}, {max}]")]
    OutOfRange {
        /// Parameter name.
        name: &'static str,
        /// Offending value.
        value: f64,
        /// Lower bound.
        min: f64,
        /// Upper bound.
        max: f64,
    },
}

impl VehicleError {
    /// `Ok` when `v` is finite and in `[lo, hi]`, else [`VehicleError::OutOfRange`] naming it.
    pub fn check_range(name: &'static str, v: f64, lo: f64, hi: f64) -> Result<(), VehicleError> {
        if v.is_finite() && v >= lo && v <= hi {
            Ok(())
        } else {
            Err(VehicleError::OutOfRange { name, value: v, min: lo, max: hi })
        }
    }
}

/// Terrain elevation under the vehicle. The runtime implements it for the world; tests use
/// [`FlatGround`].
pub trait Terrain {
    /// Ground elevation (m, up-positive) at a NED horizontal position.
    fn ground_height_m(&self, north_m: f64, east_m: f64) -> f64;
}

/// Flat ground at a fixed elevation.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FlatGround {
    /// Elevation (m, up-positive).
    pub height_m: f64,
}

impl Terrain for FlatGround {
    fn ground_height_m(&self, _north_m: f64, _east_m: f64) -> f64 {
        self.height_m
    }
}

/// Full physical state of the vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleState {
    /// Position (m, NED world).
    pub pos_ned: Vector3<f64>,
    /// Velocity (m/s, NED world).
    pub vel_ned: Vector3<f64>,
    /// Attitude, body (FRD) to NED.
    pub att: UnitQuaternion<f64>,
    /// Body angular rates (rad/s, FRD).
    pub rates_body_rads: Vector3<f64>,
    /// Rotor speeds (rad/s), ArduPilot motor order.
    pub motor_speed: [f64; 4],
    /// Resting on the ground with thrust not lifting it off.
    pub landed: bool,
    /// Roll it settles to when resting on the ground (rad): 0 on its gear; a wreck lies on its
    /// side (the JSON backend sets it at a collision).
    pub rest_roll_rad: f64,
}

impl VehicleState {
    /// Level and at rest at `pos_ned` with heading `yaw_rad`.
    pub fn at_rest(pos_ned: Vector3<f64>, yaw_rad: f64) -> Self {
        Self {
            pos_ned,
            vel_ned: Vector3::zeros(),
            att: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_rad),
            rates_body_rads: Vector3::zeros(),
            motor_speed: [0.0; 4],
            landed: false,
            rest_roll_rad: 0.0,
        }
    }

    /// ZYX Euler angles (roll, pitch, yaw) in radians, as MAVLink ATTITUDE reports them.
    pub fn euler_rad(&self) -> (f64, f64, f64) {
        self.att.euler_angles()
    }

    /// Height above the given ground elevation (m).
    pub fn height_above_m(&self, ground_height_m: f64) -> f64 {
        -self.pos_ned.z - ground_height_m
    }
}

/// Vertical part of a command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum VerticalCommand {
    /// Climb rate (m/s, up positive) through the vertical position/velocity controller.
    ClimbRate {
        /// Demanded climb rate (m/s, up positive).
        climb_mps: f64,
    },
    /// Raw collective thrust, 0..1 of full thrust (angle boost applied).
    Thrust {
        /// Normalized collective thrust.
        thrust: f64,
    },
    /// Armed on the ground: motors at spin-arm idle, controllers held in reset.
    GroundIdle,
    /// Disarmed: motors stopped.
    Off,
}

/// One control command for the vehicle's attitude and vertical controllers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeTarget {
    /// Roll target (rad); lean limited to ANGLE_MAX together with pitch.
    pub roll_rad: f64,
    /// Pitch target (rad).
    pub pitch_rad: f64,
    /// Yaw target (rad).
    pub yaw_rad: f64,
    /// Body yaw-rate feed-forward (rad/s).
    pub yaw_rate_rads: f64,
    /// When set, pure body-rate control (rad/s, FRD) and the angles above are ignored.
    pub body_rates_rads: Option<Vector3<f64>>,
    /// Vertical command.
    pub vertical: VerticalCommand,
}

impl AttitudeTarget {
    /// Level, holding `yaw_rad`, with vertical command `vertical`.
    pub fn level(yaw_rad: f64, vertical: VerticalCommand) -> Self {
        Self {
            roll_rad: 0.0,
            pitch_rad: 0.0,
            yaw_rad,
            yaw_rate_rads: 0.0,
            body_rates_rads: None,
            vertical,
        }
    }
}

/// Airframe plus controller parameters.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct QuadParams {
    /// Physical parameters.
    pub airframe: AirframeParams,
    /// Controller gains and limits.
    pub control: ControlParams,
}

impl QuadParams {
    /// Check every range.
    pub fn validate(&self) -> Result<(), VehicleError> {
        self.airframe.validate()?;
        self.control.validate()
    }
}

/// A quadrotor: state, parameters and its controllers.
#[derive(Debug, Clone)]
pub struct Quadrotor {
    /// Physical state.
    pub state: VehicleState,
    /// Parameters (validated at construction).
    pub params: QuadParams,
    /// Wind velocity (m/s, NED, the direction the air moves to).
    pub wind_ned_mps: Vector3<f64>,
    att_ctrl: AttitudeController,
    alt_ctrl: AltitudeController,
    motor_cmd: [f64; 4],
    saturated: bool,
    last_info: Option<StepInfo>,
}

impl Quadrotor {
    /// New vehicle at rest, level, at `pos_ned` heading `yaw_rad`.
    pub fn new(
        params: QuadParams,
        pos_ned: Vector3<f64>,
        yaw_rad: f64,
    ) -> Result<Self, VehicleError> {
        params.validate()?;
        Ok(Self {
            state: VehicleState::at_rest(pos_ned, yaw_rad),
            params,
            wind_ned_mps: Vector3::zeros(),
            att_ctrl: AttitudeController::default(),
            alt_ctrl: AltitudeController::default(),
            motor_cmd: [0.0; 4],
            saturated: false,
            last_info: None,
        })
    }

    /// Last motor commands (normalized thrust 0..1).
    pub fn motor_commands(&self) -> [f64; 4] {
        self.motor_cmd
    }

    /// Information from the last physics sub-step.
    pub fn last_step(&self) -> Option<StepInfo> {
        self.last_info
    }

    /// Collective thrust fraction that hovers (computed from the model).
    pub fn hover_thrust(&self) -> f64 {
        self.params.airframe.hover_thrust_fraction()
    }

    /// Vertical controller position target (NED z), if active.
    pub fn z_target_m(&self) -> Option<f64> {
        self.alt_ctrl.z_target_m()
    }

    /// Reset the controllers (integrators, vertical target).
    pub fn reset_controllers(&mut self) {
        self.att_ctrl.reset();
        self.alt_ctrl.reset();
    }

    /// Put the vehicle in steady hover at its current position (motors at hover speed, level,
    /// not landed, vertical target = current altitude).
    pub fn set_hovering(&mut self) {
        let (_, _, yaw) = self.state.att.euler_angles();
        self.state.att = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
        self.state.vel_ned = Vector3::zeros();
        self.state.rates_body_rads = Vector3::zeros();
        let w = self.params.airframe.motor_max_speed_rads * self.hover_thrust().sqrt();
        self.state.motor_speed = [w; 4];
        self.state.landed = false;
        self.reset_controllers();
    }

    /// Advance by `dt_s` under `target`, with terrain elevation `ground_height_m` under the
    /// vehicle. Steps longer than 1/[`PHYSICS_HZ`] are split into equal sub-steps.
    pub fn step(&mut self, dt_s: f64, target: &AttitudeTarget, ground_height_m: f64) {
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return;
        }
        let n = (dt_s * PHYSICS_HZ - 1e-9).ceil().max(1.0) as usize;
        let h = dt_s / n as f64;
        for _ in 0..n {
            self.substep(h, target, ground_height_m);
        }
    }

    /// Advance by `dt_s` with the motors commanded directly (normalized thrust 0..1 each, ArduPilot
    /// motor order), bypassing this vehicle's own controllers: an external flight controller
    /// (ArduPilot SITL through its JSON physics backend, [`crate::ardupilot`]) closes the loops.
    /// Sub-stepped at [`PHYSICS_HZ`] like [`Quadrotor::step`].
    pub fn step_motors(&mut self, dt_s: f64, motor_cmd: &[f64; 4], ground_height_m: f64) {
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return;
        }
        self.reset_controllers();
        let n = (dt_s * PHYSICS_HZ - 1e-9).ceil().max(1.0) as usize;
        let h = dt_s / n as f64;
        for _ in 0..n {
            self.motor_cmd = *motor_cmd;
            let info = dynamics::integrate(
                &self.params.airframe,
                &mut self.state,
                motor_cmd,
                &self.wind_ned_mps,
                ground_height_m,
                h,
            );
            self.last_info = Some(info);
        }
    }

    fn substep(&mut self, dt: f64, target: &AttitudeTarget, ground_height_m: f64) {
        let c = self.params.control;
        let a = self.params.airframe;
        let cmd = match target.vertical {
            VerticalCommand::Off => {
                self.reset_controllers();
                [0.0; 4]
            }
            VerticalCommand::GroundIdle => {
                self.reset_controllers();
                [c.spin_arm_thrust; 4]
            }
            VerticalCommand::ClimbRate { .. } | VerticalCommand::Thrust { .. } => {
                let s = &self.state;
                let rate_des = match target.body_rates_rads {
                    Some(r) => Vector3::new(
                        finite_or_zero(r.x).clamp(-c.rate_max_rads[0], c.rate_max_rads[0]),
                        finite_or_zero(r.y).clamp(-c.rate_max_rads[1], c.rate_max_rads[1]),
                        finite_or_zero(r.z).clamp(-c.rate_max_rads[2], c.rate_max_rads[2]),
                    ),
                    None => {
                        let (r, p) =
                            control::limit_lean(target.roll_rad, target.pitch_rad, c.angle_max_rad);
                        let qt =
                            UnitQuaternion::from_euler_angles(r, p, finite_or_zero(target.yaw_rad));
                        let ff = Vector3::new(0.0, 0.0, finite_or_zero(target.yaw_rate_rads));
                        self.att_ctrl.angle_to_rate(&c, &s.att, &qt, &ff, dt)
                    }
                };
                let integrate = !s.landed && !self.saturated;
                let alpha =
                    self.att_ctrl
                        .rate_to_accel(&c, &rate_des, &s.rates_body_rads, dt, integrate);
                let j = a.inertia();
                let w = s.rates_body_rads;
                let torque = j * alpha + w.cross(&(j * w));
                let cos_tilt = s.att.to_rotation_matrix()[(2, 2)].max(1.0 / c.angle_boost_max);
                let thrust_n = match target.vertical {
                    VerticalCommand::ClimbRate { climb_mps } => {
                        let a_up = self.alt_ctrl.update(
                            &c,
                            climb_mps,
                            s.pos_ned.z,
                            s.vel_ned.z,
                            dt,
                            !s.landed,
                        );
                        a.mass_kg * (GRAVITY_MPS2 + a_up) / cos_tilt
                    }
                    VerticalCommand::Thrust { thrust } => {
                        self.alt_ctrl.reset();
                        finite_or_zero(thrust).clamp(0.0, 1.0) * 4.0 * a.motor_max_thrust_n
                            / cos_tilt
                    }
                    _ => 0.0,
                };
                let out = control::mix(&a, &torque, thrust_n);
                self.saturated = out.saturated;
                out.motors
            }
        };
        self.motor_cmd = cmd;
        let info = dynamics::integrate(
            &a,
            &mut self.state,
            &cmd,
            &self.wind_ned_mps,
            ground_height_m,
            dt,
        );
        self.last_info = Some(info);
    }
}

fn finite_or_zero(v: f64) -> f64 {
    if v.is_finite() {
        v
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests;
