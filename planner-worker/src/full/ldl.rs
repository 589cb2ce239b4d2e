//! Symmetric LDLᵀ without pivoting in envelope (skyline) storage, for the stage-ordered KKT
//! system of the multiple-shooting problem (primal blocks of stage k, then the multipliers
//! of the rows that link stage k to k + 1, then stage k + 1, ...).
//!
//! The KKT matrix `[H + δ_w I, Jᵀ; J, −δ_c I]` with `H + δ_w I` positive definite is
//! quasi-definite (Vanderbei 1995): it has an LDLᵀ factorisation for every symmetric
//! ordering, with exactly as many negative pivots as there are constraint rows. The stage
//! order eliminates each stage's primal block before the multipliers that couple it to the
//! next stage, which is the order a Riccati recursion eliminates in.
//!
//! Row i stores columns `first[i] ..= i`, from its first structural non-zero on: the fill of
//! an LDLᵀ without pivoting stays inside that envelope (Jennings 1966). In the stage order
//! only the link multipliers reach back a whole stage; a primal row starts at its own stage,
//! so the envelope holds about half of what a uniform band of the widest row would, and
//! the factorisation costs Σ_i (i − first[i])², linear in the number of stages.

// Index loops over rows and envelope columns read clearer than iterator chains here.
#![allow(clippy::needless_range_loop)]

#[derive(Clone, Debug)]
pub struct EnvelopeLdl {
    /// First stored column of each row (≤ the row).
    first: Vec<usize>,
    /// Where row i's columns `first[i] ..= i` start in `data`.
    start: Vec<usize>,
    data: Vec<f64>,
    /// Pivots after `factor`.
    d: Vec<f64>,
    /// Scratch: L_ik d_k of the row being computed.
    w: Vec<f64>,
}

