//! Cholesky factorisation and solves for the QP's reduced Hessians H_k (NU × NU: 4 × 4 for
//! the quadrotor), with every loop bound a compile-time constant. nalgebra's `Cholesky`
//! solves through generic triangular routines on run-time-sized views; on 17 right-hand
//! sides per stage they took about 5% of a control tick (perf, `flightd bench controller`).

use nalgebra::SMatrix;

/// `H = L Lᵀ` of a symmetric positive definite `D × D` matrix.
#[derive(Clone, Copy, Debug)]
pub struct SmallCholesky<const D: usize> {
    /// The lower triangle of L (the upper part is zero).
    l: SMatrix<f64, D, D>,
    /// 1 / L_ii.
    inv_diag: [f64; D],
}

impl<const D: usize> SmallCholesky<D> {
    /// The factor of the identity (a placeholder before the first factorisation).
    pub fn identity() -> Self {
        SmallCholesky {
            l: SMatrix::identity(),
            inv_diag: [1.0; D],
        }
    }

    /// Factor `h` (its lower triangle is read). `None` unless every pivot is positive (a
    /// NaN pivot included).
    pub fn new(h: &SMatrix<f64, D, D>) -> Option<Self> {
        let mut l = SMatrix::<f64, D, D>::zeros();
        let mut inv_diag = [0.0; D];
        for j in 0..D {
            let mut pivot = h[(j, j)];
            for k in 0..j {
                pivot -= l[(j, k)] * l[(j, k)];
            }
            // A NaN pivot is rejected too.
            if pivot.is_nan() || pivot <= 0.0 {
                return None;
            }
            let ljj = pivot.sqrt();
            l[(j, j)] = ljj;
            inv_diag[j] = 1.0 / ljj;
            for i in j + 1..D {
                let mut v = h[(i, j)];
                for k in 0..j {
                    v -= l[(i, k)] * l[(j, k)];
                }
                l[(i, j)] = v * inv_diag[j];
            }
        }
        Some(SmallCholesky { l, inv_diag })
    }

    /// `H⁻¹ B`: forward then backward substitution, column by column.
    pub fn solve<const C: usize>(&self, b: &SMatrix<f64, D, C>) -> SMatrix<f64, D, C> {
        let mut x = *b;
        for c in 0..C {
            for i in 0..D {
                let mut v = x[(i, c)];
                for k in 0..i {
                    v -= self.l[(i, k)] * x[(k, c)];
                }
                x[(i, c)] = v * self.inv_diag[i];
            }
            for i in (0..D).rev() {
                let mut v = x[(i, c)];
                for k in i + 1..D {
                    v -= self.l[(k, i)] * x[(k, c)];
                }
                x[(i, c)] = v * self.inv_diag[i];
            }
        }
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Cholesky;

    fn spd(seed: u64) -> SMatrix<f64, 4, 4> {
        let mut state = seed;
        let m = SMatrix::<f64, 4, 4>::from_fn(|_, _| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        });
        m * m.transpose() + SMatrix::identity() * 0.1
    }

    #[test]
    fn solves_like_nalgebras_cholesky() {
        for seed in 0..20 {
            let h = spd(seed);
            let b =
                SMatrix::<f64, 4, 17>::from_fn(|i, j| (i as f64 - 1.5) * (j as f64 * 0.3).sin());
            let ours = SmallCholesky::new(&h).expect("positive definite").solve(&b);
            let theirs = Cholesky::new(h).expect("positive definite").solve(&b);
            assert!((ours - theirs).amax() < 1e-10, "seed {seed}");
            assert!((h * ours - b).amax() < 1e-10, "seed {seed}");
        }
    }

    #[test]
    fn rejects_indefinite_and_non_finite_matrices() {
        let mut h = spd(3);
        h[(2, 2)] = -5.0;
        assert!(SmallCholesky::new(&h).is_none());
        h[(2, 2)] = f64::NAN;
        assert!(SmallCholesky::new(&h).is_none());
    }
}
