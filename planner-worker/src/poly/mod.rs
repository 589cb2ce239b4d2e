//! Stages 1–2 of the paper (Sec. V-A): the polynomial time-optimal planner.

pub mod banded;
pub mod flat;
