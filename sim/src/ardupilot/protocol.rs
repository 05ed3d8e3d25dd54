//! ArduPilot's JSON physics-backend protocol (ArduPilot `libraries/SITL/SIM_JSON.cpp`; the
//! interface is described in docs/architecture.md "Real ArduCopter"): pure functions, no sockets.
//!
//! - SITL → backend, UDP, binary little-endian: `u16 magic` (18458: 16 channels; 29569: 32),
//!   `u16 frame_rate` (Hz, the step the physics should take), `u32 frame_count`, `u16 pwm[N]` (µs).
//! - backend → SITL: one line of JSON framed by `\n` before and after: `timestamp` (s, absolute
//!   physics time), `imu.gyro` (rad/s, FRD body), `imu.accel_body` (m/s², specific force in the
//!   body frame: level at rest it reads (0, 0, -g)), `position` and `velocity` (NED, m and m/s,
//!   from the origin where SITL's home is), `attitude` (roll, pitch, yaw, rad) and `quaternion`
//!   (w, x, y, z; SITL uses it when both are sent), optional `rng_1` (m, rangefinder 1).

use std::fmt::Write as _;

use nalgebra::{UnitQuaternion, Vector3};

use crate::vehicle::GRAVITY_MPS2;

/// Magic of a 16-channel servo packet.
pub const MAGIC_16: u16 = 18458;
/// Magic of a 32-channel servo packet (SERVO_32_ENABLE = 1).
pub const MAGIC_32: u16 = 29569;

/// A servo packet that is not ArduPilot's.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum PacketError {
    /// Shorter than its magic says.
    #[error("servo packet of {len} bytes: {need} expected for magic {magic}")]
    Short {
        /// Bytes received.
        len: usize,
        /// Bytes the magic needs.
        need: usize,
        /// The magic.
        magic: u16,
    },
    /// Unknown magic (another program on the port, or a protocol version we do not speak).
    #[error("servo packet magic {0}: expected {MAGIC_16} (16 channels) or {MAGIC_32} (32)")]
    Magic(u16),
}

/// One servo-output frame from SITL.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServoPacket {
    /// The step SITL asks the physics to take, Hz (SIM_RATE_HZ).
    pub frame_rate_hz: u16,
    /// Frame counter: +1 per new frame, the same on a resend, back to 0 when SITL restarts.
    pub frame_count: u32,
    /// Channel outputs, µs (only the first `channels` are meaningful).
    pub pwm_us: [u16; 32],
    /// 16 or 32.
    pub channels: usize,
}

impl ServoPacket {
    /// Parses one datagram. Extra trailing bytes are ignored (as SITL's own reader does).
    pub fn parse(b: &[u8]) -> Result<ServoPacket, PacketError> {
        let u16_at = |i: usize| u16::from_le_bytes([b[i], b[i + 1]]);
        if b.len() < 2 {
            return Err(PacketError::Short { len: b.len(), need: 2, magic: 0 });
        }
        let magic = u16_at(0);
        let channels = match magic {
            MAGIC_16 => 16,
            MAGIC_32 => 32,
            m => return Err(PacketError::Magic(m)),
        };
        let need = 8 + 2 * channels;
        if b.len() < need {
            return Err(PacketError::Short { len: b.len(), need, magic });
        }
        let mut pwm_us = [0u16; 32];
        for (i, p) in pwm_us.iter_mut().take(channels).enumerate() {
            *p = u16_at(8 + 2 * i);
        }
        Ok(ServoPacket {
            frame_rate_hz: u16_at(2),
            frame_count: u32::from_le_bytes([b[4], b[5], b[6], b[7]]),
            pwm_us,
            channels,
        })
    }

    /// The packet's bytes (what SITL sends; for tests and tools that play SITL's part).
    pub fn to_bytes(&self) -> Vec<u8> {
        let magic = if self.channels > 16 { MAGIC_32 } else { MAGIC_16 };
        let n = if self.channels > 16 { 32 } else { 16 };
        let mut v = Vec::with_capacity(8 + 2 * n);
        v.extend_from_slice(&magic.to_le_bytes());
        v.extend_from_slice(&self.frame_rate_hz.to_le_bytes());
        v.extend_from_slice(&self.frame_count.to_le_bytes());
        for p in &self.pwm_us[..n] {
            v.extend_from_slice(&p.to_le_bytes());
        }
        v
    }
}

/// How ArduCopter's motor outputs map to thrust: the inverse of its output stage
/// (`AP_MotorsMulticopter`: thrust → MOT_THST_EXPO curve → [MOT_SPIN_MIN, MOT_SPIN_MAX] →
/// [MOT_PWM_MIN, MOT_PWM_MAX]). With these equal to the flight controller's parameters, the
/// vehicle's thrust is linear in what ArduCopter's controllers demand, as its linearisation
/// assumes. The defaults are ArduCopter's and those written by
/// [`super::process::backend_params`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorCurve {
    /// MOT_PWM_MIN, µs.
    pub pwm_min_us: f64,
    /// MOT_PWM_MAX, µs.
    pub pwm_max_us: f64,
    /// MOT_SPIN_MIN: output fraction at zero thrust when flying.
    pub spin_min: f64,
    /// MOT_SPIN_MAX: output fraction at full thrust.
    pub spin_max: f64,
    /// MOT_THST_EXPO: thrust = (1 - e) a + e a² of the throttle fraction a.
    pub thrust_expo: f64,
}

