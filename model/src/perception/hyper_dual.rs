//! Second-order forward-mode differentiation over the seven inputs of the perception
//! metrics (position and attitude quaternion): a number carrying its gradient and its
//! Hessian, the Hessian packed as the 28 entries of its upper triangle.
//!
//! Against forward differences of [`super::dual::Dual`] gradients (one gradient and seven
//! perturbed ones, 64 lanes in all), this is one evaluation of 36 lanes with every `atan2`
//! and `tanh` once, and the Hessian is exact, with no step to choose.

use super::dual::Real;
use std::ops::{Add, Div, Mul, Neg, Sub};

/// Inputs: p (3) and q (4).
pub const N: usize = 7;
/// Upper-triangle entries of an N×N symmetric matrix.
const PACKED: usize = N * (N + 1) / 2;

/// Index of entry (i, j), i ≤ j, in the packed upper triangle (row by row).
const fn packed(i: usize, j: usize) -> usize {
    i * N - i * (i + 1) / 2 + j
}

/// A value with its gradient and Hessian with respect to the seven seeded inputs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HyperDual {
    pub v: f64,
    pub g: [f64; N],
    h: [f64; PACKED],
}

impl HyperDual {
    /// Input `i`: value `v`, gradient the i-th unit vector, no curvature.
    pub fn seed(v: f64, i: usize) -> Self {
        let mut g = [0.0; N];
        g[i] = 1.0;
        HyperDual {
            v,
            g,
            h: [0.0; PACKED],
        }
    }

    /// The Hessian's entry (i, j).
    pub fn hessian(&self, i: usize, j: usize) -> f64 {
        self.h[packed(i.min(j), i.max(j))]
    }

    /// Chain rule through a scalar function with value `f`, first derivative `d1` and
    /// second `d2`: ∇f = d1 ∇x, ∇²f = d1 ∇²x + d2 ∇x ∇xᵀ.
    fn chain(self, f: f64, d1: f64, d2: f64) -> Self {
        let mut out = HyperDual {
            v: f,
            g: self.g.map(|x| x * d1),
            h: self.h.map(|x| x * d1),
        };
        for i in 0..N {
            for j in i..N {
                out.h[packed(i, j)] += d2 * self.g[i] * self.g[j];
            }
        }
        out
    }
}

impl Add for HyperDual {
    type Output = Self;
    fn add(mut self, o: Self) -> Self {
        self.v += o.v;
        self.g.iter_mut().zip(o.g).for_each(|(a, b)| *a += b);
        self.h.iter_mut().zip(o.h).for_each(|(a, b)| *a += b);
        self
    }
}

impl Sub for HyperDual {
    type Output = Self;
    fn sub(self, o: Self) -> Self {
        self + -o
    }
}

impl Mul for HyperDual {
    type Output = Self;
    fn mul(self, o: Self) -> Self {
        let mut out = HyperDual {
            v: self.v * o.v,
            g: [0.0; N],
            h: [0.0; PACKED],
        };
        for i in 0..N {
            out.g[i] = self.g[i] * o.v + self.v * o.g[i];
            for j in i..N {
                let k = packed(i, j);
                out.h[k] =
                    self.h[k] * o.v + self.v * o.h[k] + self.g[i] * o.g[j] + self.g[j] * o.g[i];
            }
        }
        out
    }
}

impl Div for HyperDual {
    type Output = Self;
    fn div(self, o: Self) -> Self {
        let inv = 1.0 / o.v;
        self * o.chain(inv, -inv * inv, 2.0 * inv * inv * inv)
    }
}

impl Neg for HyperDual {
    type Output = Self;
    fn neg(self) -> Self {
        self * -1.0
    }
}

impl Add<f64> for HyperDual {
    type Output = Self;
    fn add(mut self, c: f64) -> Self {
        self.v += c;
        self
    }
}

impl Sub<f64> for HyperDual {
    type Output = Self;
    fn sub(mut self, c: f64) -> Self {
        self.v -= c;
        self
    }
}

impl Mul<f64> for HyperDual {
    type Output = Self;
    fn mul(self, c: f64) -> Self {
        HyperDual {
            v: self.v * c,
            g: self.g.map(|x| x * c),
            h: self.h.map(|x| x * c),
        }
    }
}

impl Div<f64> for HyperDual {
    type Output = Self;
    fn div(self, c: f64) -> Self {
        self * (1.0 / c)
    }
}

