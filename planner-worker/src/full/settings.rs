//! The interior-point solver's settings, with their defaults and a `validate`.

use thiserror::Error;

#[derive(Clone, Debug, PartialEq)]
pub struct IpmSettings {
    /// Iteration cap (default 300).
    pub max_iterations: usize,
    /// Stop when the scaled KKT error (stationarity, complementarity) is below this
    /// (default 1e-6) ...
    pub tolerance: f64,
    /// ... and every equality and inequality holds within this, in the problem's scaled
    /// units (default 1e-8).
    pub constraint_tolerance: f64,
    /// First barrier parameter μ (default 1e-3: warm starts are close to the optimum; 1e-2
    /// took 1.6x the iterations on uzh_19g, 1e-4 2.8x).
    pub mu_init: f64,
    /// Initial stage Hessian guess, a multiple of the identity (default 1e-2); the first
    /// BFGS update rescales it to the curvature it sees.
    pub hessian_init: f64,
    /// Dual regularisation δ_c of the KKT matrix (default 1e-9).
    pub delta_c: f64,
    /// Smallest primal regularisation δ_w of the KKT matrix (default 1e-6): a floor
    /// under the quasi-Newton curvature, so that stages whose Lagrangian is (nearly) linear
    /// keep the LDLᵀ pivots away from zero.
    pub primal_regularization: f64,
    /// Iterative refinement steps per solve (default 1; with 2 the five reference plans of
    /// `flightd bench plan --stage full` took the same iterations to the same laps, and the
    /// solver's own thread 8% more instructions on multishape_7g).
    pub refinements: usize,
    /// Smallest initial slack of an inequality that holds at the start (default 1e-2):
    /// a warm start that touches a bound must not start on the barrier's wall.
    pub slack_floor: f64,
    /// Acceptable stop (status `Acceptable`): every row holds within this (default 1e-4,
    /// scaled units: 0.1 mm of position, 1 mm/s of speed; the re-integration check
    /// holds the defects to its own 1e-4 m) ...
    pub acceptable_violation: f64,
    /// ... the barrier is at its floor, and over this many iterations (default 10) ...
    pub acceptable_iterations: usize,
    /// ... the objective changed by at most this, relative (default 1e-5: 0.1 ms of a
    /// 10 s lap; the last iterations of the proximal-regularised Newton steps creep). The plan is
    /// then verified by re-integration like a converged one.
    pub acceptable_objective_change: f64,
    /// Step-length feedback on the proximal term (default off): after a step the line search
    /// cut below a tenth of what the bounds allowed, the next ones are damped (δ_w ≥ 10×
    /// `primal_regularization`, ×10 per further cut, at most 1e6), and steps of at least half
    /// what the bounds allowed take it back (÷10).
    /// Perception plans turn it on: their costs change faster than the quadratic model
    /// over a Newton step (split_s TOWP with PUM: 246 iterations without, 145 with); the
    /// time-optimal problems do not need it (split_s TOGT: 71 without, 155 with).
    pub step_damping: bool,
    /// Non-monotone line search once the solve crawls (default true): after
    /// `nonmonotone_after` line searches in a row cut the step below an eighth of what the
    /// bounds allowed, a trial is accepted when its merit beats the worst of the last four
    /// iterates' (at the current μ and ν) instead of the current one's, for the rest of the
    /// solve. Far from the optimum
    /// (stage 3 takes 10% off stage 2's lap on some tracks) full steps along the dynamics'
    /// curvature raise the ℓ1 violation a little, and the monotone search cut every step to
    /// 1/32 for hundreds of iterations (mixed tracks 28 and 32, TOWP: time limit after 150
    /// iterations). Non-monotone from the first iteration, the reference plans took twice
    /// their iterations (the acceptable stop waits for a flat objective).
    pub nonmonotone: bool,
    /// How many crawling line searches in a row turn the search non-monotone (default 5;
    /// 0: from the first iteration). Perception plans take 0: their full steps alternate
    /// with steps cut to 1/16, so five crawls in a row never come, and the monotone search
    /// spent PUM on split_s TOGT 35 iterations at the first barrier level (91 in all; from
    /// the first iteration 81, the same plan). Time-only plans keep 5 (split_s TOGT: 35
    /// iterations, from the first iteration 41).
    pub nonmonotone_after: usize,
    /// On an inertia failure, project each stage's Hessian block onto the positive
    /// semidefinite cone first (`full::psd`), and only if that is not enough add δ_w to
    /// all (default true). Why: one δ_w damps every stage's step for the negative curvature
    /// of a few. On 2-lap TOWP tracks δ_w stayed at 1e-3 to 1e-2 for a hundred iterations
    /// and more: mixed track 88 took 16.8 s to converge, 99 stopped at 300 iterations; with
    /// the projection 5.2 and 5.7 s. The reference tracks never need it (the same iterates).
    pub project_stages: bool,
    /// Lower the barrier also once its problem's error (the KKT error at μ) has gone this
    /// many iterations without a new low (default 10; `None`: only when the error is within
    /// 10 μ, as IPOPT's monotone rule). Where the Newton steps converge only linearly (the
    /// perception block's projected curvature, the mid-interval rate rows) the last digits
    /// of a barrier problem that is not the last cost tens of iterations that the next μ
    /// undoes. Measured (`flightd bench plan --stage full`, `flightd bench perception`,
    /// split_s): time-only TOWP 54 → 43 iterations, PUM TOGT 65 → 56, the laps within
    /// 0.1 ms and the mean uncertainty within 0.001 m; split_s_seed TOWP 52 → 51, the other
    /// reference plans the same iterates; 100 generated tracks (`--random 25 --style
    /// mixed,classic --mode togt,towp`) all converge with and without it, the median and
    /// largest lap ratios to stage 2 the same to 1e-4.
    pub barrier_stall_iterations: Option<usize>,
    /// Wall-clock budget [s] (default none): no iteration starts that the last one's length
    /// says would end past it.
    pub time_limit: Option<f64>,
    /// Checked every iteration: once set, the solve stops with `Cancelled` (a newer plan
    /// request superseded this one). None by default.
    pub cancel: Option<CancelFlag>,
}

