//! The stage Hessian of the Lagrangian (what the structure-exploiting solver factors per
//! stage): analytic for the quadratic terms, forward differences of analytic gradients for
//! the nonlinear ones.

use super::RaceProblem;
use super::costs::{CostGradient, CostHessian, Z_H, Z_LEN, Z_U};
use super::gates::GateRows;
use super::layout::{ETA, U};
use crate::full::ocp::{StageMultipliers, StagedNlp};
use crate::full::step::{step_vjp, step_vjp_with_midpoint};
use model::dynamics::{Input, StateVector};
use model::state::{NX, idx};
use nalgebra::DMatrix;

impl RaceProblem<'_> {
    /// The stage Hessian, exact up to forward differences (ε = 1e-6). The stage's quadratic
    /// terms (the regularisation, the waypoint ball, plug-in costs that supply their own
    /// Hessian) are added analytically; the rest are forward differences of the analytic
    /// gradient of its nonlinear terms alone: the dynamics and the half-way body rates
    /// through reverse mode, and the plug-in costs unless every one of them supplies its
    /// Hessian. The linear rows (bounds, gate planes and sides, the
    /// fixed ends) have none and are left out of the differences, which then need no stage
    /// evaluation at all; without differenced costs the position columns are skipped too,
    /// since RK4 on the full model does not depend on where the vehicle is.
    pub(super) fn stage_hessian(
        &self,
        k: usize,
        y: &[f64],
        m: &StageMultipliers<'_>,
        out: &mut DMatrix<f64>,
    ) -> bool {
        let d = self.dims(k);
        let rows = self.rows(k);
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
                for i in 0..NX {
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
                        (m.ineq[rows.mid_rates.start + 2 * a]
                            - m.ineq[rows.mid_rates.start + 2 * a + 1])
                            / sc[i]
                    } else {
                        0.0
                    }
                });
                let substeps = self.settings.substeps;
                let mut add = |(gx, gh, gu): (StateVector, f64, Input), sign: f64| {
                    for i in 0..NX {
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
        // The waypoint ball (‖p − c‖² − r²)/r², the gate's one row.
        if let Some(g) = self.gate_at[k]
            && let GateRows::Ball { radius, .. } = &self.spec.gates[g]
        {
            let z = m.ineq[rows.gate.start];
            for j in 0..3 {
                out[(idx::P + j, idx::P + j)] +=
                    2.0 * z * sc[idx::P + j] * sc[idx::P + j] / (radius * radius);
            }
        }
        if own {
            // z = [x, u, h] → y = [x̂, η, û]: scale both sides.
            let column = |z: usize| -> Option<(usize, f64)> {
                match z {
                    z if z < NX => Some((z, self.scale[z])),
                    Z_H => (d.nv > ETA).then_some((ETA, href)),
                    z => (d.nv > U).then(|| (U + z - Z_U, self.scale[U + z - Z_U])),
                }
            };
            for a in 0..Z_LEN {
                let Some((ya, sa)) = column(a) else { continue };
                for b in 0..Z_LEN {
                    let Some((yb, sb)) = column(b) else { continue };
                    out[(ya, yb)] += cost_hessian[(a, b)] * sa * sb;
                }
            }
        }
        true
    }
}
