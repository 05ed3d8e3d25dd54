//! The expert demonstrator: a simulated pilot who flies from the first-person view through the
//! same stick interface as the learned policy, and a model of where that pilot looks.
//!
//! - [`sticks`]: normalized stick commands, the human hand (delay, tremor, smoothing, dead-zone)
//!   and the stick -> `SET_ATTITUDE_TARGET` mapping of docs/architecture.md.
//! - [`brain`]: the pilot's decisions from a [`brain::Perception`].
//! - [`gaze`]: the gaze model with the paper's four patterns.
//! - [`pilot`]: one camera tick of the whole expert (perceive, decide, hand, mapping, gaze).
//! - [`run`]: the expert flying an [`crate::episode::Episode`] through the flight stack.
//! - [`route`]: routes through the gaps between trees (privileged, for choosing a gap).
//! - [`perception`]: truck visibility, look-ahead probes and nearby obstacles from the world.

pub mod brain;
pub mod gaze;
pub mod perception;
pub mod pilot;
pub mod route;
pub mod run;
pub mod sticks;

pub use brain::{Brain, Decision, ExpertConfig, Perception, Phase};
pub use gaze::{GazeConfig, GazeModel, GazePattern, GazeSample, GazeScene};
pub use pilot::{
    Disturbance, DisturbanceConfig, ExpertPilot, ExpertSettings, ExpertTick, VehicleView, CAMERA_HZ,
};
pub use run::{fly_expert, ExpertRun, FrameRecord};
pub use sticks::{Hand, HandConfig, MappingConfig, SetpointMapper, Sticks};
