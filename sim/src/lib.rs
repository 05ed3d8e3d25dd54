//! gril-sim: the software-in-the-loop world for gril-pilot.
//!
//! Conventions shared by every module (keep to them):
//! - World frame is NED in metres: `x` north, `y` east, `z` down, origin at the world centre at
//!   elevation 0. Terrain elevation (`World::ground_height_m`) is *up*-positive, so a point is on the
//!   ground when `z == -ground_height_m(x, y)`.
//! - Body frame is FRD (forward, right, down). Attitude is a `UnitQuaternion<f64>` rotating body
//!   vectors into NED. Euler angles are ZYX (yaw, pitch, roll) like MAVLink's ATTITUDE.
//! - The camera looks along body +x (forward), image x to the right (body +y), image y down
//!   (body +z). Normalized image coordinates are (x = column, y = row) in [0, 1], origin top-left.
//! - Time is simulated seconds `t_s` from the start of an episode (`time_boot_ms` on the wire).

pub mod world;
pub mod render;
pub mod vehicle;
pub mod fc;
pub mod camera_server;
pub mod jpeg;
pub mod expert;
pub mod episode;
pub mod server;
pub mod dataset;
pub mod ardupilot;
