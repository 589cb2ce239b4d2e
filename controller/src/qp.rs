//! Fixed-size optimal-control QP (HPIPM's OCP-QP shape):
//!
//! ```text
//! min  Σ_{k<N} ½ x_kᵀQ_k x_k + u_kᵀS_k x_k + ½ u_kᵀR_k u_k + q_kᵀx_k + r_kᵀu_k  +  ½ x_NᵀQ_N x_N + q_Nᵀx_N
//! s.t. x_{k+1} = A_k x_k + B_k u_k + b_k,   x_0 given,
//!      u_lo ≤ u_k ≤ u_hi,   x_lo ≤ x_k ≤ x_hi (k ≥ 1; ±∞ for unbounded entries)
//! ```
//!
//! Solved by a primal-dual interior point with slacks on the box constraints (infeasible
//! start allowed); every Newton step is an unconstrained LQ problem with the barrier's
//! diagonal added, solved by one Riccati recursion (backward: cost-to-go; forward: the
//! step), so one iteration costs O(N (NX + NU)³). The iteration count is capped, `solve`
//! cannot fail and says what happened in a [`QpStatus`]; set-up rejects non-finite data.

mod box_duals;
mod small_cholesky;

use box_duals::{BoxDuals, Family, families};
use nalgebra::{SMatrix, SVector};
use small_cholesky::SmallCholesky;

/// What the solver found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum QpStatus {
    /// Complementarity and bound residuals below the tolerance.
    Converged,
    /// The iteration cap was reached; the iterate is feasible for the dynamics.
    MaxIterations,
    /// A reduced Hessian was not positive definite or a value became non-finite.
    NumericalError,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum QpError {
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    #[error("lower bound above upper bound in {0}")]
    EmptyBounds(&'static str),
    #[error("a dynamics matrix has a nonzero outside the declared skyline (`a_rows`)")]
    Skyline,
}

/// Solver settings with documented defaults.
#[derive(Clone, Copy, Debug)]
pub struct QpSettings {
    /// Iteration cap (default 20).
    pub max_iterations: usize,
    /// Stop when the average complementarity and the bound violation fall below this (1e-8).
    pub tolerance: f64,
    /// Floor of Mehrotra's centring σ, times 1e-3 (default 0.1, i.e. σ ≥ 1e-4).
    pub centering: f64,
    /// Fraction-to-the-boundary factor (default 0.995).
    pub boundary_fraction: f64,
    /// Bounds beyond this magnitude count as absent (default 1e19).
    pub infinity: f64,
}

impl Default for QpSettings {
    fn default() -> Self {
        QpSettings {
            max_iterations: 20,
            tolerance: 1e-8,
            centering: 0.1,
            boundary_fraction: 0.995,
            infinity: 1e19,
        }
    }
}

/// Per-stage data of one QP.
#[derive(Clone, Debug)]
pub struct QpData<const NX: usize, const NU: usize> {
    pub a: Vec<SMatrix<f64, NX, NX>>,
    pub b: Vec<SMatrix<f64, NX, NU>>,
    pub c: Vec<SVector<f64, NX>>,
    pub q: Vec<SMatrix<f64, NX, NX>>,
    pub s: Vec<SMatrix<f64, NU, NX>>,
    pub r: Vec<SMatrix<f64, NU, NU>>,
    pub qv: Vec<SVector<f64, NX>>,
    pub rv: Vec<SVector<f64, NU>>,
    pub u_lo: Vec<SVector<f64, NU>>,
    pub u_hi: Vec<SVector<f64, NU>>,
    pub x_lo: Vec<SVector<f64, NX>>,
    pub x_hi: Vec<SVector<f64, NX>>,
    pub x0: SVector<f64, NX>,
    /// Skyline of every A_k: in column j only rows below `a_rows[j]` may be nonzero (default
    /// NX: dense). The Riccati products skip the rest; `check` rejects an A that breaks it.
    pub a_rows: [usize; NX],
}

/// The solver with its workspace: `N` stages of `NX` states and `NU` inputs.
pub struct Mpc<const NX: usize, const NU: usize, const N: usize> {
    pub settings: QpSettings,
    data: QpData<NX, NU>,
    x: Vec<SVector<f64, NX>>,
    u: Vec<SVector<f64, NU>>,
    xd: Vec<BoxDuals<NX>>,
    ud: Vec<BoxDuals<NU>>,
    // Riccati workspace.
    p: Vec<SMatrix<f64, NX, NX>>,
    pv: Vec<SVector<f64, NX>>,
    k: Vec<SMatrix<f64, NU, NX>>,
    kv: Vec<SVector<f64, NU>>,
    /// Per stage: Cholesky factor of the reduced Hessian H_k and the cross term G_k, kept so
    /// the corrector re-uses the predictor's factorisation (only the right-hand side changes).
    chol: Vec<SmallCholesky<NU>>,
    g: Vec<SMatrix<f64, NU, NX>>,
    xn: Vec<SVector<f64, NX>>,
    un: Vec<SVector<f64, NU>>,
    last_iterations: usize,
}

/// All entries finite. Branch-free so it vectorises (it runs over every QP matrix every
/// tick): `v · 0` is 0 for finite v and NaN for ±∞ or NaN, and NaN survives the sum.
fn finite<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>) -> bool {
    // Four independent sums: a single one is a serial chain the compiler may not reorder.
    let data = m.as_slice();
    let mut acc = [0.0f64; 4];
    let chunks = data.chunks_exact(4);
    let tail = chunks.remainder().iter().fold(0.0, |a, v| a + v * 0.0);
    for c in chunks {
        for k in 0..4 {
            acc[k] += c[k] * 0.0;
        }
    }
    !(acc[0] + acc[1] + acc[2] + acc[3] + tail).is_nan()
}

