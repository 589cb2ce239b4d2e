//! Why a flight flies stage 2's plan although stage 3 was asked for: an outcome of
//! planning, not an error (the plan is still good, only slower or without its perception
//! costs). The caller logs it, reports it, and flies.

use super::SolverStatus;
use std::fmt;

#[derive(Clone, Debug, PartialEq)]
pub enum Stage3Fallback {
    /// The interior point method stopped without converging (iteration or time limit,
    /// numerical trouble).
    SolverStopped(SolverStatus),
    /// The solution failed its independent check (defects, limits), and why.
    CheckFailed(String),
    /// Time only: stage 3 came out slower than the stage-2 plan it started from.
    SlowerThanStage2 { stage3_s: f64, stage2_s: f64 },
    /// The body rates overshot their limit at the first margin; the retries with wider
    /// ones (the last at `retry_margin`) fell back for the reason inside.
    RetryFailed {
        peak_rate_frac: f64,
        first_margin: f64,
        retry_margin: f64,
        then: Box<Stage3Fallback>,
    },
    /// The trajectory clips a gate frame or goes round a gate between the nodes.
    PathFault(String),
    /// Stage 3 could not be set up for this track (its gate rows, its settings).
    Setup(String),
}

impl fmt::Display for Stage3Fallback {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Stage3Fallback::SolverStopped(status) => {
                write!(f, "the solver stopped: {}", status.as_str())
            }
            Stage3Fallback::CheckFailed(why) => write!(f, "the solution fails its check: {why}"),
            Stage3Fallback::SlowerThanStage2 { stage3_s, stage2_s } => write!(
                f,
                "stage 3 ({stage3_s:.3} s) is slower than stage 2 ({stage2_s:.3} s)"
            ),
            Stage3Fallback::RetryFailed {
                peak_rate_frac,
                first_margin,
                retry_margin,
                then,
            } => write!(
                f,
                "body rates reached {peak_rate_frac:.4} of their limit with a {:.1}% margin, and the retries up to {:.1}% failed: {then}",
                100.0 * first_margin,
                100.0 * retry_margin
            ),
            Stage3Fallback::PathFault(fault) => write!(f, "stage 3's plan is not flown: {fault}"),
            Stage3Fallback::Setup(why) => f.write_str(why),
        }
    }
}
