//! The safety gate: whatever the model outputs, what leaves the pilot is finite, within the
//! configured limits, rate-limited, and respects the altitude floor and ceiling.
//!
//! Order per call: (1) non-finite fields replaced by the safe value (level, zero yaw rate, hold
//! altitude); (2) per-axis tilt clamp, then combined tilt clamp (the tilt of the body z axis
//! from vertical, `acos(cos roll * cos pitch)`, scaled down along the same direction); (3) yaw
//! rate clamp; (4) thrust clamp to [thrust_min, thrust_max]; (5) altitude rules: below the floor
//! the thrust is raised to at least the climb value (no descent, climb), above the ceiling it is
//! capped at hold (no climb; in raw-thrust mode a virtual fence instead: the cap is a PD law on
//! the height over the ceiling and the climb rate, which brakes a fast climb before the ceiling
//! and settles within `hover error / ceiling_thrust_per_m` above it, so a wrong hover estimate
//! cannot carry the vehicle on up), and with a stale or missing height it is capped at hold;
//! (6) slew limits against the previous output. Slew limits always hold, so a floor climb is
//! reached at `thrust_slew_per_s` (0.4 s from 0.1 to 0.5 at the defaults). Roll/pitch slew is
//! applied to the (roll, pitch) vector as one step along the line to the target, which keeps the
//! combined-tilt limit (the set of allowed tilts is convex).

use super::mapping::{hold_thrust, throttle_to_thrust, AttitudeCommand, VerticalMode};
use crate::config::PilotConfig;

/// Longest time step the slew limits integrate over, s. A stalled loop does not earn a jump.
pub const MAX_DT_S: f64 = 0.5;

/// Limits the gate enforces (radians and per-second units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyLimits {
    /// Largest |roll|, |pitch| and combined tilt, rad.
    pub max_tilt_rad: f64,
    /// Largest |yaw rate|, rad/s.
    pub max_yaw_rate_rads: f64,
    /// Smallest thrust field.
    pub thrust_min: f64,
    /// Largest thrust field.
    pub thrust_max: f64,
    /// Roll/pitch slew, rad/s.
    pub tilt_slew_rads: f64,
    /// Yaw-rate slew, rad/s^2.
    pub yaw_rate_slew_rads2: f64,
    /// Thrust slew, 1/s.
    pub thrust_slew_per_s: f64,
    /// Altitude floor above take-off, m.
    pub alt_floor_m: f64,
    /// Altitude ceiling above take-off, m.
    pub alt_ceiling_m: f64,
    /// Climb command below the floor, normalized throttle.
    pub floor_climb_throttle: f64,
    /// Height age beyond which it is stale, s.
    pub alt_stale_s: f64,
    /// Raw-thrust hover value (hold in raw-thrust mode).
    pub hover_thrust: f64,
    /// Raw thrust, above the ceiling: cap reduction per metre over it, 1/m.
    pub ceiling_thrust_per_m: f64,
    /// Raw thrust, above the ceiling: cap reduction per m/s of climb, s/m.
    pub ceiling_thrust_per_mps: f64,
}

impl SafetyLimits {
    /// From a validated config (`[safety]` plus `mapping.hover_thrust`, which the pilot
    /// replaces by the flight controller's MOT_THST_HOVER in ArduPilot raw-thrust mode).
    pub fn from_config(cfg: &PilotConfig) -> SafetyLimits {
        let s = &cfg.safety;
        SafetyLimits {
            max_tilt_rad: s.max_tilt_deg.to_radians(),
            max_yaw_rate_rads: s.max_yaw_rate_dps.to_radians(),
            thrust_min: s.thrust_min,
            thrust_max: s.thrust_max,
            tilt_slew_rads: s.tilt_slew_dps.to_radians(),
            yaw_rate_slew_rads2: s.yaw_rate_slew_dps2.to_radians(),
            thrust_slew_per_s: s.thrust_slew_per_s,
            alt_floor_m: s.alt_floor_m,
            alt_ceiling_m: s.alt_ceiling_m,
            floor_climb_throttle: s.floor_climb_throttle,
            alt_stale_s: s.alt_stale_s,
            hover_thrust: cfg.mapping.hover_thrust,
            ceiling_thrust_per_m: s.ceiling_thrust_per_m,
            ceiling_thrust_per_mps: s.ceiling_thrust_per_mps,
        }
    }

