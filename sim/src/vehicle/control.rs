//! ArduCopter-like control cascade: angle controller (square-root shaped P) -> rate controller
//! (PID with limits) -> Quad-X mixer with attitude priority; vertical position/climb-rate/accel
//! controller for ArduPilot's climb-rate thrust semantics, and a raw-thrust path with angle boost.

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::dynamics::{AirframeParams, GRAVITY_MPS2, QUAD_X_LAYOUT};
use super::VehicleError;

/// Controller gains and limits. Defaults are tuned for [`AirframeParams::default`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ControlParams {
    /// Angle P gain per axis (roll, pitch, yaw), (rad/s) per rad (ArduPilot ATC_ANG_*_P).
    pub angle_p: [f64; 3],
    /// Angular acceleration limit of the square-root angle controller (rad/s^2) per axis.
    pub angle_accel_max_radss: [f64; 3],
    /// Body-rate demand limit (rad/s) per axis.
    pub rate_max_rads: [f64; 3],
    /// Rate P gain, (rad/s^2) per (rad/s).
    pub rate_p: [f64; 3],
    /// Rate I gain, (rad/s^2) per rad.
    pub rate_i: [f64; 3],
    /// Rate D gain, (rad/s^2) per (rad/s^2), on the measured rate.
    pub rate_d: [f64; 3],
    /// Rate integrator limit (rad/s^2).
    pub rate_i_max_radss: [f64; 3],
    /// Cut-off of the derivative filter (Hz).
    pub rate_d_filter_hz: f64,
    /// Maximum lean angle (rad), ArduPilot ANGLE_MAX.
    pub angle_max_rad: f64,
    /// Vertical position P, (m/s) per m (PSC_POSZ_P).
    pub pos_z_p: f64,
    /// Vertical velocity P, (m/s^2) per (m/s) (PSC_VELZ_P).
    pub vel_z_p: f64,
    /// Vertical velocity I, (m/s^2) per m.
    pub vel_z_i: f64,
    /// Vertical acceleration demand limit (m/s^2).
    pub accel_z_max_mps2: f64,
    /// Largest position error the vertical controller keeps before moving its target (m).
    pub pos_z_leash_m: f64,
    /// Motor output at ground idle when armed (normalized thrust, ArduPilot MOT_SPIN_ARM-like).
    pub spin_arm_thrust: f64,
    /// Largest angle-boost factor applied to collective thrust when tilted.
    pub angle_boost_max: f64,
}

impl Default for ControlParams {
    fn default() -> Self {
        Self {
            angle_p: [9.0, 9.0, 5.0],
            angle_accel_max_radss: [40.0, 40.0, 12.0],
            rate_max_rads: [3.5, 3.5, 1.6],
            rate_p: [25.0, 25.0, 12.0],
            rate_i: [25.0, 25.0, 5.0],
            rate_d: [0.25, 0.25, 0.0],
            rate_i_max_radss: [10.0, 10.0, 4.0],
            rate_d_filter_hz: 30.0,
            angle_max_rad: 30f64.to_radians(),
            pos_z_p: 1.0,
            vel_z_p: 5.0,
            vel_z_i: 2.0,
            accel_z_max_mps2: 6.0,
            pos_z_leash_m: 2.0,
            spin_arm_thrust: 0.02,
            angle_boost_max: 1.5,
        }
    }
}

impl ControlParams {
    /// Check ranges; a clear error names the bad field.
    pub fn validate(&self) -> Result<(), VehicleError> {
        let check = VehicleError::check_range;
        for i in 0..3 {
            check("angle_p", self.angle_p[i], 0.0, 50.0)?;
            check(
                "angle_accel_max_radss",
                self.angle_accel_max_radss[i],
                0.0,
                1000.0,
            )?;
            check("rate_max_rads", self.rate_max_rads[i], 0.1, 20.0)?;
            check("rate_p", self.rate_p[i], 0.0, 200.0)?;
            check("rate_i", self.rate_i[i], 0.0, 500.0)?;
            check("rate_d", self.rate_d[i], 0.0, 5.0)?;
            check("rate_i_max_radss", self.rate_i_max_radss[i], 0.0, 200.0)?;
        }
        check("rate_d_filter_hz", self.rate_d_filter_hz, 1.0, 200.0)?;
        check(
            "angle_max_rad",
            self.angle_max_rad,
            10f64.to_radians(),
            80f64.to_radians(),
        )?;
        check("pos_z_p", self.pos_z_p, 0.0, 10.0)?;
        check("vel_z_p", self.vel_z_p, 0.1, 50.0)?;
        check("vel_z_i", self.vel_z_i, 0.0, 50.0)?;
        check("accel_z_max_mps2", self.accel_z_max_mps2, 0.5, 30.0)?;
        check("pos_z_leash_m", self.pos_z_leash_m, 0.1, 20.0)?;
        check("spin_arm_thrust", self.spin_arm_thrust, 0.0, 0.2)?;
        check("angle_boost_max", self.angle_boost_max, 1.0, 3.0)?;
        Ok(())
    }
}