impl<const NX: usize, const NU: usize, const N: usize> Mpc<NX, NU, N> {
    /// Allocate the workspace (the only allocation; `solve` allocates nothing).
    pub fn new(settings: QpSettings) -> Self {
        let zx = SVector::<f64, NX>::zeros();
        let zu = SVector::<f64, NU>::zeros();
        let inf_x = SVector::<f64, NX>::repeat(f64::INFINITY);
        let inf_u = SVector::<f64, NU>::repeat(f64::INFINITY);
        let data = QpData {
            a: vec![SMatrix::identity(); N],
            b: vec![SMatrix::zeros(); N],
            c: vec![zx; N],
            q: vec![SMatrix::identity(); N + 1],
            s: vec![SMatrix::zeros(); N],
            r: vec![SMatrix::identity(); N],
            qv: vec![zx; N + 1],
            rv: vec![zu; N],
            u_lo: vec![-inf_u; N],
            u_hi: vec![inf_u; N],
            x_lo: vec![-inf_x; N + 1],
            x_hi: vec![inf_x; N + 1],
            x0: zx,
            a_rows: [NX; NX],
        };
        Mpc {
            settings,
            data,
            x: vec![zx; N + 1],
            u: vec![zu; N],
            xd: vec![BoxDuals::new(); N + 1],
            ud: vec![BoxDuals::new(); N],
            p: vec![SMatrix::zeros(); N + 1],
            pv: vec![zx; N + 1],
            k: vec![SMatrix::zeros(); N],
            kv: vec![zu; N],
            chol: vec![SmallCholesky::identity(); N],
            g: vec![SMatrix::zeros(); N],
            xn: vec![zx; N + 1],
            un: vec![zu; N],
            last_iterations: 0,
        }
    }

    /// The data to fill in before [`Self::solve`]; [`Self::check`] validates it.
    pub fn data_mut(&mut self) -> &mut QpData<NX, NU> {
        &mut self.data
    }

    pub fn data(&self) -> &QpData<NX, NU> {
        &self.data
    }

    /// Reject non-finite data and empty boxes (the caller holds its last command then).
    pub fn check(&self) -> Result<(), QpError> {
        let d = &self.data;
        if !finite(&d.x0) {
            return Err(QpError::NonFinite("x0"));
        }
        let skyline_ok = d.a.iter().all(|a| {
            (0..NX).all(|j| d.a_rows[j] <= NX && (d.a_rows[j]..NX).all(|i| a[(i, j)] == 0.0))
        });
        if !skyline_ok {
            return Err(QpError::Skyline);
        }
        for k in 0..N {
            if !(finite(&d.a[k]) && finite(&d.b[k]) && finite(&d.c[k])) {
                return Err(QpError::NonFinite("dynamics"));
            }
            if !(finite(&d.q[k])
                && finite(&d.s[k])
                && finite(&d.r[k])
                && finite(&d.qv[k])
                && finite(&d.rv[k]))
            {
                return Err(QpError::NonFinite("cost"));
            }
            if (0..NU).any(|i| {
                d.u_lo[k][i].is_nan() || d.u_hi[k][i].is_nan() || d.u_lo[k][i] > d.u_hi[k][i]
            }) {
                return Err(QpError::EmptyBounds("input bounds"));
            }
        }
        if !(finite(&d.q[N]) && finite(&d.qv[N])) {
            return Err(QpError::NonFinite("terminal cost"));
        }
        for k in 0..=N {
            if (0..NX).any(|i| {
                d.x_lo[k][i].is_nan() || d.x_hi[k][i].is_nan() || d.x_lo[k][i] > d.x_hi[k][i]
            }) {
                return Err(QpError::EmptyBounds("state bounds"));
            }
        }
        Ok(())
    }

