//! Perception-aware, time-optimal trajectory planning (paper Sec. V).
//!
//! - [`poly`]: stages 1–2, the polynomial gate-traversing planner (MINCO with the gate
//!   constraints eliminated, L-BFGS), and the split into more pieces per segment.
//! - [`full`]: stage 3, multiple shooting on the full model (in progress).
//! - [`flight`]: the plan a flight tracks (margins for the controller, frames cleared).
//!
//! The library has no I/O; the worker binary wires it to shared memory.

pub mod flight;
pub mod full;
pub mod perception;
pub mod poly;
