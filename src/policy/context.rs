//! The optional context input of a model (contract key `gril.context`, docs/architecture.md
//! "Model (ONNX)"): a little memory that the pilot feeds back from its own outputs.
//!
//! Two kinds:
//! - `turn_memory`: one float, the sign (-1, 0 or +1) of the last yaw-rate output whose
//!   magnitude exceeded `gril.context_threshold`, 0 before any since the policy engaged. A frame
//!   without the truck in it cannot say which way a search was turning; this bit can ("keep
//!   turning the way you last turned"). The training side computes the same value from the
//!   executed yaw of each frame (`training/src/gril_train/augment.py::turn_memory`).
//! - `turn_memory+body_velocity`: three floats, the turn memory, then the vehicle's horizontal
//!   velocity in its heading frame from the flight controller's estimate, forward and right, each
//!   divided by [`VELOCITY_SCALE_MPS`] and clamped to [-2, 2]; 0 when the estimate is missing or
//!   stale. The expert's pitch and roll are feedback laws on that velocity (speed hold, sideslip
//!   damping), which one frame cannot show.
//!
//! Pure state, no IO: [`TurnMemory::update`] after each inference, [`TurnMemory::reset`] when
//! the policy engages, [`body_velocity`] for the frame change.

use std::fmt;

/// Metadata key naming the context kind.
pub const CONTEXT_KEY: &str = "gril.context";
/// Metadata key with the turn-memory threshold.
pub const THRESHOLD_KEY: &str = "gril.context_threshold";
/// Name of the context input.
pub const CONTEXT_INPUT: &str = "context";
/// Velocity that maps to 1.0 in a `body_velocity` context (the expert's cruise speed), m/s.
pub const VELOCITY_SCALE_MPS: f32 = 4.0;
/// The turn-memory threshold that gril_train exports by default (`model.context_threshold`);
/// the shadow expert's turn-memory search rule reads the pilot's memory with it.
pub const DEFAULT_THRESHOLD: f32 = 0.25;
/// Largest magnitude of a scaled velocity context value.
pub const VELOCITY_CLAMP: f32 = 2.0;

/// The `body_velocity` part of the context: NED horizontal velocity `(vn, ve)` (m/s) turned into
/// the heading frame (forward, right), scaled and clamped. Non-finite input gives zeros.
pub fn body_velocity(vn_mps: f32, ve_mps: f32, yaw_rad: f32) -> [f32; 2] {
    if !(vn_mps.is_finite() && ve_mps.is_finite() && yaw_rad.is_finite()) {
        return [0.0; 2];
    }
    let (s, c) = yaw_rad.sin_cos();
    let fwd = vn_mps * c + ve_mps * s;
    let right = -vn_mps * s + ve_mps * c;
    let k = |v: f32| (v / VELOCITY_SCALE_MPS).clamp(-VELOCITY_CLAMP, VELOCITY_CLAMP);
    [k(fwd), k(right)]
}

/// Kinds of context input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ContextKind {
    /// Sign of the last strong yaw output.
    TurnMemory,
    /// The turn memory and the body-frame horizontal velocity.
    TurnMemoryVelocity,
}

impl ContextKind {
    /// Parses the metadata spelling.
    pub fn parse(s: &str) -> Option<ContextKind> {
        match s {
            "turn_memory" => Some(ContextKind::TurnMemory),
            "turn_memory+body_velocity" => Some(ContextKind::TurnMemoryVelocity),
            _ => None,
        }
    }
    /// The metadata spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            ContextKind::TurnMemory => "turn_memory",
            ContextKind::TurnMemoryVelocity => "turn_memory+body_velocity",
        }
    }
    /// Number of floats in the context input.
    pub fn width(self) -> usize {
        match self {
            ContextKind::TurnMemory => 1,
            ContextKind::TurnMemoryVelocity => 3,
        }
    }
    /// Whether the context carries the vehicle's velocity (the pilot must provide it).
    pub fn needs_velocity(self) -> bool {
        matches!(self, ContextKind::TurnMemoryVelocity)
    }
}

impl fmt::Display for ContextKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A model's declared context: kind and threshold.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContextSpec {
    /// What the input carries.
    pub kind: ContextKind,
    /// |yaw| above which an output sets the memory, in (0, 1).
    pub threshold: f32,
}

impl fmt::Display for ContextSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} (threshold {})", self.kind, self.threshold)
    }
}

/// The turn memory: the value fed to the model and its update rule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TurnMemory {
    threshold: f32,
    sign: f32,
}

impl TurnMemory {
    /// A cleared memory (value 0).
    pub fn new(threshold: f32) -> TurnMemory {
        TurnMemory {
            threshold,
            sign: 0.0,
        }
    }
    /// What the next inference receives: -1, 0 or +1.
    pub fn value(&self) -> f32 {
        self.sign
    }
    /// Takes the yaw-rate output of the inference just run. A non-finite output (which the
    /// failsafe will not fly) leaves the memory as it was.
    pub fn update(&mut self, yaw: f32) {
        if yaw.is_finite() && yaw.abs() > self.threshold {
            self.sign = yaw.signum();
        }
    }
    /// Clears the memory (on engage).
    pub fn reset(&mut self) {
        self.sign = 0.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memory_holds_the_sign_of_the_last_strong_yaw() {
        let mut m = TurnMemory::new(0.25);
        assert_eq!(m.value(), 0.0);
        for (yaw, want) in [
            (0.1, 0.0),
            (-0.25, 0.0), // not above the threshold
            (-0.3, -1.0),
            (0.0, -1.0),
            (0.2, -1.0),
            (f32::NAN, -1.0),
            (f32::INFINITY, -1.0),
            (0.9, 1.0),
            (-0.1, 1.0),
        ] {
            m.update(yaw);
            assert_eq!(m.value(), want, "after yaw {yaw}");
        }
        m.reset();
        assert_eq!(m.value(), 0.0);
    }

    #[test]
    fn body_velocity_is_in_the_heading_frame_scaled_and_clamped() {
        // Heading east (yaw 90 deg): moving east at 4 m/s is 1.0 forward; north is to the left.
        let yaw = std::f32::consts::FRAC_PI_2;
        let [f, r] = body_velocity(0.0, 4.0, yaw);
        assert!((f - 1.0).abs() < 1e-6 && r.abs() < 1e-6, "{f} {r}");
        let [f, r] = body_velocity(2.0, 0.0, yaw);
        assert!(f.abs() < 1e-6 && (r + 0.5).abs() < 1e-6, "{f} {r}");
        assert_eq!(body_velocity(40.0, 0.0, 0.0), [2.0, 0.0]);
        assert_eq!(body_velocity(f32::NAN, 1.0, 0.0), [0.0, 0.0]);
    }

    #[test]
    fn kind_spelling_round_trips() {
        assert_eq!(
            ContextKind::parse("turn_memory"),
            Some(ContextKind::TurnMemory)
        );
        assert_eq!(ContextKind::TurnMemory.as_str(), "turn_memory");
        assert_eq!(ContextKind::parse("prev_action"), None);
        let k = ContextKind::parse("turn_memory+body_velocity").unwrap();
        assert_eq!(
            (k.width(), k.needs_velocity(), k.as_str()),
            (3, true, "turn_memory+body_velocity")
        );
        assert_eq!(ContextKind::TurnMemory.width(), 1);
    }
}