    /// Iterations of the last solve.
    pub fn iterations(&self) -> usize {
        self.last_iterations
    }

    pub fn x(&self) -> &[SVector<f64, NX>] {
        &self.x
    }

    pub fn u(&self) -> &[SVector<f64, NU>] {
        &self.u
    }

    /// Initialise slacks and duals from the current primal iterate.
    fn init_duals(&mut self) {
        let inf = self.settings.infinity;
        fn init<const D: usize>(
            z: &SVector<f64, D>,
            lo: &SVector<f64, D>,
            hi: &SVector<f64, D>,
            inf: f64,
            d: &mut BoxDuals<D>,
        ) {
            for i in 0..D {
                d.has_lo[i] = f64::from(u8::from(lo[i].abs() < inf));
                d.has_hi[i] = f64::from(u8::from(hi[i].abs() < inf));
                d.lo_s[i] = if d.has_lo[i] > 0.0 {
                    (z[i] - lo[i]).max(1.0)
                } else {
                    1.0
                };
                d.hi_s[i] = if d.has_hi[i] > 0.0 {
                    (hi[i] - z[i]).max(1.0)
                } else {
                    1.0
                };
                // Well centred start: every product s λ equals 1.
                d.lo_l[i] = d.has_lo[i] / d.lo_s[i];
                d.hi_l[i] = d.has_hi[i] / d.hi_s[i];
            }
        }
        for k in 0..N {
            init(
                &self.u[k],
                &self.data.u_lo[k],
                &self.data.u_hi[k],
                inf,
                &mut self.ud[k],
            );
        }
        for k in 1..=N {
            init(
                &self.x[k],
                &self.data.x_lo[k],
                &self.data.x_hi[k],
                inf,
                &mut self.xd[k],
            );
        }
        self.xd[0] = BoxDuals::new();
    }

    /// Roll the dynamics forward from x0 with the current inputs (clamped into their box).
    fn rollout(&mut self) {
        self.x[0] = self.data.x0;
        for k in 0..N {
            for i in 0..NU {
                let (lo, hi) = (self.data.u_lo[k][i], self.data.u_hi[k][i]);
                if self.u[k][i].is_nan() {
                    self.u[k][i] = 0.0;
                }
                self.u[k][i] = self.u[k][i].clamp(lo, hi);
            }
            self.x[k + 1] =
                self.data.a[k] * self.x[k] + self.data.b[k] * self.u[k] + self.data.c[k];
        }
    }

    fn mu(&self) -> (f64, usize) {
        let (mut sum, mut m) = (0.0, 0usize);
        let mut add = |d_s: f64, d_l: f64, on: f64| {
            if on > 0.0 {
                sum += d_s * d_l;
                m += 1;
            }
        };
        for d in self.ud.iter() {
            for i in 0..NU {
                add(d.lo_s[i], d.lo_l[i], d.has_lo[i]);
                add(d.hi_s[i], d.hi_l[i], d.has_hi[i]);
            }
        }
        for d in self.xd.iter().skip(1) {
            for i in 0..NX {
                add(d.lo_s[i], d.lo_l[i], d.has_lo[i]);
                add(d.hi_s[i], d.hi_l[i], d.has_hi[i]);
            }
        }
        (if m > 0 { sum / m as f64 } else { 0.0 }, m)
    }

    /// Barrier diagonal Σ and linear correction of one block, for target σμ.
    fn barrier<const D: usize>(
        z: &SVector<f64, D>,
        lo: &SVector<f64, D>,
        hi: &SVector<f64, D>,
        d: &BoxDuals<D>,
    ) -> (SVector<f64, D>, SVector<f64, D>) {
        let mut sig = SVector::<f64, D>::zeros();
        let mut lin = SVector::<f64, D>::zeros();
        for i in 0..D {
            if d.has_lo[i] > 0.0 {
                let rp = z[i] - lo[i] - d.lo_s[i];
                let w = d.lo_l[i] / d.lo_s[i];
                sig[i] += w;
                lin[i] += -d.tgt_lo[i] / d.lo_s[i] + w * rp;
            }
            if d.has_hi[i] > 0.0 {
                let rp = hi[i] - z[i] - d.hi_s[i];
                let w = d.hi_l[i] / d.hi_s[i];
                sig[i] += w;
                lin[i] += d.tgt_hi[i] / d.hi_s[i] - w * rp;
            }
        }
        (sig, lin)
    }

