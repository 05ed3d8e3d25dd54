//! ArduCopter-like flight stack speaking MAVLink 2 (dialect ardupilotmega).
//!
//! - [`FlightStack`] ([`stack`]): synchronous, deterministic state machine (modes, arming,
//!   SET_ATTITUDE_TARGET rules, GUID_TIMEOUT, telemetry scheduling, parameters) that owns the
//!   [`crate::vehicle::Quadrotor`]. The runtime loop calls [`FlightStack::handle`] for each message,
//!   [`FlightStack::step`] to advance time, and sends [`FlightStack::drain_outgoing`].
//! - [`FcServer`] ([`transport`]): TCP server (default 127.0.0.1:5760 like ArduPilot SITL) with a
//!   thread per client, delivering received messages through a channel.
//!
//! Known differences from ArduCopter: no RC input (STABILIZE flies with the throttle stick at
//! minimum, ALT_HOLD with sticks centred); GUIDED takes SET_ATTITUDE_TARGET like GUIDED_NOGPS and
//! has no position targets or NAV_TAKEOFF; SET_MODE is not acked (ArduPilot acks it with
//! command id 11, which the mavlink crate's MAV_CMD cannot carry); no EKF: telemetry is truth
//! plus the SIM_* faults.

pub mod params;
pub mod stack;
pub mod transport;

pub use params::{ParamDef, ParamError, ParamTable};
pub use stack::{mode, FlightStack, LinkStats, SetpointReject, COMPONENT_ID};
pub use transport::{FcServer, TransportError, DEFAULT_ADDR};

use crate::vehicle::{FlatGround, PHYSICS_HZ};
use mavlink::dialects::ardupilotmega::{
    AttitudeTargetTypemask, MavMessage, SET_ATTITUDE_TARGET_DATA,
};
use mavlink::MavHeader;
use nalgebra::Vector3;

/// Benchmark for the lead: simulated seconds per wall-clock second of [`FlightStack`] stepping
/// at [`PHYSICS_HZ`] while hovering in GUIDED_NOGPS (one SET_ATTITUDE_TARGET handled every 1/15 s,
/// like a camera-rate pilot; no telemetry streams). Runs for `sim_seconds` of simulated time.
pub fn bench_physics(sim_seconds: f64) -> f64 {
    let mut fc = FlightStack::new(1, Vector3::new(0.0, 0.0, -20.0), 0.0, 0.0);
    fc.start_airborne(0.0);
    let ground = FlatGround::default();
    let header = MavHeader {
        system_id: 255,
        component_id: 191,
        sequence: 0,
    };
    let n = (sim_seconds.max(0.0) * PHYSICS_HZ).round() as usize;
    let dt = 1.0 / PHYSICS_HZ;
    let start = std::time::Instant::now();
    for i in 0..n {
        let t = (i + 1) as f64 * dt;
        if i % 27 == 0 {
            let msg = MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
                time_boot_ms: FlightStack::time_boot_ms(t),
                q: [1.0, 0.0, 0.0, 0.0],
                body_roll_rate: 0.0,
                body_pitch_rate: 0.0,
                body_yaw_rate: 0.0,
                thrust: 0.5,
                target_system: 1,
                target_component: 1,
                type_mask: AttitudeTargetTypemask::empty(),
            });
            fc.handle(&header, &msg, t);
        }
        fc.step(dt, &ground, t);
        let _ = fc.drain_outgoing();
    }
    let wall = start.elapsed().as_secs_f64().max(1e-9);
    std::hint::black_box(fc.state().pos_ned);
    n as f64 * dt / wall
}

#[cfg(test)]
mod tests;
