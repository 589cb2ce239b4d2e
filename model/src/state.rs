//! The 17-value vehicle state of eq. (1): `x = [p, q, v, ω, f]`.

use nalgebra::{SVector, Vector3, Vector4};

/// Number of state values.
pub const NX: usize = 17;
/// Number of inputs (rotor thrust rates).
pub const NU: usize = 4;

/// Offsets of each block inside the state vector.
pub mod idx {
    pub const P: usize = 0;
    pub const Q: usize = 3;
    pub const V: usize = 7;
    pub const W: usize = 10;
    pub const F: usize = 13;
}

/// Vehicle state: position p (world), attitude q (body→world, `[w, x, y, z]`), velocity v
/// (world), body rates ω (body), rotor thrusts f.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct State {
    pub p: Vector3<f64>,
    pub q: Vector4<f64>,
    pub v: Vector3<f64>,
    pub w: Vector3<f64>,
    pub f: Vector4<f64>,
}

impl State {
    /// At rest at `p`, level, with the given rotor thrusts.
    pub fn at_rest(p: Vector3<f64>, f: Vector4<f64>) -> State {
        State {
            p,
            q: Vector4::new(1.0, 0.0, 0.0, 0.0),
            v: Vector3::zeros(),
            w: Vector3::zeros(),
            f,
        }
    }

    pub fn to_vector(&self) -> SVector<f64, NX> {
        let mut x = SVector::<f64, NX>::zeros();
        x.fixed_rows_mut::<3>(idx::P).copy_from(&self.p);
        x.fixed_rows_mut::<4>(idx::Q).copy_from(&self.q);
        x.fixed_rows_mut::<3>(idx::V).copy_from(&self.v);
        x.fixed_rows_mut::<3>(idx::W).copy_from(&self.w);
        x.fixed_rows_mut::<4>(idx::F).copy_from(&self.f);
        x
    }

    pub fn from_vector(x: &SVector<f64, NX>) -> State {
        State {
            p: x.fixed_rows::<3>(idx::P).into_owned(),
            q: x.fixed_rows::<4>(idx::Q).into_owned(),
            v: x.fixed_rows::<3>(idx::V).into_owned(),
            w: x.fixed_rows::<3>(idx::W).into_owned(),
            f: x.fixed_rows::<4>(idx::F).into_owned(),
        }
    }

    /// True when every value is finite and the quaternion is not degenerate.
    pub fn is_valid(&self) -> bool {
        self.to_vector().iter().all(|v| v.is_finite()) && self.q.norm() > 1e-6
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vector_round_trip_keeps_every_block() {
        let s = State {
            p: Vector3::new(1.0, 2.0, 3.0),
            q: Vector4::new(0.5, 0.5, 0.5, 0.5),
            v: Vector3::new(4.0, 5.0, 6.0),
            w: Vector3::new(7.0, 8.0, 9.0),
            f: Vector4::new(10.0, 11.0, 12.0, 13.0),
        };
        assert_eq!(State::from_vector(&s.to_vector()), s);
    }

    #[test]
    fn non_finite_state_is_invalid() {
        let mut s = State::at_rest(Vector3::zeros(), Vector4::zeros());
        assert!(s.is_valid());
        s.v.x = f64::NAN;
        assert!(!s.is_valid());
    }
}