    /// One Riccati solve of the barrier-augmented LQ problem, writing the new primal point
    /// into `xn`, `un`. False if a reduced Hessian is not positive definite.
    fn newton(&mut self) -> bool {
        self.factor() && self.solve_rhs()
    }

    /// The matrix half of the Riccati recursion: cost-to-go Hessians P_k (k ≥ 1), reduced Hessians
    /// H_k = R_k + Σ_u + Bᵀ P B (factorised), G_k = S + Bᵀ P A and gains K_k. Depends on the
    /// iterate through the barrier diagonals only, so one factorisation serves the predictor
    /// and the corrector of an iteration.
    fn factor(&mut self) -> bool {
        let d = &self.data;
        let (sig, _) = Self::barrier(&self.x[N], &d.x_lo[N], &d.x_hi[N], &self.xd[N]);
        self.p[N] = d.q[N] + SMatrix::from_diagonal(&sig);
        for k in (0..N).rev() {
            // Q_k + Σ_k without forming (copying) the sum: Σ is added on the diagonal below.
            let qk = &d.q[k];
            let qsig = if k == 0 {
                SVector::<f64, NX>::zeros()
            } else {
                Self::barrier(&self.x[k], &d.x_lo[k], &d.x_hi[k], &self.xd[k]).0
            };
            let (usig, _) = Self::barrier(&self.u[k], &d.u_lo[k], &d.u_hi[k], &self.ud[k]);
            let rk = d.r[k] + SMatrix::from_diagonal(&usig);
            let pn = &self.p[k + 1];
            let pb = pn * d.b[k];
            // `xᵀ y` by `tr_mul`: `x.transpose() * y` copies the transpose first (callgrind:
            // these products by `tr_mul` took 2.6% off the tick's instructions).
            let h = rk + d.b[k].tr_mul(&pb);
            let g = d.s[k] + pb.tr_mul(&d.a[k]);
            let Some(chol) = SmallCholesky::new(&h) else {
                return false;
            };
            self.k[k] = -chol.solve(&g);
            self.chol[k] = chol;
            self.g[k] = g;
            // P_0 is never used: x_0 is fixed, and the rollout needs only K_0 and k_0.
            if k == 0 {
                break;
            }
            // P A over A's skyline only (column j of A has a_rows[j] leading nonzeros).
            let a = &d.a[k];
            let mut pa = SMatrix::<f64, NX, NX>::zeros();
            for j in 0..NX {
                let mut col = pa.column_mut(j);
                for l in 0..d.a_rows[j] {
                    col.axpy(a[(l, j)], &pn.column(l), 1.0);
                }
            }
            // P_k = Q + Aᵀ P A + Gᵀ K is symmetric: its upper triangle by column dot products
            // (each as long as A's column), mirrored.
            let gk = g.tr_mul(&self.k[k]);
            let p = &mut self.p[k];
            for j in 0..NX {
                for i in 0..=j {
                    let r = d.a_rows[i];
                    let dot = a.column(i).rows(0, r).dot(&pa.column(j).rows(0, r));
                    let mut v = qk[(i, j)] + dot + gk[(i, j)];
                    if i == j {
                        v += qsig[i];
                    }
                    p[(i, j)] = v;
                    p[(j, i)] = v;
                }
            }
        }
        true
    }

