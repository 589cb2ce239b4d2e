//! Perception-aware, time-optimal trajectory planning (paper Sec. V).
//!
//! Its stages arrive with their issues: the polynomial gate-traversing planner (stages 1–2),
//! the multiple-shooting refinement on the full model (stage 3) and the perception
//! objectives. The library has no I/O; the worker binary wires it to shared memory.
