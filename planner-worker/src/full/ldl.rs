//! Symmetric banded LDLᵀ without pivoting, for the stage-ordered KKT system of the
//! multiple-shooting problem (primal blocks of stage k, then the multipliers of the rows
//! that link stage k to k + 1, then stage k + 1, ...).
//!
//! The KKT matrix `[H + δ_w I, Jᵀ; J, −δ_c I]` with `H + δ_w I` positive definite is
//! quasi-definite (Vanderbei 1995): it has an LDLᵀ factorisation for every symmetric
//! ordering, with exactly as many negative pivots as there are constraint rows. The stage
//! order eliminates each stage's primal block before the multipliers that couple it to the
//! next stage, which is the order a Riccati recursion eliminates in: the pivots stay away
//! from the tiny `−δ_c` and the fill stays inside the band. Cost O(n b²) for bandwidth b,
//! linear in the number of stages.

// Index loops over rows and band columns read clearer than iterator chains here.
#![allow(clippy::needless_range_loop)]

#[derive(Clone, Debug)]
pub struct BandedLdl {
    n: usize,
    /// Lower bandwidth: entries (i, j) with i − b ≤ j ≤ i are stored.
    b: usize,
    /// Row-major: row i holds columns i − b ..= i at `i * (b + 1) + (j + b − i)`.
    data: Vec<f64>,
    /// Pivots after `factor`.
    d: Vec<f64>,
    /// Scratch: L_ik d_k of the row being computed.
    w: Vec<f64>,
}

/// Σ a_i b_i with four accumulators (the factorisation's inner loop; lets the compiler
/// vectorise it).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f64; 4];
    let chunks = n / 4;
    for c in 0..chunks {
        for l in 0..4 {
            acc[l] += a[4 * c + l] * b[4 * c + l];
        }
    }
    let mut s = (acc[0] + acc[1]) + (acc[2] + acc[3]);
    for i in 4 * chunks..n {
        s += a[i] * b[i];
    }
    s
}

/// What a factorisation found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Inertia {
    pub positive: usize,
    pub negative: usize,
    pub zero: usize,
}

impl BandedLdl {
    pub fn new(n: usize, b: usize) -> BandedLdl {
        BandedLdl {
            n,
            b,
            data: vec![0.0; n * (b + 1)],
            d: vec![0.0; n],
            w: vec![0.0; b + 1],
        }
    }

    pub fn clear(&mut self) {
        self.data.fill(0.0);
    }

    fn at(&self, i: usize, j: usize) -> usize {
        debug_assert!(j <= i && i - j <= self.b, "({i}, {j}) outside the band");
        i * (self.b + 1) + (j + self.b - i)
    }

    /// Add `v` to the symmetric entry (i, j) (either triangle).
    pub fn add(&mut self, i: usize, j: usize, v: f64) {
        let (i, j) = if i >= j { (i, j) } else { (j, i) };
        let k = self.at(i, j);
        self.data[k] += v;
    }

    pub fn get(&self, i: usize, j: usize) -> f64 {
        let (i, j) = if i >= j { (i, j) } else { (j, i) };
        if i - j > self.b {
            return 0.0;
        }
        self.data[self.at(i, j)]
    }

    /// Factor in place; the inertia counts pivots by sign (|d| ≤ `zero_tol` counts as zero).
    pub fn factor(&mut self, zero_tol: f64) -> Inertia {
        let (n, b) = (self.n, self.b);
        let width = b + 1;
        for i in 0..n {
            let lo = i.saturating_sub(b);
            let row_i = i * width;
            // L_ij for j < i, left to right: L_ij d_j = A_ij − Σ_{k<j} L_ik d_k L_jk.
            for j in lo..i {
                let row_j = j * width;
                let klo = lo.max(j.saturating_sub(b));
                let s = self.data[row_i + (j + b - i)]
                    - dot(
                        &self.w[klo - lo..j - lo],
                        &self.data[row_j + (klo + b - j)..row_j + b],
                    );
                self.w[j - lo] = s;
                self.data[row_i + (j + b - i)] = s / self.d[j];
            }
            let mut dii = self.data[row_i + b];
            for j in lo..i {
                dii -= self.w[j - lo] * self.data[row_i + (j + b - i)];
            }
            self.d[i] = dii;
            self.data[row_i + b] = 1.0;
        }
        let mut inertia = Inertia {
            positive: 0,
            negative: 0,
            zero: 0,
        };
        for &d in &self.d {
            if !d.is_finite() || d.abs() <= zero_tol {
                inertia.zero += 1;
            } else if d > 0.0 {
                inertia.positive += 1;
            } else {
                inertia.negative += 1;
            }
        }
        inertia
    }