/// A flag another thread sets to stop the solver; two are equal when they are one flag.
#[derive(Clone, Debug, Default)]
pub struct CancelFlag(pub std::sync::Arc<std::sync::atomic::AtomicBool>);

impl PartialEq for CancelFlag {
    fn eq(&self, other: &Self) -> bool {
        std::sync::Arc::ptr_eq(&self.0, &other.0)
    }
}

impl CancelFlag {
    pub fn is_set(&self) -> bool {
        self.0.load(std::sync::atomic::Ordering::Relaxed)
    }
}

impl Default for IpmSettings {
    fn default() -> Self {
        IpmSettings {
            max_iterations: 300,
            tolerance: 1e-6,
            constraint_tolerance: 1e-8,
            mu_init: 1e-3,
            hessian_init: 1e-2,
            delta_c: 1e-9,
            primal_regularization: 1e-3,
            refinements: 1,
            slack_floor: 1e-2,
            acceptable_violation: 1e-4,
            acceptable_iterations: 10,
            acceptable_objective_change: 1e-5,
            step_damping: false,
            nonmonotone: true,
            nonmonotone_after: 5,
            project_stages: true,
            barrier_stall_iterations: Some(10),
            time_limit: None,
            cancel: None,
        }
    }
}

#[derive(Debug, Error, PartialEq)]
pub enum SettingsError {
    #[error("solver setting `{name}` must be a positive finite number, got {value}")]
    NotPositive { name: &'static str, value: f64 },
    #[error("solver setting `max_iterations` must be at least 1")]
    NoIterations,
    #[error("solver setting `barrier_stall_iterations` must be at least 1 (or none)")]
    NoStallIterations,
}

impl IpmSettings {
    pub fn validate(&self) -> Result<(), SettingsError> {
        if self.max_iterations == 0 {
            return Err(SettingsError::NoIterations);
        }
        if self.barrier_stall_iterations == Some(0) {
            return Err(SettingsError::NoStallIterations);
        }
        let positive = [
            ("tolerance", self.tolerance),
            ("constraint_tolerance", self.constraint_tolerance),
            ("mu_init", self.mu_init),
            ("hessian_init", self.hessian_init),
            ("delta_c", self.delta_c),
            ("primal_regularization", self.primal_regularization),
            ("slack_floor", self.slack_floor),
            ("acceptable_violation", self.acceptable_violation),
            (
                "acceptable_objective_change",
                self.acceptable_objective_change,
            ),
            ("time_limit", self.time_limit.unwrap_or(1.0)),
        ];
        for (name, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(SettingsError::NotPositive { name, value });
            }
        }
        Ok(())
    }
}

/// What the solver found (an outcome, not an error: the caller decides what to fly).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SolverStatus {
    Converged,
    /// Feasible and no longer improving, but the KKT error is above `tolerance`.
    Acceptable,
    MaxIterations,
    TimeLimit,
    /// Stopped through `IpmSettings::cancel`.
    Cancelled,
    /// No step along the Newton direction decreased the merit function.
    LineSearchFailed,
    /// The constraints' violation stopped decreasing while the penalty grew without bound:
    /// most likely no feasible point nearby.
    Infeasible,
    /// Non-finite values or a factorisation that could not be repaired.
    NumericalError,
}

impl SolverStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            SolverStatus::Converged => "converged",
            SolverStatus::Acceptable => "acceptable",
            SolverStatus::MaxIterations => "max_iterations",
            SolverStatus::TimeLimit => "time_limit",
            SolverStatus::Cancelled => "cancelled",
            SolverStatus::LineSearchFailed => "line_search_failed",
            SolverStatus::Infeasible => "infeasible",
            SolverStatus::NumericalError => "numerical_error",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_nonsense_is_named() {
        assert_eq!(IpmSettings::default().validate(), Ok(()));
        let bad = IpmSettings {
            tolerance: f64::NAN,
            ..Default::default()
        };
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("tolerance")
        );
        let never = IpmSettings {
            barrier_stall_iterations: Some(0),
            ..Default::default()
        };
        assert_eq!(never.validate(), Err(SettingsError::NoStallIterations));
    }
}
