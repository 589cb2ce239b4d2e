//! The primal-dual Newton system of one interior-point iteration, ordered by stages and
//! solved by an envelope LDLᵀ (paper eq. 53's structure; cost linear in the stage count).
//!
//! With the inequalities condensed (Σ = S⁻¹Z folded into the stage blocks), the system is
//!
//! ```text
//! [ H + δ_w I   Jᵀ     ] [Δy]   [r_y]
//! [ J          −δ_c I  ] [Δλ] = [r_λ]
//! ```
//!
//! The unknowns are ordered block by block as `y_k, λ(local_k), λ(link_{k−1})`: a link row
//! (x_{k+1} − F(y_k) = 0) is eliminated only after both stages it joins, so its pivot is
//! the negative definite `−(J_k H_k⁻¹ J_kᵀ + H_{k+1}⁻¹)` even where the initial state or a
//! gate pins stage k down — ordering it right after y_k would leave pivots of size δ_c.
//! The small regularisations keep the matrix quasi-definite (an LDLᵀ exists without
//! pivoting); iterative refinement against the unregularised matrix removes their bias.

use super::ldl::{EnvelopeLdl, Inertia};
use super::ocp::{StageDims, StageEval};
use nalgebra::DMatrix;

/// Where each stage's unknowns sit in the ordered system.
#[derive(Clone, Debug)]
pub struct KktLayout {
    pub dims: Vec<StageDims>,
    /// Offset of y_k.
    pub y: Vec<usize>,
    /// Offset of stage k's local multipliers.
    pub local: Vec<usize>,
    /// Offset of stage k's link multipliers (they sit in block k + 1).
    pub link: Vec<usize>,
    pub n: usize,
    /// First structurally non-zero column of each row of the lower triangle (the
    /// factorisation's envelope): a stage's primal and local rows start at its own y_k, the
    /// link rows of stage k at y_k too (they see both stages they join).
    pub first: Vec<usize>,
    /// Number of equality rows (the negative pivots a correct factorisation has).
    pub rows: usize,
}

impl KktLayout {
    pub fn new(dims: &[StageDims]) -> KktLayout {
        let k_n = dims.len();
        let (mut y, mut local, mut link) = (vec![0; k_n], vec![0; k_n], vec![0; k_n]);
        let mut at = 0;
        let mut rows = 0;
        for k in 0..k_n {
            y[k] = at;
            at += dims[k].nv;
            local[k] = at;
            at += dims[k].local;
            rows += dims[k].local + dims[k].link;
            if k > 0 {
                link[k - 1] = at;
                at += dims[k - 1].link;
            }
        }
        // The last stage's link rows (none in a well-formed problem) would go at the end.
        link[k_n - 1] = at;
        at += dims[k_n - 1].link;
        let mut first = vec![0; at];
        for k in 0..k_n {
            let rows = (y[k]..local[k] + dims[k].local).chain(link[k]..link[k] + dims[k].link);
            for i in rows {
                first[i] = y[k];
            }
        }
        KktLayout {
            dims: dims.to_vec(),
            y,
            local,
            link,
            n: at,
            first,
            rows,
        }
    }
}

/// The assembled system, its factors and the regularisation it was factored with.
pub struct Kkt {
    pub layout: KktLayout,
    /// The unregularised matrix (for refinement residuals).
    matrix: EnvelopeLdl,
    factors: EnvelopeLdl,
    pub delta_w: f64,
    pub delta_c: f64,
    scratch: Vec<f64>,
}

impl Kkt {
    pub fn new(layout: KktLayout) -> Kkt {
        let n = layout.n;
        Kkt {
            matrix: EnvelopeLdl::new(layout.first.clone()),
            factors: EnvelopeLdl::new(layout.first.clone()),
            layout,
            delta_w: 0.0,
            delta_c: 0.0,
            scratch: vec![0.0; n],
        }
    }

    /// Write the unregularised matrix from the stage blocks `h[k]` (nv × nv, symmetric,
    /// inequalities already condensed) and the Jacobians in `evals`.
    pub fn assemble(&mut self, h: &[DMatrix<f64>], evals: &[StageEval]) {
        let l = &self.layout;
        let m = &mut self.matrix;
        m.clear();
        for k in 0..l.dims.len() {
            let d = l.dims[k];
            let (oy, ol, ok) = (l.y[k], l.local[k], l.link[k]);
            for j in 0..d.nv {
                for i in j..d.nv {
                    m.add(oy + i, oy + j, h[k][(i, j)]);
                }
            }
            let e = &evals[k];
            for r in 0..d.local {
                for j in 0..d.nv {
                    let v = e.local_jac[(r, j)];
                    if v != 0.0 {
                        m.add(ol + r, oy + j, v);
                    }
                }
            }
            if d.link > 0 {
                let oy_next = l.y[k + 1];
                let nv_next = l.dims[k + 1].nv;
                for r in 0..d.link {
                    for j in 0..d.nv {
                        let v = e.link_jac[(r, j)];
                        if v != 0.0 {
                            m.add(ok + r, oy + j, v);
                        }
                    }
                    for j in 0..nv_next {
                        let v = e.link_jac_next[(r, j)];
                        if v != 0.0 {
                            m.add(ok + r, oy_next + j, v);
                        }
                    }
                }
            }
        }
    }

