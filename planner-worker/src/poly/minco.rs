//! MINCO for s = 4 (minimum snap, degree-7 pieces; Wang et al., "Geometrically Constrained
//! Trajectory Optimization for Multicopters", T-RO 2022): the coefficients follow from the
//! intermediate points P and the durations T by one banded solve, and the gradient of any
//! cost in the coefficients maps back to P and T by the transposed solve, both O(pieces).
//!
//! Row order per interior point i (piece i at its end T_i against piece i+1 at 0):
//! snap, crackle, pop continuity; position = P_i; position, velocity, acceleration, jerk
//! continuity. With the boundary rows (position … jerk at both ends) every diagonal entry is
//! non-zero and the bandwidths are 8 and 8.

// Index loops mirror the equations (rows, columns, coefficient orders) and read clearer.
#![allow(clippy::needless_range_loop)]

use super::banded::Banded;
use nalgebra::Vector3;

/// Number of coefficients per piece (degree 7).
pub const NC: usize = 8;

/// `j! / (j − d)!`
const fn falling_const(j: usize, d: usize) -> f64 {
    let mut acc = 1.0;
    let mut k = j + 1 - d;
    while k <= j {
        acc *= k as f64;
        k += 1;
    }
    acc
}

/// `FALLING[d][j] = j! / (j − d)!` for j ≥ d (0 otherwise).
const FALLING: [[f64; NC]; NC] = {
    let mut t = [[0.0; NC]; NC];
    let mut d = 0;
    while d < NC {
        let mut j = d;
        while j < NC {
            t[d][j] = falling_const(j, d);
            j += 1;
        }
        d += 1;
    }
    t
};

fn falling(j: usize, d: usize) -> f64 {
    FALLING[d][j]
}

/// Powers `[1, t, …, t⁷]`.
pub fn powers(t: f64) -> [f64; NC] {
    let mut p = [1.0; NC];
    for k in 1..NC {
        p[k] = p[k - 1] * t;
    }
    p
}

/// Basis row of the d-th derivative from precomputed powers.
pub fn basis_from(p: &[f64; NC], d: usize) -> [f64; NC] {
    let mut b = [0.0; NC];
    for j in d..NC {
        b[j] = FALLING[d][j] * p[j - d];
    }
    b
}

/// Basis row: the d-th derivative of `[1, t, …, t⁷]` at t.
pub fn basis(t: f64, d: usize) -> [f64; NC] {
    basis_from(&powers(t), d)
}

#[derive(Clone, Debug)]
pub struct Minco {
    head: [Vector3<f64>; 4],
    tail: [Vector3<f64>; 4],
    durations: Vec<f64>,
    a: Banded,
    /// Coefficients, row-major (8 n) × 3: row `8 i + j` is the t^j coefficient of piece i.
    pub c: Vec<f64>,
    lambda: Vec<f64>,
}

impl Minco {
    /// `head` and `tail`: position, velocity, acceleration, jerk at the ends.
    pub fn new(head: [Vector3<f64>; 4], tail: [Vector3<f64>; 4]) -> Minco {
        Minco {
            head,
            tail,
            durations: Vec::new(),
            a: Banded::new(0, 8, 8),
            c: Vec::new(),
            lambda: Vec::new(),
        }
    }

    pub fn pieces(&self) -> usize {
        self.durations.len()
    }

    pub fn durations(&self) -> &[f64] {
        &self.durations
    }

    /// Solve for the coefficients; false if the system is singular (non-positive durations).
    pub fn set(&mut self, points: &[Vector3<f64>], durations: &[f64]) -> bool {
        let n = durations.len();
        debug_assert_eq!(points.len() + 1, n);
        self.durations.clear();
        self.durations.extend_from_slice(durations);
        let dim = NC * n;
        self.a.reset(dim);
        self.c.clear();
        self.c.resize(dim * 3, 0.0);
        let put = |c: &mut Vec<f64>, row: usize, v: &Vector3<f64>| {
            c[row * 3] = v.x;
            c[row * 3 + 1] = v.y;
            c[row * 3 + 2] = v.z;
        };
        for d in 0..4 {
            self.a.set(d, d, falling(d, d));
            put(&mut self.c, d, &self.head[d]);
        }
        for i in 0..n.saturating_sub(1) {
            let t = durations[i];
            let (r, col, next) = (NC * i + 4, NC * i, NC * (i + 1));
            // snap, crackle, pop continuity
            for (k, d) in [4usize, 5, 6].iter().enumerate() {
                let b = basis(t, *d);
                for j in *d..NC {
                    self.a.set(r + k, col + j, b[j]);
                }
                self.a.set(r + k, next + d, -falling(*d, *d));
            }
            // position equals P_i
            let b = basis(t, 0);
            for j in 0..NC {
                self.a.set(r + 3, col + j, b[j]);
            }
            put(&mut self.c, r + 3, &points[i]);
            // position … jerk continuity
            for d in 0..4 {
                let b = basis(t, d);
                for j in d..NC {
                    self.a.set(r + 4 + d, col + j, b[j]);
                }
                self.a.set(r + 4 + d, next + d, -falling(d, d));
            }
        }
        let last = NC * (n - 1);
        let t = durations[n - 1];
        for d in 0..4 {
            let b = basis(t, d);
            for j in d..NC {
                self.a.set(dim - 4 + d, last + j, b[j]);
            }
            put(&mut self.c, dim - 4 + d, &self.tail[d]);
        }
        if !self.a.factorize() {
            return false;
        }
        self.a.solve(self.c.as_chunks_mut::<3>().0);
        self.c.iter().all(|x| x.is_finite())
    }

