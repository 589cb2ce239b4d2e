//! Truncated time-derivative arithmetic ("jets"): a scalar together with its first `K − 1`
//! time derivatives, propagated exactly through +, −, ×, ÷, √, sin and cos.
//!
//! The flatness map builds the attitude from the acceleration with a chain of cross products
//! and normalisations; differentiating that chain by hand three times is error-prone, while
//! pushing jets through the same code gives the body rates, their derivatives and the thrust
//! rates exactly (to round-off), which the round-trip tests check against the dynamics.

use std::ops::{Add, Div, Mul, Neg, Sub};

/// Binomial coefficient for the small orders used here.
fn binom(n: usize, k: usize) -> f64 {
    let mut r = 1.0;
    for i in 0..k {
        r = r * (n - i) as f64 / (i + 1) as f64;
    }
    r
}

/// `d[k]` is the k-th time derivative of the quantity.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Jet<const K: usize> {
    pub d: [f64; K],
}

impl<const K: usize> Jet<K> {
    pub fn new(d: [f64; K]) -> Self {
        Jet { d }
    }

    pub fn constant(c: f64) -> Self {
        let mut d = [0.0; K];
        d[0] = c;
        Jet { d }
    }

    pub fn value(&self) -> f64 {
        self.d[0]
    }

    pub fn scale(self, s: f64) -> Self {
        Jet {
            d: self.d.map(|x| x * s),
        }
    }

    /// The derivative as a jet, losing the highest order (which becomes 0).
    pub fn derivative(self) -> Self {
        let mut d = [0.0; K];
        d[..K - 1].copy_from_slice(&self.d[1..]);
        Jet { d }
    }

    pub fn sqrt(self) -> Self {
        let mut s = [0.0; K];
        s[0] = self.d[0].sqrt();
        for k in 1..K {
            let mut acc = self.d[k];
            for i in 1..k {
                acc -= binom(k, i) * s[i] * s[k - i];
            }
            s[k] = acc / (2.0 * s[0]);
        }
        Jet { d: s }
    }

    /// `(sin θ, cos θ)` from `s' = c θ'`, `c' = −s θ'`.
    pub fn sin_cos(self) -> (Self, Self) {
        let mut s = [0.0; K];
        let mut c = [0.0; K];
        s[0] = self.d[0].sin();
        c[0] = self.d[0].cos();
        for k in 1..K {
            let (mut sk, mut ck) = (0.0, 0.0);
            for i in 0..k {
                let b = binom(k - 1, i);
                sk += b * c[i] * self.d[k - i];
                ck -= b * s[i] * self.d[k - i];
            }
            s[k] = sk;
            c[k] = ck;
        }
        (Jet { d: s }, Jet { d: c })
    }
}

impl<const K: usize> Add for Jet<K> {
    type Output = Self;
    fn add(self, o: Self) -> Self {
        let mut d = self.d;
        for (a, b) in d.iter_mut().zip(o.d) {
            *a += b;
        }
        Jet { d }
    }
}

impl<const K: usize> Sub for Jet<K> {
    type Output = Self;
    fn sub(self, o: Self) -> Self {
        self + (-o)
    }
}

impl<const K: usize> Neg for Jet<K> {
    type Output = Self;
    fn neg(self) -> Self {
        self.scale(-1.0)
    }
}

impl<const K: usize> Div for Jet<K> {
    type Output = Self;
    /// `self / b` by the Leibniz rule on `self = b c`.
    fn div(self, b: Self) -> Self {
        let mut c = [0.0; K];
        for k in 0..K {
            let mut s = self.d[k];
            for i in 1..=k {
                s -= binom(k, i) * b.d[i] * c[k - i];
            }
            c[k] = s / b.d[0];
        }
        Jet { d: c }
    }
}

impl<const K: usize> Mul for Jet<K> {
    type Output = Self;
    fn mul(self, o: Self) -> Self {
        let mut d = [0.0; K];
        for (k, dk) in d.iter_mut().enumerate() {
            for i in 0..=k {
                *dk += binom(k, i) * self.d[i] * o.d[k - i];
            }
        }
        Jet { d }
    }
}

/// A 3-vector of jets.
pub type Jet3<const K: usize> = [Jet<K>; 3];

pub fn dot<const K: usize>(a: &Jet3<K>, b: &Jet3<K>) -> Jet<K> {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub fn cross<const K: usize>(a: &Jet3<K>, b: &Jet3<K>) -> Jet3<K> {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

pub fn norm<const K: usize>(a: &Jet3<K>) -> Jet<K> {
    dot(a, a).sqrt()
}

pub fn normalize<const K: usize>(a: &Jet3<K>) -> Jet3<K> {
    let n = norm(a);
    [a[0] / n, a[1] / n, a[2] / n]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Jet of t ↦ g(t) at t0 by finite differences of an explicit function (orders 0..3).
    fn fd_jet(g: impl Fn(f64) -> f64, t0: f64) -> [f64; 4] {
        let h = 1e-3;
        let (m2, m1, z, p1, p2) = (
            g(t0 - 2.0 * h),
            g(t0 - h),
            g(t0),
            g(t0 + h),
            g(t0 + 2.0 * h),
        );
        [
            z,
            (p1 - m1) / (2.0 * h),
            (p1 - 2.0 * z + m1) / (h * h),
            (p2 - 2.0 * p1 + 2.0 * m1 - m2) / (2.0 * h * h * h),
        ]
    }

    #[test]
    fn operations_match_finite_differences() {
        let t0 = 0.4;
        // x(t) = 1 + t + t², y(t) = 2 − t³ as exact jets at t0.
        let x = Jet::new([1.0 + t0 + t0 * t0, 1.0 + 2.0 * t0, 2.0, 0.0]);
        let y = Jet::new([2.0 - t0.powi(3), -3.0 * t0 * t0, -6.0 * t0, -6.0]);
        let fx = |t: f64| 1.0 + t + t * t;
        let fy = |t: f64| 2.0 - t.powi(3);
        let cases: Vec<(Jet<4>, [f64; 4])> = vec![
            (x * y, fd_jet(|t| fx(t) * fy(t), t0)),
            (x / y, fd_jet(|t| fx(t) / fy(t), t0)),
            (x.sqrt(), fd_jet(|t| fx(t).sqrt(), t0)),
            (x.sin_cos().0, fd_jet(|t| fx(t).sin(), t0)),
            (x.sin_cos().1, fd_jet(|t| fx(t).cos(), t0)),
        ];
        for (jet, fd) in cases {
            for k in 0..4 {
                assert!(
                    (jet.d[k] - fd[k]).abs() < 1e-4 * (1.0 + fd[k].abs()),
                    "order {k}: {:?} vs {:?}",
                    jet.d,
                    fd
                );
            }
        }
    }
}
