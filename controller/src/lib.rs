//! Model predictive contouring tracking control (paper Sec. VI).
//!
//! - [`qp`]: the optimal-control QP solver — a Riccati recursion inside a primal-dual interior
//!   point for box constraints, all sizes fixed at compile time, workspace allocated once.
//! - [`reference`]: closest-point search, reference nodes and the contouring / progress split.
//!
//! The control law (reference selection, contouring errors, real-time iteration) and the
//! 100 Hz process arrive with the rest of the controller issue.

pub mod alloc_count;
pub mod discretize;
pub mod estimator;
pub mod mpctc;
pub mod qp;
pub mod reference;
