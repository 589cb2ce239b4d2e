//! Forward-mode automatic differentiation for the perception metrics: a number carrying its
//! gradient with respect to `N` seeded inputs (position and attitude of the vehicle).
//!
//! The uncertainty metric (eqs. 30–48) chains a projection, three `tanh` visibilities,
//! `atan2`s and a log-determinant; its gradient by hand is long and fragile. The metric is
//! written once over [`Real`], evaluated in `f64` for its value and in [`Dual`] for its
//! exact gradient (checked against finite differences in the tests).

use std::ops::{Add, Div, Mul, Neg, Sub};

/// The arithmetic the metric needs, for `f64` and [`Dual`].
pub trait Real:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + Add<f64, Output = Self>
    + Sub<f64, Output = Self>
    + Mul<f64, Output = Self>
    + Div<f64, Output = Self>
{
    fn cst(v: f64) -> Self;
    fn re(&self) -> f64;
    fn sqrt(self) -> Self;
    fn tanh(self) -> Self;
    fn exp(self) -> Self;
    fn ln(self) -> Self;
    fn acos(self) -> Self;
    /// atan2(self, x).
    fn atan2(self, x: Self) -> Self;
}

impl Real for f64 {
    fn cst(v: f64) -> Self {
        v
    }
    fn re(&self) -> f64 {
        *self
    }
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    fn tanh(self) -> Self {
        f64::tanh(self)
    }
    fn exp(self) -> Self {
        f64::exp(self)
    }
    fn ln(self) -> Self {
        f64::ln(self)
    }
    fn acos(self) -> Self {
        f64::acos(self)
    }
    fn atan2(self, x: Self) -> Self {
        f64::atan2(self, x)
    }
}

/// A value and its gradient with respect to `N` inputs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Dual<const N: usize> {
    pub v: f64,
    pub g: [f64; N],
}

impl<const N: usize> Dual<N> {
    /// Input `i` of the function: value `v`, gradient the i-th unit vector.
    pub fn seed(v: f64, i: usize) -> Self {
        let mut g = [0.0; N];
        g[i] = 1.0;
        Dual { v, g }
    }

    /// Chain rule through a scalar function with value `f` and derivative `df`.
    fn chain(self, f: f64, df: f64) -> Self {
        Dual {
            v: f,
            g: self.g.map(|x| x * df),
        }
    }
}

impl<const N: usize> Add for Dual<N> {
    type Output = Self;
    fn add(self, o: Self) -> Self {
        let mut g = self.g;
        for (a, b) in g.iter_mut().zip(o.g) {
            *a += b;
        }
        Dual { v: self.v + o.v, g }
    }
}

impl<const N: usize> Sub for Dual<N> {
    type Output = Self;
    fn sub(self, o: Self) -> Self {
        let mut g = self.g;
        for (a, b) in g.iter_mut().zip(o.g) {
            *a -= b;
        }
        Dual { v: self.v - o.v, g }
    }
}

impl<const N: usize> Mul for Dual<N> {
    type Output = Self;
    fn mul(self, o: Self) -> Self {
        let mut g = self.g;
        for (a, b) in g.iter_mut().zip(o.g) {
            *a = *a * o.v + self.v * b;
        }
        Dual { v: self.v * o.v, g }
    }
}

impl<const N: usize> Div for Dual<N> {
    type Output = Self;
    fn div(self, o: Self) -> Self {
        let inv = 1.0 / o.v;
        let v = self.v * inv;
        let mut g = self.g;
        for (a, b) in g.iter_mut().zip(o.g) {
            *a = (*a - v * b) * inv;
        }
        Dual { v, g }
    }
}

impl<const N: usize> Neg for Dual<N> {
    type Output = Self;
    fn neg(self) -> Self {
        Dual {
            v: -self.v,
            g: self.g.map(|x| -x),
        }
    }
}

impl<const N: usize> Add<f64> for Dual<N> {
    type Output = Self;
    fn add(self, c: f64) -> Self {
        Dual {
            v: self.v + c,
            g: self.g,
        }
    }
}

impl<const N: usize> Sub<f64> for Dual<N> {
    type Output = Self;
    fn sub(self, c: f64) -> Self {
        Dual {
            v: self.v - c,
            g: self.g,
        }
    }
}

impl<const N: usize> Mul<f64> for Dual<N> {
    type Output = Self;
    fn mul(self, c: f64) -> Self {
        Dual {
            v: self.v * c,
            g: self.g.map(|x| x * c),
        }
    }
}

impl<const N: usize> Div<f64> for Dual<N> {
    type Output = Self;
    fn div(self, c: f64) -> Self {
        self * (1.0 / c)
    }
}