/// ArduPilot's `sqrt_controller`: linear (gain `p`) near zero error, square-root beyond, so the
/// correction decelerates at most at `accel_max`; never overshoots the error within one `dt_s`.
pub fn sqrt_controller(error: f64, p: f64, accel_max: f64, dt_s: f64) -> f64 {
    let rate = if accel_max <= 0.0 {
        error * p
    } else if p == 0.0 {
        error.signum() * (2.0 * accel_max * error.abs()).sqrt()
    } else {
        let linear_dist = accel_max / (p * p);
        if error > linear_dist {
            (2.0 * accel_max * (error - linear_dist / 2.0)).sqrt()
        } else if error < -linear_dist {
            -(2.0 * accel_max * (-error - linear_dist / 2.0)).sqrt()
        } else {
            error * p
        }
    };
    if dt_s > 0.0 {
        let lim = error.abs() / dt_s;
        rate.clamp(-lim, lim)
    } else {
        rate
    }
}

/// Limit roll and pitch so that the total tilt stays within `angle_max_rad` (keeps direction).
pub fn limit_lean(roll_rad: f64, pitch_rad: f64, angle_max_rad: f64) -> (f64, f64) {
    let r = if roll_rad.is_finite() { roll_rad } else { 0.0 };
    let p = if pitch_rad.is_finite() {
        pitch_rad
    } else {
        0.0
    };
    let total = (r * r + p * p).sqrt();
    if total > angle_max_rad && total > 0.0 {
        let k = angle_max_rad / total;
        (r * k, p * k)
    } else {
        (r, p)
    }
}

/// Attitude + rate controller state. Output: desired body angular acceleration (rad/s^2).
#[derive(Debug, Clone, Default)]
pub struct AttitudeController {
    rate_integrator: Vector3<f64>,
    d_filtered: Vector3<f64>,
    last_rate: Option<Vector3<f64>>,
    /// Last body-rate demand (rad/s), for logging and tests.
    pub rate_target_rads: Vector3<f64>,
}

impl AttitudeController {
    /// Forget integrator and derivative history (ArduPilot resets the I terms on the ground).
    pub fn reset(&mut self) {
        self.rate_integrator = Vector3::zeros();
        self.d_filtered = Vector3::zeros();
        self.last_rate = None;
    }

    /// Angle controller: body-rate demand towards `target` from `att`, plus body-frame
    /// feed-forward `ff_body_rads`, limited per axis.
    pub fn angle_to_rate(
        &self,
        c: &ControlParams,
        att: &UnitQuaternion<f64>,
        target: &UnitQuaternion<f64>,
        ff_body_rads: &Vector3<f64>,
        dt_s: f64,
    ) -> Vector3<f64> {
        // Error rotation in the body frame, shortest way round.
        let err_q = att.inverse() * target;
        let err = err_q.scaled_axis();
        let mut rate = Vector3::zeros();
        for i in 0..3 {
            let r = sqrt_controller(err[i], c.angle_p[i], c.angle_accel_max_radss[i], dt_s)
                + ff_body_rads[i];
            rate[i] = r.clamp(-c.rate_max_rads[i], c.rate_max_rads[i]);
        }
        rate
    }

    /// Rate controller (PID, D on measurement): desired body angular acceleration (rad/s^2).
    /// `integrate` false freezes the integrator (on the ground, or when the mixer saturates).
    pub fn rate_to_accel(
        &mut self,
        c: &ControlParams,
        rate_target: &Vector3<f64>,
        rate_meas: &Vector3<f64>,
        dt_s: f64,
        integrate: bool,
    ) -> Vector3<f64> {
        self.rate_target_rads = *rate_target;
        let err = rate_target - rate_meas;
        let deriv = match self.last_rate {
            Some(last) if dt_s > 0.0 => (rate_meas - last) / dt_s,
            _ => Vector3::zeros(),
        };
        self.last_rate = Some(*rate_meas);
        let a = if dt_s > 0.0 {
            let rc = 1.0 / (2.0 * std::f64::consts::PI * c.rate_d_filter_hz);
            dt_s / (rc + dt_s)
        } else {
            0.0
        };
        self.d_filtered += (deriv - self.d_filtered) * a;
        let mut out = Vector3::zeros();
        for i in 0..3 {
            if integrate {
                self.rate_integrator[i] = (self.rate_integrator[i] + c.rate_i[i] * err[i] * dt_s)
                    .clamp(-c.rate_i_max_radss[i], c.rate_i_max_radss[i]);
            }
            out[i] =
                c.rate_p[i] * err[i] + self.rate_integrator[i] - c.rate_d[i] * self.d_filtered[i];
        }
        out
    }
}

