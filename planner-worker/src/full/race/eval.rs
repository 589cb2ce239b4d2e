//! One stage's evaluation (paper eq. 53): the cost (the step, the regularisation, the
//! plug-in costs), the local equalities (initial state, gate plane, terminal state), the
//! link rows of the shooting (RK4 over the interval, η held per segment), and the
//! inequalities in the order of the stage's row layout.

use super::RaceProblem;
use super::costs::CostGradient;
use super::gates::GateRows;
use super::layout::{ETA, NV, Rows, U};
use crate::full::ocp::StageEval;
use crate::full::step::{stage_jacobian, step, step_with_jacobian};
use model::state::{NX, idx};
use nalgebra::Vector3;

/// Writes the inequality rows in order and checks that each block starts where the stage's
/// layout puts it.
struct RowWriter {
    next: usize,
}

impl RowWriter {
    fn block(&self, rows: Rows) {
        debug_assert_eq!(
            self.next, rows.start,
            "a block out of the stage layout's order"
        );
    }

    fn row(&mut self, out: &mut StageEval, value: f64, grads: &[(usize, f64)]) {
        out.ineq[self.next] = value;
        for &(c, d) in grads {
            out.ineq_jac[(self.next, c)] = d;
        }
        self.next += 1;
    }
}

impl RaceProblem<'_> {
    /// [`crate::full::ocp::StagedNlp::eval`], with or without the plug-in costs.
    pub(super) fn eval_stage(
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
        for i in 0..NX {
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
            for i in 0..NX {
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
                for i in 0..NX {
                    out.link[i] = next[i] - j.next[i] / sc[i];
                    out.link_jac_next[(i, i)] = 1.0;
                    for c in 0..NV {
                        let dc = if c == ETA { href } else { sc[c] };
                        out.link_jac[(i, c)] = -jac[(i, c)] * dc / sc[i];
                    }
                }
            } else {
                let f = step(&self.dynamics, &x, &u, h, self.settings.substeps);
                for i in 0..NX {
                    out.link[i] = next[i] - f[i] / sc[i];
                }
            }
            if out.link.len() > NX {
                out.link[NX] = next[ETA] - y[ETA];
                out.link_jac[(NX, ETA)] = -1.0;
                out.link_jac_next[(NX, ETA)] = 1.0;
            }
        }

        // Inequalities g ≤ 0, block by block in the order of the stage's row layout.
        let rows = self.rows(k);
        let mut ineq = RowWriter { next: 0 };
        let (fmin, fmax) = (v.thrust_min / v.thrust_max, 1.0);
        ineq.block(rows.thrust);
        if rows.thrust.len > 0 {
            for i in 0..4 {
                ineq.row(out, y[idx::F + i] - fmax, &[(idx::F + i, 1.0)]);
                ineq.row(out, fmin - y[idx::F + i], &[(idx::F + i, -1.0)]);
            }
        }
        ineq.block(rows.rates);
        if rows.rates.len > 0 {
            for j in 0..3 {
                let wmax = v.body_rate_max[j] * (1.0 - self.settings.rate_margin) / sc[idx::W + j];
                ineq.row(out, y[idx::W + j] - wmax, &[(idx::W + j, 1.0)]);
                ineq.row(out, -wmax - y[idx::W + j], &[(idx::W + j, -1.0)]);
            }
        }
        if k < n {
            ineq.block(rows.thrust_rates);
            for i in 0..4 {
                ineq.row(out, y[U + i] - 1.0, &[(U + i, 1.0)]);
                ineq.row(out, -1.0 - y[U + i], &[(U + i, -1.0)]);
            }
            ineq.block(rows.time_step);
            ineq.row(out, y[ETA] - self.settings.eta_max, &[(ETA, 1.0)]);
            ineq.row(out, self.settings.eta_min - y[ETA], &[(ETA, -1.0)]);
            // The body rates half-way through the interval (one RK4 step of h/2 from the
            // node): with a tiny yaw inertia ω_z swings past the node values by more than
            // any sensible margin (cpc_19wp: 3.5% of its 3 rad/s).
            let href = self.h_ref[self.segment_of[k]];
            ineq.block(rows.mid_rates);
            if derivatives {
                let j = step_with_jacobian(&self.dynamics, &x, &u, 0.5 * h, 1);
                for a in 0..3 {
                    let wmax =
                        v.body_rate_max[a] * (1.0 - self.settings.rate_margin) / sc[idx::W + a];
                    let w = j.next[idx::W + a] / sc[idx::W + a];
                    let mut grads = [(0, 0.0); NV];
                    for (c, g) in grads.iter_mut().enumerate() {
                        let d = if c < NX {
                            j.dx[(idx::W + a, c)] * sc[c]
                        } else if c == ETA {
                            0.5 * j.dh[idx::W + a] * href
                        } else {
                            j.du[(idx::W + a, c - U)] * sc[c]
                        };
                        *g = (c, d / sc[idx::W + a]);
                    }
                    ineq.row(out, w - wmax, &grads);
                    let neg: Vec<(usize, f64)> = grads.iter().map(|&(c, d)| (c, -d)).collect();
                    ineq.row(out, -wmax - w, &neg);
                }
            } else {
                let mid = step(&self.dynamics, &x, &u, 0.5 * h, 1);
                for a in 0..3 {
                    let wmax =
                        v.body_rate_max[a] * (1.0 - self.settings.rate_margin) / sc[idx::W + a];
                    let w = mid[idx::W + a] / sc[idx::W + a];
                    ineq.row(out, w - wmax, &[]);
                    ineq.row(out, -wmax - w, &[]);
                }
            }
        }
        ineq.block(rows.height);
        if self.height_row(k) {
            ineq.row(
                out,
                self.height_floor() - p.z,
                &[(idx::P + 2, -sc[idx::P + 2])],
            );
        }
        ineq.block(rows.gate);
        if let Some(g) = self.gate_at[k] {
            match &self.spec.gates[g] {
                GateRows::Halfspaces { sides, .. } => {
                    for (a, b) in sides {
                        let grads: Vec<(usize, f64)> = (0..3)
                            .map(|j| (idx::P + j, a[j] * sc[idx::P + j]))
                            .collect();
                        ineq.row(out, a.dot(&p) - b, &grads);
                    }
                }
                GateRows::Ball { center, radius } => {
                    // (‖p − c‖² − r²) / r²: of order one for any tolerance.
                    let d = p - center;
                    let r2 = radius * radius;
                    let grads: Vec<(usize, f64)> = (0..3)
                        .map(|j| (idx::P + j, 2.0 * d[j] * sc[idx::P + j] / r2))
                        .collect();
                    ineq.row(out, d.norm_squared() / r2 - 1.0, &grads);
                }
            }
        }
        debug_assert_eq!(ineq.next, rows.total(), "the rows follow the stage layout");
    }
}
