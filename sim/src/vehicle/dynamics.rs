//! Rigid-body quadrotor dynamics: four motors with first-order lag, thrust and reaction torque
//! proportional to rotor speed squared, linear + quadratic drag, rotational drag, gravity and ground
//! contact. Pure functions of state and inputs; no scheduling here.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::{VehicleError, VehicleState};

/// Physics integration rate (Hz). `Quadrotor::step` subdivides longer steps to this rate.
pub const PHYSICS_HZ: f64 = 400.0;
/// Standard gravity (m/s^2).
pub const GRAVITY_MPS2: f64 = 9.80665;

/// Motor layout of an ArduCopter Quad-X frame (FRD body, metres, unit arm).
/// Index order is ArduPilot's: 1 front-right CCW, 2 back-left CCW, 3 front-left CW, 4 back-right CW.
/// Each entry: (x forward, y right, yaw sign: +1 for a CCW propeller, whose reaction torque yaws
/// the body clockwise seen from above = +yaw in FRD).
pub const QUAD_X_LAYOUT: [(f64, f64, f64); 4] = [
    (
        std::f64::consts::FRAC_1_SQRT_2,
        std::f64::consts::FRAC_1_SQRT_2,
        1.0,
    ),
    (
        -std::f64::consts::FRAC_1_SQRT_2,
        -std::f64::consts::FRAC_1_SQRT_2,
        1.0,
    ),
    (
        std::f64::consts::FRAC_1_SQRT_2,
        -std::f64::consts::FRAC_1_SQRT_2,
        -1.0,
    ),
    (
        -std::f64::consts::FRAC_1_SQRT_2,
        std::f64::consts::FRAC_1_SQRT_2,
        -1.0,
    ),
];

/// Physical parameters of the airframe (a 1.5 kg, 500 mm-class quadrotor by default).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AirframeParams {
    /// Take-off mass (kg), range 0.1..20.
    pub mass_kg: f64,
    /// Principal moments of inertia about body x, y, z (kg m^2).
    pub inertia_kgm2: [f64; 3],
    /// Distance from the centre to each motor (m), range 0.05..2.
    pub arm_length_m: f64,
    /// Thrust of one motor at full speed (N).
    pub motor_max_thrust_n: f64,
    /// Rotor speed at full command (rad/s).
    pub motor_max_speed_rads: f64,
    /// Motor/ESC/propeller first-order time constant (s), range 0.001..0.5.
    pub motor_time_constant_s: f64,
    /// Reaction (yaw) torque per newton of thrust (m): k_q / k_t.
    pub torque_per_thrust_m: f64,
    /// Linear translational drag coefficient (N per m/s of airspeed).
    pub drag_linear_nspm: f64,
    /// Quadratic translational drag coefficient (N per (m/s)^2).
    pub drag_quadratic_nspm2: f64,
    /// Rotational drag (N m per rad/s).
    pub drag_rotational_nmsprad: f64,
    /// Coulomb friction coefficient of the landing gear on the ground.
    pub ground_friction: f64,
}

impl Default for AirframeParams {
    fn default() -> Self {
        Self {
            mass_kg: 1.5,
            inertia_kgm2: [0.021, 0.021, 0.037],
            arm_length_m: 0.25,
            // thrust/weight 2.5 -> hover near 40 % thrust.
            motor_max_thrust_n: 1.5 * GRAVITY_MPS2 * 2.5 / 4.0,
            motor_max_speed_rads: 1100.0,
            motor_time_constant_s: 0.025,
            torque_per_thrust_m: 0.016,
            drag_linear_nspm: 0.10,
            drag_quadratic_nspm2: 0.03,
            drag_rotational_nmsprad: 0.003,
            ground_friction: 0.6,
        }
    }
}