/// Mixer output: normalized thrust command per motor (0..1) and whether it had to give up demand.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MixerOutput {
    /// Normalized thrust per motor in ArduPilot order.
    pub motors: [f64; 4],
    /// True when roll/pitch, yaw or collective demand was cut to fit the motor range.
    pub saturated: bool,
}

/// Quad-X mixer: body torques (N m) and collective thrust (N) to motor thrust fractions.
/// Priority as ArduCopter: roll/pitch first, then yaw, then collective thrust.
pub fn mix(p: &AirframeParams, torque_nm: &Vector3<f64>, thrust_n: f64) -> MixerOutput {
    let tmax = p.motor_max_thrust_n;
    let d = p.arm_length_m * std::f64::consts::FRAC_1_SQRT_2;
    let mut rp = [0.0; 4];
    let mut yaw = [0.0; 4];
    for (i, &(x, y, s)) in QUAD_X_LAYOUT.iter().enumerate() {
        let (xm, ym) = (x * p.arm_length_m, y * p.arm_length_m);
        rp[i] = (torque_nm.x * (-ym) / (4.0 * d * d) + torque_nm.y * xm / (4.0 * d * d)) / tmax;
        yaw[i] = torque_nm.z * s / (4.0 * p.torque_per_thrust_m) / tmax;
    }
    let range = |v: &[f64; 4]| {
        let mx = v.iter().cloned().fold(f64::MIN, f64::max);
        let mn = v.iter().cloned().fold(f64::MAX, f64::min);
        (mn, mx)
    };
    let mut saturated = false;
    // 1. roll/pitch alone must fit in [0, 1].
    let (mn, mx) = range(&rp);
    if mx - mn > 1.0 {
        let k = 1.0 / (mx - mn);
        rp.iter_mut().for_each(|v| *v *= k);
        yaw = [0.0; 4];
        saturated = true;
    }
    // 2. yaw scaled so that roll/pitch + yaw fits.
    let combined = |k: f64| {
        let mut m = [0.0; 4];
        for i in 0..4 {
            m[i] = rp[i] + k * yaw[i];
        }
        m
    };
    let (mn, mx) = range(&combined(1.0));
    let mut k_yaw = 1.0;
    if mx - mn > 1.0 {
        saturated = true;
        let (mut lo, mut hi) = (0.0, 1.0);
        for _ in 0..20 {
            let mid = 0.5 * (lo + hi);
            let (a, b) = range(&combined(mid));
            if b - a > 1.0 {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        k_yaw = lo;
    }
    let m = combined(k_yaw);
    let (mn, mx) = range(&m);
    // 3. collective moved to fit (thrust gives way to attitude).
    let c_des = if thrust_n.is_finite() {
        thrust_n / (4.0 * tmax)
    } else {
        0.0
    };
    let lo = -mn;
    let hi = 1.0 - mx;
    let c = if lo <= hi {
        c_des.clamp(lo, hi)
    } else {
        0.5 * (lo + hi)
    };
    if (c - c_des).abs() > 1e-9 {
        saturated = true;
    }
    let mut motors = [0.0; 4];
    for i in 0..4 {
        motors[i] = (c + m[i]).clamp(0.0, 1.0);
    }
    MixerOutput { motors, saturated }
}

/// Vertical controller: position target integrated from the climb-rate demand (ArduPilot
/// AC_PosControl z): position P -> velocity PI -> acceleration -> thrust through the
/// computed hover thrust, with tilt compensation done by the caller.
#[derive(Debug, Clone, Default)]
pub struct AltitudeController {
    z_target_m: Option<f64>,
    vel_integrator_mps2: f64,
}

impl AltitudeController {
    /// Re-initialise to the current altitude (ArduPilot `init_z_controller`).
    pub fn reset(&mut self) {
        self.z_target_m = None;
        self.vel_integrator_mps2 = 0.0;
    }

    /// Current vertical position target (NED z, m), if any.
    pub fn z_target_m(&self) -> Option<f64> {
        self.z_target_m
    }

    /// Upward acceleration demand (m/s^2, gravity excluded) for climb rate `climb_mps` (up
    /// positive), given NED position z and velocity z.
    pub fn update(
        &mut self,
        c: &ControlParams,
        climb_mps: f64,
        z_ned_m: f64,
        vz_ned_mps: f64,
        dt_s: f64,
        integrate: bool,
    ) -> f64 {
        let climb = if climb_mps.is_finite() {
            climb_mps
        } else {
            0.0
        };
        let mut zt = self.z_target_m.unwrap_or(z_ned_m) - climb * dt_s;
        // Leash: do not build up more error than the vehicle can follow.
        zt = zt.clamp(z_ned_m - c.pos_z_leash_m, z_ned_m + c.pos_z_leash_m);
        self.z_target_m = Some(zt);
        let vz_target = -climb + c.pos_z_p * (zt - z_ned_m); // NED, down positive
        let verr = vz_target - vz_ned_mps;
        if integrate {
            self.vel_integrator_mps2 = (self.vel_integrator_mps2 + c.vel_z_i * verr * dt_s)
                .clamp(-0.5 * c.accel_z_max_mps2, 0.5 * c.accel_z_max_mps2);
        }
        let a_down = c.vel_z_p * verr + self.vel_integrator_mps2;
        (-a_down).clamp(
            -c.accel_z_max_mps2.min(GRAVITY_MPS2 * 0.9),
            c.accel_z_max_mps2,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sqrt_controller_is_linear_near_zero_and_sqrt_far() {
        assert!((sqrt_controller(0.01, 5.0, 40.0, 0.0) - 0.05).abs() < 1e-12);
        let ld = 40.0 / 25.0; // linear region ends at 1.6 rad
        assert!((sqrt_controller(1.0, 5.0, 40.0, 0.0) - 5.0).abs() < 1e-9);
        let far2 = sqrt_controller(10.0, 5.0, 40.0, 0.0);
        assert!((far2 - (2.0f64 * 40.0 * (10.0 - ld / 2.0)).sqrt()).abs() < 1e-9);
        assert_eq!(sqrt_controller(-10.0, 5.0, 40.0, 0.0), -far2);
        // never overshoots in one step
        assert!(sqrt_controller(0.001, 5.0, 40.0, 1.0) <= 0.001);
    }

    #[test]
    fn lean_limit_keeps_direction() {
        let (r, p) = limit_lean(0.6, 0.8, 0.5);
        assert!(((r * r + p * p).sqrt() - 0.5).abs() < 1e-12);
        assert!((r / p - 0.75).abs() < 1e-12);
        assert_eq!(limit_lean(0.1, -0.1, 0.5), (0.1, -0.1));
        assert_eq!(limit_lean(f64::NAN, 0.1, 0.5), (0.0, 0.1));
    }

    #[test]
    fn mixer_reproduces_torque_and_thrust_when_unsaturated() {
        let p = AirframeParams::default();
        let tau = Vector3::new(0.3, -0.2, 0.05);
        let out = mix(&p, &tau, 15.0);
        assert!(!out.saturated);
        let t: Vec<f64> = out
            .motors
            .iter()
            .map(|m| m * p.motor_max_thrust_n)
            .collect();
        let mut back = Vector3::zeros();
        for (i, &(x, y, s)) in QUAD_X_LAYOUT.iter().enumerate() {
            back.x += -y * p.arm_length_m * t[i];
            back.y += x * p.arm_length_m * t[i];
            back.z += s * p.torque_per_thrust_m * t[i];
        }
        assert!((back - tau).norm() < 1e-9, "{back:?}");
        assert!((t.iter().sum::<f64>() - 15.0).abs() < 1e-9);
    }

    #[test]
    fn mixer_gives_yaw_and_thrust_way_to_roll() {
        let p = AirframeParams::default();
        // Huge yaw demand at hover: roll torque must survive exactly, yaw is cut.
        let tau = Vector3::new(0.5, 0.0, 5.0);
        let out = mix(&p, &tau, 14.7);
        assert!(out.saturated);
        let t: Vec<f64> = out
            .motors
            .iter()
            .map(|m| m * p.motor_max_thrust_n)
            .collect();
        let roll: f64 = QUAD_X_LAYOUT
            .iter()
            .enumerate()
            .map(|(i, &(_, y, _))| -y * p.arm_length_m * t[i])
            .sum();
        assert!((roll - 0.5).abs() < 1e-6, "roll {roll}");
        assert!(out.motors.iter().all(|m| (0.0..=1.0).contains(m)));
        // Full thrust with roll demand: collective gives way, roll kept.
        let out = mix(&p, &Vector3::new(0.5, 0.0, 0.0), 4.0 * p.motor_max_thrust_n);
        let t: Vec<f64> = out
            .motors
            .iter()
            .map(|m| m * p.motor_max_thrust_n)
            .collect();
        let roll: f64 = QUAD_X_LAYOUT
            .iter()
            .enumerate()
            .map(|(i, &(_, y, _))| -y * p.arm_length_m * t[i])
            .sum();
        assert!(out.saturated && (roll - 0.5).abs() < 1e-6);
    }
}
