//! Continuous dynamics of eq. (3), their analytic Jacobians, and an RK4 step.
//!
//! ```text
//! ṗ = v
//! q̇ = ½ q ⊗ [0, ω]
//! v̇ = R(q) e_z f_T / m + g − R(q) D R(q)ᵀ v
//! ω̇ = J⁻¹ (τ − ω × J ω)
//! ḟ = u
//! ```
//! with `[f_T, τ] = A f` from eq. (2) (see [`crate::vehicle`]) and `g = [0, 0, −g]`.
//! The drag is linear in the body frame (the model of the paper's ref. [52]); the gyroscopic
//! term `ω × J ω` is kept.

use crate::math::{d_rotate_dq, d_rotate_transpose_dq, rotation, skew};
use crate::state::{NU, NX, idx};
use crate::vehicle::Vehicle;
use nalgebra::{Matrix3, Matrix3x4, SMatrix, SVector, Vector3, Vector4};

pub type StateVector = SVector<f64, NX>;
pub type Input = SVector<f64, NU>;
pub type StateJacobian = SMatrix<f64, NX, NX>;
pub type InputJacobian = SMatrix<f64, NX, NU>;

/// The vehicle model with its derived constants cached (inverse inertia, allocation).
#[derive(Clone, Debug)]
pub struct Dynamics {
    pub vehicle: Vehicle,
    inertia: Matrix3<f64>,
    inertia_inv: Matrix3<f64>,
    torque_alloc: Matrix3x4<f64>,
    drag: Matrix3<f64>,
}

impl Dynamics {
    pub fn new(vehicle: Vehicle) -> Dynamics {
        let inertia = vehicle.inertia_matrix();
        let inertia_inv = Matrix3::from_diagonal(&vehicle.inertia.map(|j| 1.0 / j));
        let torque_alloc = vehicle.torque_allocation();
        let drag = Matrix3::from_diagonal(&vehicle.drag);
        Dynamics {
            vehicle,
            inertia,
            inertia_inv,
            torque_alloc,
            drag,
        }
    }

    /// Replace the mass and the drag coefficients (an adaptive controller's estimates); the
    /// inertia and the allocation stay. Allocation-free, for use in a control loop.
    pub fn set_mass_and_drag(&mut self, mass: f64, drag: Vector3<f64>) {
        self.vehicle.mass = mass;
        self.vehicle.drag = drag;
        self.drag = Matrix3::from_diagonal(&drag);
    }

    /// ẋ = f(x, u), eq. (3).
    pub fn derivative(&self, x: &StateVector, u: &Input) -> StateVector {
        self.derivative_in_wind(x, u, &Vector3::zeros())
    }

    /// ẋ with the drag acting on the velocity relative to the air moving at `wind` (world).
    pub fn derivative_in_wind(
        &self,
        x: &StateVector,
        u: &Input,
        wind: &Vector3<f64>,
    ) -> StateVector {
        let q: Vector4<f64> = x.fixed_rows::<4>(idx::Q).into_owned();
        let v: Vector3<f64> = x.fixed_rows::<3>(idx::V).into_owned();
        let w: Vector3<f64> = x.fixed_rows::<3>(idx::W).into_owned();
        let f: Vector4<f64> = x.fixed_rows::<4>(idx::F).into_owned();
        let r = rotation(&q);
        let m = self.vehicle.mass;
        let thrust = f.sum();
        let tau = self.torque_alloc * f;

        let mut dx = StateVector::zeros();
        dx.fixed_rows_mut::<3>(idx::P).copy_from(&v);
        dx.fixed_rows_mut::<4>(idx::Q).copy_from(&quat_rate(&q, &w));
        let acc = r.column(2) * (thrust / m) + Vector3::new(0.0, 0.0, -self.vehicle.gravity)
            - r * self.drag * r.transpose() * (v - wind);
        dx.fixed_rows_mut::<3>(idx::V).copy_from(&acc);
        let wdot = self.inertia_inv * (tau - w.cross(&(self.inertia * w)));
        dx.fixed_rows_mut::<3>(idx::W).copy_from(&wdot);
        dx.fixed_rows_mut::<4>(idx::F).copy_from(u);
        dx
    }