    /// d-th derivative of piece i at local time t.
    pub fn eval(&self, i: usize, t: f64, d: usize) -> Vector3<f64> {
        let b = basis(t, d);
        let mut out = Vector3::zeros();
        for (j, bj) in b.iter().enumerate().skip(d) {
            let r = (NC * i + j) * 3;
            out += Vector3::new(self.c[r], self.c[r + 1], self.c[r + 2]) * *bj;
        }
        out
    }

    /// Derivatives 0..=5 of piece i at local time t, sharing the powers of t.
    pub fn eval_all(&self, i: usize, t: f64) -> ([Vector3<f64>; 6], [f64; NC]) {
        let p = powers(t);
        let c = &self.c[NC * i * 3..NC * (i + 1) * 3];
        let mut out = [Vector3::zeros(); 6];
        for (d, o) in out.iter_mut().enumerate() {
            for j in d..NC {
                let k = FALLING[d][j] * p[j - d];
                *o += Vector3::new(c[j * 3], c[j * 3 + 1], c[j * 3 + 2]) * k;
            }
        }
        (out, p)
    }

    /// Piece and local time of an absolute time (clamped to the trajectory).
    pub fn locate(&self, mut t: f64) -> (usize, f64) {
        let n = self.durations.len();
        for (i, d) in self.durations.iter().enumerate() {
            if t <= *d || i + 1 == n {
                return (i, t.min(*d).max(0.0));
            }
            t -= d;
        }
        (0, 0.0)
    }

    pub fn total_duration(&self) -> f64 {
        self.durations.iter().sum()
    }

