//! Control: pure math from the model's normalized action to a safe SET_ATTITUDE_TARGET.
//!
//! Pipeline per tick: [`mapping::Mapper::map`] (action -> physical [`mapping::AttitudeCommand`]),
//! [`safety::SafetyGate::apply`] (clamps, slew limits, altitude floor/ceiling, non-finite
//! replacement), [`mapping::YawIntegrator::step`] (yaw target from the yaw rate), then
//! [`mapping::to_setpoint`] (quaternion + type mask for the flight stack). No IO, no allocation.
//!
//! Sign conventions (docs/architecture.md): action +roll = right, +pitch = forward (nose down),
//! +yaw_rate = clockwise seen from above, +throttle = up. Physical commands use MAVLink's
//! FRD/NED conventions: +roll_rad = right wing down, **nose down = negative pitch_rad**,
//! +yaw_rate_rads = clockwise seen from above.

pub mod mapping;
pub mod safety;

pub use mapping::{
    hold_thrust, resolve_hover_thrust, resolve_vertical, throttle_to_thrust, to_setpoint, Action, AttitudeCommand,
    Mapper, MappingError, Setpoint, VerticalMode, YawIntegrator,
};
pub use safety::{AltitudeInfo, GateReport, SafetyGate, SafetyLimits};
