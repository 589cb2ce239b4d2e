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
        let w = p + q + 1;
        for k in 0..n {
            let pivot = self.data[k * w + p];
            if pivot == 0.0 || !pivot.is_finite() {
                return false;
            }
            let hi = (k + q + 1).min(n);
            for i in (k + 1)..(k + p + 1).min(n) {
                let idx = i * w + k + p - i;
                let l = self.data[idx] / pivot;
                self.data[idx] = l;
                if l != 0.0 {
                    // Row i, columns k+1..hi, minus l times row k, same columns.
                    let (head, tail) = self.data.split_at_mut(i * w);
                    let src = &head[k * w + p + 1..k * w + p + (hi - k)];
                    let dst = &mut tail[k + 1 + p - i..hi + p - i];
                    for (d, s) in dst.iter_mut().zip(src) {
                        *d -= l * s;
                    }
                }
            }
        }
        true
    }

    fn width(&self) -> usize {
        self.lower + self.upper + 1
    }

    /// Solve `A X = B` in place; each row of `B` holds `C` right-hand-side entries.
    pub fn solve<const C: usize>(&self, b: &mut [[f64; C]]) {
        let (n, p, q, w) = (self.n, self.lower, self.upper, self.width());
        // L y = b: row i of L holds columns i − p .. i − 1 at band offsets.
        for i in 0..n {
            let lo = i.saturating_sub(p);
            let row = &self.data[i * w + lo + p - i..i * w + p];
            let mut acc = b[i];
            for (k, l) in row.iter().enumerate() {
                let bj = &b[lo + k];
                for c in 0..C {
                    acc[c] -= l * bj[c];
                }
            }
            b[i] = acc;
        }
        // U x = y.
        for i in (0..n).rev() {
            let hi = (i + q + 1).min(n);
            let row = &self.data[i * w + p..i * w + p + (hi - i)];
            let mut acc = b[i];
            for (k, u) in row.iter().enumerate().skip(1) {
                let bj = &b[i + k];
                for c in 0..C {
                    acc[c] -= u * bj[c];
                }
            }
            let d = row[0];
            for v in acc.iter_mut() {
                *v /= d;
            }
            b[i] = acc;
        }
    }

    /// Solve `Aᵀ X = B` with the same factors (`Aᵀ = Uᵀ Lᵀ`), as column sweeps over the rows
    /// of U and L so that the band is read contiguously.
    pub fn solve_transposed<const C: usize>(&self, b: &mut [[f64; C]]) {
        let (n, p, q, w) = (self.n, self.lower, self.upper, self.width());
        // Uᵀ y = b: once y_i is known, subtract U(i, j) y_i from every later b_j.
        for i in 0..n {
            let hi = (i + q + 1).min(n);
            let row = &self.data[i * w + p..i * w + p + (hi - i)];
            let d = row[0];
            let mut yi = b[i];
            for v in yi.iter_mut() {
                *v /= d;
            }
            b[i] = yi;
            for (k, u) in row.iter().enumerate().skip(1) {
                let bj = &mut b[i + k];
                for c in 0..C {
                    bj[c] -= u * yi[c];
                }
            }
        }
        // Lᵀ x = y (unit diagonal): once x_i is known, subtract L(i, j) x_i from earlier b_j.
        for i in (0..n).rev() {
            let lo = i.saturating_sub(p);
            let row = &self.data[i * w + lo + p - i..i * w + p];
            let xi = b[i];
            for (k, l) in row.iter().enumerate() {
                let bj = &mut b[lo + k];
                for c in 0..C {
                    bj[c] -= l * xi[c];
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
        let mut b: Vec<[f64; 1]> = dense_mul(&original, &x, false, n)
            .into_iter()
            .map(|v| [v])
            .collect();
        a.solve(&mut b);
        assert!(b.iter().zip(&x).all(|(u, v)| (u[0] - v).abs() < 1e-10));
        let mut bt: Vec<[f64; 1]> = dense_mul(&original, &x, true, n)
            .into_iter()
            .map(|v| [v])
            .collect();
        a.solve_transposed(&mut bt);
        assert!(bt.iter().zip(&x).all(|(u, v)| (u[0] - v).abs() < 1e-10));
    }
}