impl Default for MotorCurve {
    fn default() -> Self {
        MotorCurve { pwm_min_us: 1000.0, pwm_max_us: 2000.0, spin_min: 0.15, spin_max: 0.95, thrust_expo: 0.65 }
    }
}

impl MotorCurve {
    /// Normalized thrust (0..1 of full) of one motor at `pwm_us`; 0 below MOT_SPIN_MIN (an
    /// idling or stopped motor lifts nothing worth modelling) and for a non-output (0 µs).
    pub fn thrust_fraction(&self, pwm_us: u16) -> f64 {
        let span = (self.pwm_max_us - self.pwm_min_us).max(1.0);
        let out = ((f64::from(pwm_us) - self.pwm_min_us) / span).clamp(0.0, 1.0);
        let a = ((out - self.spin_min) / (self.spin_max - self.spin_min).max(1e-6)).clamp(0.0, 1.0);
        let e = self.thrust_expo.clamp(-1.0, 1.0);
        ((1.0 - e) * a + e * a * a).clamp(0.0, 1.0)
    }

    /// The throttle fraction ArduCopter outputs for normalized thrust `t` (MOT_THST_HOVER for
    /// the hover thrust): the inverse of the expo curve.
    pub fn throttle_for_thrust(&self, t: f64) -> f64 {
        let e = self.thrust_expo;
        let t = t.clamp(0.0, 1.0);
        if e.abs() < 1e-9 {
            return t;
        }
        ((e - 1.0) + ((1.0 - e) * (1.0 - e) + 4.0 * e * t).sqrt()) / (2.0 * e)
    }

    /// Whether the outputs say the motors are armed (any of the first four above MOT_PWM_MIN).
    pub fn armed(&self, pkt: &ServoPacket) -> bool {
        pkt.pwm_us[..4].iter().any(|&p| f64::from(p) > self.pwm_min_us + 20.0)
    }
}

/// The vehicle state SITL's sensors are synthesised from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FdmState {
    /// Physics time, s.
    pub timestamp_s: f64,
    /// Body rates, rad/s (FRD).
    pub gyro_rads: Vector3<f64>,
    /// Specific force, m/s² (FRD body): what an accelerometer reads.
    pub accel_body_mps2: Vector3<f64>,
    /// Position from the origin, m (NED).
    pub position_ned_m: Vector3<f64>,
    /// Velocity, m/s (NED).
    pub velocity_ned_mps: Vector3<f64>,
    /// Attitude, body to NED.
    pub attitude: UnitQuaternion<f64>,
    /// Rangefinder 1 (downward), m, when modelled.
    pub rangefinder_m: Option<f64>,
}

/// Specific force in the body frame from the NED acceleration (gravity included in `accel_ned`,
/// as the dynamics report it): `R^T (a - g)`.
pub fn specific_force_body(att: &UnitQuaternion<f64>, accel_ned_mps2: &Vector3<f64>) -> Vector3<f64> {
    att.inverse() * (accel_ned_mps2 - Vector3::new(0.0, 0.0, GRAVITY_MPS2))
}

