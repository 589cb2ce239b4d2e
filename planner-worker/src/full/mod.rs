//! Stage 3 (paper Sec. V-B): multi-stage multiple shooting on the full model, solved by a
//! structure-exploiting interior-point method of our own.
//!
//! - [`step`]: the discrete dynamics F (RK4 with substeps) and its exact Jacobians.
//! - [`ldl`]: the banded LDLᵀ factorisation of the KKT system, with its inertia.

pub mod ldl;
pub mod step;