    /// The vector half: cost-to-go gradients and feed-forward terms for the current barrier
    /// targets on the factorisation of [`Self::factor`], then the forward rollout.
    fn solve_rhs(&mut self) -> bool {
        let d = &self.data;
        let (sig, lin) = Self::barrier(&self.x[N], &d.x_lo[N], &d.x_hi[N], &self.xd[N]);
        self.pv[N] = d.qv[N] + lin - sig.component_mul(&self.x[N]);
        for k in (0..N).rev() {
            let qvk = if k == 0 {
                d.qv[0]
            } else {
                let (sig, lin) = Self::barrier(&self.x[k], &d.x_lo[k], &d.x_hi[k], &self.xd[k]);
                d.qv[k] + lin - sig.component_mul(&self.x[k])
            };
            let (usig, ulin) = Self::barrier(&self.u[k], &d.u_lo[k], &d.u_hi[k], &self.ud[k]);
            let rvk = d.rv[k] + ulin - usig.component_mul(&self.u[k]);
            let next = self.p[k + 1] * d.c[k] + self.pv[k + 1];
            let hv = rvk + d.b[k].tr_mul(&next);
            self.kv[k] = -self.chol[k].solve(&hv);
            // p_0, like P_0, is never used.
            if k > 0 {
                self.pv[k] = qvk + d.a[k].tr_mul(&next) + self.g[k].tr_mul(&self.kv[k]);
            }
        }
        self.xn[0] = d.x0;
        for k in 0..N {
            self.un[k] = self.k[k] * self.xn[k] + self.kv[k];
            self.xn[k + 1] = d.a[k] * self.xn[k] + d.b[k] * self.un[k] + d.c[k];
        }
        self.xn.iter().all(finite) && self.un.iter().all(finite)
    }

    /// Predictor targets (`None`: all 0) or corrector targets from the current directions.
    fn set_targets(&mut self, corrector: Option<f64>) {
        let (uf, xf) = families(&self.u, &self.un, &self.x, &self.xn, &self.data);
        fn set<const D: usize>(f: &Family<D>, duals: &mut [BoxDuals<D>], corrector: Option<f64>) {
            for (k, d) in duals.iter_mut().enumerate() {
                match corrector {
                    Some(smu) => d.set_corrector(&f.block(k), smu),
                    None => {
                        d.tgt_lo.fill(0.0);
                        d.tgt_hi.fill(0.0);
                    }
                }
            }
        }
        set(&uf, &mut self.ud, corrector);
        set(&xf, &mut self.xd[1..], corrector);
    }

    /// Primal and dual step lengths of the current directions (fraction to the boundary τ).
    fn step_lengths(&self, tau: f64) -> (f64, f64) {
        let (uf, xf) = families(&self.u, &self.un, &self.x, &self.xn, &self.data);
        let (mut a_p, mut a_d) = (1.0f64, 1.0f64);
        for (k, d) in self.ud.iter().enumerate() {
            d.limit_steps(&uf.block(k), tau, &mut a_p, &mut a_d);
        }
        for (k, d) in self.xd[1..].iter().enumerate() {
            d.limit_steps(&xf.block(k), tau, &mut a_p, &mut a_d);
        }
        (a_p, a_d)
    }

    /// Σ of the complementarity products after a step of length `a`.
    fn complementarity_after(&self, a: f64) -> f64 {
        let (uf, xf) = families(&self.u, &self.un, &self.x, &self.xn, &self.data);
        // One running sum, u blocks first: the order the iterates depend on.
        let mut sum = 0.0;
        for (k, d) in self.ud.iter().enumerate() {
            sum += d.complementarity_after(&uf.block(k), a);
        }
        for (k, d) in self.xd[1..].iter().enumerate() {
            sum += d.complementarity_after(&xf.block(k), a);
        }
        sum
    }

    /// Move primal, slack and dual variables by `a` along the current directions.
    fn apply_step(&mut self, a: f64) {
        let (uf, xf) = families(&self.u, &self.un, &self.x, &self.xn, &self.data);
        for (k, d) in self.ud.iter_mut().enumerate() {
            d.apply(&uf.block(k), a, a);
        }
        for (k, d) in self.xd[1..].iter_mut().enumerate() {
            d.apply(&xf.block(k), a, a);
        }
        for (u, un) in self.u.iter_mut().zip(&self.un) {
            *u += (un - *u) * a;
        }
        for (x, xn) in self.x.iter_mut().zip(&self.xn).skip(1) {
            *x += (xn - *x) * a;
        }
    }

    /// Largest violation of the box constraints by the current iterate.
    pub fn bound_violation(&self) -> f64 {
        let d = &self.data;
        let mut v: f64 = 0.0;
        for k in 0..N {
            for i in 0..NU {
                v = v
                    .max(d.u_lo[k][i] - self.u[k][i])
                    .max(self.u[k][i] - d.u_hi[k][i]);
            }
        }
        for k in 1..=N {
            for i in 0..NX {
                v = v
                    .max(d.x_lo[k][i] - self.x[k][i])
                    .max(self.x[k][i] - d.x_hi[k][i]);
            }
        }
        v
    }

    /// Solve from the current inputs as warm start. Never fails; see the status.
    pub fn solve(&mut self) -> QpStatus {
        self.rollout();
        self.init_duals();
        self.iterate()
    }

