//! The shape of a multi-stage NLP (eq. 53) as the interior-point solver sees it.
//!
//! Stage k owns variables y_k; its equality rows come in two kinds: *local* rows
//! c_k(y_k) = 0 (initial state, gate planes, terminal state) and *link* rows
//! l_k(y_k, y_{k+1}) = 0 (the shooting defects and the per-segment time continuity),
//! which must be linear in y_{k+1}. Inequalities g_k(y_k) ≤ 0 are stage-local. That is all
//! the solver needs to order the KKT system by stages and keep each iteration linear in
//! the number of stages; the quadrotor race, the perception costs and the tests' small
//! problems are all written against this trait.

use nalgebra::DMatrix;

/// How many variables and rows a stage has.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StageDims {
    /// Variables y_k.
    pub nv: usize,
    /// Local equality rows c_k(y_k) = 0.
    pub local: usize,
    /// Link rows l_k(y_k, y_{k+1}) = 0 (zero at the last stage).
    pub link: usize,
    /// Inequality rows g_k(y_k) ≤ 0.
    pub ineq: usize,
}

/// One stage's functions and first derivatives at a point.
#[derive(Clone, Debug)]
pub struct StageEval {
    pub cost: f64,
    /// ∂cost/∂y_k.
    pub grad: Vec<f64>,
    pub local: Vec<f64>,
    /// ∂c_k/∂y_k (local × nv).
    pub local_jac: DMatrix<f64>,
    pub link: Vec<f64>,
    /// ∂l_k/∂y_k (link × nv).
    pub link_jac: DMatrix<f64>,
    /// ∂l_k/∂y_{k+1} (link × nv_{k+1}), constant.
    pub link_jac_next: DMatrix<f64>,
    pub ineq: Vec<f64>,
    /// ∂g_k/∂y_k (ineq × nv).
    pub ineq_jac: DMatrix<f64>,
}

impl StageEval {
    pub fn new(d: StageDims, nv_next: usize) -> StageEval {
        StageEval {
            cost: 0.0,
            grad: vec![0.0; d.nv],
            local: vec![0.0; d.local],
            local_jac: DMatrix::zeros(d.local, d.nv),
            link: vec![0.0; d.link],
            link_jac: DMatrix::zeros(d.link, d.nv),
            link_jac_next: DMatrix::zeros(d.link, nv_next),
            ineq: vec![0.0; d.ineq],
            ineq_jac: DMatrix::zeros(d.ineq, d.nv),
        }
    }

    /// Zero everything a stage writes (evaluators may then add terms). The matrices are
    /// zeroed through their slices (one memset each): `DMatrix::fill` goes element by
    /// element, and the finite-difference Hessians clear a stage 23 times per iteration.
    pub fn clear(&mut self) {
        self.cost = 0.0;
        self.grad.fill(0.0);
        self.local.fill(0.0);
        self.local_jac.as_mut_slice().fill(0.0);
        self.link.fill(0.0);
        self.link_jac.as_mut_slice().fill(0.0);
        self.link_jac_next.as_mut_slice().fill(0.0);
        self.ineq.fill(0.0);
        self.ineq_jac.as_mut_slice().fill(0.0);
    }
}

/// A multi-stage NLP: minimise Σ cost_k subject to the stage rows.
pub trait StagedNlp {
    fn stages(&self) -> usize;
    fn dims(&self, k: usize) -> StageDims;
    /// The starting point of stage k's variables.
    fn initial(&self, k: usize, y: &mut [f64]);
    /// Evaluate stage k at y_k (and y_{k+1}, `None` at the last stage). Functions only
    /// when `derivatives` is false (the line search), else also the Jacobians.
    fn eval(
        &self,
        k: usize,
        y: &[f64],
        next: Option<&[f64]>,
        out: &mut StageEval,
        derivatives: bool,
    );
    /// What an inequality row of stage k is, for the solver's debug log.
    fn inequality_name(&self, _k: usize, row: usize) -> String {
        format!("inequality {row}")
    }
    /// The exact Hessian in y_k of cost_k + λ_localᵀc_k + λ_linkᵀl_k + zᵀg_k, if the problem
    /// has it (then the solver uses it with inertia correction instead of BFGS).
    fn hessian(
        &self,
        _k: usize,
        _y: &[f64],
        _multipliers: &StageMultipliers<'_>,
        _out: &mut DMatrix<f64>,
    ) -> bool {
        false
    }
}

/// The multipliers of one stage's rows.
pub struct StageMultipliers<'a> {
    pub local: &'a [f64],
    pub link: &'a [f64],
    pub ineq: &'a [f64],
}
