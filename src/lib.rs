//! gril-pilot: onboard autopilot flying a quadrotor from its camera with a GRIL policy.