impl AirframeParams {
    /// Check ranges; a clear error names the bad field.
    pub fn validate(&self) -> Result<(), VehicleError> {
        let check = VehicleError::check_range;
        check("mass_kg", self.mass_kg, 0.1, 20.0)?;
        for (i, n) in ["inertia_x", "inertia_y", "inertia_z"].iter().enumerate() {
            check(n, self.inertia_kgm2[i], 1e-5, 10.0)?;
        }
        check("arm_length_m", self.arm_length_m, 0.05, 2.0)?;
        check("motor_max_thrust_n", self.motor_max_thrust_n, 0.1, 500.0)?;
        check(
            "motor_max_speed_rads",
            self.motor_max_speed_rads,
            10.0,
            10000.0,
        )?;
        check(
            "motor_time_constant_s",
            self.motor_time_constant_s,
            0.001,
            0.5,
        )?;
        check("torque_per_thrust_m", self.torque_per_thrust_m, 1e-4, 0.2)?;
        check("drag_linear_nspm", self.drag_linear_nspm, 0.0, 10.0)?;
        check("drag_quadratic_nspm2", self.drag_quadratic_nspm2, 0.0, 10.0)?;
        check(
            "drag_rotational_nmsprad",
            self.drag_rotational_nmsprad,
            0.0,
            1.0,
        )?;
        check("ground_friction", self.ground_friction, 0.0, 2.0)?;
        let tw = 4.0 * self.motor_max_thrust_n / (self.mass_kg * GRAVITY_MPS2);
        if tw <= 1.05 {
            return Err(VehicleError::OutOfRange {
                name: "thrust_to_weight",
                value: tw,
                min: 1.05,
                max: f64::INFINITY,
            });
        }
        Ok(())
    }

    /// Inertia tensor (diagonal).
    pub fn inertia(&self) -> Matrix3<f64> {
        Matrix3::from_diagonal(&Vector3::from(self.inertia_kgm2))
    }

    /// Thrust coefficient k_t (N per (rad/s)^2).
    pub fn thrust_coeff(&self) -> f64 {
        self.motor_max_thrust_n / (self.motor_max_speed_rads * self.motor_max_speed_rads)
    }

    /// Collective thrust fraction (0..1) that balances gravity when level.
    pub fn hover_thrust_fraction(&self) -> f64 {
        self.mass_kg * GRAVITY_MPS2 / (4.0 * self.motor_max_thrust_n)
    }
}

/// Result of one physics step that the controller and the flight stack care about.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    /// Vehicle touches the ground this step.
    pub in_contact: bool,
    /// Total rotor thrust (N).
    pub thrust_n: f64,
    /// Acceleration in NED (m/s^2) after contact forces.
    pub accel_ned_mps2: Vector3<f64>,
}