impl<const N: usize> Real for Dual<N> {
    fn cst(v: f64) -> Self {
        Dual { v, g: [0.0; N] }
    }
    fn re(&self) -> f64 {
        self.v
    }
    fn sqrt(self) -> Self {
        let s = self.v.sqrt();
        self.chain(s, 0.5 / s)
    }
    fn tanh(self) -> Self {
        let t = self.v.tanh();
        self.chain(t, 1.0 - t * t)
    }
    fn exp(self) -> Self {
        let e = self.v.exp();
        self.chain(e, e)
    }
    fn ln(self) -> Self {
        self.chain(self.v.ln(), 1.0 / self.v)
    }
    fn acos(self) -> Self {
        self.chain(self.v.acos(), -1.0 / (1.0 - self.v * self.v).sqrt())
    }
    fn atan2(self, x: Self) -> Self {
        // d atan2(y, x) = (x dy − y dx) / (x² + y²)
        let r2 = self.v * self.v + x.v * x.v;
        let mut g = self.g;
        for (a, b) in g.iter_mut().zip(x.g) {
            *a = (x.v * *a - self.v * b) / r2;
        }
        Dual {
            v: self.v.atan2(x.v),
            g,
        }
    }
}

/// 3-vectors and symmetric 3×3 matrices over [`Real`] (nalgebra's generic scalars would ask
/// for more traits than the metric uses).
pub type V3<S> = [S; 3];
pub type M3<S> = [[S; 3]; 3];

pub fn sub3<S: Real>(a: V3<S>, b: V3<S>) -> V3<S> {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub fn dot3<S: Real>(a: V3<S>, b: V3<S>) -> S {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub fn norm3<S: Real>(a: V3<S>) -> S {
    dot3(a, a).sqrt()
}

pub fn scale3<S: Real>(a: V3<S>, s: S) -> V3<S> {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// m · a
pub fn mul_mv<S: Real>(m: &M3<S>, a: V3<S>) -> V3<S> {
    [dot3(m[0], a), dot3(m[1], a), dot3(m[2], a)]
}

/// mᵀ · a
pub fn mul_mtv<S: Real>(m: &M3<S>, a: V3<S>) -> V3<S> {
    [
        m[0][0] * a[0] + m[1][0] * a[1] + m[2][0] * a[2],
        m[0][1] * a[0] + m[1][1] * a[1] + m[2][1] * a[2],
        m[0][2] * a[0] + m[1][2] * a[1] + m[2][2] * a[2],
    ]
}

pub fn det3<S: Real>(m: &M3<S>) -> S {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

/// Rotation matrix of the quaternion [w, x, y, z] after normalising it (the optimiser's q is
/// only near unit length).
pub fn rotation<S: Real>(q: [S; 4]) -> M3<S> {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let [w, x, y, z] = [q[0] / n, q[1] / n, q[2] / n, q[3] / n];
    let one = S::cst(1.0);
    [
        [
            one - (y * y + z * z) * 2.0,
            (x * y - w * z) * 2.0,
            (x * z + w * y) * 2.0,
        ],
        [
            (x * y + w * z) * 2.0,
            one - (x * x + z * z) * 2.0,
            (y * z - w * x) * 2.0,
        ],
        [
            (x * z - w * y) * 2.0,
            (y * z + w * x) * 2.0,
            one - (x * x + y * y) * 2.0,
        ],
    ]
}

/// Matrix product a · b.
pub fn mul_mm<S: Real>(a: &M3<S>, b: &M3<S>) -> M3<S> {
    let mut out = [[S::cst(0.0); 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    out
}

pub fn constant3<S: Real>(a: &nalgebra::Vector3<f64>) -> V3<S> {
    [S::cst(a.x), S::cst(a.y), S::cst(a.z)]
}

pub fn constant_m3<S: Real>(m: &nalgebra::Matrix3<f64>) -> M3<S> {
    let mut out = [[S::cst(0.0); 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = S::cst(m[(i, j)]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_gradient_of_a_composition_matches_finite_differences() {
        let f = |x: [f64; 2]| {
            let (a, b) = (Dual::<2>::seed(x[0], 0), Dual::<2>::seed(x[1], 1));
            ((a * b).tanh() + a.atan2(b) * (a / b).exp() - (a * a + b * b).sqrt().ln()
                + (a * 0.3).acos())
                / (b + 2.0)
        };
        let x = [0.7, -1.3];
        let d = f(x);
        for i in 0..2 {
            let mut xp = x;
            let mut xm = x;
            xp[i] += 1e-6;
            xm[i] -= 1e-6;
            let fd = (f(xp).v - f(xm).v) / 2e-6;
            assert!((d.g[i] - fd).abs() < 1e-7, "{i}: {} vs {fd}", d.g[i]);
        }
    }

    #[test]
    fn the_rotation_of_a_scaled_quaternion_is_the_unit_one() {
        let q = [0.9, 0.1, -0.3, 0.2];
        let r = rotation::<f64>(q);
        let r2 = rotation::<f64>(q.map(|c| c * 1.7));
        let m = crate::math::rotation(&nalgebra::Vector4::from(q).normalize());
        for i in 0..3 {
            for j in 0..3 {
                assert!((r[i][j] - m[(i, j)]).abs() < 1e-12);
                assert!((r2[i][j] - m[(i, j)]).abs() < 1e-12);
            }
        }
        assert!((det3(&r) - 1.0).abs() < 1e-12);
    }
}