    /// Largest thrust `over_m` above the ceiling (negative: below it) while climbing at
    /// `climb_mps` (up positive; NaN when unknown, then only the height term acts).
    /// Climb-rate mode: hold above the ceiling (the flight controller holds the height), no
    /// limit below it. Raw-thrust mode: a virtual fence, hold minus the height and climb terms
    /// (a PD law on the height over the ceiling), never below `thrust_min`: far below the
    /// ceiling it is above any command, approaching it fast it brakes, and a hover estimate off
    /// by `e` settles at most `e / ceiling_thrust_per_m` above it instead of climbing on.
    pub fn ceiling_thrust(&self, vertical: VerticalMode, over_m: f64, climb_mps: f64) -> f64 {
        let hold = self.hold_thrust(vertical);
        match vertical {
            VerticalMode::ClimbRate if over_m > 0.0 => hold,
            VerticalMode::ClimbRate => f64::INFINITY,
            VerticalMode::Thrust => {
                let climb = if climb_mps.is_finite() { climb_mps.max(0.0) } else { 0.0 };
                (hold - self.ceiling_thrust_per_m * over_m - self.ceiling_thrust_per_mps * climb)
                    .max(self.thrust_min)
            }
        }
    }

    /// Thrust that holds altitude, inside [thrust_min, thrust_max].
    pub fn hold_thrust(&self, vertical: VerticalMode) -> f64 {
        hold_thrust(vertical, self.hover_thrust).clamp(self.thrust_min, self.thrust_max)
    }

    /// Thrust commanded below the floor, inside [thrust_min, thrust_max].
    pub fn floor_climb_thrust(&self, vertical: VerticalMode) -> f64 {
        throttle_to_thrust(vertical, self.hover_thrust, self.floor_climb_throttle)
            .clamp(self.thrust_min, self.thrust_max)
    }
}

/// Height above the take-off point from telemetry (LOCAL_POSITION_NED: -z, -vz).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AltitudeInfo {
    /// Height above take-off, m, up positive; NaN when unknown.
    pub height_m: f64,
    /// Age of that measurement, s; +inf when never received.
    pub age_s: f64,
    /// Climb rate, m/s, up positive; NaN when unknown.
    pub climb_mps: f64,
}

impl AltitudeInfo {
    /// No height known.
    pub fn unknown() -> AltitudeInfo {
        AltitudeInfo {
            height_m: f64::NAN,
            age_s: f64::INFINITY,
            climb_mps: f64::NAN,
        }
    }

    /// A height measured `age_s` ago (climb rate unknown).
    pub fn new(height_m: f64, age_s: f64) -> AltitudeInfo {
        AltitudeInfo {
            height_m,
            age_s,
            climb_mps: f64::NAN,
        }
    }

    /// The same measurement with its climb rate, m/s up.
    pub fn with_climb(self, climb_mps: f64) -> AltitudeInfo {
        AltitudeInfo { climb_mps, ..self }
    }

    /// Finite height no older than `stale_s` (a slightly negative age from clock skew counts
    /// as fresh).
    pub fn is_fresh(&self, stale_s: f64) -> bool {
        self.height_m.is_finite() && self.age_s.is_finite() && self.age_s <= stale_s
    }
}

/// Which rules changed the command on one call (for logs and tests).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct GateReport {
    /// Roll was non-finite, replaced by 0.
    pub nonfinite_roll: bool,
    /// Pitch was non-finite, replaced by 0.
    pub nonfinite_pitch: bool,
    /// Yaw rate was non-finite, replaced by 0.
    pub nonfinite_yaw_rate: bool,
    /// Thrust was non-finite, replaced by hold.
    pub nonfinite_thrust: bool,
    /// |roll| clamped to max tilt.
    pub clamp_roll: bool,
    /// |pitch| clamped to max tilt.
    pub clamp_pitch: bool,
    /// Combined tilt scaled down to max tilt.
    pub clamp_tilt: bool,
    /// |yaw rate| clamped.
    pub clamp_yaw_rate: bool,
    /// Thrust clamped to [thrust_min, thrust_max].
    pub clamp_thrust: bool,
    /// Below the altitude floor: thrust raised to climb.
    pub alt_floor: bool,
    /// Above the altitude ceiling: climb removed.
    pub alt_ceiling: bool,
    /// Height stale or unknown: climb removed.
    pub alt_unknown: bool,
    /// Roll/pitch slew-limited.
    pub slew_tilt: bool,
    /// Yaw rate slew-limited.
    pub slew_yaw_rate: bool,
    /// Thrust slew-limited.
    pub slew_thrust: bool,
}

impl GateReport {
    /// Names of the bits of [`bits`](Self::bits), lowest first.
    pub const BIT_NAMES: [&'static str; 15] = [
        "nonfinite_roll",
        "nonfinite_pitch",
        "nonfinite_yaw_rate",
        "nonfinite_thrust",
        "clamp_roll",
        "clamp_pitch",
        "clamp_tilt",
        "clamp_yaw_rate",
        "clamp_thrust",
        "alt_floor",
        "alt_ceiling",
        "alt_unknown",
        "slew_tilt",
        "slew_yaw_rate",
        "slew_thrust",
    ];