    /// Overwrite with another matrix of the same shape (before `factor`).
    pub fn copy_from(&mut self, other: &BandedLdl) {
        assert!(self.n == other.n && self.b == other.b, "shapes differ");
        self.data.copy_from_slice(&other.data);
    }

    /// `out = A x` of the (unfactored) symmetric matrix.
    pub fn symmetric_matvec(&self, x: &[f64], out: &mut [f64]) {
        let (n, b) = (self.n, self.b);
        let width = b + 1;
        out[..n].fill(0.0);
        for i in 0..n {
            let lo = i.saturating_sub(b);
            let row = &self.data[i * width..(i + 1) * width];
            let mut s = row[b] * x[i];
            for j in lo..i {
                let a = row[j + b - i];
                s += a * x[j];
                out[j] += a * x[i];
            }
            out[i] += s;
        }
    }

    /// Solve `A x = rhs` in place with the factors.
    pub fn solve(&self, x: &mut [f64]) {
        let (n, b) = (self.n, self.b);
        let width = b + 1;
        for i in 0..n {
            let lo = i.saturating_sub(b);
            let mut s = x[i];
            for j in lo..i {
                s -= self.data[i * width + (j + b - i)] * x[j];
            }
            x[i] = s;
        }
        for i in 0..n {
            x[i] /= self.d[i];
        }
        for i in (0..n).rev() {
            let hi = (i + b).min(n - 1);
            let mut s = x[i];
            for j in i + 1..=hi {
                s -= self.data[j * width + (i + b - j)] * x[j];
            }
            x[i] = s;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::rng::Rng;
    use nalgebra::{DMatrix, DVector};

    /// A random quasi-definite banded KKT-like matrix: n primal, m dual, interleaved.
    fn random_kkt(rng: &mut Rng, n: usize, b: usize) -> (DMatrix<f64>, usize) {
        let mut a = DMatrix::<f64>::zeros(n, n);
        let mut negatives = 0;
        for i in 0..n {
            let dual = i % 5 == 4;
            if dual {
                negatives += 1;
                a[(i, i)] = -1e-6;
            } else {
                a[(i, i)] = 2.0 + rng.uniform();
            }
            for j in i.saturating_sub(b)..i {
                let dual_j = j % 5 == 4;
                if dual && dual_j {
                    continue;
                }
                let v = rng.uniform() - 0.5;
                a[(i, j)] = v;
                a[(j, i)] = v;
            }
        }
        // Make the primal block dominant so it is positive definite.
        for i in 0..n {
            if i % 5 != 4 {
                let row: f64 = (0..n)
                    .filter(|&j| j != i && j % 5 != 4)
                    .map(|j| a[(i, j)].abs())
                    .sum();
                a[(i, i)] += row;
            }
        }
        (a, negatives)
    }

    #[test]
    fn banded_solve_matches_a_dense_solve_and_counts_the_inertia() {
        let mut rng = Rng::new(3);
        for &(n, b) in &[(7, 2), (30, 6), (61, 9)] {
            let (a, negatives) = random_kkt(&mut rng, n, b);
            let mut ldl = BandedLdl::new(n, b);
            for i in 0..n {
                for j in i.saturating_sub(b)..=i {
                    ldl.add(i, j, a[(i, j)]);
                }
            }
            let inertia = ldl.factor(1e-14);
            assert_eq!(inertia.negative, negatives);
            assert_eq!(inertia.positive, n - negatives);
            let rhs = DVector::from_fn(n, |i, _| (i as f64 * 0.37).sin());
            let dense = a.clone().lu().solve(&rhs).unwrap();
            let mut x: Vec<f64> = rhs.iter().copied().collect();
            ldl.solve(&mut x);
            let err = (DVector::from_vec(x) - dense).amax();
            assert!(err < 1e-8, "n {n} b {b}: error {err}");
        }
    }
}