    /// Analytic Jacobians `(∂f/∂x, ∂f/∂u)` of the continuous dynamics.
    pub fn jacobians(&self, x: &StateVector, _u: &Input) -> (StateJacobian, InputJacobian) {
        let q: Vector4<f64> = x.fixed_rows::<4>(idx::Q).into_owned();
        let v: Vector3<f64> = x.fixed_rows::<3>(idx::V).into_owned();
        let w: Vector3<f64> = x.fixed_rows::<3>(idx::W).into_owned();
        let f: Vector4<f64> = x.fixed_rows::<4>(idx::F).into_owned();
        let r = rotation(&q);
        let m = self.vehicle.mass;
        let thrust = f.sum();
        let mut a = StateJacobian::zeros();

        // ṗ = v
        a.fixed_view_mut::<3, 3>(idx::P, idx::V)
            .copy_from(&Matrix3::identity());

        // q̇ = ½ q ⊗ [0, ω]: linear in q for fixed ω, linear in ω for fixed q.
        let omega_right = 0.5
            * nalgebra::Matrix4::new(
                0.0, -w.x, -w.y, -w.z, //
                w.x, 0.0, w.z, -w.y, //
                w.y, -w.z, 0.0, w.x, //
                w.z, w.y, -w.x, 0.0,
            );
        a.fixed_view_mut::<4, 4>(idx::Q, idx::Q)
            .copy_from(&omega_right);
        let dq_dw = 0.5
            * nalgebra::Matrix4x3::new(
                -q[1], -q[2], -q[3], //
                q[0], -q[3], q[2], //
                q[3], q[0], -q[1], //
                -q[2], q[1], q[0],
            );
        a.fixed_view_mut::<4, 3>(idx::Q, idx::W).copy_from(&dq_dw);

        // v̇ = R e_z f_T/m + g − R D Rᵀ v
        let ez = Vector3::z();
        let body_v = r.transpose() * v;
        let d_thrust_dq = d_rotate_dq(&q, &ez) * (thrust / m);
        let d_drag_dq =
            d_rotate_dq(&q, &(self.drag * body_v)) + r * self.drag * d_rotate_transpose_dq(&q, &v);
        a.fixed_view_mut::<3, 4>(idx::V, idx::Q)
            .copy_from(&(d_thrust_dq - d_drag_dq));
        a.fixed_view_mut::<3, 3>(idx::V, idx::V)
            .copy_from(&(-r * self.drag * r.transpose()));
        let zb = r.column(2) / m;
        for i in 0..4 {
            a.fixed_view_mut::<3, 1>(idx::V, idx::F + i).copy_from(&zb);
        }

        // ω̇ = J⁻¹ (τ − ω × J ω)
        let jw = self.inertia * w;
        let d_gyro = skew(&w) * self.inertia - skew(&jw);
        a.fixed_view_mut::<3, 3>(idx::W, idx::W)
            .copy_from(&(-self.inertia_inv * d_gyro));
        a.fixed_view_mut::<3, 4>(idx::W, idx::F)
            .copy_from(&(self.inertia_inv * self.torque_alloc));

        let mut b = InputJacobian::zeros();
        b.fixed_view_mut::<4, 4>(idx::F, 0)
            .copy_from(&nalgebra::Matrix4::identity());
        (a, b)
    }

    /// `(∂f/∂x)ᵀ w` without forming ∂f/∂x: the blocks of [`Dynamics::jacobians`] applied
    /// transposed (the reverse-mode sweeps of the shooting problem's Hessians call this
    /// four times per RK4 step; the 17 × 17 matrix and its product cost several times more).
    pub fn jacobian_transpose_times(&self, x: &StateVector, w: &StateVector) -> StateVector {
        let q: Vector4<f64> = x.fixed_rows::<4>(idx::Q).into_owned();
        let v: Vector3<f64> = x.fixed_rows::<3>(idx::V).into_owned();
        let om: Vector3<f64> = x.fixed_rows::<3>(idx::W).into_owned();
        let f: Vector4<f64> = x.fixed_rows::<4>(idx::F).into_owned();
        let (wp, wq, wv, ww) = (
            w.fixed_rows::<3>(idx::P).into_owned(),
            w.fixed_rows::<4>(idx::Q).into_owned(),
            w.fixed_rows::<3>(idx::V).into_owned(),
            w.fixed_rows::<3>(idx::W).into_owned(),
        );
        let r = rotation(&q);
        let m = self.vehicle.mass;
        let mut out = StateVector::zeros();
        // q̇ = ½ q ⊗ [0, ω]
        let omega_right = 0.5
            * nalgebra::Matrix4::new(
                0.0, -om.x, -om.y, -om.z, //
                om.x, 0.0, om.z, -om.y, //
                om.y, -om.z, 0.0, om.x, //
                om.z, om.y, -om.x, 0.0,
            );
        let dq_dw = 0.5
            * nalgebra::Matrix4x3::new(
                -q[1], -q[2], -q[3], //
                q[0], -q[3], q[2], //
                q[3], q[0], -q[1], //
                -q[2], q[1], q[0],
            );
        // v̇ = R e_z f_T/m + g − R D Rᵀ v
        let body_v = r.transpose() * v;
        let d_v_dq = d_rotate_dq(&q, &Vector3::z()) * (f.sum() / m)
            - d_rotate_dq(&q, &(self.drag * body_v))
            - r * self.drag * d_rotate_transpose_dq(&q, &v);
        let bar_q = omega_right.tr_mul(&wq) + d_v_dq.tr_mul(&wv);
        let bar_v = wp - (r * self.drag * r.transpose()).tr_mul(&wv);
        // ω̇ = J⁻¹ (τ − ω × J ω)
        let jw = self.inertia * om;
        let d_gyro = skew(&om) * self.inertia - skew(&jw);
        let jinv_w = self.inertia_inv.tr_mul(&ww);
        let bar_w = dq_dw.tr_mul(&wq) - d_gyro.tr_mul(&jinv_w);
        let bar_f = Vector4::repeat(r.column(2).dot(&wv) / m) + self.torque_alloc.tr_mul(&jinv_w);
        out.fixed_rows_mut::<4>(idx::Q).copy_from(&bar_q);
        out.fixed_rows_mut::<3>(idx::V).copy_from(&bar_v);
        out.fixed_rows_mut::<3>(idx::W).copy_from(&bar_w);
        out.fixed_rows_mut::<4>(idx::F).copy_from(&bar_f);
        out
    }

