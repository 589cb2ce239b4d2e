//! Plug-in stage costs (the perception objectives of eq. 19a and any regularisation): each
//! node's integrand h_k L_k in physical units, with its gradient and, optionally, its
//! Hessian over z = [x, u, h].

use model::dynamics::{Input, StateVector};
use model::state::{NU, NX};

/// An extra cost at every node (perception objectives, regularisation) in physical units.
pub trait StageCost: Sync {
    /// The cost of node k with state x, input u (the rotor thrust rates; zero at the last
    /// node) and step h (h = 0 at the last node), adding its gradient to `grad`.
    fn eval(&self, node: usize, x: &StateVector, u: &Input, h: f64, grad: &mut CostGradient)
    -> f64;

    /// Add the cost's Hessian with respect to z = [x (17), u (4), h] (physical units) to
    /// `out` and return true; the default returns false and the solver differentiates the
    /// gradient instead (every column of the stage, so a costly gradient is worth this).
    fn hessian(
        &self,
        _node: usize,
        _x: &StateVector,
        _u: &Input,
        _h: f64,
        _out: &mut CostHessian,
    ) -> bool {
        false
    }
}

/// Length of z = [x, u, h].
pub const Z_LEN: usize = NX + NU + 1;
/// A [`StageCost`]'s Hessian over z = [x (17), u (4), h].
pub type CostHessian = nalgebra::SMatrix<f64, Z_LEN, Z_LEN>;
/// Where u and h sit in z.
pub const Z_U: usize = NX;
pub const Z_H: usize = NX + NU;

/// The gradient of a [`StageCost`] with respect to the node's state, input and step.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CostGradient {
    pub x: StateVector,
    pub u: Input,
    pub h: f64,
}
