//! A primal-dual interior-point method for [`StagedNlp`] problems (the solver of stage 3).
//!
//! The barrier problem  min Σ cost_k − μ Σ ln s  s.t.  c = 0, l = 0, g + s = 0  is solved
//! by Newton steps on its KKT conditions for a decreasing μ (Fiacco–McCormick, the update
//! of Wächter & Biegler 2006), with
//! - the stage-ordered KKT system of [`super::kkt`], one envelope factorisation per step;
//! - the partitioned damped-BFGS Hessian of [`super::bfgs`];
//! - an ℓ1 merit line search with the fraction-to-boundary rule and a second-order
//!   correction of the constraints when the full step is rejected (Maratos effect).

use super::bfgs::StageBfgs;
use super::kkt::{Kkt, KktLayout};
use super::ocp::{StageDims, StageEval, StageMultipliers, StagedNlp};
use super::psd::project_psd;
pub use super::settings::{IpmSettings, SolverStatus};
use nalgebra::{DMatrix, DVector};
use std::time::Instant;

/// The solver's answer.
#[derive(Clone, Debug)]
pub struct IpmResult {
    pub status: SolverStatus,
    /// Stage variables at the last accepted iterate.
    pub y: Vec<Vec<f64>>,
    pub iterations: usize,
    pub objective: f64,
    /// Scaled KKT error of the unperturbed problem (μ = 0).
    pub kkt_error: f64,
    /// Largest equality residual or inequality excess.
    pub constraint_violation: f64,
    pub solve_time: f64,
    /// The multipliers at the last accepted iterate (to start a related solve from).
    pub duals: Duals,
}

/// The multipliers of every stage: of the local and link equalities and of the
/// inequalities.
#[derive(Clone, Debug, Default)]
pub struct Duals {
    pub local: Vec<Vec<f64>>,
    pub link: Vec<Vec<f64>>,
    pub inequality: Vec<Vec<f64>>,
}

/// Primal and dual variables of every stage.
#[derive(Clone, Debug)]
struct Iterate {
    y: Vec<DVector<f64>>,
    lam_local: Vec<DVector<f64>>,
    lam_link: Vec<DVector<f64>>,
    s: Vec<DVector<f64>>,
    z: Vec<DVector<f64>>,
}

/// Residuals and error measures at an iterate.
struct Residuals {
    /// ∇_y of the Lagrangian, per stage.
    dual: Vec<DVector<f64>>,
    stationarity: f64,
    violation: f64,
    complementarity: f64,
    /// Scale factors of the stationarity and complementarity errors (IPOPT's s_d, s_c).
    scale_d: f64,
    scale_c: f64,
    /// Where `violation` is largest: stage, and the row (local, link or inequality).
    worst: (usize, WorstRow),
}

/// A row of a stage, for the debug log.
#[derive(Clone, Copy, Debug)]
enum WorstRow {
    Local(usize),
    Link(usize),
    Inequality(usize),
}

/// Threads for the per-stage work (the stages are independent given the iterate).
fn threads() -> usize {
    std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(8)
}