impl Real for HyperDual {
    fn cst(v: f64) -> Self {
        HyperDual {
            v,
            g: [0.0; N],
            h: [0.0; PACKED],
        }
    }
    fn re(&self) -> f64 {
        self.v
    }
    fn sqrt(self) -> Self {
        let s = self.v.sqrt();
        self.chain(s, 0.5 / s, -0.25 / (s * self.v))
    }
    fn tanh(self) -> Self {
        let t = self.v.tanh();
        let d1 = 1.0 - t * t;
        self.chain(t, d1, -2.0 * t * d1)
    }
    fn exp(self) -> Self {
        let e = self.v.exp();
        self.chain(e, e, e)
    }
    fn ln(self) -> Self {
        let inv = 1.0 / self.v;
        self.chain(self.v.ln(), inv, -inv * inv)
    }
    fn acos(self) -> Self {
        let r = 1.0 - self.v * self.v;
        let d1 = -1.0 / r.sqrt();
        self.chain(self.v.acos(), d1, d1 * self.v / r)
    }
    /// θ = atan2(y, x) with y = self: θ_y = x/r², θ_x = −y/r², θ_yy = −2xy/r⁴ = −θ_xx,
    /// θ_xy = (y² − x²)/r⁴.
    fn atan2(self, x: Self) -> Self {
        let (yv, xv) = (self.v, x.v);
        let r2 = yv * yv + xv * xv;
        let r4 = r2 * r2;
        let (ty, tx) = (xv / r2, -yv / r2);
        let (tyy, txy) = (-2.0 * xv * yv / r4, (yv * yv - xv * xv) / r4);
        let mut out = HyperDual {
            v: yv.atan2(xv),
            g: [0.0; N],
            h: [0.0; PACKED],
        };
        for i in 0..N {
            out.g[i] = ty * self.g[i] + tx * x.g[i];
            for j in i..N {
                let k = packed(i, j);
                out.h[k] = ty * self.h[k]
                    + tx * x.h[k]
                    + tyy * (self.g[i] * self.g[j] - x.g[i] * x.g[j])
                    + txy * (self.g[i] * x.g[j] + x.g[i] * self.g[j]);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::dual::Dual;

    /// Every operation of [`Real`], over all seven inputs.
    fn f<S: Real>(x: [S; N]) -> S {
        let [a, b, c, d, e, p, q] = x;
        ((a * b).tanh() + a.atan2(b - c) * (a / (b + 3.0)).exp()
            - (a * a + c * c + 0.5).sqrt().ln()
            + (d * 0.3).acos() * e
            - p * q / (e * e + 1.0))
            / (c - 4.0)
            + -(d * p) * 2.0
            - 1.5
    }

    const X: [f64; N] = [0.7, -1.3, 0.4, 0.9, -0.6, 1.1, 0.2];

    fn dual_gradient(x: [f64; N]) -> [f64; N] {
        f(std::array::from_fn(|i| Dual::<N>::seed(x[i], i))).g
    }

    #[test]
    fn the_value_and_gradient_are_those_of_the_first_order_dual() {
        let h = f(std::array::from_fn(|i| HyperDual::seed(X[i], i)));
        let d = f(std::array::from_fn(|i| Dual::<N>::seed(X[i], i)));
        assert!((h.v - d.v).abs() < 1e-14);
        for i in 0..N {
            assert!(
                (h.g[i] - d.g[i]).abs() < 1e-13,
                "{i}: {} vs {}",
                h.g[i],
                d.g[i]
            );
        }
        assert!((h.v - f(X)).abs() < 1e-14);
    }

    #[test]
    fn the_hessian_matches_central_differences_of_the_exact_gradient() {
        let h = f(std::array::from_fn(|i| HyperDual::seed(X[i], i)));
        let eps = 1e-5;
        for j in 0..N {
            let (mut xp, mut xm) = (X, X);
            xp[j] += eps;
            xm[j] -= eps;
            let (gp, gm) = (dual_gradient(xp), dual_gradient(xm));
            for i in 0..N {
                let fd = (gp[i] - gm[i]) / (2.0 * eps);
                assert!(
                    (h.hessian(i, j) - fd).abs() < 1e-7 * (1.0 + fd.abs()),
                    "({i}, {j}): {} vs {fd}",
                    h.hessian(i, j)
                );
            }
        }
        assert_eq!(h.hessian(2, 5), h.hessian(5, 2));
    }

    #[test]
    fn the_packed_triangle_is_laid_out_row_by_row() {
        assert_eq!(packed(0, 0), 0);
        assert_eq!(packed(0, 6), 6);
        assert_eq!(packed(1, 1), 7);
        assert_eq!(packed(6, 6), PACKED - 1);
    }
}
