//! Partitioned quasi-Newton Hessian: one damped BFGS matrix per stage for the stage's part
//! of the Lagrangian, ∇²_{y_k}(cost_k + λ_kᵀ(c_k, l_k) + z_kᵀ g_k) (Bock & Plitt 1984: the
//! Lagrangian of a multiple-shooting problem is separable by stages, as the link rows are
//! linear in the next stage's variables). Powell's damping keeps every block positive
//! definite, so the KKT matrix stays quasi-definite without inertia correction.

use nalgebra::{DMatrix, DVector};

#[derive(Clone, Debug)]
pub struct StageBfgs {
    pub b: DMatrix<f64>,
    /// Whether the first update should rescale the initial guess (Shanno–Phua).
    fresh: bool,
    init: f64,
}

impl StageBfgs {
    pub fn new(n: usize, init: f64) -> StageBfgs {
        StageBfgs {
            b: DMatrix::identity(n, n) * init,
            fresh: true,
            init,
        }
    }

    /// Forget the curvature learnt so far.
    pub fn reset(&mut self) {
        let n = self.b.nrows();
        self.b = DMatrix::identity(n, n) * self.init;
        self.fresh = true;
    }

    /// Update with the step `s` and the change `r` of the stage Lagrangian's gradient.
    pub fn update(&mut self, s: &DVector<f64>, r: &DVector<f64>) {
        let ss = s.norm_squared();
        if !(ss > 1e-24) || !r.iter().all(|v| v.is_finite()) {
            return;
        }
        let sr = s.dot(r);
        if self.fresh && sr > 0.0 {
            // Scale the guess to the curvature along the first step.
            let scale = (r.norm_squared() / sr).clamp(1e-6, 1e6);
            let n = self.b.nrows();
            self.b = DMatrix::identity(n, n) * scale;
        }
        self.fresh = false;
        let bs = &self.b * s;
        let sbs = s.dot(&bs);
        if !(sbs > 0.0) {
            return;
        }
        // Powell: blend r with Bs so that sᵀr ≥ 0.2 sᵀBs.
        let r = if sr >= 0.2 * sbs {
            r.clone()
        } else {
            let theta = 0.8 * sbs / (sbs - sr);
            r * theta + &bs * (1.0 - theta)
        };
        let sr = s.dot(&r);
        self.b += &r * r.transpose() / sr - &bs * bs.transpose() / sbs;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn updates_learn_a_quadratics_curvature_and_stay_positive_definite() {
        let a = DMatrix::from_row_slice(3, 3, &[4.0, 1.0, 0.0, 1.0, 3.0, 0.5, 0.0, 0.5, 2.0]);
        let mut q = StageBfgs::new(3, 1.0);
        let dirs = [
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 1.0],
        ];
        for _ in 0..4 {
            for d in dirs {
                let s = DVector::from_row_slice(&d);
                q.update(&s, &(&a * &s));
            }
        }
        // The secant condition of the last update, and a matrix near A.
        let s = DVector::from_row_slice(&dirs[4]);
        assert!((&q.b * &s - &a * &s).amax() < 1e-9);
        assert!((&q.b - &a).amax() < 0.5, "{}", q.b);
        // Negative curvature is damped, not taken.
        let s = DVector::from_row_slice(&[1.0, 0.0, 0.0]);
        q.update(&s, &(-&s));
        assert!(q.b.clone().cholesky().is_some());
    }
}