    /// One classical Runge-Kutta 4 step of length `dt` with the input held constant.
    ///
    /// The quaternion is renormalised afterwards: the optimisers must not be able to gain
    /// time by letting ‖q‖ drift (a known trap with tiny inertias), and the simulator keeps
    /// q on the manifold the same way.
    pub fn rk4(&self, x: &StateVector, u: &Input, dt: f64) -> StateVector {
        self.rk4_in_wind(x, u, &Vector3::zeros(), dt)
    }

    /// RK4 without the renormalisation (used when the caller differentiates the raw step).
    pub fn rk4_raw(&self, x: &StateVector, u: &Input, dt: f64) -> StateVector {
        self.rk4_raw_in_wind(x, u, &Vector3::zeros(), dt)
    }

    /// RK4 step (renormalised) with a constant wind over the step.
    pub fn rk4_in_wind(
        &self,
        x: &StateVector,
        u: &Input,
        wind: &Vector3<f64>,
        dt: f64,
    ) -> StateVector {
        let mut next = self.rk4_raw_in_wind(x, u, wind, dt);
        normalize_quaternion(&mut next);
        next
    }

    fn rk4_raw_in_wind(
        &self,
        x: &StateVector,
        u: &Input,
        wind: &Vector3<f64>,
        dt: f64,
    ) -> StateVector {
        let k1 = self.derivative_in_wind(x, u, wind);
        let k2 = self.derivative_in_wind(&(x + k1 * (dt / 2.0)), u, wind);
        let k3 = self.derivative_in_wind(&(x + k2 * (dt / 2.0)), u, wind);
        let k4 = self.derivative_in_wind(&(x + k3 * dt), u, wind);
        x + (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (dt / 6.0)
    }
}

/// q̇ = ½ q ⊗ [0, ω].
pub fn quat_rate(q: &Vector4<f64>, w: &Vector3<f64>) -> Vector4<f64> {
    0.5 * Vector4::new(
        -q[1] * w.x - q[2] * w.y - q[3] * w.z,
        q[0] * w.x + q[2] * w.z - q[3] * w.y,
        q[0] * w.y - q[1] * w.z + q[3] * w.x,
        q[0] * w.z + q[1] * w.y - q[2] * w.x,
    )
}

/// Rescale the quaternion block of a state vector to unit length.
pub fn normalize_quaternion(x: &mut StateVector) {
    let n = x.fixed_rows::<4>(idx::Q).norm();
    if n > 0.0 && n.is_finite() {
        x.fixed_rows_mut::<4>(idx::Q).unscale_mut(n);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::state::State;
    use crate::vehicle::fixtures::rpg;

    fn model() -> Dynamics {
        Dynamics::new(rpg())
    }

    fn sample_state() -> (StateVector, Input) {
        let q = Vector4::new(0.9, 0.2, -0.3, 0.25).normalize();
        let s = State {
            p: Vector3::new(1.0, -2.0, 3.0),
            q,
            v: Vector3::new(4.0, -3.0, 1.5),
            w: Vector3::new(2.0, -1.0, 0.7),
            f: Vector4::new(1.5, 2.5, 3.0, 2.0),
        };
        (s.to_vector(), Input::new(10.0, -20.0, 5.0, 0.0))
    }

    #[test]
    fn hover_is_an_equilibrium_for_ten_seconds() {
        let dyn_ = model();
        let f = dyn_.vehicle.hover_thrusts().unwrap();
        let x0 = State::at_rest(Vector3::new(0.0, 0.0, 1.0), f).to_vector();
        let mut x = x0;
        for _ in 0..10_000 {
            x = dyn_.rk4(&x, &Input::zeros(), 1e-3);
        }
        assert!((x - x0).amax() < 1e-9, "drift {}", (x - x0).amax());
    }

    #[test]
    fn rk4_keeps_the_quaternion_unit_for_ten_seconds() {
        let dyn_ = model();
        let (x0, _) = sample_state();
        let mut x = x0;
        // Tumbling at the body-rate limits, torque-free (equal thrusts).
        x.fixed_rows_mut::<3>(idx::W)
            .copy_from(&dyn_.vehicle.body_rate_max);
        x.fixed_rows_mut::<4>(idx::F)
            .copy_from(&Vector4::repeat(2.0));
        let mut worst_raw_step: f64 = 0.0;
        for _ in 0..10_000 {
            let raw = dyn_.rk4_raw(&x, &Input::zeros(), 1e-3);
            worst_raw_step = worst_raw_step.max((raw.fixed_rows::<4>(idx::Q).norm() - 1.0).abs());
            x = dyn_.rk4(&x, &Input::zeros(), 1e-3);
            let n = x.fixed_rows::<4>(idx::Q).norm();
            assert!((n - 1.0).abs() < 1e-9, "norm {n}");
        }
        // The renormalisation only removes integrator drift far below the tolerance.
        assert!(
            worst_raw_step < 1e-11,
            "raw RK4 drift per step {worst_raw_step}"
        );
    }

    #[test]
    fn torque_free_spin_conserves_angular_momentum() {
        let mut v = rpg();
        v.drag = Vector3::zeros();
        let dyn_ = Dynamics::new(v.clone());
        // Zero torque: equal thrusts on a symmetric frame.
        let f = Vector4::repeat(1.0);
        let s = State {
            p: Vector3::zeros(),
            q: Vector4::new(1.0, 0.0, 0.0, 0.0),
            v: Vector3::zeros(),
            w: Vector3::new(3.0, -2.0, 5.0),
            f,
        };
        let momentum = |x: &StateVector| {
            let s = State::from_vector(x);
            rotation(&s.q) * (v.inertia_matrix() * s.w)
        };
        let mut x = s.to_vector();
        let h0 = momentum(&x);
        for _ in 0..10_000 {
            x = dyn_.rk4(&x, &Input::zeros(), 1e-3);
        }
        let h = momentum(&x);
        assert!((h - h0).norm() / h0.norm() < 1e-8, "{} vs {}", h, h0);
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let dyn_ = model();
        let (x, u) = sample_state();
        let (a, b) = dyn_.jacobians(&x, &u);
        let h = 1e-6;
        for c in 0..NX {
            let mut xp = x;
            let mut xm = x;
            xp[c] += h;
            xm[c] -= h;
            let col = (dyn_.derivative(&xp, &u) - dyn_.derivative(&xm, &u)) / (2.0 * h);
            assert!(
                (a.column(c) - col).amax() < 1e-6,
                "state column {c}: {} vs {}",
                a.column(c),
                col
            );
        }
        for c in 0..NU {
            let mut up = u;
            let mut um = u;
            up[c] += h;
            um[c] -= h;
            let col = (dyn_.derivative(&x, &up) - dyn_.derivative(&x, &um)) / (2.0 * h);
            assert!((b.column(c) - col).amax() < 1e-6, "input column {c}");
        }
    }

    #[test]
    fn the_transposed_jacobian_product_equals_the_jacobians_transpose_applied() {
        let dyn_ = model();
        let mut rng = crate::rng::Rng::new(5);
        for _ in 0..20 {
            let (mut x, u) = sample_state();
            for v in x.iter_mut() {
                *v += rng.uniform() - 0.5;
            }
            let w = StateVector::from_fn(|_, _| rng.uniform() * 2.0 - 1.0);
            let (a, _) = dyn_.jacobians(&x, &u);
            let want = a.tr_mul(&w);
            let got = dyn_.jacobian_transpose_times(&x, &w);
            assert!(
                (got - want).amax() < 1e-12 * want.amax().max(1.0),
                "{got} vs {want}"
            );
        }
    }
}
