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

use super::ocp::{StageDims, StageEval, StageMultipliers, StagedNlp};
use super::step::{stage_jacobian, step, step_vjp, step_vjp_with_midpoint, step_with_jacobian};
use model::dynamics::{Dynamics, Input, StateVector};
use model::state::idx;
use nalgebra::DMatrix;
use nalgebra::{SVector, Vector3};

/// Variables of a stage that has an input.
pub const NV: usize = 22;
/// Where the half-way body-rate rows start among a stage's inequalities (after thrust 8,
/// rates 6, thrust rates 8, η 2).
const MID_RATE_ROWS: usize = 24;
const ETA: usize = 17;
const U: usize = 18;

/// What a traversal set asks of the node that ends its segment.
#[derive(Clone, Debug, PartialEq)]
pub enum GateRows {
    /// a·p = b rows (the plane of a planar gate) and a·p ≤ b rows (its sides, or a tunnel).
    Halfspaces {
        planes: Vec<(Vector3<f64>, f64)>,
        sides: Vec<(Vector3<f64>, f64)>,
    },
    /// ‖p − c‖ ≤ r (TOWP).
    Ball { center: Vector3<f64>, radius: f64 },
}

impl GateRows {
    /// From a convex set: a prism's two opposite caps at one offset are a plane.
    pub fn from_set(set: &model::geometry::ConvexSet) -> GateRows {
        match set {
            model::geometry::ConvexSet::Ball { center, radius } => GateRows::Ball {
                center: *center,
                radius: *radius,
            },
            model::geometry::ConvexSet::Prism(prism) => {
                let h = prism.halfspaces();
                let rows: Vec<(Vector3<f64>, f64)> = h
                    .normals
                    .iter()
                    .copied()
                    .zip(h.offsets.iter().copied())
                    .collect();
                let n = rows.len();
                if prism.is_planar() && n >= 2 {
                    GateRows::Halfspaces {
                        planes: vec![rows[n - 2]],
                        sides: rows[..n - 2].to_vec(),
                    }
                } else {
                    GateRows::Halfspaces {
                        planes: Vec::new(),
                        sides: rows,
                    }
                }
            }
        }
    }

    fn equalities(&self) -> usize {
        match self {
            GateRows::Halfspaces { planes, .. } => planes.len(),
            GateRows::Ball { .. } => 0,
        }
    }

    fn inequalities(&self) -> usize {
        match self {
            GateRows::Halfspaces { sides, .. } => sides.len(),
            GateRows::Ball { .. } => 1,
        }
    }
}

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

/// A [`StageCost`]'s Hessian over z = [x (17), u (4), h].
pub type CostHessian = nalgebra::SMatrix<f64, 22, 22>;
/// Where u and h sit in z.
pub const Z_U: usize = 17;
pub const Z_H: usize = 21;

/// The gradient of a [`StageCost`] with respect to the node's state, input and step.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CostGradient {
    pub x: StateVector,
    pub u: Input,
    pub h: f64,
}

/// The node layout of a race: nodes per segment (⌈T_s / dt⌉, at least one) and the nominal
/// step h̄_s = T_s / N_s of each segment.
pub fn node_layout(segment_durations: &[f64], dt: f64) -> (Vec<usize>, Vec<f64>) {
    let nodes: Vec<usize> = segment_durations
        .iter()
        .map(|t| ((t / dt).ceil() as usize).max(1))
        .collect();
    let h_ref = segment_durations
        .iter()
        .zip(&nodes)
        .map(|(t, n)| t / *n as f64)
        .collect();
    (nodes, h_ref)
}