/// `f(k)` for every stage, on all cores.
fn parallel_map<T: Send>(n: usize, f: &(impl Fn(usize) -> T + Sync)) -> Vec<T> {
    let t = threads().min(n.max(1));
    if t <= 1 {
        return (0..n).map(f).collect();
    }
    let chunk = n.div_ceil(t);
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..t)
            .map(|c| {
                scope.spawn(move || {
                    (c * chunk..((c + 1) * chunk).min(n))
                        .map(f)
                        .collect::<Vec<T>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    })
}

fn evaluate_all<P: StagedNlp + Sync>(
    p: &P,
    y: &[DVector<f64>],
    evals: &mut [StageEval],
    derivatives: bool,
) {
    let n = y.len();
    let t = threads().min(n.max(1));
    let chunk = n.div_ceil(t.max(1)).max(1);
    std::thread::scope(|scope| {
        for (c, part) in evals.chunks_mut(chunk).enumerate() {
            scope.spawn(move || {
                for (i, e) in part.iter_mut().enumerate() {
                    let k = c * chunk + i;
                    let next = (k + 1 < n).then(|| y[k + 1].as_slice());
                    e.clear();
                    p.eval(k, y[k].as_slice(), next, e, derivatives);
                }
            });
        }
    });
}

/// ∇_{y_k} of stage k's own Lagrangian terms (without the previous stage's link rows).
fn stage_lagrangian_gradient(
    e: &StageEval,
    lam_local: &DVector<f64>,
    lam_link: &DVector<f64>,
    z: &DVector<f64>,
) -> DVector<f64> {
    let mut g = DVector::from_column_slice(&e.grad);
    g += e.local_jac.tr_mul(lam_local);
    g += e.link_jac.tr_mul(lam_link);
    g += e.ineq_jac.tr_mul(z);
    g
}

fn residuals(dims: &[StageDims], evals: &[StageEval], it: &Iterate, mu: f64) -> Residuals {
    let n = dims.len();
    let mut dual = Vec::with_capacity(n);
    let (mut stat, mut viol, mut comp) = (0.0f64, 0.0f64, 0.0f64);
    let (mut lam_sum, mut z_sum, mut rows, mut ineqs) = (0.0, 0.0, 0usize, 0usize);
    let mut worst = (0, WorstRow::Local(0));
    for k in 0..n {
        let e = &evals[k];
        let mut g = stage_lagrangian_gradient(e, &it.lam_local[k], &it.lam_link[k], &it.z[k]);
        if k > 0 {
            g += evals[k - 1].link_jac_next.tr_mul(&it.lam_link[k - 1]);
        }
        stat = stat.max(g.amax());
        dual.push(g);
        let mut note = |v: f64, row: WorstRow| {
            if v > viol {
                viol = v;
                worst = (k, row);
            }
        };
        for (r, v) in e.local.iter().enumerate() {
            note(v.abs(), WorstRow::Local(r));
        }
        for (r, v) in e.link.iter().enumerate() {
            note(v.abs(), WorstRow::Link(r));
        }
        for i in 0..dims[k].ineq {
            note((e.ineq[i] + it.s[k][i]).abs(), WorstRow::Inequality(i));
            comp = comp.max((it.s[k][i] * it.z[k][i] - mu).abs());
        }
        lam_sum += it.lam_local[k].lp_norm(1) + it.lam_link[k].lp_norm(1);
        z_sum += it.z[k].lp_norm(1);
        rows += dims[k].local + dims[k].link;
        ineqs += dims[k].ineq;
    }
    let s_max = 100.0;
    let scale_d = ((lam_sum + z_sum) / ((rows + ineqs).max(1) as f64)).max(s_max) / s_max;
    let scale_c = (z_sum / (ineqs.max(1) as f64)).max(s_max) / s_max;
    Residuals {
        dual,
        stationarity: stat,
        violation: viol,
        complementarity: comp,
        scale_d,
        scale_c,
        worst,
    }
}

impl Residuals {
    fn error(&self) -> f64 {
        (self.stationarity / self.scale_d)
            .max(self.violation)
            .max(self.complementarity / self.scale_c)
    }
}

/// The ℓ1 merit function of the barrier problem and the parts of it a step changes.
fn merit(evals: &[StageEval], s: &[DVector<f64>], mu: f64, nu: f64) -> f64 {
    let mut phi = 0.0;
    for (e, s) in evals.iter().zip(s) {
        phi += e.cost;
        phi += nu
            * (e.local
                .iter()
                .chain(e.link.iter())
                .map(|v| v.abs())
                .sum::<f64>());
        for i in 0..s.len() {
            phi += nu * (e.ineq[i] + s[i]).abs() - mu * s[i].ln();
        }
    }
    phi
}

/// The parts of the merit function at an iterate: cost, ℓ1 violation, Σ ln s. The merit is
/// cost + ν·violation − μ·Σ ln s, so earlier iterates' merits can be taken at today's μ, ν.
#[derive(Clone, Copy, Debug)]
struct MeritParts {
    cost: f64,
    violation: f64,
    log_slack: f64,
}

impl MeritParts {
    fn at(evals: &[StageEval], s: &[DVector<f64>]) -> MeritParts {
        MeritParts {
            cost: evals.iter().map(|e| e.cost).sum(),
            violation: violation_l1(evals, s),
            log_slack: s.iter().flat_map(|s| s.iter()).map(|v| v.ln()).sum(),
        }
    }

    fn merit(&self, mu: f64, nu: f64) -> f64 {
        self.cost + nu * self.violation - mu * self.log_slack
    }
}

/// Iterates whose merit the line search may compare against ([`IpmSettings::nonmonotone`]).
const NONMONOTONE_MEMORY: usize = 4;

/// The barrier's next level: superlinear (μ^1.5) near zero, at least a fifth of it, never
/// below `mu_min` (IPOPT's κ_μ = 0.2, θ_μ = 1.5).
fn next_barrier(mu: f64, mu_min: f64) -> f64 {
    mu_min.max((0.2 * mu).min(mu.powf(1.5)))
}

/// The barrier problem's error at the current μ: its lowest so far, and the iterations since.
#[derive(Clone, Copy, Debug)]
struct BarrierProgress {
    best: f64,
    since_best: usize,
}

impl Default for BarrierProgress {
    fn default() -> Self {
        BarrierProgress::starting_at(f64::INFINITY)
    }
}

impl BarrierProgress {
    fn starting_at(error: f64) -> Self {
        BarrierProgress {
            best: error,
            since_best: 0,
        }
    }

    /// Note this iteration's error: has it gone `limit` iterations without a new low?
    fn stalled(&mut self, error: f64, limit: Option<usize>) -> bool {
        if error < self.best {
            *self = BarrierProgress::starting_at(error);
        } else {
            self.since_best += 1;
        }
        limit.is_some_and(|n| self.since_best >= n)
    }
}

fn violation_l1(evals: &[StageEval], s: &[DVector<f64>]) -> f64 {
    let mut v = 0.0;
    for (e, s) in evals.iter().zip(s) {
        v += e
            .local
            .iter()
            .chain(e.link.iter())
            .map(|v| v.abs())
            .sum::<f64>();
        for i in 0..s.len() {
            v += (e.ineq[i] + s[i]).abs();
        }
    }
    v
}

/// Largest α ≤ 1 with v + α dv ≥ (1 − τ) v.
fn fraction_to_boundary(v: &[DVector<f64>], dv: &[DVector<f64>], tau: f64) -> f64 {
    let mut alpha: f64 = 1.0;
    for (v, dv) in v.iter().zip(dv) {
        for i in 0..v.len() {
            if dv[i] < 0.0 {
                alpha = alpha.min(-tau * v[i] / dv[i]);
            }
        }
    }
    alpha
}

/// The stage and row of the slack that limits [`fraction_to_boundary`] (for the debug log).
fn blocking_row(v: &[DVector<f64>], dv: &[DVector<f64>], tau: f64) -> Option<(usize, usize)> {
    let mut best = (1.0, None);
    for (k, (v, dv)) in v.iter().zip(dv).enumerate() {
        for i in 0..v.len() {
            if dv[i] < 0.0 && -tau * v[i] / dv[i] < best.0 {
                best = (-tau * v[i] / dv[i], Some((k, i)));
            }
        }
    }
    best.1
}

/// An accepted trial: step length, stage variables, slacks.
type TrialPoint = (f64, Vec<DVector<f64>>, Vec<DVector<f64>>);

/// The Newton direction of one iteration.
struct Direction {
    dy: Vec<DVector<f64>>,
    dlam_local: Vec<DVector<f64>>,
    dlam_link: Vec<DVector<f64>>,
    ds: Vec<DVector<f64>>,
    dz: Vec<DVector<f64>>,
}

/// Solve for the step; `eq_residual` overrides the equality right-hand sides (the
/// second-order correction), else they are −c and −l at the iterate.
#[allow(clippy::too_many_arguments)]
fn direction(
    kkt: &mut Kkt,
    evals: &[StageEval],
    it: &Iterate,
    res: &Residuals,
    ineq_residual: &[DVector<f64>],
    eq_residual: Option<&[(DVector<f64>, DVector<f64>)]>,
    mu: f64,
    refinements: usize,
) -> Direction {
    let l = kkt.layout.clone();
    let n = l.dims.len();
    let mut rhs = vec![0.0; l.n];
    for k in 0..n {
        let e = &evals[k];
        let d = l.dims[k];
        // −r_d − Gᵀ S⁻¹ (Z r_g − r_s), r_g = g + s, r_s = s∘z − μ.
        let mut w = DVector::zeros(d.ineq);
        for i in 0..d.ineq {
            let (s, z) = (it.s[k][i], it.z[k][i]);
            w[i] = (z * ineq_residual[k][i] - (s * z - mu)) / s;
        }
        let r = -&res.dual[k] - e.ineq_jac.tr_mul(&w);
        rhs[l.y[k]..l.y[k] + d.nv].copy_from_slice(r.as_slice());
        match eq_residual {
            None => {
                for r in 0..d.local {
                    rhs[l.local[k] + r] = -e.local[r];
                }
                for r in 0..d.link {
                    rhs[l.link[k] + r] = -e.link[r];
                }
            }
            Some(eq) => {
                for r in 0..d.local {
                    rhs[l.local[k] + r] = -eq[k].0[r];
                }
                for r in 0..d.link {
                    rhs[l.link[k] + r] = -eq[k].1[r];
                }
            }
        }
    }
    kkt.solve(&mut rhs, refinements);
    let mut dir = Direction {
        dy: Vec::with_capacity(n),
        dlam_local: Vec::with_capacity(n),
        dlam_link: Vec::with_capacity(n),
        ds: Vec::with_capacity(n),
        dz: Vec::with_capacity(n),
    };
    for k in 0..n {
        let d = l.dims[k];
        let dy = DVector::from_column_slice(&rhs[l.y[k]..l.y[k] + d.nv]);
        dir.dlam_local.push(DVector::from_column_slice(
            &rhs[l.local[k]..l.local[k] + d.local],
        ));
        dir.dlam_link.push(DVector::from_column_slice(
            &rhs[l.link[k]..l.link[k] + d.link],
        ));
        // Δs = −r_g − G Δy;  Δz = S⁻¹(Z r_g − r_s) + Σ G Δy.
        let gdy = &evals[k].ineq_jac * &dy;
        let mut ds = DVector::zeros(d.ineq);
        let mut dz = DVector::zeros(d.ineq);
        for i in 0..d.ineq {
            let (s, z) = (it.s[k][i], it.z[k][i]);
            ds[i] = -ineq_residual[k][i] - gdy[i];
            dz[i] = (z * ineq_residual[k][i] - (s * z - mu)) / s + z / s * gdy[i];
        }
        dir.dy.push(dy);
        dir.ds.push(ds);
        dir.dz.push(dz);
    }
    dir
}

/// Solve `problem` from its initial point.
pub fn solve<P: StagedNlp + Sync>(problem: &P, settings: &IpmSettings) -> IpmResult {
    solve_from(problem, settings, None)
}

/// Solve `problem` from its initial point and, when they fit its rows, these multipliers
/// (a related problem's, e.g. the same race with tighter bounds): without them the
/// multipliers start at zero and μ/s, and the solver spends its first tens of iterations
/// finding them again.
pub fn solve_from<P: StagedNlp + Sync>(
    problem: &P,
    settings: &IpmSettings,
    duals: Option<&Duals>,
) -> IpmResult {
    let started = Instant::now();
    let n = problem.stages();
    let dims: Vec<StageDims> = (0..n).map(|k| problem.dims(k)).collect();
    let nv_next = |k: usize| if k + 1 < n { dims[k + 1].nv } else { 0 };
    let mut evals: Vec<StageEval> = (0..n)
        .map(|k| StageEval::new(dims[k], nv_next(k)))
        .collect();
    let mut trial = evals.clone();
    let mut kkt = Kkt::new(KktLayout::new(&dims));
    let mut bfgs: Vec<StageBfgs> = dims
        .iter()
        .map(|d| StageBfgs::new(d.nv, settings.hessian_init))
        .collect();

    let mut it = Iterate {
        y: dims
            .iter()
            .enumerate()
            .map(|(k, d)| {
                let mut y = vec![0.0; d.nv];
                problem.initial(k, &mut y);
                DVector::from_vec(y)
            })
            .collect(),
        lam_local: dims.iter().map(|d| DVector::zeros(d.local)).collect(),
        lam_link: dims.iter().map(|d| DVector::zeros(d.link)).collect(),
        s: Vec::new(),
        z: Vec::new(),
    };
    let mut mu = settings.mu_init;
    evaluate_all(problem, &it.y, &mut evals, true);
    for k in 0..n {
        let s = DVector::from_iterator(
            dims[k].ineq,
            evals[k].ineq.iter().map(|g| (-g).max(settings.slack_floor)),
        );
        let z = s.map(|s| mu / s);
        it.s.push(s);
        it.z.push(z);
    }
    let fits = |v: &Vec<Vec<f64>>, len: &dyn Fn(&StageDims) -> usize| {
        v.len() == n
            && v.iter().zip(&dims).all(|(v, d)| v.len() == len(d))
            && v.iter().flatten().all(|x| x.is_finite())
    };
    if let Some(d) = duals.filter(|d| {
        fits(&d.local, &|d| d.local)
            && fits(&d.link, &|d| d.link)
            && fits(&d.inequality, &|d| d.ineq)
    }) {
        for k in 0..n {
            it.lam_local[k] = DVector::from_column_slice(&d.local[k]);
            it.lam_link[k] = DVector::from_column_slice(&d.link[k]);
            // Kept positive and within the κ_Σ band of μ/s (step 7's safeguard).
            for i in 0..dims[k].ineq {
                let s = it.s[k][i];
                it.z[k][i] = d.inequality[k][i].clamp(mu / (1e10 * s), 1e10 * mu / s);
            }
        }
    }
    let mut nu: f64 = 1.0;
    let mut delta_w: f64 = 0.0;
    // Step-length feedback on the proximal term (Levenberg–Marquardt style; see step 6).
    let mut damping: f64 = 0.0;
    let tau_min: f64 = 0.99;
    let mu_min = settings.tolerance / 10.0;
    let status;
    let mut iterations = 0;
    let mut failures = 0;
    let mut history: Vec<f64> = Vec::new();
    let mut recent: Vec<MeritParts> = Vec::with_capacity(NONMONOTONE_MEMORY + 1);
    // Consecutive line searches that cut the step below an eighth of what the bounds allow.
    let mut crawls = 0usize;
    let mut timing = [0.0f64; 3];
    // When the current iteration began [s after `started`].
    let mut iteration_started = 0.0f64;
    let mut barrier = BarrierProgress::default();

    loop {
        if !evals
            .iter()
            .all(|e| e.cost.is_finite() && e.link.iter().all(|v| v.is_finite()))
        {
            status = SolverStatus::NumericalError;
            break;
        }
        // Step 1: the errors; stop, or lower the barrier while its problem is solved.
        let res0 = residuals(&dims, &evals, &it, 0.0);
        if res0.error() <= settings.tolerance && res0.violation <= settings.constraint_tolerance {
            status = SolverStatus::Converged;
            break;
        }
        // Acceptable (IPOPT's second level): feasible to `acceptable_violation` and the
        // objective has stopped improving over `acceptable_iterations` iterations.
        let objective: f64 = evals.iter().map(|e| e.cost).sum();
        history.push(objective);
        if res0.violation <= settings.acceptable_violation
            && mu <= 10.0 * mu_min
            && history.len() > settings.acceptable_iterations
        {
            let before = history[history.len() - 1 - settings.acceptable_iterations];
            if (before - objective).abs()
                <= settings.acceptable_objective_change * objective.abs().max(1.0)
            {
                status = SolverStatus::Acceptable;
                break;
            }
        }
        if iterations >= settings.max_iterations {
            status = SolverStatus::MaxIterations;
            break;
        }
        // An iteration that would end past the budget is not started: the last one's
        // length predicts the next's (they cost the same factorisation).
        let elapsed = started.elapsed().as_secs_f64();
        if settings
            .time_limit
            .is_some_and(|t| elapsed + (elapsed - iteration_started).max(0.0) > t)
        {
            status = SolverStatus::TimeLimit;
            break;
        }
        iteration_started = elapsed;
        if settings.cancel.as_ref().is_some_and(|c| c.is_set()) {
            status = SolverStatus::Cancelled;
            break;
        }
        // Lower the barrier while its problem is solved (IPOPT's monotone rule: error ≤ κ_ε μ,
        // κ_ε = 10), or once its error has stopped improving at this μ
        // (`IpmSettings::barrier_stall_iterations`).
        let mut res = residuals(&dims, &evals, &it, mu);
        if mu > mu_min && barrier.stalled(res.error(), settings.barrier_stall_iterations) {
            tracing::debug!(
                "ipm: the error at mu {mu:.1e} has not improved in {} iterations: lowering it",
                barrier.since_best
            );
            mu = next_barrier(mu, mu_min);
            res = residuals(&dims, &evals, &it, mu);
            barrier = BarrierProgress::starting_at(res.error());
        }
        while mu > mu_min && res.error() <= 10.0 * mu {
            mu = next_barrier(mu, mu_min);
            res = residuals(&dims, &evals, &it, mu);
            barrier = BarrierProgress::default();
        }
        iterations += 1;

        // Step 2: the condensed stage blocks H_k = B_k + Gᵀ Σ G and the factorisation,
        // regularised further if the inertia says it went wrong numerically.
        let t_h = Instant::now();
        let stage_block = |k: usize| {
            let g = &evals[k].ineq_jac;
            let sigma = DVector::from_fn(dims[k].ineq, |i, _| it.z[k][i] / it.s[k][i]);
            let mut h = bfgs[k].b.clone();
            let m = StageMultipliers {
                local: it.lam_local[k].as_slice(),
                link: it.lam_link[k].as_slice(),
                ineq: it.z[k].as_slice(),
            };
            let exact = problem.hessian(k, it.y[k].as_slice(), &m, &mut h);
            // Gᵀ Σ G with Σ diagonal: scale G's rows instead of forming Σ.
            let scaled = DMatrix::from_fn(g.nrows(), g.ncols(), |i, j| g[(i, j)] * sigma[i]);
            h += g.tr_mul(&scaled);
            (h, exact)
        };
        let (mut h, exact): (Vec<DMatrix<f64>>, Vec<bool>) =
            parallel_map(n, &stage_block).into_iter().unzip();
        timing[0] += t_h.elapsed().as_secs_f64();
        let t_k = Instant::now();
        kkt.assemble(&h, &evals);
        let mut projected = false;
        // Inertia correction (Wächter & Biegler 2006, Alg. IC): an exact Hessian may be
        // indefinite; δ_w grows until the factorisation has one negative pivot per row.
        let last = delta_w;
        // Try a smaller δ_w only every few iterations: each failed try is a factorisation.
        let mut trial_w = if last == 0.0 {
            0.0
        } else if iterations % 4 == 0 {
            (last / 3.0).max(1e-20)
        } else {
            last
        };
        let mut factored = false;
        for _ in 0..40 {
            let inertia = kkt.factor(
                trial_w.max(settings.primal_regularization).max(damping),
                settings.delta_c,
            );
            if kkt.inertia_is_correct(inertia) {
                factored = true;
                break;
            }
            // First the stages' own blocks onto the PSD cone (`IpmSettings::project_stages`),
            // then, if that is not enough, δ_w on all of them.
            if settings.project_stages && !projected {
                projected = true;
                h = parallel_map(n, &|k: usize| project_psd(&h[k]));
                kkt.assemble(&h, &evals);
                trial_w = 0.0;
                continue;
            }
            // Below the damping a larger trial would factor the same matrix again.
            trial_w = trial_w.max(damping);
            trial_w = if trial_w == 0.0 {
                if last == 0.0 { 1e-4 } else { last / 3.0 }
            } else {
                trial_w * if last == 0.0 { 100.0 } else { 8.0 }
            };
            if trial_w > 1e20 {
                break;
            }
        }
        if !factored {
            status = SolverStatus::NumericalError;
            break;
        }
        delta_w = trial_w;
        timing[1] += t_k.elapsed().as_secs_f64();

        // Step 3: the Newton direction.
        let ineq_res: Vec<DVector<f64>> = (0..n)
            .map(|k| DVector::from_fn(dims[k].ineq, |i, _| evals[k].ineq[i] + it.s[k][i]))
            .collect();
        let dir = direction(
            &mut kkt,
            &evals,
            &it,
            &res,
            &ineq_res,
            None,
            mu,
            settings.refinements,
        );
        if !dir.dy.iter().all(|d| d.iter().all(|v| v.is_finite())) {
            status = SolverStatus::NumericalError;
            break;
        }

        // Step 4: the step lengths the bounds allow (fraction to the boundary).
        let tau = tau_min.max(1.0 - mu);
        let alpha_p = fraction_to_boundary(&it.s, &dir.ds, tau);
        let alpha_d = fraction_to_boundary(&it.z, &dir.dz, tau);

        // Step 5: the merit penalty. Above the largest new multiplier the Newton direction
        // descends: D ≤ −dᵀWd − (ν − ‖λ⁺‖∞)‖c‖₁ (Nocedal & Wright Thm. 18.2); halfway
        // back towards it otherwise, so that one wild early multiplier does not freeze the
        // line search for the rest of the solve (Powell 1978).
        let mut d_f = 0.0;
        let mut largest: f64 = 0.0;
        for k in 0..n {
            d_f += DVector::from_column_slice(&evals[k].grad).dot(&dir.dy[k]);
            for i in 0..dims[k].ineq {
                d_f -= mu * dir.ds[k][i] / it.s[k][i];
            }
            largest = largest
                .max((&it.lam_local[k] + &dir.dlam_local[k]).amax())
                .max((&it.lam_link[k] + &dir.dlam_link[k]).amax())
                .max((&it.z[k] + &dir.dz[k]).amax());
        }
        let v1 = violation_l1(&evals, &it.s);
        nu = (1.1 * largest).max(0.5 * (nu + largest)).max(1e-6);
        if !nu.is_finite() || nu > 1e12 {
            status = SolverStatus::Infeasible;
            break;
        }
        let phi0 = merit(&evals, &it.s, mu, nu);
        // Non-monotone (Grippo–Lampariello–Lucidi): a trial may beat the worst merit of the
        // last few iterates, at today's μ and ν, rather than the current one's.
        recent.push(MeritParts::at(&evals, &it.s));
        if recent.len() > NONMONOTONE_MEMORY {
            recent.remove(0);
        }
        let reference = if settings.nonmonotone && crawls >= settings.nonmonotone_after {
            recent.iter().map(|m| m.merit(mu, nu)).fold(phi0, f64::max)
        } else {
            phi0
        };
        let slope = d_f - nu * v1;

        // Step 6: backtracking on the merit function, with one second-order correction.
        let mut alpha = alpha_p;
        let mut accepted: Option<TrialPoint> = None;
        let mut tried_soc = false;
        for _ in 0..40 {
            let y_t: Vec<DVector<f64>> = (0..n).map(|k| &it.y[k] + &dir.dy[k] * alpha).collect();
            let s_t: Vec<DVector<f64>> = (0..n).map(|k| &it.s[k] + &dir.ds[k] * alpha).collect();
            evaluate_all(problem, &y_t, &mut trial, false);
            let phi = merit(&trial, &s_t, mu, nu);
            if phi.is_finite() && phi <= reference + 1e-4 * alpha * slope.min(0.0) {
                accepted = Some((alpha, y_t, s_t));
                break;
            }
            if !tried_soc && alpha == alpha_p {
                tried_soc = true;
                // Correct the equality rows by their value after the full step.
                let eq: Vec<(DVector<f64>, DVector<f64>)> = (0..n)
                    .map(|k| {
                        (
                            DVector::from_fn(dims[k].local, |r, _| {
                                alpha * evals[k].local[r] + trial[k].local[r]
                            }),
                            DVector::from_fn(dims[k].link, |r, _| {
                                alpha * evals[k].link[r] + trial[k].link[r]
                            }),
                        )
                    })
                    .collect();
                let soc = direction(
                    &mut kkt,
                    &evals,
                    &it,
                    &res,
                    &ineq_res,
                    Some(&eq),
                    mu,
                    settings.refinements,
                );
                let a_soc = fraction_to_boundary(&it.s, &soc.ds, tau);
                let y_c: Vec<DVector<f64>> =
                    (0..n).map(|k| &it.y[k] + &soc.dy[k] * a_soc).collect();
                let s_c: Vec<DVector<f64>> =
                    (0..n).map(|k| &it.s[k] + &soc.ds[k] * a_soc).collect();
                evaluate_all(problem, &y_c, &mut trial, false);
                let phi = merit(&trial, &s_c, mu, nu);
                if phi.is_finite() && phi <= reference + 1e-4 * alpha * slope.min(0.0) {
                    accepted = Some((a_soc, y_c, s_c));
                    break;
                }
            }
            alpha *= 0.5;
            if alpha < 1e-12 {
                break;
            }
        }
        let Some((alpha, y_new, s_new)) = accepted else {
            // Forget the curvature once before giving up.
            failures += 1;
            if failures > 2 {
                status = SolverStatus::LineSearchFailed;
                break;
            }
            bfgs.iter_mut().for_each(StageBfgs::reset);
            delta_w = delta_w.max(1e-4);
            continue;
        };
        failures = 0;
        if alpha < 0.125 * alpha_p {
            crawls += 1;
        } else if crawls < settings.nonmonotone_after {
            crawls = 0;
        }
        // A step the line search cut below a tenth of what the bounds allow trusted the
        // quadratic model too far: damp the next ones (shorter, closer to steepest descent,
        // accepted whole) instead of crawling along a long direction at 1/64 of it; full
        // steps take the damping back (`IpmSettings::step_damping`).
        let floor = 10.0 * settings.primal_regularization;
        if settings.step_damping {
            if alpha < 0.1 * alpha_p {
                damping = (damping * 10.0).clamp(floor, 1e6);
            } else if alpha >= 0.5 * alpha_p {
                damping = if damping > floor { damping / 10.0 } else { 0.0 };
            }
        }
        if tracing::enabled!(tracing::Level::DEBUG) {
            let (k, row) = res0.worst;
            let worst = match row {
                WorstRow::Local(r) => format!("local {r}"),
                WorstRow::Link(r) => format!("link {r}"),
                WorstRow::Inequality(r) => problem.inequality_name(k, r),
            };
            let largest_z = it.z.iter().map(|z| z.amax()).fold(0.0, f64::max);
            let largest_lam = it
                .lam_local
                .iter()
                .chain(&it.lam_link)
                .map(|l| l.amax())
                .fold(0.0, f64::max);
            let blocking = blocking_row(&it.s, &dir.ds, tau).map_or_else(
                || "none".to_string(),
                |(k, r)| {
                    format!(
                        "stage {k} {} (slack {:.1e})",
                        problem.inequality_name(k, r),
                        it.s[k][r]
                    )
                },
            );
            tracing::debug!(
                "ipm {iterations:3}: blocking {blocking}; objective {:.6} error {:.1e} (stationarity {:.1e}, complementarity {:.1e}) violation {:.1e} at stage {k} {worst}; mu {mu:.1e} nu {nu:.1e} |lambda| {largest_lam:.1e} |z| {largest_z:.1e}; alpha {alpha:.1e} (bounds allow {alpha_p:.1e}, dual {alpha_d:.1e}) soc {tried_soc} delta_w {delta_w:.1e} damping {damping:.1e} |dy| {:.1e}",
                evals.iter().map(|e| e.cost).sum::<f64>(),
                res0.error(),
                res0.stationarity / res0.scale_d,
                res0.complementarity / res0.scale_c,
                res0.violation,
                dir.dy.iter().map(|d| d.amax()).fold(0.0, f64::max),
            );
        }

        // Step 7: move, update the multipliers, keep z near μ/s (IPOPT's κ_Σ safeguard).
        let y_old = std::mem::replace(&mut it.y, y_new);
        it.s = s_new;
        for k in 0..n {
            it.lam_local[k] += &dir.dlam_local[k] * alpha;
            it.lam_link[k] += &dir.dlam_link[k] * alpha;
            it.z[k] += &dir.dz[k] * alpha_d;
            for i in 0..dims[k].ineq {
                let (s, z) = (it.s[k][i], it.z[k][i]);
                it.z[k][i] = z.clamp(mu / (1e10 * s), 1e10 * mu / s);
            }
        }
        std::mem::swap(&mut evals, &mut trial);
        let t_e = Instant::now();
        evaluate_all(problem, &it.y, &mut evals, true);
        timing[2] += t_e.elapsed().as_secs_f64();

        // Step 8: the BFGS blocks (of stages without an exact Hessian) learn from the change
        // of each stage's Lagrangian gradient.
        for k in (0..n).filter(|&k| !exact[k]) {
            let s = &it.y[k] - &y_old[k];
            let g_new =
                stage_lagrangian_gradient(&evals[k], &it.lam_local[k], &it.lam_link[k], &it.z[k]);
            let g_old =
                stage_lagrangian_gradient(&trial[k], &it.lam_local[k], &it.lam_link[k], &it.z[k]);
            bfgs[k].update(&s, &(g_new - g_old));
        }
    }
    tracing::debug!(
        "ipm time: Hessians {:.3} s, KKT factorisations {:.3} s, evaluations {:.3} s, total {:.3} s",
        timing[0],
        timing[1],
        timing[2],
        started.elapsed().as_secs_f64()
    );
    let res0 = residuals(&dims, &evals, &it, 0.0);
    let mut violation = res0.violation;
    for e in &evals {
        for g in &e.ineq {
            violation = violation.max(*g);
        }
    }
    IpmResult {
        status,
        y: it.y.iter().map(|y| y.as_slice().to_vec()).collect(),
        iterations,
        objective: evals.iter().map(|e| e.cost).sum(),
        kkt_error: res0.error(),
        constraint_violation: violation,
        solve_time: started.elapsed().as_secs_f64(),
        duals: Duals {
            local: it.lam_local.iter().map(|v| v.as_slice().to_vec()).collect(),
            link: it.lam_link.iter().map(|v| v.as_slice().to_vec()).collect(),
            inequality: it.z.iter().map(|v| v.as_slice().to_vec()).collect(),
        },
    }
}

#[cfg(test)]
mod barrier_tests {
    use super::*;

    #[test]
    fn the_barrier_problem_stalls_after_the_given_iterations_without_a_new_low() {
        let mut b = BarrierProgress::default();
        assert!(!b.stalled(1e-2, Some(3)), "a first error is a new low");
        assert!(!b.stalled(2e-2, Some(3)));
        assert!(!b.stalled(3e-2, Some(3)));
        assert!(b.stalled(1.5e-2, Some(3)), "three without beating 1e-2");
        let mut b = BarrierProgress::starting_at(1e-2);
        assert!(!b.stalled(2e-2, Some(2)));
        assert!(
            !b.stalled(0.9e-2, Some(2)),
            "a new low starts the count again"
        );
        assert!(!b.stalled(2e-2, Some(2)));
        assert!(b.stalled(2e-2, Some(2)));
        let mut off = BarrierProgress::default();
        assert!((0..100).all(|_| !off.stalled(1.0, None)));
    }

    #[test]
    fn the_barrier_falls_superlinearly_to_its_floor() {
        assert!((next_barrier(1e-3, 1e-7) - 1e-3f64.powf(1.5)).abs() < 1e-18);
        assert!(
            (next_barrier(0.5, 1e-7) - 0.1).abs() < 1e-15,
            "a fifth far from zero"
        );
        assert_eq!(next_barrier(1e-7, 1e-7), 1e-7);
    }
}
