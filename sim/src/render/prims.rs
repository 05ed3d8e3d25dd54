//! Ray-primitive hit tests used by the screen-space tracer: the world's own (one
//! implementation for collisions, ray casts and rendering).

pub(super) use crate::world::geom::{ray_cone, ray_cylinder, ray_ellipsoid, ray_sphere};