    fn flags(&self) -> [bool; 15] {
        [
            self.nonfinite_roll,
            self.nonfinite_pitch,
            self.nonfinite_yaw_rate,
            self.nonfinite_thrust,
            self.clamp_roll,
            self.clamp_pitch,
            self.clamp_tilt,
            self.clamp_yaw_rate,
            self.clamp_thrust,
            self.alt_floor,
            self.alt_ceiling,
            self.alt_unknown,
            self.slew_tilt,
            self.slew_yaw_rate,
            self.slew_thrust,
        ]
    }

    /// Bit set (bit i = `BIT_NAMES[i]`), for the per-tick log.
    pub fn bits(&self) -> u16 {
        self.flags()
            .iter()
            .enumerate()
            .fold(0u16, |acc, (i, f)| if *f { acc | (1 << i) } else { acc })
    }

    /// Any field was non-finite.
    pub fn any_nonfinite(&self) -> bool {
        self.nonfinite_roll
            || self.nonfinite_pitch
            || self.nonfinite_yaw_rate
            || self.nonfinite_thrust
    }

    /// Nothing fired.
    pub fn is_clean(&self) -> bool {
        self.bits() == 0
    }
}

/// Stateful gate (remembers the last output for slew limiting). One per command stream.
#[derive(Debug, Clone)]
pub struct SafetyGate {
    limits: SafetyLimits,
    prev: Option<AttitudeCommand>,
}

