//! Stages 1–2 of the paper (Sec. V-A): the polynomial time-optimal planner.

pub mod banded;
pub mod flat;
pub mod lbfgs;
pub mod minco;
pub mod planner;
pub mod problem;
pub mod recovery;
pub mod surjection;
#[cfg(test)]
mod tests;