impl FdmState {
    /// The JSON line SITL reads, framed by `\n` on both sides, written into `out` (cleared
    /// first; reused, so the loop does not allocate once it has grown).
    pub fn write_json(&self, out: &mut String) {
        out.clear();
        let v = |out: &mut String, x: &Vector3<f64>| {
            let _ = write!(out, "[{:.6},{:.6},{:.6}]", x.x, x.y, x.z);
        };
        let (r, p, y) = self.attitude.euler_angles();
        let q = self.attitude.quaternion();
        let _ = write!(out, "\n{{\"timestamp\":{:.6},\"imu\":{{\"gyro\":", self.timestamp_s);
        v(out, &self.gyro_rads);
        out.push_str(",\"accel_body\":");
        v(out, &self.accel_body_mps2);
        out.push_str("},\"position\":");
        v(out, &self.position_ned_m);
        out.push_str(",\"velocity\":");
        v(out, &self.velocity_ned_mps);
        let _ = write!(out, ",\"attitude\":[{r:.6},{p:.6},{y:.6}]");
        let _ = write!(out, ",\"quaternion\":[{:.7},{:.7},{:.7},{:.7}]", q.w, q.i, q.j, q.k);
        if let Some(d) = self.rangefinder_m {
            let _ = write!(out, ",\"rng_1\":{d:.3}");
        }
        out.push_str("}\n");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn packet(pwm: [u16; 4]) -> ServoPacket {
        let mut pwm_us = [0u16; 32];
        pwm_us[..4].copy_from_slice(&pwm);
        ServoPacket { frame_rate_hz: 400, frame_count: 7, pwm_us, channels: 16 }
    }

    #[test]
    fn servo_packets_round_trip_and_bad_ones_are_refused() {
        let p = packet([1000, 1500, 1600, 2000]);
        let b = p.to_bytes();
        assert_eq!(b.len(), 40);
        assert_eq!(ServoPacket::parse(&b), Ok(p));
        let mut p32 = p;
        p32.channels = 32;
        p32.pwm_us[31] = 1234;
        let b32 = p32.to_bytes();
        assert_eq!(b32.len(), 72);
        assert_eq!(ServoPacket::parse(&b32), Ok(p32));
        assert_eq!(
            ServoPacket::parse(&b[..39]),
            Err(PacketError::Short { len: 39, need: 40, magic: MAGIC_16 })
        );
        assert_eq!(ServoPacket::parse(&[1, 2, 3, 4, 5, 6, 7, 8]), Err(PacketError::Magic(0x0201)));
        assert!(ServoPacket::parse(&[]).is_err());
        // A 16-channel header claiming 32 channels' magic but short: refused, no panic.
        assert!(ServoPacket::parse(&b32[..50]).is_err());
    }

    #[test]
    fn motor_curve_inverts_arducopters_output_stage() {
        let c = MotorCurve::default();
        assert_eq!(c.thrust_fraction(1000), 0.0);
        assert_eq!(c.thrust_fraction(0), 0.0, "no output: no thrust");
        // MOT_SPIN_ARM (0.10) and MOT_SPIN_MIN (0.15): no thrust yet.
        assert_eq!(c.thrust_fraction(1100), 0.0);
        assert_eq!(c.thrust_fraction(1150), 0.0);
        assert!((c.thrust_fraction(1950) - 1.0).abs() < 1e-12);
        assert!((c.thrust_fraction(2000) - 1.0).abs() < 1e-12);
        // Monotonic in between, and the expo inverse lands on the same thrust.
        let mut last = 0.0;
        for pwm in 1150..=1950u16 {
            let t = c.thrust_fraction(pwm);
            assert!(t >= last);
            last = t;
        }
        for t in [0.1, 0.4, 0.75] {
            let a = c.throttle_for_thrust(t);
            let pwm = 1000.0 + 1000.0 * (c.spin_min + a * (c.spin_max - c.spin_min));
            let back = (1.0 - c.thrust_expo) * a + c.thrust_expo * a * a;
            assert!((back - t).abs() < 1e-12, "{t} {a}");
            assert!((c.thrust_fraction(pwm.round() as u16) - t).abs() < 2e-3, "{t} {pwm}");
        }
        assert!(!c.armed(&packet([1000; 4])));
        assert!(c.armed(&packet([1100, 1000, 1000, 1000])));
    }

    #[test]
    fn level_at_rest_the_accelerometer_reads_minus_g() {
        let att = UnitQuaternion::from_euler_angles(0.0, 0.0, 1.2);
        let f = specific_force_body(&att, &Vector3::zeros());
        assert!((f - Vector3::new(0.0, 0.0, -GRAVITY_MPS2)).norm() < 1e-12);
        // Free fall reads zero; pitched 90 deg nose up at rest, gravity is along body -x... +x.
        assert!(specific_force_body(&att, &Vector3::new(0.0, 0.0, GRAVITY_MPS2)).norm() < 1e-12);
        let up = UnitQuaternion::from_euler_angles(0.0, std::f64::consts::FRAC_PI_2, 0.0);
        let f = specific_force_body(&up, &Vector3::zeros());
        assert!((f - Vector3::new(GRAVITY_MPS2, 0.0, 0.0)).norm() < 1e-9, "{f}");
    }

    #[test]
    fn json_line_is_framed_and_has_every_field_sitl_needs() {
        let s = FdmState {
            timestamp_s: 12.5,
            gyro_rads: Vector3::new(0.1, -0.2, 0.3),
            accel_body_mps2: Vector3::new(0.0, 0.0, -9.80665),
            position_ned_m: Vector3::new(1.0, 2.0, -3.0),
            velocity_ned_mps: Vector3::new(0.5, 0.0, -0.25),
            attitude: UnitQuaternion::from_euler_angles(0.05, -0.1, 2.0),
            rangefinder_m: Some(3.0),
        };
        let mut out = String::new();
        s.write_json(&mut out);
        assert!(out.starts_with('\n') && out.ends_with('\n'));
        let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
        assert_eq!(v["timestamp"], 12.5);
        assert_eq!(v["imu"]["gyro"][2], 0.3);
        assert_eq!(v["imu"]["accel_body"][2], -9.80665);
        assert_eq!(v["position"][2], -3.0);
        assert_eq!(v["velocity"][2], -0.25);
        assert!((v["attitude"][2].as_f64().unwrap() - 2.0).abs() < 1e-6);
        let q: Vec<f64> = (0..4).map(|i| v["quaternion"][i].as_f64().unwrap()).collect();
        let back = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
        assert!(back.angle_to(&s.attitude) < 1e-5);
        assert_eq!(v["rng_1"], 3.0);
        // Reused buffer: the next line replaces the last.
        let cap = out.capacity();
        s.write_json(&mut out);
        assert_eq!(out.capacity(), cap);
        assert_eq!(out.matches('\n').count(), 2);
    }
}
