//! fc (in progress)