/// Σ a_i b_i with four accumulators (the factorisation's inner loop): exact chunks, so the
/// compiler drops the bounds checks and vectorises it.
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (a[..n].chunks_exact(4), b[..n].chunks_exact(4));
    let (tail_a, tail_b) = (a.remainder(), b.remainder());
    let mut acc = [0.0f64; 4];
    for (x, y) in a.zip(b) {
        for l in 0..4 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s = (acc[0] + acc[1]) + (acc[2] + acc[3]);
    for (x, y) in tail_a.iter().zip(tail_b) {
        s += x * y;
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

impl EnvelopeLdl {
    /// A zero matrix whose row i may hold columns `first[i] ..= i` (and, by symmetry, the
    /// column above). Panics if some `first[i] > i`: the envelope is the caller's layout.
    pub fn new(first: Vec<usize>) -> EnvelopeLdl {
        let mut start = Vec::with_capacity(first.len());
        let mut at = 0;
        let mut widest = 0;
        for (i, &f) in first.iter().enumerate() {
            assert!(f <= i, "row {i} cannot start at column {f}");
            start.push(at);
            at += i - f + 1;
            widest = widest.max(i - f + 1);
        }
        EnvelopeLdl {
            d: vec![0.0; first.len()],
            first,
            start,
            data: vec![0.0; at],
            w: vec![0.0; widest],
        }
    }

    /// The uniform band of lower bandwidth `b` as an envelope.
    pub fn banded(n: usize, b: usize) -> EnvelopeLdl {
        EnvelopeLdl::new((0..n).map(|i| i.saturating_sub(b)).collect())
    }

    pub fn clear(&mut self) {
        self.data.fill(0.0);
    }

    /// Stored entries (the envelope's size).
    pub fn stored(&self) -> usize {
        self.data.len()
    }

    /// Add `v` to the symmetric entry (i, j) (either triangle). Panics outside the
    /// envelope: a layout that places an entry there is a bug.
    pub fn add(&mut self, i: usize, j: usize, v: f64) {
        let (i, j) = if i >= j { (i, j) } else { (j, i) };
        assert!(j >= self.first[i], "({i}, {j}) outside the envelope");
        self.data[self.start[i] + j - self.first[i]] += v;
    }

    pub fn get(&self, i: usize, j: usize) -> f64 {
        let (i, j) = if i >= j { (i, j) } else { (j, i) };
        if j < self.first[i] {
            return 0.0;
        }
        self.data[self.start[i] + j - self.first[i]]
    }

    /// Factor in place; the inertia counts pivots by sign (|d| ≤ `zero_tol` counts as zero).
    pub fn factor(&mut self, zero_tol: f64) -> Inertia {
        for i in 0..self.first.len() {
            let (lo, row_i) = (self.first[i], self.start[i]);
            // The rows above i are stored before it: read them while row i is written.
            let (above, rest) = self.data.split_at_mut(row_i);
            let row = &mut rest[..=i - lo];
            let w = &mut self.w[..i - lo];
            // L_ij for j < i, left to right: L_ij d_j = A_ij − Σ_{k<j} L_ik d_k L_jk. The
            // row's columns j, their rows' starts and pivots, zipped: no index checks per j.
            let columns = self.first[lo..i]
                .iter()
                .zip(&self.start[lo..i])
                .zip(&self.d[lo..i]);
            for (c, ((&lo_j, &row_j), &d_j)) in columns.enumerate() {
                let j = lo + c;
                let klo = lo.max(lo_j);
                let s = row[c]
                    - dot(
                        &w[klo - lo..c],
                        &above[row_j + klo - lo_j..row_j + j - lo_j],
                    );
                w[c] = s;
                row[c] = s / d_j;
            }
            let (l_i, diagonal) = row.split_at_mut(i - lo);
            let mut dii = diagonal[0];
            for (w_j, l_ij) in w.iter().zip(l_i.iter()) {
                dii -= w_j * l_ij;
            }
            self.d[i] = dii;
            diagonal[0] = 1.0;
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

    /// Overwrite with another matrix of the same envelope (before `factor`).
    pub fn copy_from(&mut self, other: &EnvelopeLdl) {
        assert!(self.first == other.first, "envelopes differ");
        self.data.copy_from_slice(&other.data);
    }

    /// `out = A x` of the (unfactored) symmetric matrix.
    pub fn symmetric_matvec(&self, x: &[f64], out: &mut [f64]) {
        let n = self.first.len();
        out[..n].fill(0.0);
        for i in 0..n {
            let lo = self.first[i];
            let row = &self.data[self.start[i]..=self.start[i] + i - lo];
            let mut s = row[i - lo] * x[i];
            for j in lo..i {
                let a = row[j - lo];
                s += a * x[j];
                out[j] += a * x[i];
            }
            out[i] += s;
        }
    }

    /// Solve `A x = rhs` in place with the factors.
    pub fn solve(&self, x: &mut [f64]) {
        let n = self.first.len();
        // L y = rhs, row by row.
        for i in 0..n {
            let lo = self.first[i];
            let row = &self.data[self.start[i]..self.start[i] + i - lo];
            x[i] -= dot(row, &x[lo..i]);
        }
        for i in 0..n {
            x[i] /= self.d[i];
        }
        // Lᵀ x = y: x_i is final once every later row has been subtracted; scatter it.
        for i in (0..n).rev() {
            let lo = self.first[i];
            let xi = x[i];
            let row = &self.data[self.start[i]..self.start[i] + i - lo];
            for (xj, l) in x[lo..i].iter_mut().zip(row) {
                *xj -= l * xi;
            }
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
            let mut ldl = EnvelopeLdl::banded(n, b);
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

    /// A ragged envelope (rows starting anywhere up to 9 columns back, not monotone) with
    /// primal and dual rows, diagonally dominant so that it is quasi-definite.
    #[test]
    fn an_envelope_solve_matches_a_dense_solve_and_counts_the_inertia() {
        let mut rng = Rng::new(11);
        let n = 60;
        let dual = |i: usize| i % 4 == 3;
        let first: Vec<usize> = (0..n)
            .map(|i| i - ((rng.uniform() * 10.0) as usize).min(i))
            .collect();
        let mut a = DMatrix::<f64>::zeros(n, n);
        for i in 0..n {
            for j in first[i]..i {
                if !(dual(i) && dual(j)) {
                    let v = rng.uniform() - 0.5;
                    a[(i, j)] = v;
                    a[(j, i)] = v;
                }
            }
        }
        for i in 0..n {
            let off: f64 = (0..n).filter(|&j| j != i).map(|j| a[(i, j)].abs()).sum();
            a[(i, i)] = if dual(i) { -(off + 0.5) } else { off + 0.5 };
        }
        let mut ldl = EnvelopeLdl::new(first.clone());
        for i in 0..n {
            for j in first[i]..=i {
                ldl.add(i, j, a[(i, j)]);
            }
        }
        assert_eq!(ldl.get(5, n - 1), a[(5, n - 1)]);
        let rhs = DVector::from_fn(n, |i, _| (i as f64 * 0.61).cos());
        let mut product = vec![0.0; n];
        ldl.symmetric_matvec(rhs.as_slice(), &mut product);
        assert!((DVector::from_vec(product) - &a * &rhs).amax() < 1e-12);
        let inertia = ldl.factor(1e-14);
        let negatives = (0..n).filter(|&i| dual(i)).count();
        assert_eq!(
            (inertia.negative, inertia.positive),
            (negatives, n - negatives)
        );
        let dense = a.clone().lu().solve(&rhs).unwrap();
        let mut x: Vec<f64> = rhs.iter().copied().collect();
        ldl.solve(&mut x);
        assert!((DVector::from_vec(x) - dense).amax() < 1e-10);
    }

    #[test]
    #[should_panic(expected = "outside the envelope")]
    fn an_entry_outside_the_envelope_is_a_bug_not_a_silent_write() {
        EnvelopeLdl::new(vec![0, 1, 1]).add(1, 0, 1.0);
    }
}