/// The warm start's time at every node 0..=N of the layout.
pub fn node_times(segment_durations: &[f64], dt: f64) -> Vec<f64> {
    let (nodes, h_ref) = node_layout(segment_durations, dt);
    let mut times = vec![0.0];
    let mut t = 0.0;
    for (n, h) in nodes.iter().zip(&h_ref) {
        for _ in 0..*n {
            t += h;
            times.push(t);
        }
    }
    times
}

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
    /// Lay out the nodes and take the warm start from `guess(t) = (x, ḟ)`.
    pub fn new(
        dynamics: Dynamics,
        spec: RaceSpec,
        settings: RaceSettings,
        guess: impl Fn(f64) -> (StateVector, Input),
        costs: Vec<&'a dyn StageCost>,
    ) -> RaceProblem<'a> {
        let (nodes, h_ref) = node_layout(&spec.segment_durations, settings.dt);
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
            y.fixed_rows_mut::<17>(0).copy_from(&x);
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

    /// Total number of intervals N.
    /// The minimum-height row sits at every node between the fixed ends.
    fn height_row(&self, k: usize) -> bool {
        k > 0 && k < self.intervals()
    }

    /// The height floor: the setting, or the start's or end's height if lower.
    fn height_floor(&self) -> f64 {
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
        for i in 0..17 {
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

    fn inequality_count(&self, k: usize) -> usize {
        let mut n = 8 + 6; // thrust, body rates
        if k < self.intervals() {
            n += 8 + 2 + 6; // thrust rates, η, body rates half-way to the next node
        }
        if self.height_row(k) {
            n += 1;
        }
        if let Some(g) = self.gate_at[k] {
            n += self.spec.gates[g].inequalities();
        }
        n
    }
}

impl StagedNlp for RaceProblem<'_> {
    fn stages(&self) -> usize {
        self.intervals() + 1
    }

    fn dims(&self, k: usize) -> StageDims {
        let n = self.intervals();
        let mut local = self.gate_at[k].map_or(0, |g| self.spec.gates[g].equalities());
        if k == 0 {
            local += 17;
        }
        if k == n {
            local += 9;
        }
        let link = if k < n {
            17 + usize::from(k + 1 < n && self.segment_of[k + 1] == self.segment_of[k])
        } else {
            0
        };
        StageDims {
            nv: if k < n { NV } else { 17 },
            local,
            link,
            ineq: self.inequality_count(k),
        }
    }

    /// The stage Hessian, exact up to forward differences (ε = 1e-6). The stage's quadratic
    /// terms (the regularisation, the waypoint ball, plug-in costs that supply their own
    /// Hessian) are added analytically; the rest are forward differences of the analytic
    /// gradient of its nonlinear terms alone: the dynamics and the half-way body rates
    /// through reverse mode, and the plug-in costs unless every one of them supplies its
    /// Hessian. The linear rows (bounds, gate planes and sides, the
    /// fixed ends) have none and are left out of the differences, which then need no stage
    /// evaluation at all; without differenced costs the position columns are skipped too,
    /// since RK4 on the full model does not depend on where the vehicle is.
    fn hessian(
        &self,
        k: usize,
        y: &[f64],
        m: &StageMultipliers<'_>,
        out: &mut DMatrix<f64>,
    ) -> bool {
        let d = self.dims(k);
        let n = self.intervals();
        let sc = &self.scale;
        let href = if k < n {
            self.h_ref[self.segment_of[k]]
        } else {
            0.0
        };
        // Plug-in costs with a Hessian of their own are added below, not differentiated.
        let (x0, h0, u0) = self.unscale(k, y);
        let mut cost_hessian = CostHessian::zeros();
        let own = self
            .costs
            .iter()
            .all(|c| c.hessian(k, &x0, &u0, h0, &mut cost_hessian));
        // ∇ of the nonlinear terms: differenced costs + λ_linkᵀl (dynamics) + zᵀg (the
        // half-way rates), both by reverse mode.
        let gradient = |y: &[f64]| {
            let mut g = nalgebra::DVector::<f64>::zeros(d.nv);
            let (x, h, u) = self.unscale(k, y);
            if !own {
                let mut cg = CostGradient::default();
                for c in &self.costs {
                    c.eval(k, &x, &u, h, &mut cg);
                }
                for i in 0..17 {
                    g[i] += cg.x[i] * sc[i];
                }
                if k < n {
                    g[ETA] += cg.h * href;
                    for i in 0..4 {
                        g[U + i] += cg.u[i] * sc[U + i];
                    }
                }
            }
            if k < n {
                // −λ_linkᵀF (the link rows are x̂_{k+1} − F/D) and zᵀg of the half-way
                // body-rate rows (their Jacobian is not formed without derivatives), both
                // by reverse mode: in one pass when the half step is the first of two
                // sub-steps, as by default.
                let w = StateVector::from_fn(|i, _| m.link[i] / sc[i]);
                let w_mid = StateVector::from_fn(|i, _| {
                    if (idx::W..idx::W + 3).contains(&i) {
                        let a = i - idx::W;
                        (m.ineq[MID_RATE_ROWS + 2 * a] - m.ineq[MID_RATE_ROWS + 2 * a + 1]) / sc[i]
                    } else {
                        0.0
                    }
                });
                let substeps = self.settings.substeps;
                let mut add = |(gx, gh, gu): (StateVector, f64, Input), sign: f64| {
                    for i in 0..17 {
                        g[i] += sign * gx[i] * sc[i];
                    }
                    g[ETA] += sign * gh * href;
                    for i in 0..4 {
                        g[U + i] += sign * gu[i] * sc[U + i];
                    }
                };
                if substeps == 2 {
                    add(
                        step_vjp_with_midpoint(&self.dynamics, &x, &u, h, 2, &w, Some(&-w_mid)),
                        -1.0,
                    );
                } else {
                    add(step_vjp(&self.dynamics, &x, &u, h, substeps, &w), -1.0);
                    let (gx, gh, gu) = step_vjp(&self.dynamics, &x, &u, 0.5 * h, 1, &w_mid);
                    // The half step's h is half the node's.
                    add((gx, 0.5 * gh, gu), 1.0);
                }
            }
            g
        };
        out.fill(0.0);
        // The last stage has no dynamics: only differenced costs need differences there.
        if k < n || !own {
            const { assert!(idx::P == 0, "the skipped position columns lead the state") };
            let first = if own { idx::P + 3 } else { 0 };
            let g0 = gradient(y);
            let mut yp = y.to_vec();
            let eps = 1e-6;
            for j in first..d.nv {
                yp[j] = y[j] + eps;
                let g = gradient(&yp);
                yp[j] = y[j];
                for i in 0..d.nv {
                    out[(i, j)] = (g[i] - g0[i]) / eps;
                }
            }
            let sym = (&*out + out.transpose()) * 0.5;
            out.copy_from(&sym);
        }
        // The regularisation w h ‖û‖² = w h̄ η Σ û_i² (in the scaled inputs).
        if k < n {
            let w = self.settings.input_weight;
            for i in 0..4 {
                out[(U + i, U + i)] += 2.0 * w * href * y[ETA];
                out[(U + i, ETA)] += 2.0 * w * href * y[U + i];
                out[(ETA, U + i)] += 2.0 * w * href * y[U + i];
            }
        }
        // The waypoint ball (‖p − c‖² − r²)/r², the stage's last inequality.
        if let Some(g) = self.gate_at[k]
            && let GateRows::Ball { radius, .. } = &self.spec.gates[g]
        {
            let z = m.ineq[d.ineq - 1];
            for j in 0..3 {
                out[(idx::P + j, idx::P + j)] +=
                    2.0 * z * sc[idx::P + j] * sc[idx::P + j] / (radius * radius);
            }
        }
        if own {
            // z = [x, u, h] → y = [x̂, η, û]: scale both sides.
            let column = |z: usize| -> Option<(usize, f64)> {
                match z {
                    z if z < 17 => Some((z, self.scale[z])),
                    Z_H => (d.nv > ETA).then_some((ETA, href)),
                    z => (d.nv > U).then(|| (U + z - Z_U, self.scale[U + z - Z_U])),
                }
            };
            for a in 0..22 {
                let Some((ya, sa)) = column(a) else { continue };
                for b in 0..22 {
                    let Some((yb, sb)) = column(b) else { continue };
                    out[(ya, yb)] += cost_hessian[(a, b)] * sa * sb;
                }
            }
        }
        true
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

impl RaceProblem<'_> {
    /// [`StagedNlp::eval`], with or without the plug-in costs.
    fn eval_stage(
        &self,
        k: usize,
        y: &[f64],
        next: Option<&[f64]>,
        out: &mut StageEval,
        derivatives: bool,
        with_costs: bool,
    ) {
        let n = self.intervals();
        let (x, h, u) = self.unscale(k, y);
        let sc = &self.scale;
        let v = &self.dynamics.vehicle;

        // Cost: the step (its sum is the lap time), the regularisation, the plug-ins.
        if k < n {
            let href = self.h_ref[self.segment_of[k]];
            let w = self.settings.input_weight;
            let uu: f64 = (0..4).map(|i| y[U + i] * y[U + i]).sum();
            out.cost += h + w * h * uu;
            out.grad[ETA] += href * (1.0 + w * uu);
            for i in 0..4 {
                out.grad[U + i] += 2.0 * w * h * y[U + i];
            }
        }
        let mut g = CostGradient::default();
        for c in self.costs.iter().filter(|_| with_costs) {
            out.cost += c.eval(k, &x, &u, h, &mut g);
        }
        for i in 0..17 {
            out.grad[i] += g.x[i] * sc[i];
        }
        if k < n {
            out.grad[ETA] += g.h * self.h_ref[self.segment_of[k]];
            for i in 0..4 {
                out.grad[U + i] += g.u[i] * sc[U + i];
            }
        }

        // Local rows: the initial state, the gate plane, the terminal state.
        let mut r = 0;
        if k == 0 {
            for i in 0..17 {
                out.local[r] = y[i] - self.spec.start[i] / sc[i];
                out.local_jac[(r, i)] = 1.0;
                r += 1;
            }
        }
        let p = x.fixed_rows::<3>(idx::P).into_owned();
        if let Some(g) = self.gate_at[k]
            && let GateRows::Halfspaces { planes, .. } = &self.spec.gates[g]
        {
            for (a, b) in planes {
                out.local[r] = a.dot(&p) - b;
                for j in 0..3 {
                    out.local_jac[(r, idx::P + j)] = a[j] * sc[idx::P + j];
                }
                r += 1;
            }
        }
        if k == n {
            for (off, target) in [
                (idx::P, self.spec.end_position),
                (idx::V, self.spec.end_velocity),
                (idx::W, Vector3::zeros()),
            ] {
                for j in 0..3 {
                    out.local[r] = y[off + j] - target[j] / sc[off + j];
                    out.local_jac[(r, off + j)] = 1.0;
                    r += 1;
                }
            }
        }

        // Link rows: x̂_{k+1} − F(x_k, h_k, u_k)/D and η_{k+1} − η_k.
        if let Some(next) = next {
            if derivatives {
                let j = step_with_jacobian(&self.dynamics, &x, &u, h, self.settings.substeps);
                let jac = stage_jacobian(&j);
                let href = self.h_ref[self.segment_of[k]];
                for i in 0..17 {
                    out.link[i] = next[i] - j.next[i] / sc[i];
                    out.link_jac_next[(i, i)] = 1.0;
                    for c in 0..NV {
                        let dc = if c == ETA { href } else { sc[c] };
                        out.link_jac[(i, c)] = -jac[(i, c)] * dc / sc[i];
                    }
                }
            } else {
                let f = step(&self.dynamics, &x, &u, h, self.settings.substeps);
                for i in 0..17 {
                    out.link[i] = next[i] - f[i] / sc[i];
                }
            }
            if out.link.len() > 17 {
                out.link[17] = next[ETA] - y[ETA];
                out.link_jac[(17, ETA)] = -1.0;
                out.link_jac_next[(17, ETA)] = 1.0;
            }
        }

        // Inequalities g ≤ 0.
        let mut r = 0;
        let mut row = |value: f64, grads: &[(usize, f64)], out: &mut StageEval| {
            out.ineq[r] = value;
            for &(c, d) in grads {
                out.ineq_jac[(r, c)] = d;
            }
            r += 1;
        };
        let (fmin, fmax) = (v.thrust_min / v.thrust_max, 1.0);
        for i in 0..4 {
            row(y[idx::F + i] - fmax, &[(idx::F + i, 1.0)], out);
            row(fmin - y[idx::F + i], &[(idx::F + i, -1.0)], out);
        }
        for j in 0..3 {
            let wmax = v.body_rate_max[j] * (1.0 - self.settings.rate_margin) / sc[idx::W + j];
            row(y[idx::W + j] - wmax, &[(idx::W + j, 1.0)], out);
            row(-wmax - y[idx::W + j], &[(idx::W + j, -1.0)], out);
        }
        if k < n {
            for i in 0..4 {
                row(y[U + i] - 1.0, &[(U + i, 1.0)], out);
                row(-1.0 - y[U + i], &[(U + i, -1.0)], out);
            }
            row(y[ETA] - self.settings.eta_max, &[(ETA, 1.0)], out);
            row(self.settings.eta_min - y[ETA], &[(ETA, -1.0)], out);
            // The body rates half-way through the interval (one RK4 step of h/2 from the
            // node): with a tiny yaw inertia ω_z swings past the node values by more than
            // any sensible margin (cpc_19wp: 3.5% of its 3 rad/s).
            let href = self.h_ref[self.segment_of[k]];
            if derivatives {
                let j = step_with_jacobian(&self.dynamics, &x, &u, 0.5 * h, 1);
                for a in 0..3 {
                    let wmax =
                        v.body_rate_max[a] * (1.0 - self.settings.rate_margin) / sc[idx::W + a];
                    let w = j.next[idx::W + a] / sc[idx::W + a];
                    let mut grads = [(0, 0.0); NV];
                    for (c, g) in grads.iter_mut().enumerate() {
                        let d = if c < 17 {
                            j.dx[(idx::W + a, c)] * sc[c]
                        } else if c == ETA {
                            0.5 * j.dh[idx::W + a] * href
                        } else {
                            j.du[(idx::W + a, c - U)] * sc[c]
                        };
                        *g = (c, d / sc[idx::W + a]);
                    }
                    row(w - wmax, &grads, out);
                    let neg: Vec<(usize, f64)> = grads.iter().map(|&(c, d)| (c, -d)).collect();
                    row(-wmax - w, &neg, out);
                }
            } else {
                let mid = step(&self.dynamics, &x, &u, 0.5 * h, 1);
                for a in 0..3 {
                    let wmax =
                        v.body_rate_max[a] * (1.0 - self.settings.rate_margin) / sc[idx::W + a];
                    let w = mid[idx::W + a] / sc[idx::W + a];
                    row(w - wmax, &[], out);
                    row(-wmax - w, &[], out);
                }
            }
        }
        if self.height_row(k) {
            row(
                self.height_floor() - p.z,
                &[(idx::P + 2, -sc[idx::P + 2])],
                out,
            );
        }
        if let Some(g) = self.gate_at[k] {
            match &self.spec.gates[g] {
                GateRows::Halfspaces { sides, .. } => {
                    for (a, b) in sides {
                        let grads: Vec<(usize, f64)> = (0..3)
                            .map(|j| (idx::P + j, a[j] * sc[idx::P + j]))
                            .collect();
                        row(a.dot(&p) - b, &grads, out);
                    }
                }
                GateRows::Ball { center, radius } => {
                    // (‖p − c‖² − r²) / r²: of order one for any tolerance.
                    let d = p - center;
                    let r2 = radius * radius;
                    let grads: Vec<(usize, f64)> = (0..3)
                        .map(|j| (idx::P + j, 2.0 * d[j] * sc[idx::P + j] / r2))
                        .collect();
                    row(d.norm_squared() / r2 - 1.0, &grads, out);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::state::State;
    use nalgebra::Vector4;

    /// A hover start, a planar square gate, a waypoint ball and the end, 12 nodes.
    fn small_problem(costs: Vec<&dyn StageCost>) -> RaceProblem<'_> {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml");
        let vehicle = model::config::load_vehicle(&path).unwrap();
        let hover = vehicle.hover_thrusts().unwrap();
        let square = model::geometry::ConvexSet::Prism(model::geometry::Prism {
            origin: Vector3::new(1.0, 0.0, 1.0),
            rotation: nalgebra::Matrix3::identity(),
            vertices: model::geometry::regular_polygon(4, 0.5, 0.3),
            x_min: 0.0,
            x_max: 0.0,
        });
        let spec = RaceSpec {
            start: State::at_rest(Vector3::new(0.0, 0.0, 1.0), hover).to_vector(),
            end_position: Vector3::new(3.0, 0.0, 1.0),
            end_velocity: Vector3::zeros(),
            gates: vec![
                GateRows::from_set(&square),
                GateRows::Ball {
                    center: Vector3::new(2.0, 0.5, 1.2),
                    radius: 0.3,
                },
            ],
            segment_durations: vec![0.2, 0.2, 0.2],
        };
        let settings = RaceSettings {
            dt: 0.05,
            ..Default::default()
        };
        RaceProblem::new(
            Dynamics::new(vehicle),
            spec,
            settings,
            move |t| {
                let mut x = State::at_rest(Vector3::new(5.0 * t, 0.3 * t, 1.0 + 0.2 * t), hover)
                    .to_vector();
                x[idx::Q + 1] = 0.2;
                x[idx::W] = 1.5;
                x[idx::V] = 5.0;
                (x, Vector4::new(20.0, -10.0, 5.0, 0.0))
            },
            costs,
        )
    }

    /// A perception-like plug-in: h (‖p − c‖² + 10⁻⁴ ‖u‖²) (smooth in x, u and h).
    struct PullTowards(Vector3<f64>);
    impl StageCost for PullTowards {
        fn eval(&self, _n: usize, x: &StateVector, u: &Input, h: f64, g: &mut CostGradient) -> f64 {
            let d = x.fixed_rows::<3>(idx::P) - self.0;
            let c = d.norm_squared() + 1e-4 * u.norm_squared();
            for j in 0..3 {
                g.x[idx::P + j] += 2.0 * h * d[j];
            }
            for j in 0..4 {
                g.u[j] += 2e-4 * h * u[j];
            }
            g.h += c;
            h * c
        }
    }

    /// The floor row at the interior nodes only, at the start's height when that is lower
    /// than the setting, and positive (violated) below it.
    #[test]
    fn interior_nodes_keep_above_a_floor_lowered_to_the_start() {
        let mut p = small_problem(vec![]);
        p.settings.min_height = 1.5;
        assert_eq!(p.height_floor(), 1.0, "the start hovers at 1 m");
        let n = p.intervals();
        assert!(!p.height_row(0) && !p.height_row(n) && p.height_row(1));
        // Stage 1 has no gate: its floor row is the last inequality.
        let k = 1;
        let d = p.dims(k);
        let mut y = vec![0.0; d.nv];
        p.initial(k, &mut y);
        let mut next = vec![0.0; p.dims(k + 1).nv];
        p.initial(k + 1, &mut next);
        y[idx::P + 2] = 0.8 / p.scale[idx::P + 2];
        let mut e = StageEval::new(d, next.len());
        p.eval(k, &y, Some(&next), &mut e, true);
        let r = d.ineq - 1;
        assert!((e.ineq[r] - 0.2).abs() < 1e-12, "{}", e.ineq[r]);
        assert_eq!(e.ineq_jac[(r, idx::P + 2)], -p.scale[idx::P + 2]);
    }

    #[test]
    fn every_row_and_the_cost_match_central_differences() {
        let pull = PullTowards(Vector3::new(1.0, 1.0, 1.0));
        let p = small_problem(vec![&pull]);
        let n = p.stages();
        assert_eq!(n, 13);
        let ys: Vec<Vec<f64>> = (0..n)
            .map(|k| {
                let mut y = vec![0.0; p.dims(k).nv];
                p.initial(k, &mut y);
                y
            })
            .collect();
        for k in 0..n {
            let d = p.dims(k);
            let next_nv = if k + 1 < n { p.dims(k + 1).nv } else { 0 };
            let next = (k + 1 < n).then(|| ys[k + 1].as_slice());
            let mut e = StageEval::new(d, next_nv);
            p.eval(k, &ys[k], next, &mut e, true);
            let eps = 1e-6;
            for j in 0..d.nv {
                let (mut a, mut b) = (ys[k].clone(), ys[k].clone());
                a[j] += eps;
                b[j] -= eps;
                let (mut ea, mut eb) = (StageEval::new(d, next_nv), StageEval::new(d, next_nv));
                p.eval(k, &a, next, &mut ea, false);
                p.eval(k, &b, next, &mut eb, false);
                let fd = |x: f64, y: f64| (x - y) / (2.0 * eps);
                assert!(
                    (fd(ea.cost, eb.cost) - e.grad[j]).abs() < 1e-6,
                    "stage {k} cost/d{j}"
                );
                for r in 0..d.local {
                    assert!(
                        (fd(ea.local[r], eb.local[r]) - e.local_jac[(r, j)]).abs() < 1e-6,
                        "stage {k} local {r}/d{j}"
                    );
                }
                for r in 0..d.link {
                    let err = (fd(ea.link[r], eb.link[r]) - e.link_jac[(r, j)]).abs();
                    assert!(err < 1e-6, "stage {k} link {r}/d{j}: {err}");
                }
                for r in 0..d.ineq {
                    assert!(
                        (fd(ea.ineq[r], eb.ineq[r]) - e.ineq_jac[(r, j)]).abs() < 1e-6,
                        "stage {k} ineq {r}/d{j}"
                    );
                }
            }
            // The rows are linear in the next stage with the stated coefficients.
            if let Some(next) = next {
                for j in 0..next_nv {
                    let mut a = next.to_vec();
                    a[j] += 0.5;
                    let mut ea = StageEval::new(d, next_nv);
                    p.eval(k, &ys[k], Some(&a), &mut ea, false);
                    for r in 0..d.link {
                        assert!(
                            ((ea.link[r] - e.link[r]) / 0.5 - e.link_jac_next[(r, j)]).abs()
                                < 1e-12
                        );
                    }
                }
            }
        }
    }

    /// The same cost with its own (analytic) Hessian, for the solver's other path.
    struct PullWithHessian(PullTowards);
    impl StageCost for PullWithHessian {
        fn eval(&self, n: usize, x: &StateVector, u: &Input, h: f64, g: &mut CostGradient) -> f64 {
            self.0.eval(n, x, u, h, g)
        }
        fn hessian(
            &self,
            _n: usize,
            x: &StateVector,
            u: &Input,
            h: f64,
            out: &mut CostHessian,
        ) -> bool {
            let d = x.fixed_rows::<3>(idx::P) - self.0.0;
            for j in 0..3 {
                out[(idx::P + j, idx::P + j)] += 2.0 * h;
                out[(idx::P + j, Z_H)] += 2.0 * d[j];
                out[(Z_H, idx::P + j)] += 2.0 * d[j];
            }
            for j in 0..4 {
                out[(Z_U + j, Z_U + j)] += 2e-4 * h;
                out[(Z_U + j, Z_H)] += 2e-4 * u[j];
                out[(Z_H, Z_U + j)] += 2e-4 * u[j];
            }
            true
        }
    }

    #[test]
    fn the_stage_hessian_matches_differences_of_the_jacobians() {
        let pull = PullTowards(Vector3::new(1.0, 1.0, 1.0));
        let own = PullWithHessian(PullTowards(Vector3::new(1.0, 1.0, 1.0)));
        // Differenced plug-in cost, then one with its own Hessian.
        for cost in [&pull as &dyn StageCost, &own] {
            stage_hessian_matches_differences(cost);
        }
    }

    fn stage_hessian_matches_differences(cost: &dyn StageCost) {
        let mut p = small_problem(vec![cost]);
        // A square gate's node, the waypoint ball's (its row has curvature), a plain node
        // and the last one (no dynamics); then with a regularisation large enough to see.
        assert!(matches!(
            p.gate_at(8).map(|g| &p.spec.gates[g]),
            Some(GateRows::Ball { .. })
        ));
        for input_weight in [p.settings.input_weight, 1.0] {
            p.settings.input_weight = input_weight;
            for k in [4, 8, 9, p.intervals()] {
                stage_hessian_matches_differences_at(&p, k);
            }
        }
    }

    fn stage_hessian_matches_differences_at(p: &RaceProblem<'_>, k: usize) {
        let d = p.dims(k);
        let mut y = vec![0.0; d.nv];
        p.initial(k, &mut y);
        let next = if k < p.intervals() {
            vec![0.0; p.dims(k + 1).nv]
        } else {
            Vec::new()
        };
        let (local, link, ineq) = (
            vec![0.0; d.local],
            (0..d.link)
                .map(|i| 0.1 * i as f64 - 0.7)
                .collect::<Vec<_>>(),
            // Distinct multipliers: the half-way rates enter as z⁺ − z⁻, and the ball's
            // row must be read from its own index.
            (0..d.ineq)
                .map(|i| 0.05 + 0.03 * i as f64)
                .collect::<Vec<_>>(),
        );
        let m = StageMultipliers {
            local: &local,
            link: &link,
            ineq: &ineq,
        };
        let mut hess = DMatrix::zeros(d.nv, d.nv);
        assert!(p.hessian(k, &y, &m, &mut hess));
        // Reference: central differences of the full Jacobian's transpose times λ.
        let grad = |y: &[f64]| {
            let mut e = StageEval::new(d, next.len());
            p.eval(k, y, (!next.is_empty()).then_some(&next[..]), &mut e, true);
            let mut g = nalgebra::DVector::from_column_slice(&e.grad);
            g += e
                .link_jac
                .tr_mul(&nalgebra::DVector::from_column_slice(&link));
            g += e
                .ineq_jac
                .tr_mul(&nalgebra::DVector::from_column_slice(&ineq));
            g
        };
        let eps = 1e-5;
        for j in 0..d.nv {
            let (mut a, mut b) = (y.clone(), y.clone());
            a[j] += eps;
            b[j] -= eps;
            let col = (grad(&a) - grad(&b)) / (2.0 * eps);
            for i in 0..d.nv {
                let want = 0.5 * (col[i] + hess[(j, i)]);
                assert!(
                    (hess[(i, j)] - col[i]).abs() < 1e-4 * (1.0 + want.abs()),
                    "H[{i},{j}] {} vs {}",
                    hess[(i, j)],
                    col[i]
                );
            }
        }
    }
}
