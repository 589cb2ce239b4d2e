//! Banded LU without pivoting, for the MINCO coefficient system (MINCO's row order puts a
//! non-zero on every diagonal: Wang et al., T-RO 2022). Solves `A x = b` and `Aᵀ x = b`
//! in O(n · p · q) for lower / upper bandwidths p, q.

// Index loops mirror the equations (rows, columns, coefficient orders) and read clearer.
#![allow(clippy::needless_range_loop)]

#[derive(Clone, Debug)]
pub struct Banded {
    n: usize,
    lower: usize,
    upper: usize,
    /// Row-major band storage: element (i, j) at `i * width + (j + lower - i)`.
    data: Vec<f64>,
}

impl Banded {
    pub fn new(n: usize, lower: usize, upper: usize) -> Banded {
        Banded {
            n,
            lower,
            upper,
            data: vec![0.0; n * (lower + upper + 1)],
        }
    }

    pub fn reset(&mut self, n: usize) {
        self.n = n;
        self.data.clear();
        self.data.resize(n * (self.lower + self.upper + 1), 0.0);
    }

    fn index(&self, i: usize, j: usize) -> usize {
        debug_assert!(
            j + self.lower >= i && j <= i + self.upper,
            "({i}, {j}) outside the band"
        );
        i * (self.lower + self.upper + 1) + (j + self.lower - i)
    }

    pub fn get(&self, i: usize, j: usize) -> f64 {
        if j + self.lower < i || j > i + self.upper {
            0.0
        } else {
            self.data[self.index(i, j)]
        }
    }

    pub fn set(&mut self, i: usize, j: usize, v: f64) {
        let k = self.index(i, j);
        self.data[k] = v;
    }

    /// In-place LU (Doolittle, no pivoting). Returns false on a zero pivot.
    pub fn factorize(&mut self) -> bool {
        let (n, p, q) = (self.n, self.lower, self.upper);
        for k in 0..n {
            let pivot = self.get(k, k);
            if pivot == 0.0 || !pivot.is_finite() {
                return false;
            }
            for i in (k + 1)..(k + p + 1).min(n) {
                let idx = self.index(i, k);
                let l = self.data[idx] / pivot;
                self.data[idx] = l;
                if l != 0.0 {
                    for j in (k + 1)..(k + q + 1).min(n) {
                        let kj = self.get(k, j);
                        let ij = self.index(i, j);
                        self.data[ij] -= l * kj;
                    }
                }
            }
        }
        true
    }

    /// Solve `A X = B` for `B` with `cols` columns stored row-major (`b[i * cols + c]`).
    pub fn solve(&self, b: &mut [f64], cols: usize) {
        let (n, p, q) = (self.n, self.lower, self.upper);
        for i in 0..n {
            for j in i.saturating_sub(p)..i {
                let l = self.get(i, j);
                for c in 0..cols {
                    b[i * cols + c] -= l * b[j * cols + c];
                }
            }
        }
        for i in (0..n).rev() {
            for j in (i + 1)..(i + q + 1).min(n) {
                let u = self.get(i, j);
                for c in 0..cols {
                    b[i * cols + c] -= u * b[j * cols + c];
                }
            }
            let d = self.get(i, i);
            for c in 0..cols {
                b[i * cols + c] /= d;
            }
        }
    }

    /// Solve `Aᵀ X = B` with the same factors (`Aᵀ = Uᵀ Lᵀ`).
    pub fn solve_transposed(&self, b: &mut [f64], cols: usize) {
        let (n, p, q) = (self.n, self.lower, self.upper);
        // Uᵀ y = b (forward: Uᵀ is lower triangular).
        for i in 0..n {
            for j in i.saturating_sub(q)..i {
                let u = self.get(j, i);
                for c in 0..cols {
                    b[i * cols + c] -= u * b[j * cols + c];
                }
            }
            let d = self.get(i, i);
            for c in 0..cols {
                b[i * cols + c] /= d;
            }
        }
        // Lᵀ x = y (backward, unit diagonal).
        for i in (0..n).rev() {
            for j in (i + 1)..(i + p + 1).min(n) {
                let l = self.get(j, i);
                for c in 0..cols {
                    b[i * cols + c] -= l * b[j * cols + c];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dense_mul(a: &Banded, x: &[f64], transpose: bool, n: usize) -> Vec<f64> {
        (0..n)
            .map(|i| {
                (0..n)
                    .map(|j| if transpose { a.get(j, i) } else { a.get(i, j) } * x[j])
                    .sum()
            })
            .collect()
    }

    #[test]
    fn solves_match_dense_products() {
        let n = 30;
        let mut a = Banded::new(n, 3, 2);
        let mut seed = 1.0f64;
        for i in 0..n {
            for j in i.saturating_sub(3)..(i + 3).min(n) {
                seed = (seed * 7.31 + 0.17).fract();
                a.set(i, j, if i == j { 4.0 + seed } else { seed - 0.5 });
            }
        }
        let original = a.clone();
        assert!(a.factorize());
        let x: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin()).collect();
        let mut b = dense_mul(&original, &x, false, n);
        a.solve(&mut b, 1);
        assert!(b.iter().zip(&x).all(|(u, v)| (u - v).abs() < 1e-10));
        let mut bt = dense_mul(&original, &x, true, n);
        a.solve_transposed(&mut bt, 1);
        assert!(bt.iter().zip(&x).all(|(u, v)| (u - v).abs() < 1e-10));
    }
}