    /// Solve from the previous solution's inputs, slacks and duals (the structure of the
    /// problem must be the same: which bounds exist). For a sequence of similar problems,
    /// as in receding-horizon control, this needs far fewer iterations than [`Self::solve`].
    pub fn solve_warm(&mut self) -> QpStatus {
        self.rollout();
        let inf = self.settings.infinity;
        // Keep slacks and duals, only pushing them back inside a safe interior.
        fn refresh<const D: usize>(
            lo: &SVector<f64, D>,
            hi: &SVector<f64, D>,
            inf: f64,
            d: &mut BoxDuals<D>,
        ) {
            for i in 0..D {
                d.has_lo[i] = f64::from(u8::from(lo[i].abs() < inf));
                d.has_hi[i] = f64::from(u8::from(hi[i].abs() < inf));
                d.lo_s[i] = d.lo_s[i].max(1e-6);
                d.hi_s[i] = d.hi_s[i].max(1e-6);
                d.lo_l[i] = if d.has_lo[i] > 0.0 {
                    d.lo_l[i].max(1e-6)
                } else {
                    0.0
                };
                d.hi_l[i] = if d.has_hi[i] > 0.0 {
                    d.hi_l[i].max(1e-6)
                } else {
                    0.0
                };
            }
        }
        for k in 0..N {
            refresh(&self.data.u_lo[k], &self.data.u_hi[k], inf, &mut self.ud[k]);
        }
        for k in 1..=N {
            refresh(&self.data.x_lo[k], &self.data.x_hi[k], inf, &mut self.xd[k]);
        }
        self.iterate()
    }

    /// The interior-point loop from the current iterate.
    fn iterate(&mut self) -> QpStatus {
        let tau = self.settings.boundary_fraction;
        let mut last_step = f64::INFINITY;
        for it in 0..self.settings.max_iterations {
            let (mu, m) = self.mu();
            if m == 0 {
                // No inequalities: one Newton step is the exact LQ solution.
                self.set_targets(None);
                if !self.newton() {
                    return self.finish(QpStatus::NumericalError, it + 1);
                }
                self.x.copy_from_slice(&self.xn);
                self.u.copy_from_slice(&self.un);
                return self.finish(QpStatus::Converged, it + 1);
            }
            // Converged: complementarity, bounds, and stationarity (the last Newton step, which
            // would remove any stationarity residual, was negligible).
            if mu < self.settings.tolerance
                && self.bound_violation() < self.settings.tolerance
                && last_step < self.settings.tolerance.sqrt()
            {
                return self.finish(QpStatus::Converged, it);
            }
            // Mehrotra predictor: the affine-scaling step (targets 0) ...
            self.set_targets(None);
            if !self.newton() {
                return self.finish(QpStatus::NumericalError, it + 1);
            }
            let (a_p, a_d) = self.step_lengths(1.0);
            let mu_aff = self.complementarity_after(a_p.min(a_d)) / m as f64;
            // ... sets the centring σ = (μ_aff/μ)³, and the corrector aims at σμ − Δs Δλ.
            let sigma = (mu_aff / mu)
                .powi(3)
                .clamp(self.settings.centering * 1e-3, 1.0);
            self.set_targets(Some(sigma * mu));
            if !self.solve_rhs() {
                return self.finish(QpStatus::NumericalError, it + 1);
            }
            last_step = 0.0;
            for k in 0..N {
                last_step = last_step
                    .max((self.un[k] - self.u[k]).amax())
                    .max((self.xn[k + 1] - self.x[k + 1]).amax());
            }
            let (a_p, a_d) = self.step_lengths(tau);
            // One step length for primal and dual variables (more robust for QPs).
            let a = a_p.min(a_d);
            self.apply_step(a);
            if !(self.x.iter().all(finite) && self.u.iter().all(finite)) {
                return self.finish(QpStatus::NumericalError, it + 1);
            }
        }
        let (mu, _) = self.mu();
        let status = if mu < self.settings.tolerance
            && self.bound_violation() < self.settings.tolerance
            && last_step < self.settings.tolerance.sqrt()
        {
            QpStatus::Converged
        } else {
            QpStatus::MaxIterations
        };
        self.finish(status, self.settings.max_iterations)
    }

    fn finish(&mut self, status: QpStatus, iterations: usize) -> QpStatus {
        self.last_iterations = iterations;
        status
    }
}

#[cfg(test)]
mod tests;