/// Largest scale k in [0, 1] with the combined tilt of (k*roll, k*pitch) <= max (bisection;
/// valid because |roll|, |pitch| <= max <= 90 deg makes the tilt increase with k).
fn scale_to_tilt(roll: f64, pitch: f64, max_tilt: f64) -> f64 {
    let cos_max = max_tilt.cos();
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    for _ in 0..40 {
        let mid = 0.5 * (lo + hi);
        if (mid * roll).cos() * (mid * pitch).cos() >= cos_max {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

/// Combined tilt of the body z axis from vertical, rad.
pub fn combined_tilt_rad(roll_rad: f64, pitch_rad: f64) -> f64 {
    (roll_rad.cos() * pitch_rad.cos()).clamp(-1.0, 1.0).acos()
}

impl SafetyGate {
    /// A gate whose first output slews from level hover.
    pub fn new(limits: SafetyLimits) -> SafetyGate {
        SafetyGate { limits, prev: None }
    }

    /// The limits.
    pub fn limits(&self) -> &SafetyLimits {
        &self.limits
    }

    /// Last output, if any.
    pub fn last(&self) -> Option<AttitudeCommand> {
        self.prev
    }

    /// Forgets the last output: the next call slews from level hover.
    pub fn reset(&mut self) {
        self.prev = None;
    }

    /// The time step the slew limits use for a given `dt_s`: non-finite or negative -> 0,
    /// at most [`MAX_DT_S`].
    pub fn effective_dt(dt_s: f64) -> f64 {
        if dt_s.is_finite() && dt_s > 0.0 {
            dt_s.min(MAX_DT_S)
        } else {
            0.0
        }
    }

    /// Applies every rule to `cmd` (see the module docs). `dt_s` is the time since the previous
    /// call. The output is always finite and within the limits.
    pub fn apply(
        &mut self,
        cmd: &AttitudeCommand,
        alt: &AltitudeInfo,
        dt_s: f64,
    ) -> (AttitudeCommand, GateReport) {
        let l = self.limits;
        let mut r = GateReport::default();
        let vertical = cmd.vertical;
        let hold = l.hold_thrust(vertical);
        let dt = Self::effective_dt(dt_s);

        // 1. Non-finite -> safe value.
        let fin = |v: f64, safe: f64, flag: &mut bool| {
            if v.is_finite() {
                v
            } else {
                *flag = true;
                safe
            }
        };
        let mut roll = fin(cmd.roll_rad, 0.0, &mut r.nonfinite_roll);
        let mut pitch = fin(cmd.pitch_rad, 0.0, &mut r.nonfinite_pitch);
        let mut yaw_rate = fin(cmd.yaw_rate_rads, 0.0, &mut r.nonfinite_yaw_rate);
        let mut thrust = fin(cmd.thrust, hold, &mut r.nonfinite_thrust);

        // 2. Tilt: per axis, then combined.
        let clamp = |v: f64, lo: f64, hi: f64, flag: &mut bool| {
            let c = v.clamp(lo, hi);
            if c != v {
                *flag = true;
            }
            c
        };
        roll = clamp(roll, -l.max_tilt_rad, l.max_tilt_rad, &mut r.clamp_roll);
        pitch = clamp(pitch, -l.max_tilt_rad, l.max_tilt_rad, &mut r.clamp_pitch);
        // The tolerance keeps a single-axis command at the limit (acos(cos x) rounds up) from
        // counting as a combined-tilt clamp.
        if combined_tilt_rad(roll, pitch) > l.max_tilt_rad + 1e-9 {
            let k = scale_to_tilt(roll, pitch, l.max_tilt_rad);
            roll *= k;
            pitch *= k;
            r.clamp_tilt = true;
        }

        // 3. Yaw rate.
        yaw_rate = clamp(
            yaw_rate,
            -l.max_yaw_rate_rads,
            l.max_yaw_rate_rads,
            &mut r.clamp_yaw_rate,
        );

        // 4. Thrust range.
        thrust = clamp(thrust, l.thrust_min, l.thrust_max, &mut r.clamp_thrust);

        // 5. Altitude rules.
        if alt.is_fresh(l.alt_stale_s) {
            if alt.height_m < l.alt_floor_m {
                let climb = l.floor_climb_thrust(vertical);
                if thrust < climb {
                    thrust = climb;
                }
                r.alt_floor = true;
            } else {
                let over_m = alt.height_m - l.alt_ceiling_m;
                let cap = l.ceiling_thrust(vertical, over_m, alt.climb_mps);
                if over_m > 0.0 || thrust > cap {
                    r.alt_ceiling = true;
                }
                if thrust > cap {
                    thrust = cap;
                }
            }
        } else {
            if thrust > hold {
                thrust = hold;
            }
            r.alt_unknown = true;
        }

        // 6. Slew against the previous output (level hover before the first one).
        let prev = self.prev.unwrap_or_else(|| AttitudeCommand {
            roll_rad: 0.0,
            pitch_rad: 0.0,
            yaw_rate_rads: 0.0,
            thrust: hold,
            vertical,
        });
        let max_step = l.tilt_slew_rads * dt;
        let (dr, dp) = (roll - prev.roll_rad, pitch - prev.pitch_rad);
        let m = dr.abs().max(dp.abs());
        if m > max_step {
            let k = if m > 0.0 { max_step / m } else { 0.0 };
            roll = prev.roll_rad + dr * k;
            pitch = prev.pitch_rad + dp * k;
            r.slew_tilt = true;
        }
        let slew = |v: f64, p: f64, step: f64, flag: &mut bool| {
            let d = v - p;
            if d > step {
                *flag = true;
                p + step
            } else if d < -step {
                *flag = true;
                p - step
            } else {
                v
            }
        };
        yaw_rate = slew(
            yaw_rate,
            prev.yaw_rate_rads,
            l.yaw_rate_slew_rads2 * dt,
            &mut r.slew_yaw_rate,
        );
        thrust = slew(
            thrust,
            prev.thrust,
            l.thrust_slew_per_s * dt,
            &mut r.slew_thrust,
        );

        let out = AttitudeCommand {
            roll_rad: roll,
            pitch_rad: pitch,
            yaw_rate_rads: yaw_rate,
            thrust,
            vertical,
        };
        self.prev = Some(out);
        (out, r)
    }
}

#[cfg(test)]
mod tests {
    use super::super::mapping::{to_setpoint, Action, Mapper, YawIntegrator};
    use super::*;
    use crate::config::{MappingConfig, Profile, SafetyConfig};
    use proptest::prelude::*;

    fn cfg() -> PilotConfig {
        PilotConfig::default()
    }

    fn gate() -> SafetyGate {
        SafetyGate::new(SafetyLimits::from_config(&cfg()))
    }

    fn cmd(roll_deg: f64, pitch_deg: f64, yaw_dps: f64, thrust: f64) -> AttitudeCommand {
        AttitudeCommand {
            roll_rad: roll_deg.to_radians(),
            pitch_rad: pitch_deg.to_radians(),
            yaw_rate_rads: yaw_dps.to_radians(),
            thrust,
            vertical: VerticalMode::ClimbRate,
        }
    }

    const FRESH_MID: AltitudeInfo = AltitudeInfo {
        height_m: 5.0,
        age_s: 0.01,
        climb_mps: 0.0,
    };
    /// A dt long enough that no slew limit bites on one step.
    const BIG_DT: f64 = MAX_DT_S;

    /// Runs the same command until the gate output settles.
    fn settle(
        g: &mut SafetyGate,
        c: &AttitudeCommand,
        alt: &AltitudeInfo,
    ) -> (AttitudeCommand, GateReport) {
        let mut out = g.apply(c, alt, BIG_DT);
        for _ in 0..20 {
            out = g.apply(c, alt, BIG_DT);
        }
        out
    }

    #[test]
    fn passes_a_safe_command_unchanged() {
        let mut g = gate();
        let c = cmd(5.0, -5.0, 10.0, 0.6);
        let (o, r) = g.apply(&c, &FRESH_MID, BIG_DT);
        assert_eq!(o, c);
        assert!(r.is_clean(), "{r:?}");
    }

    #[test]
    fn per_axis_tilt_clamp() {
        let mut g = gate();
        let (o, r) = settle(&mut g, &cmd(40.0, 0.0, 0.0, 0.5), &FRESH_MID);
        assert!((o.roll_rad - 25f64.to_radians()).abs() < 1e-12);
        assert!(r.clamp_roll && !r.clamp_pitch && !r.clamp_tilt);
        let (o, r) = settle(&mut g, &cmd(0.0, -40.0, 0.0, 0.5), &FRESH_MID);
        assert!((o.pitch_rad + 25f64.to_radians()).abs() < 1e-12);
        assert!(r.clamp_pitch && !r.clamp_roll);
    }

    #[test]
    fn combined_tilt_clamp_keeps_direction() {
        let mut g = gate();
        let (o, r) = settle(&mut g, &cmd(20.0, 20.0, 0.0, 0.5), &FRESH_MID);
        assert!(r.clamp_tilt && !r.clamp_roll && !r.clamp_pitch);
        let tilt = combined_tilt_rad(o.roll_rad, o.pitch_rad);
        assert!(
            tilt <= 25f64.to_radians() + 1e-12 && tilt > 25f64.to_radians() - 1e-6,
            "{}",
            tilt.to_degrees()
        );
        assert!((o.roll_rad - o.pitch_rad).abs() < 1e-12, "direction kept");
    }

    #[test]
    fn yaw_rate_clamp() {
        let mut g = gate();
        let (o, r) = settle(&mut g, &cmd(0.0, 0.0, -500.0, 0.5), &FRESH_MID);
        assert!((o.yaw_rate_rads + 120f64.to_radians()).abs() < 1e-12);
        assert!(r.clamp_yaw_rate);
    }

    #[test]
    fn thrust_clamp() {
        let mut g = gate();
        let (o, r) = settle(&mut g, &cmd(0.0, 0.0, 0.0, 1.0), &FRESH_MID);
        assert!((o.thrust - 0.9).abs() < 1e-12 && r.clamp_thrust);
        let (o, r) = settle(&mut g, &cmd(0.0, 0.0, 0.0, -2.0), &FRESH_MID);
        assert!((o.thrust - 0.1).abs() < 1e-12 && r.clamp_thrust);
    }

    #[test]
    fn nonfinite_replaced_by_safe_values_and_reported() {
        let mut g = gate();
        let bad = AttitudeCommand {
            roll_rad: f64::NAN,
            pitch_rad: f64::INFINITY,
            yaw_rate_rads: f64::NEG_INFINITY,
            thrust: f64::NAN,
            vertical: VerticalMode::ClimbRate,
        };
        let (o, r) = g.apply(&bad, &FRESH_MID, 0.02);
        assert_eq!(
            (o.roll_rad, o.pitch_rad, o.yaw_rate_rads, o.thrust),
            (0.0, 0.0, 0.0, 0.5)
        );
        assert!(
            r.nonfinite_roll && r.nonfinite_pitch && r.nonfinite_yaw_rate && r.nonfinite_thrust
        );
        assert!(r.any_nonfinite());
        // Hold in raw-thrust mode is hover_thrust.
        let mut c = cfg();
        c.mapping.hover_thrust = 0.35;
        let mut g = SafetyGate::new(SafetyLimits::from_config(&c));
        let (o, _) = g.apply(
            &AttitudeCommand {
                vertical: VerticalMode::Thrust,
                ..bad
            },
            &FRESH_MID,
            0.02,
        );
        assert!((o.thrust - 0.35).abs() < 1e-12);
    }

    #[test]
    fn slew_limits() {
        let mut g = gate();
        let dt = 0.02;
        let (o, r) = g.apply(&cmd(25.0, 0.0, 120.0, 0.9), &FRESH_MID, dt);
        assert!(r.slew_tilt && r.slew_yaw_rate && r.slew_thrust);
        assert!((o.roll_rad - 180f64.to_radians() * dt).abs() < 1e-12);
        assert!((o.yaw_rate_rads - 360f64.to_radians() * dt).abs() < 1e-12);
        assert!((o.thrust - (0.5 + 1.0 * dt)).abs() < 1e-12);
        // Vector slew: both axes move along the line to the target, the larger one at the limit.
        let mut g = gate();
        let (o, _) = g.apply(&cmd(20.0, -10.0, 0.0, 0.5), &FRESH_MID, dt);
        assert!((o.roll_rad - 180f64.to_radians() * dt).abs() < 1e-12);
        assert!((o.pitch_rad + 0.5 * 180f64.to_radians() * dt).abs() < 1e-12);
        // dt = 0 or garbage: nothing moves.
        let mut g = gate();
        for dt in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let (o, _) = g.apply(&cmd(20.0, 0.0, 90.0, 0.9), &FRESH_MID, dt);
            assert_eq!(
                (o.roll_rad, o.yaw_rate_rads, o.thrust),
                (0.0, 0.0, 0.5),
                "dt {dt}"
            );
        }
        // Reset: slews from level again.
        let mut g = gate();
        settle(&mut g, &cmd(20.0, 0.0, 0.0, 0.5), &FRESH_MID);
        g.reset();
        let (o, _) = g.apply(&cmd(20.0, 0.0, 0.0, 0.5), &FRESH_MID, dt);
        assert!((o.roll_rad - 180f64.to_radians() * dt).abs() < 1e-12);
    }

    #[test]
    fn altitude_floor_forces_climb() {
        let mut g = gate();
        let low = AltitudeInfo::new(0.5, 0.0);
        let (o, r) = settle(&mut g, &cmd(0.0, 0.0, 0.0, 0.2), &low);
        assert!(r.alt_floor);
        assert!(
            (o.thrust - 0.65).abs() < 1e-12,
            "0.5 + 0.5 * floor_climb_throttle 0.3, got {}",
            o.thrust
        );
        // A stronger climb is allowed.
        let (o, _) = settle(&mut g, &cmd(0.0, 0.0, 0.0, 0.8), &low);
        assert!((o.thrust - 0.8).abs() < 1e-12);
    }

    #[test]
    fn altitude_ceiling_stops_climb() {
        let mut g = gate();
        let high = AltitudeInfo::new(31.0, 0.0);
        let (o, r) = settle(&mut g, &cmd(0.0, 0.0, 0.0, 0.9), &high);
        assert!(r.alt_ceiling && (o.thrust - 0.5).abs() < 1e-12);
        let (o, _) = settle(&mut g, &cmd(0.0, 0.0, 0.0, 0.3), &high);
        assert!(
            (o.thrust - 0.3).abs() < 1e-12,
            "descent allowed above the ceiling"
        );
    }

    /// Raw-thrust mode with a hover estimate that is too high (the issue-16 defect: the pilot
    /// assumed 0.5, the vehicle hovers at 0.39): a point mass whose acceleration is
    /// g (thrust / true hover - 1), fed by the gate at 15 Hz with the policy asking for "hold".
    /// The ceiling must hold within the documented overshoot (hover error / gain), not be
    /// climbed through.
    fn fly_vertical_with_wrong_hover(gate_hover: f64, true_hover: f64, throttle_thrust: f64) -> f64 {
        let mut c = cfg();
        c.mapping.hover_thrust = gate_hover;
        c.safety.alt_ceiling_m = 10.0;
        let mut g = SafetyGate::new(SafetyLimits::from_config(&c));
        let (dt, mut h, mut v, mut max_h) = (1.0 / 15.0, 9.0, 0.0f64, 0.0f64);
        for _ in 0..(120.0 / dt) as usize {
            let alt = AltitudeInfo::new(h, 0.0).with_climb(v);
            let mut c = cmd(0.0, 0.0, 0.0, throttle_thrust);
            c.vertical = VerticalMode::Thrust;
            let (o, _) = g.apply(&c, &alt, dt);
            let a = 9.81 * (o.thrust / true_hover - 1.0);
            for _ in 0..10 {
                v += a * dt / 10.0;
                h += v * dt / 10.0;
            }
            max_h = max_h.max(h);
        }
        max_h
    }

    #[test]
    fn raw_thrust_ceiling_holds_with_a_wrong_hover_estimate() {
        // Hold (throttle 0) at the assumed hover 0.5; the vehicle hovers at 0.39.
        let max_h = fly_vertical_with_wrong_hover(0.5, 0.39, 0.5);
        let bound = 10.0 + (0.5 - 0.39) / SafetyConfig::default().ceiling_thrust_per_m;
        assert!(max_h < bound + 0.5, "climbed to {max_h:.1} m over a 10 m ceiling (bound {bound:.1})");
        // Full throttle asked for: the same bound (the cap does not depend on the command).
        let max_h = fly_vertical_with_wrong_hover(0.5, 0.39, 0.9);
        assert!(max_h < bound + 0.5, "climbed to {max_h:.1} m at full throttle (bound {bound:.1})");
        // With the right hover value it stays within a metre of the ceiling.
        let max_h = fly_vertical_with_wrong_hover(0.39, 0.39, 0.9);
        assert!(max_h < 11.0, "climbed to {max_h:.1} m with the right hover");
    }

    #[test]
    fn ceiling_cap_in_climb_rate_mode_is_hold_and_falls_in_raw_thrust_mode() {
        let l = SafetyLimits::from_config(&cfg());
        assert_eq!(l.ceiling_thrust(VerticalMode::ClimbRate, 5.0, 3.0), 0.5);
        assert_eq!(l.ceiling_thrust(VerticalMode::ClimbRate, -5.0, 3.0), f64::INFINITY);
        // Raw thrust below the ceiling: no limit at rest far below, braking when climbing fast
        // close below it.
        assert!(l.ceiling_thrust(VerticalMode::Thrust, -20.0, 0.0) >= l.thrust_max);
        assert!(l.ceiling_thrust(VerticalMode::Thrust, -1.0, 5.0) < l.hold_thrust(VerticalMode::Thrust));
        let t0 = l.ceiling_thrust(VerticalMode::Thrust, 0.0, f64::NAN);
        assert_eq!(t0, l.hold_thrust(VerticalMode::Thrust));
        let t1 = l.ceiling_thrust(VerticalMode::Thrust, 2.0, 1.0);
        assert!((t1 - (0.5 - 0.1 - 0.1)).abs() < 1e-12, "{t1}");
        // Never below thrust_min, and a descent does not raise the cap above hold.
        assert_eq!(l.ceiling_thrust(VerticalMode::Thrust, 100.0, 50.0), l.thrust_min);
        assert_eq!(l.ceiling_thrust(VerticalMode::Thrust, 0.0, -3.0), t0);
    }

    #[test]
    fn stale_or_missing_altitude_no_climb() {
        for alt in [
            AltitudeInfo::unknown(),
            AltitudeInfo::new(5.0, 2.0),
            AltitudeInfo::new(f64::NAN, 0.0),
            AltitudeInfo::new(5.0, f64::NAN),
        ] {
            let mut g = gate();
            let (o, r) = settle(&mut g, &cmd(0.0, 0.0, 0.0, 0.9), &alt);
            assert!(r.alt_unknown && (o.thrust - 0.5).abs() < 1e-12, "{alt:?}");
            let (o, _) = settle(&mut g, &cmd(0.0, 0.0, 0.0, 0.3), &alt);
            assert!((o.thrust - 0.3).abs() < 1e-12);
        }
    }

    #[test]
    fn report_bits_are_distinct() {
        let r = GateReport {
            nonfinite_roll: true,
            slew_thrust: true,
            ..Default::default()
        };
        assert_eq!(r.bits(), 1 | (1 << 14));
        assert_eq!(GateReport::BIT_NAMES[14], "slew_thrust");
    }

    // ---- property tests -------------------------------------------------------------------

    fn any_f32() -> impl Strategy<Value = f32> {
        prop_oneof![
            3 => -1.5f32..1.5f32,
            1 => any::<f32>(),
            1 => prop::sample::select(vec![f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MAX, f32::MIN, 1e30, -1e30, 0.0, -0.0, 1.0, -1.0]),
        ]
    }

    fn any_f64() -> impl Strategy<Value = f64> {
        prop_oneof![
            3 => -5.0f64..60.0f64,
            1 => any::<f64>(),
            1 => prop::sample::select(vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY, f64::MAX, -1e300, 0.0, -0.0]),
        ]
    }

    fn any_dt() -> impl Strategy<Value = f64> {
        prop_oneof![
            4 => 0.0f64..0.1f64,
            1 => any::<f64>(),
            1 => prop::sample::select(vec![f64::NAN, f64::INFINITY, -1.0, 0.0, 10.0]),
        ]
    }

    /// A valid random configuration (mapping limits within safety limits, hold inside thrust
    /// range), as `validate` accepts.
    fn any_config() -> impl Strategy<Value = (PilotConfig, Profile, VerticalMode)> {
        (
            1.0f64..60.0,
            0.0f64..1.0,
            1.0f64..360.0,
            0.0f64..1.0,
            (0.0f64..0.45, 0.55f64..1.0, 0.0f64..1.0),
            (1.0f64..2000.0, 1.0f64..10000.0, 0.05f64..20.0),
            (0.0f64..10.0, 1.0f64..50.0, 0.05f64..1.0),
            prop::bool::ANY,
            prop::bool::ANY,
        )
            .prop_map(
                |(
                    st,
                    mt,
                    sy,
                    my,
                    (tmin, tmax, hov),
                    (ts, ys, ths),
                    (floor, span, climb),
                    px4,
                    raw,
                )| {
                    let mut c = PilotConfig::default();
                    c.safety = SafetyConfig {
                        max_tilt_deg: st,
                        max_yaw_rate_dps: sy,
                        thrust_min: tmin,
                        thrust_max: tmax,
                        tilt_slew_dps: ts,
                        yaw_rate_slew_dps2: ys,
                        thrust_slew_per_s: ths,
                        alt_floor_m: floor,
                        alt_ceiling_m: floor + span,
                        floor_climb_throttle: climb,
                        alt_stale_s: 0.5,
                        ..SafetyConfig::default()
                    };
                    let hover = (tmin + 0.01 + hov * (tmax - tmin - 0.02)).clamp(0.1, 0.9);
                    c.mapping = MappingConfig {
                        profile: if px4 {
                            Profile::Px4
                        } else {
                            Profile::Ardupilot
                        },
                        max_tilt_deg: (1.0 + mt * (st - 1.0)).min(st),
                        max_yaw_rate_dps: (1.0 + my * (sy - 1.0)).min(sy),
                        hover_thrust: hover,
                        ..Default::default()
                    };
                    let vertical = if px4 || raw {
                        VerticalMode::Thrust
                    } else {
                        VerticalMode::ClimbRate
                    };
                    (c, c_profile(px4), vertical)
                },
            )
    }

    fn c_profile(px4: bool) -> Profile {
        if px4 {
            Profile::Px4
        } else {
            Profile::Ardupilot
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 512, .. ProptestConfig::default() })]

        /// For any configuration, any model output (NaN, infinities, huge values), any telemetry
        /// and any time step, every emitted setpoint is finite, within the limits, slew-limited,
        /// and its quaternion has unit norm.
        #[test]
        fn every_setpoint_is_safe(
            (c, profile, vertical) in any_config(),
            ticks in prop::collection::vec(((any_f32(), any_f32(), any_f32(), any_f32()), (any_f64(), any_f64()), any_dt()), 1..40),
            yaw0 in any_f64(),
        ) {
            let l = SafetyLimits::from_config(&c);
            let mapper = Mapper::new(&c.mapping, vertical);
            let mut g = SafetyGate::new(l);
            let mut yi = YawIntegrator::new();
            yi.anchor(yaw0);
            let hold = l.hold_thrust(vertical);
            let mut prev = AttitudeCommand { roll_rad: 0.0, pitch_rad: 0.0, yaw_rate_rads: 0.0, thrust: hold, vertical };
            let eps = 1e-9;
            for ((r, p, y, t), (h, age), dt) in ticks {
                let a = Action { roll: r, pitch: p, yaw_rate: y, throttle: t };
                let alt = AltitudeInfo::new(h, age);
                let (o, _rep) = g.apply(&mapper.map(&a), &alt, dt);
                let yaw = yi.step(o.yaw_rate_rads, dt);
                let sp = to_setpoint(&o, yaw, profile, 0);

                for v in [o.roll_rad, o.pitch_rad, o.yaw_rate_rads, o.thrust, yaw] {
                    prop_assert!(v.is_finite());
                }
                prop_assert!(o.roll_rad.abs() <= l.max_tilt_rad + eps);
                prop_assert!(o.pitch_rad.abs() <= l.max_tilt_rad + eps);
                prop_assert!(combined_tilt_rad(o.roll_rad, o.pitch_rad) <= l.max_tilt_rad + 1e-7);
                prop_assert!(o.yaw_rate_rads.abs() <= l.max_yaw_rate_rads + eps);
                prop_assert!(o.thrust >= l.thrust_min - eps && o.thrust <= l.thrust_max + eps);
                prop_assert!(yaw > -std::f64::consts::PI && yaw <= std::f64::consts::PI);

                let edt = SafetyGate::effective_dt(dt);
                prop_assert!((o.roll_rad - prev.roll_rad).abs() <= l.tilt_slew_rads * edt + eps);
                prop_assert!((o.pitch_rad - prev.pitch_rad).abs() <= l.tilt_slew_rads * edt + eps);
                prop_assert!((o.yaw_rate_rads - prev.yaw_rate_rads).abs() <= l.yaw_rate_slew_rads2 * edt + eps);
                prop_assert!((o.thrust - prev.thrust).abs() <= l.thrust_slew_per_s * edt + eps);

                // Altitude rules never make things worse: no climb above hold when the height is
                // unknown/stale or above the ceiling, unless still slewing down from before.
                if !alt.is_fresh(l.alt_stale_s) || alt.height_m > l.alt_ceiling_m {
                    prop_assert!(o.thrust <= hold.max(prev.thrust) + eps);
                }
                if alt.is_fresh(l.alt_stale_s) && alt.height_m < l.alt_floor_m {
                    prop_assert!(o.thrust >= prev.thrust.min(l.floor_climb_thrust(vertical)) - eps);
                }

                for v in sp.q.iter().chain([sp.body_yaw_rate_rads, sp.thrust].iter()) {
                    prop_assert!(v.is_finite());
                }
                let n: f32 = sp.q.iter().map(|v| v * v).sum::<f32>().sqrt();
                prop_assert!((n - 1.0).abs() < 1e-5, "norm {}", n);
                prop_assert!(f64::from(sp.body_yaw_rate_rads).abs() <= l.max_yaw_rate_rads + 1e-5);
                prop_assert!(f64::from(sp.thrust) >= l.thrust_min - 1e-6 && f64::from(sp.thrust) <= l.thrust_max + 1e-6);
                prop_assert_eq!(sp.type_mask, if profile == Profile::Px4 { 3 } else { 0 });
                prev = o;
            }
        }

        /// A valid config built by `any_config` passes `validate` (keeps the generator honest).
        #[test]
        fn generated_configs_are_valid((c, _p, _v) in any_config()) {
            let mut c = c;
            c.model.allow_unverified = true;
            if c.mapping.profile == Profile::Px4 { c.link.mode = "OFFBOARD".into(); }
            c.link.takeoff_alt_m = (c.safety.alt_floor_m + c.safety.alt_ceiling_m) / 2.0;
            if c.link.takeoff_alt_m < 0.5 { c.link.takeoff_alt_m = 0.5; }
            prop_assume!(c.link.takeoff_alt_m <= c.safety.alt_ceiling_m);
            prop_assert!(c.validate().is_ok(), "{:?}", c.validate());
        }
    }
}