    /// Factor `matrix + diag(δ_w on y, −δ_c on λ)`; the inertia it found.
    pub fn factor(&mut self, delta_w: f64, delta_c: f64) -> Inertia {
        self.delta_w = delta_w;
        self.delta_c = delta_c;
        self.factors.copy_from(&self.matrix);
        let l = &self.layout;
        for k in 0..l.dims.len() {
            let d = l.dims[k];
            for i in 0..d.nv {
                self.factors.add(l.y[k] + i, l.y[k] + i, delta_w);
            }
            for r in 0..d.local {
                self.factors.add(l.local[k] + r, l.local[k] + r, -delta_c);
            }
            for r in 0..d.link {
                self.factors.add(l.link[k] + r, l.link[k] + r, -delta_c);
            }
        }
        self.factors.factor(1e-300)
    }

    /// Does the inertia say H is positive definite on J's null space and J has full rank?
    pub fn inertia_is_correct(&self, inertia: Inertia) -> bool {
        inertia.zero == 0 && inertia.negative == self.layout.rows
    }

    /// Solve in place with `refinements` steps of iterative refinement against the
    /// unregularised matrix (δ_w stays: it is part of the step the solver chose).
    pub fn solve(&mut self, x: &mut [f64], refinements: usize) {
        let rhs = x.to_vec();
        self.factors.solve(x);
        for _ in 0..refinements {
            // r = rhs − (M + δ_w I_y) x
            self.matrix.symmetric_matvec(x, &mut self.scratch);
            let l = &self.layout;
            for k in 0..l.dims.len() {
                for i in 0..l.dims[k].nv {
                    self.scratch[l.y[k] + i] += self.delta_w * x[l.y[k] + i];
                }
            }
            let mut worst: f64 = 0.0;
            for i in 0..x.len() {
                self.scratch[i] = rhs[i] - self.scratch[i];
                worst = worst.max(self.scratch[i].abs());
            }
            if worst < 1e-14 {
                break;
            }
            let mut corr = std::mem::take(&mut self.scratch);
            self.factors.solve(&mut corr);
            for i in 0..x.len() {
                x[i] += corr[i];
            }
            self.scratch = corr;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DVector;

    /// A small random staged system, solved through the layout and densely.
    #[test]
    fn the_staged_solve_matches_a_dense_solve() {
        let mut rng = model::rng::Rng::new(7);
        let dims = vec![
            StageDims {
                nv: 4,
                local: 2,
                link: 3,
                ineq: 0,
            },
            StageDims {
                nv: 4,
                local: 1,
                link: 3,
                ineq: 0,
            },
            StageDims {
                nv: 4,
                local: 0,
                link: 3,
                ineq: 0,
            },
            StageDims {
                nv: 3,
                local: 2,
                link: 0,
                ineq: 0,
            },
        ];
        let layout = KktLayout::new(&dims);
        let mut h = Vec::new();
        let mut evals = Vec::new();
        for k in 0..dims.len() {
            let d = dims[k];
            let a = DMatrix::from_fn(d.nv, d.nv, |_, _| rng.uniform() * 2.0 - 1.0);
            h.push(&a * a.transpose() + DMatrix::identity(d.nv, d.nv) * 0.5);
            let next = if k + 1 < dims.len() {
                dims[k + 1].nv
            } else {
                0
            };
            let mut e = StageEval::new(d, next);
            e.local_jac = DMatrix::from_fn(d.local, d.nv, |_, _| rng.uniform() * 2.0 - 1.0);
            e.link_jac = DMatrix::from_fn(d.link, d.nv, |_, _| rng.uniform() * 2.0 - 1.0);
            e.link_jac_next = DMatrix::from_fn(d.link, next, |i, j| f64::from(u8::from(i == j)));
            evals.push(e);
        }
        let mut kkt = Kkt::new(layout.clone());
        kkt.assemble(&h, &evals);
        let inertia = kkt.factor(0.0, 0.0);
        assert!(kkt.inertia_is_correct(inertia), "{inertia:?}");
        // Dense matrix from the same pieces.
        let n = layout.n;
        let mut dense = DMatrix::zeros(n, n);
        for i in 0..n {
            for j in 0..n {
                dense[(i, j)] = kkt.matrix.get(i, j);
            }
        }
        let rhs = DVector::from_fn(n, |_, _| rng.uniform() * 2.0 - 1.0);
        let want = dense.clone().lu().solve(&rhs).expect("nonsingular");
        let mut got = rhs.as_slice().to_vec();
        kkt.solve(&mut got, 1);
        for i in 0..n {
            assert!(
                (got[i] - want[i]).abs() < 1e-9,
                "{i}: {} vs {}",
                got[i],
                want[i]
            );
        }
        // Every entry placed by the layout is inside the envelope: the dense matrix has the
        // blocks where the layout says (a link row sees both of its stages).
        assert!(dense[(layout.link[0], layout.y[1])].abs() > 0.0);
        assert!(dense[(layout.link[0], layout.y[0])].abs() > 0.0);
    }
}
