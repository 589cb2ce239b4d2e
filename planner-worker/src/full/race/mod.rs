//! The race as a multi-stage NLP (paper eq. 53): RK4 multiple shooting on the full model,
//! one time-step variable per segment, the gates (TOGT) or waypoint balls (TOWP) at the
//! nodes that end the segments, and the vehicle's limits at every node.
//!
//! Stage k < N holds y_k = [x̂_k (17), η_k, û_k (4)], stage N holds x̂_N. The hats are
//! scaled units (speeds /10 m/s, rates /10 rad/s, thrusts /f_max, thrust rates /ḟ_max):
//! every variable and row is of order one, which the solver's tolerances assume. The
//! step of node k is h_k = h̄_s η_k with h̄_s = T_s / N_s from stage 2, so η = 1 is the
//! warm start and the continuity rows η_{k+1} = η_k hold it per segment (the "augmented
//! state" of the issue).

mod costs;
mod eval;
mod gates;
mod hessian;
mod layout;
#[cfg(test)]
pub(crate) mod tests;

pub use costs::{CostGradient, CostHessian, StageCost, Z_H, Z_LEN, Z_U};
pub use gates::GateRows;
pub use layout::{NV, Rows, STATE_BOUND_ROWS, StageRows, node_layout, node_times};

use super::ocp::{StageDims, StageEval, StageMultipliers, StagedNlp};
use layout::{ETA, U};
use model::dynamics::{Dynamics, Input, StateVector};
use model::state::{NX, idx};
use nalgebra::DMatrix;
use nalgebra::{SVector, Vector3};

/// The race's data.
#[derive(Clone, Debug)]
pub struct RaceSpec {
    pub start: StateVector,
    pub end_position: Vector3<f64>,
    pub end_velocity: Vector3<f64>,
    /// One per traversal set, in flight order.
    pub gates: Vec<GateRows>,
    /// Stage 2's segment durations (one more than the gates: the last ends at the end).
    pub segment_durations: Vec<f64>,
}

/// Discretisation and limits of the problem.
#[derive(Clone, Debug, PartialEq)]
pub struct RaceSettings {
    /// Target node spacing [s] (default 0.03; each segment gets ⌈T_s/dt⌉ nodes). Measured
    /// against 0.02 on the five reference plans (`flightd bench plan --stage full`): laps at
    /// most 0.005 s longer, a third fewer nodes, up to half the iterations (uzh_19g: 16.465 s
    /// in 70 iterations and 11.5 s for stages 1–3 → 16.468 s in 36 and 5.0 s); the largest
    /// defect stays below 6e-6 m. At 0.04 the rates overshoot 8% between the nodes on
    /// uzh_19g, and the check rejects the plan.
    pub dt: f64,
    /// RK4 steps per shooting interval (default 2).
    pub substeps: usize,
    /// Fraction of the body-rate limit kept free at the nodes, so the rates between them
    /// stay inside the limit too (default 0.03; the rates are also bounded half-way between
    /// the nodes). At dt 0.02, uzh_19g still overshot 1.2% past a 1% margin. At dt 0.03,
    /// cpc_19wp overshot 0.4% past 2%; with 3%, 20 of 50 random RPG tracks overshot by up
    /// to 1.9% (49 of 50 pass with a blanket 5%, but cpc_19wp then needs 45 iterations
    /// instead of 32).
    pub rate_margin: f64,
    /// When the check finds the rates past their limit between the nodes (and nothing
    /// else wrong), solve once more with `rate_margin` widened by the overshoot and 1%
    /// (default true).
    pub rate_retry: bool,
    /// Weight of Σ h ‖û‖² (motion regularisation; default 1e-4): it makes the singular
    /// arcs of a minimum-time problem well-posed.
    pub input_weight: f64,
    /// Bounds of η = h / h̄ (defaults 0.3 and 3).
    pub eta_min: f64,
    pub eta_max: f64,
    /// Lowest height of the nodes between the fixed start and end [m] (default 0.3, as
    /// stage 2's `PolySettings::min_height`; lowered to the start's or end's height when
    /// one of them is lower). Without it the time-optimal split_s dives through the floor
    /// (z = −0.11 m) and a perception plan skims it at 0.22 m.
    pub min_height: f64,
}

