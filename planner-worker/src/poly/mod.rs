//! Stages 1–2 of the paper (Sec. V-A): the polynomial time-optimal planner.

pub mod banded;
pub mod flat;
pub mod minco;
pub mod surjection;
pub mod lbfgs;
pub mod problem;