    /// Adjoint step: given ∂J/∂c in `grad_c` (same layout as `c`) and the explicit ∂J/∂T in
    /// `grad_t`, add the implicit part to `grad_t` and write ∂J/∂P_i to `grad_p`.
    pub fn propagate(&mut self, grad_c: &[f64], grad_t: &mut [f64], grad_p: &mut [Vector3<f64>]) {
        let n = self.durations.len();
        self.lambda.clear();
        self.lambda.extend_from_slice(grad_c);
        self.a.solve_transposed(self.lambda.as_chunks_mut::<3>().0);
        let lam = |row: usize| {
            Vector3::new(
                self.lambda[row * 3],
                self.lambda[row * 3 + 1],
                self.lambda[row * 3 + 2],
            )
        };
        for i in 0..n.saturating_sub(1) {
            let t = self.durations[i];
            let r = NC * i + 4;
            // ∂(row · c)/∂T is the next derivative of piece i at T.
            let rows = [
                (r, 5),
                (r + 1, 6),
                (r + 2, 7),
                (r + 3, 1),
                (r + 4, 1),
                (r + 5, 2),
                (r + 6, 3),
                (r + 7, 4),
            ];
            let mut g = 0.0;
            for (row, d) in rows {
                g += lam(row).dot(&self.eval(i, t, d));
            }
            grad_t[i] -= g;
            grad_p[i] = lam(r + 3);
        }
        let t = self.durations[n - 1];
        let dim = NC * n;
        let mut g = 0.0;
        for d in 0..4 {
            g += lam(dim - 4 + d).dot(&self.eval(n - 1, t, d + 1));
        }
        grad_t[n - 1] -= g;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ends() -> ([Vector3<f64>; 4], [Vector3<f64>; 4]) {
        let z = Vector3::zeros();
        (
            [
                Vector3::new(0.0, 0.0, 1.0),
                Vector3::new(1.0, 0.0, 0.0),
                z,
                z,
            ],
            [Vector3::new(6.0, 2.0, 1.5), z, z, z],
        )
    }

    fn points() -> Vec<Vector3<f64>> {
        vec![
            Vector3::new(1.5, 1.0, 2.0),
            Vector3::new(3.0, -1.0, 1.0),
            Vector3::new(4.5, 0.5, 2.5),
        ]
    }

    #[test]
    fn interpolates_points_with_continuous_derivatives_and_boundary_states() {
        let (head, tail) = ends();
        let mut m = Minco::new(head, tail);
        let t = [0.8, 1.1, 0.6, 1.3];
        assert!(m.set(&points(), &t));
        for (i, p) in points().iter().enumerate() {
            assert!((m.eval(i, t[i], 0) - p).norm() < 1e-9);
            for d in 0..7 {
                assert!(
                    (m.eval(i, t[i], d) - m.eval(i + 1, 0.0, d)).norm()
                        < 1e-6 * (1.0 + m.eval(i, t[i], d).norm()),
                    "piece {i}, derivative {d}"
                );
            }
        }
        for d in 0..4 {
            assert!((m.eval(0, 0.0, d) - head[d]).norm() < 1e-9);
            assert!((m.eval(3, t[3], d) - tail[d]).norm() < 1e-8);
        }
    }

    /// A cost that depends on the coefficients through sampled positions, velocities and
    /// snaps, with explicit time dependence through the sample times.
    fn cost(m: &Minco, grad_c: Option<&mut Vec<f64>>, grad_t: Option<&mut Vec<f64>>) -> f64 {
        let w = Vector3::new(0.3, -0.7, 1.1);
        let mut j = 0.0;
        let (mut gc, mut gt) = (grad_c, grad_t);
        for i in 0..m.pieces() {
            let t = m.durations()[i];
            for k in 0..=4 {
                let s = k as f64 / 4.0;
                let (p, v, sn, cr) = (
                    m.eval(i, s * t, 0),
                    m.eval(i, s * t, 1),
                    m.eval(i, s * t, 4),
                    m.eval(i, s * t, 5),
                );
                j += w.dot(&p) + 0.5 * v.norm_squared() + 1e-4 * w.dot(&sn);
                if let Some(gc) = gc.as_deref_mut() {
                    let (b0, b1, b4) = (basis(s * t, 0), basis(s * t, 1), basis(s * t, 4));
                    for jj in 0..NC {
                        for c in 0..3 {
                            gc[(NC * i + jj) * 3 + c] +=
                                b0[jj] * w[c] + b1[jj] * v[c] + 1e-4 * b4[jj] * w[c];
                        }
                    }
                }
                if let Some(gt) = gt.as_deref_mut() {
                    // d/dT of the sample values through t = sT.
                    let a = m.eval(i, s * t, 2);
                    gt[i] += s * (w.dot(&v) + v.dot(&a) + 1e-4 * w.dot(&cr));
                }
            }
        }
        j
    }

    #[test]
    fn gradient_in_points_and_durations_matches_finite_differences() {
        let (head, tail) = ends();
        let pts = points();
        let t = vec![0.8, 1.1, 0.6, 1.3];
        let mut m = Minco::new(head, tail);
        m.set(&pts, &t);
        let mut gc = vec![0.0; m.c.len()];
        let mut gt = vec![0.0; t.len()];
        cost(&m, Some(&mut gc), Some(&mut gt));
        let mut gp = vec![Vector3::zeros(); pts.len()];
        m.propagate(&gc, &mut gt, &mut gp);
        let f = |pts: &[Vector3<f64>], t: &[f64]| {
            let mut mm = Minco::new(head, tail);
            mm.set(pts, t);
            cost(&mm, None, None)
        };
        let h = 1e-6;
        for i in 0..t.len() {
            let (mut tp, mut tm) = (t.clone(), t.clone());
            tp[i] += h;
            tm[i] -= h;
            let fd = (f(&pts, &tp) - f(&pts, &tm)) / (2.0 * h);
            assert!(
                (gt[i] - fd).abs() < 1e-5 * (1.0 + fd.abs()),
                "T{i}: {} vs {fd}",
                gt[i]
            );
        }
        for i in 0..pts.len() {
            for c in 0..3 {
                let (mut pp, mut pm) = (pts.clone(), pts.clone());
                pp[i][c] += h;
                pm[i][c] -= h;
                let fd = (f(&pp, &t) - f(&pm, &t)) / (2.0 * h);
                assert!(
                    (gp[i][c] - fd).abs() < 1e-5 * (1.0 + fd.abs()),
                    "P{i}[{c}]: {} vs {fd}",
                    gp[i][c]
                );
            }
        }
    }
}