impl Default for RaceSettings {
    fn default() -> Self {
        RaceSettings {
            dt: 0.03,
            substeps: 2,
            rate_margin: 0.03,
            rate_retry: true,
            input_weight: 1e-4,
            eta_min: 0.3,
            eta_max: 3.0,
            min_height: 0.3,
        }
    }
}

/// The race problem, ready for the solver.
pub struct RaceProblem<'a> {
    pub dynamics: Dynamics,
    pub spec: RaceSpec,
    pub settings: RaceSettings,
    /// Nodes per segment and the nominal step h̄_s.
    pub nodes: Vec<usize>,
    pub h_ref: Vec<f64>,
    /// Segment of each interval k < N.
    segment_of: Vec<usize>,
    /// Gate index ending at node k, if any.
    gate_at: Vec<Option<usize>>,
    /// Physical value per scaled unit of the 22 stage variables.
    pub scale: SVector<f64, NV>,
    initial: Vec<Vec<f64>>,
    costs: Vec<&'a dyn StageCost>,
}

impl<'a> RaceProblem<'a> {
    /// Lay out the nodes ([`node_layout`]) and take the warm start from `guess(t) = (x, ḟ)`.
    pub fn new(
        dynamics: Dynamics,
        spec: RaceSpec,
        settings: RaceSettings,
        guess: impl Fn(f64) -> (StateVector, Input),
        costs: Vec<&'a dyn StageCost>,
    ) -> RaceProblem<'a> {
        let (nodes, _) = node_layout(&spec.segment_durations, settings.dt);
        RaceProblem::with_nodes(dynamics, spec, settings, nodes, guess, costs)
    }

    /// As [`RaceProblem::new`] with `nodes` per segment (at least one each; a replan keeps
    /// the flown plan's), the nominal step of each segment its duration over its nodes.
    pub fn with_nodes(
        dynamics: Dynamics,
        spec: RaceSpec,
        settings: RaceSettings,
        nodes: Vec<usize>,
        guess: impl Fn(f64) -> (StateVector, Input),
        costs: Vec<&'a dyn StageCost>,
    ) -> RaceProblem<'a> {
        let nodes: Vec<usize> = nodes.into_iter().map(|n| n.max(1)).collect();
        let h_ref = spec
            .segment_durations
            .iter()
            .zip(&nodes)
            .map(|(t, n)| t / *n as f64)
            .collect();
        let total: usize = nodes.iter().sum();
        let mut segment_of = Vec::with_capacity(total);
        let mut gate_at = vec![None; total + 1];
        let mut end = 0;
        for (s, n) in nodes.iter().enumerate() {
            segment_of.extend(std::iter::repeat_n(s, *n));
            end += n;
            if s < spec.gates.len() {
                gate_at[end] = Some(s);
            }
        }
        let v = &dynamics.vehicle;
        let mut scale = SVector::<f64, NV>::repeat(1.0);
        for i in 0..3 {
            scale[idx::V + i] = 10.0;
            scale[idx::W + i] = 10.0;
        }
        for i in 0..4 {
            scale[idx::F + i] = v.thrust_max;
            scale[U + i] = v.thrust_rate_max;
        }
        let mut p = RaceProblem {
            dynamics,
            spec,
            settings,
            nodes,
            h_ref,
            segment_of,
            gate_at,
            scale,
            initial: Vec::new(),
            costs,
        };
        let mut last_q: Option<nalgebra::Vector4<f64>> = None;
        let mut t = 0.0;
        for k in 0..=total {
            let (mut x, u) = if k == 0 {
                (p.spec.start, guess(0.0).1)
            } else {
                guess(t)
            };
            let q: nalgebra::Vector4<f64> = x.fixed_rows::<4>(idx::Q).into_owned();
            if last_q.is_some_and(|prev| prev.dot(&q) < 0.0) {
                x.fixed_rows_mut::<4>(idx::Q).copy_from(&(-q));
            }
            last_q = Some(x.fixed_rows::<4>(idx::Q).into_owned());
            let mut y = SVector::<f64, NV>::zeros();
            y.fixed_rows_mut::<NX>(0).copy_from(&x);
            y[ETA] = 1.0;
            y.fixed_rows_mut::<4>(U).copy_from(&u);
            let y = y.component_div(&p.scale);
            let nv = p.dims(k).nv;
            p.initial.push(y.as_slice()[..nv].to_vec());
            if k < total {
                t += p.h_ref[p.segment_of[k]];
            }
        }
        p
    }

    /// Start from an earlier solution of the same race (the same nodes: the same spec and
    /// node spacing) instead of the warm start; `y` is ignored unless its shape fits.
    pub fn start_from(mut self, y: &[Vec<f64>]) -> Self {
        let fits = y.len() == self.initial.len()
            && y.iter().zip(&self.initial).all(|(a, b)| a.len() == b.len())
            && y.iter().flatten().all(|v| v.is_finite());
        if fits {
            self.initial = y.to_vec();
        }
        self
    }

    /// Total number of intervals N.
    /// The minimum-height row sits at every node between the fixed ends.
    fn height_row(&self, k: usize) -> bool {
        k > 0 && k < self.intervals()
    }

    /// The height floor: the setting, or the start's or end's height if lower.
    pub fn height_floor(&self) -> f64 {
        self.settings
            .min_height
            .min(self.spec.start[idx::P + 2])
            .min(self.spec.end_position.z)
    }

    pub fn intervals(&self) -> usize {
        self.segment_of.len()
    }

    pub fn segment_of(&self, k: usize) -> usize {
        self.segment_of[k]
    }

    pub fn gate_at(&self, k: usize) -> Option<usize> {
        self.gate_at[k]
    }

    /// Physical state, step and input of a stage's scaled variables.
    pub fn unscale(&self, k: usize, y: &[f64]) -> (StateVector, f64, Input) {
        let mut x = StateVector::zeros();
        for i in 0..NX {
            x[i] = y[i] * self.scale[i];
        }
        if k < self.intervals() {
            let h = self.h_ref[self.segment_of[k]] * y[ETA];
            let u = Input::from_fn(|i, _| y[U + i] * self.scale[U + i]);
            (x, h, u)
        } else {
            (x, 0.0, Input::zeros())
        }
    }

    /// The inequality rows of stage k.
    pub fn rows(&self, k: usize) -> StageRows {
        let gate = self.gate_at[k].map_or(0, |g| self.spec.gates[g].inequalities());
        StageRows::new(k < self.intervals(), k > 0, self.height_row(k), gate)
    }
}

