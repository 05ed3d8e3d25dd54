//! The optional context input of a model (contract key `gril.context`, docs/architecture.md
//! "Model (ONNX)"): a little memory that the pilot feeds back from its own outputs.
//!
//! One kind exists, `turn_memory`: one float, the sign (-1, 0 or +1) of the last yaw-rate output
//! whose magnitude exceeded `gril.context_threshold`, 0 before any since the policy engaged. A
//! frame without the truck in it cannot say which way a search was turning; this bit can
//! ("keep turning the way you last turned"). The training side computes the same value from the
//! executed yaw of each demonstration frame (`training/src/gril_train/augment.py::turn_memory`).
//!
//! Pure state, no IO: [`TurnMemory::update`] after each inference, [`TurnMemory::reset`] when
//! the policy engages.

use std::fmt;

/// Metadata key naming the context kind.
pub const CONTEXT_KEY: &str = "gril.context";
/// Metadata key with the turn-memory threshold.
pub const THRESHOLD_KEY: &str = "gril.context_threshold";
/// Name of the context input.
pub const CONTEXT_INPUT: &str = "context";

/// Kinds of context input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ContextKind {
    /// Sign of the last strong yaw output.
    TurnMemory,
}

impl ContextKind {
    /// Parses the metadata spelling.
    pub fn parse(s: &str) -> Option<ContextKind> {
        match s {
            "turn_memory" => Some(ContextKind::TurnMemory),
            _ => None,
        }
    }
    /// The metadata spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            ContextKind::TurnMemory => "turn_memory",
        }
    }
    /// Number of floats in the context input.
    pub fn width(self) -> usize {
        1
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
    fn kind_spelling_round_trips() {
        assert_eq!(
            ContextKind::parse("turn_memory"),
            Some(ContextKind::TurnMemory)
        );
        assert_eq!(ContextKind::TurnMemory.as_str(), "turn_memory");
        assert_eq!(ContextKind::parse("prev_action"), None);
    }
}
