//! vehicle (in progress)