impl StagedNlp for RaceProblem<'_> {
    fn stages(&self) -> usize {
        self.intervals() + 1
    }

    fn dims(&self, k: usize) -> StageDims {
        let n = self.intervals();
        let mut local = self.gate_at[k].map_or(0, |g| self.spec.gates[g].equalities());
        // The initial state; the terminal position, velocity and body rates.
        if k == 0 {
            local += NX;
        }
        if k == n {
            local += 9;
        }
        // The shooting rows, and η held within a segment.
        let link = if k < n {
            NX + usize::from(k + 1 < n && self.segment_of[k + 1] == self.segment_of[k])
        } else {
            0
        };
        StageDims {
            nv: if k < n { NV } else { NX },
            local,
            link,
            ineq: self.rows(k).total(),
        }
    }

    fn inequality_name(&self, k: usize, row: usize) -> String {
        self.rows(k).name(row)
    }

    fn hessian(
        &self,
        k: usize,
        y: &[f64],
        m: &StageMultipliers<'_>,
        out: &mut DMatrix<f64>,
    ) -> bool {
        self.stage_hessian(k, y, m, out)
    }

    fn initial(&self, k: usize, y: &mut [f64]) {
        y.copy_from_slice(&self.initial[k]);
    }

    fn eval(
        &self,
        k: usize,
        y: &[f64],
        next: Option<&[f64]>,
        out: &mut StageEval,
        derivatives: bool,
    ) {
        self.eval_stage(k, y, next, out, derivatives, true);
    }
}
