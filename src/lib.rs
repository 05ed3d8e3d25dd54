//! gril-pilot: onboard autopilot flying a quadrotor from its camera with a GRIL policy.
//!
//! Data flow per frame: `camera` (latest frame wins) -> `policy` (tract, int8 GRIL) ->
//! `control::mapping` (normalized action -> physical command) -> `control::safety` (clamps,
//! slew limits, altitude floor/ceiling) -> `link` (SET_ATTITUDE_TARGET stream), with the
//! `failsafe` state machine able to override at every step and `flightlog` recording it all.

pub mod config;
pub mod clock;
pub mod control;
pub mod failsafe;
pub mod flightlog;
pub mod policy;
pub mod camera;
pub mod link;
pub mod attention;
pub mod bench;
pub mod int8;
pub mod pilot;
#[cfg(feature = "sitl")]
pub mod eval;