/// Advance `state` by `dt_s` with motor commands `motor_cmd` (normalized thrust 0..1 each, values
/// outside are clamped, non-finite treated as 0), wind `wind_ned_mps` and terrain elevation
/// `ground_height_m` (up-positive) under the vehicle. Semi-implicit Euler; quaternion renormalized.
pub fn integrate(
    p: &AirframeParams,
    state: &mut VehicleState,
    motor_cmd: &[f64; 4],
    wind_ned_mps: &Vector3<f64>,
    ground_height_m: f64,
    dt_s: f64,
) -> StepInfo {
    // Motors: commanded normalized thrust u -> steady-state speed w_max * sqrt(u) (ideal thrust
    // linearisation, as ArduPilot's MOT_THST_EXPO aims for), first-order lag, exact discretization.
    let alpha = 1.0 - (-dt_s / p.motor_time_constant_s).exp();
    let kt = p.thrust_coeff();
    let mut thrust = [0.0; 4];
    for i in 0..4 {
        let u = if motor_cmd[i].is_finite() {
            motor_cmd[i].clamp(0.0, 1.0)
        } else {
            0.0
        };
        let w_cmd = p.motor_max_speed_rads * u.sqrt();
        state.motor_speed[i] += (w_cmd - state.motor_speed[i]) * alpha;
        thrust[i] = kt * state.motor_speed[i] * state.motor_speed[i];
    }
    let total_thrust: f64 = thrust.iter().sum();

    // Body torques.
    let mut torque = Vector3::zeros();
    for (i, &(x, y, s)) in QUAD_X_LAYOUT.iter().enumerate() {
        let (xm, ym) = (x * p.arm_length_m, y * p.arm_length_m);
        // r x F with F = (0, 0, -T): (-y T, x T, 0)
        torque.x += -ym * thrust[i];
        torque.y += xm * thrust[i];
        torque.z += s * p.torque_per_thrust_m * thrust[i];
    }
    let w = state.rates_body_rads;
    let j = p.inertia();
    torque -= w * p.drag_rotational_nmsprad;
    let ang_acc = Vector3::new(
        (torque.x - (w.y * w.z * (j[(2, 2)] - j[(1, 1)]))) / j[(0, 0)],
        (torque.y - (w.z * w.x * (j[(0, 0)] - j[(2, 2)]))) / j[(1, 1)],
        (torque.z - (w.x * w.y * (j[(1, 1)] - j[(0, 0)]))) / j[(2, 2)],
    );

    // Forces in NED.
    let f_thrust = state.att * Vector3::new(0.0, 0.0, -total_thrust);
    let v_air = state.vel_ned - wind_ned_mps;
    let f_drag = -v_air * (p.drag_linear_nspm + p.drag_quadratic_nspm2 * v_air.norm());
    let mut acc = (f_thrust + f_drag) / p.mass_kg + Vector3::new(0.0, 0.0, GRAVITY_MPS2);

    // Ground contact: the ground supports the vehicle (no penetration) and holds it with friction.
    let ground_z = -ground_height_m;
    let in_contact = ground_height_m.is_finite() && state.pos_ned.z >= ground_z - 1e-4;
    let mut ang_acc = ang_acc;
    if in_contact && acc.z >= 0.0 {
        let normal_accel = acc.z; // specific normal force (m/s^2)
        acc.z = 0.0;
        if state.vel_ned.z > 0.0 {
            state.vel_ned.z = 0.0;
        }
        // Coulomb friction opposing horizontal motion, never reversing it within a step.
        let vh = Vector3::new(state.vel_ned.x, state.vel_ned.y, 0.0);
        let ah = Vector3::new(acc.x, acc.y, 0.0);
        let fric = p.ground_friction * normal_accel;
        let speed = vh.norm();
        if speed > 1e-6 {
            let dec = (fric).min(speed / dt_s + ah.dot(&vh) / speed);
            acc -= vh / speed * dec.max(0.0);
        } else if ah.norm() <= fric {
            acc.x = 0.0;
            acc.y = 0.0;
            state.vel_ned.x = 0.0;
            state.vel_ned.y = 0.0;
        } else {
            acc -= ah.normalize() * fric;
        }
        // Sitting on its gear: roll and pitch settle level (a wreck: on its side, at
        // `rest_roll_rad`), rotation damped; yaw keeps its torque balance against friction only
        // when thrust is low.
        let (_, _, yaw) = state.att.euler_angles();
        let rest = UnitQuaternion::from_euler_angles(state.rest_roll_rad, 0.0, yaw);
        if state.rest_roll_rad == 0.0 {
            state.att = state.att.slerp(&rest, (dt_s * 20.0).min(1.0));
            state.rates_body_rads.x = 0.0;
            state.rates_body_rads.y = 0.0;
        } else {
            // Tipping over onto its side: a real rotation (the gyro sees it), at most 3 rad/s.
            let to_rest = (state.att.inverse() * rest).scaled_axis() * 8.0;
            let rates = if to_rest.norm() > 3.0 { to_rest * (3.0 / to_rest.norm()) } else { to_rest };
            state.rates_body_rads.x = rates.x;
            state.rates_body_rads.y = rates.y;
        }
        ang_acc.x = 0.0;
        ang_acc.y = 0.0;
        let yaw_hold = p.ground_friction * normal_accel * p.mass_kg * p.arm_length_m;
        if torque.z.abs() <= yaw_hold {
            state.rates_body_rads.z = 0.0;
            ang_acc.z = 0.0;
        }
    }

    // Semi-implicit Euler.
    state.vel_ned += acc * dt_s;
    state.pos_ned += state.vel_ned * dt_s;
    state.rates_body_rads += ang_acc * dt_s;
    let dq = UnitQuaternion::from_scaled_axis(state.rates_body_rads * dt_s);
    state.att = UnitQuaternion::new_normalize((state.att * dq).into_inner());

    if ground_height_m.is_finite() && state.pos_ned.z > ground_z {
        state.pos_ned.z = ground_z;
        if state.vel_ned.z > 0.0 {
            state.vel_ned.z = 0.0;
        }
    }
    let on_ground = ground_height_m.is_finite() && state.pos_ned.z >= ground_z - 1e-4;
    // Landed: resting on the ground, thrust not lifting it off.
    let thrust_up_n = total_thrust * state.att.to_rotation_matrix()[(2, 2)].max(0.0);
    state.landed =
        on_ground && thrust_up_n < p.mass_kg * GRAVITY_MPS2 && state.vel_ned.z.abs() < 0.5;

    StepInfo {
        in_contact: on_ground,
        thrust_n: total_thrust,
        accel_ned_mps2: acc,
    }
}
