//! Differential flatness with linear drag (paper eq. 49; the drag construction follows
//! Faessler et al., "Differential flatness of quadrotor dynamics subject to rotor drag").
//!
//! Flat outputs: position p and yaw ψ. From the dynamics of eq. (3),
//! `Rᵀ (a + g e_z + R D Rᵀ v) = [0, 0, f_T/m]`. Two ways to attach the heading:
//!
//! - [`flat_to_state`] (the stack's convention, as GCOPTER and TOGT-Planner): with
//!   `d_h = (d_x + d_y)/2`, `z_B = α/‖α‖` for `α = a + g e_z + d_h v`, and the attitude is the
//!   minimal tilt from `e_z` to `z_B` followed by the yaw ψ about the tilted z:
//!   `q = [1 + z_z, −z_y, z_x, 0]/√(2(1 + z_z)) ⊗ [cos ψ/2, 0, 0, sin ψ/2]`. Singular only
//!   upside down (z_z = −1); exact when d_x = d_y (every shipped vehicle).
//! - [`flat_to_state_lateral`] (Faessler et al.), exact for any diagonal drag: with
//!   `α = a + g e_z + d_x v`, `β = a + g e_z + d_y v`, `y_C = [−sin ψ, cos ψ, 0]`,
//!   `x_B = (y_C × α)/‖y_C × α‖`, `y_B = (β × x_B)/‖β × x_B‖`, `z_B = x_B × y_B`. Singular when
//!   the thrust lies along y_C (a hard banked turn), which is why it is not the default.
//!
//! In both, `c = f_T/m = z_Bᵀ (a + g e_z + d_z v)`.
//!
//! The body rates follow from `[ω]× = Rᵀ Ṙ`, the torques from `τ = J ω̇ + ω × J ω`, and the
//! rotor thrusts from the inverse allocation of eq. (2). All time derivatives are carried
//! exactly by [`crate::jet`] arithmetic, so the map needs p up to its 5th derivative
//! (crackle) and ψ up to its 3rd for the thrust *rates*; with snap only, pass crackle = 0.

use crate::jet::{Jet, Jet3, cross, dot, normalize};
use crate::math::quat_from_rotation;
use crate::state::State;
use crate::vehicle::Vehicle;
use nalgebra::{Matrix3, Vector3, Vector4};

/// Number of carried derivatives + 1 (value, 1st, 2nd, 3rd).
const K: usize = 4;

/// Flat output and its derivatives at one instant.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FlatOutput {
    pub p: Vector3<f64>,
    pub v: Vector3<f64>,
    pub a: Vector3<f64>,
    pub jerk: Vector3<f64>,
    pub snap: Vector3<f64>,
    pub crackle: Vector3<f64>,
    /// ψ, ψ̇, ψ̈, ψ⃛.
    pub yaw: [f64; 4],
}

/// Full state and inputs recovered from a flat output.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlatState {
    pub state: State,
    /// Rotation matrix (body→world) equal to R(state.q).
    pub rotation: Matrix3<f64>,
    /// Body-rate derivative ω̇.
    pub w_dot: Vector3<f64>,
    /// Mass-normalised collective thrust c = f_T/m [m/s²] and its rate.
    pub collective_acc: f64,
    pub collective_acc_rate: f64,
    /// Rotor thrust rates ḟ = u (exact when crackle and ψ⃛ are supplied).
    pub thrust_rates: Vector4<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum FlatnessError {
    #[error(
        "the attitude is undefined: the thrust direction is parallel to the yaw axis y_C (or zero)"
    )]
    SingularAttitude,
    #[error("the rotor layout cannot be inverted")]
    DegenerateAllocation,
}

fn vec_jet(d: [Vector3<f64>; K]) -> Jet3<K> {
    std::array::from_fn(|i| Jet::new([d[0][i], d[1][i], d[2][i], d[3][i]]))
}

fn rotation_from_columns(x_b: &Jet3<K>, y_b: &Jet3<K>, z_b: &Jet3<K>) -> [Matrix3<f64>; K] {
    std::array::from_fn(|k| {
        Matrix3::from_columns(&[
            Vector3::new(x_b[0].d[k], x_b[1].d[k], x_b[2].d[k]),
            Vector3::new(y_b[0].d[k], y_b[1].d[k], y_b[2].d[k]),
            Vector3::new(z_b[0].d[k], z_b[1].d[k], z_b[2].d[k]),
        ])
    })
}

/// Map flat outputs to the state, attitude, body-rate derivative and thrust rates, with the
/// tilt-then-yaw attitude (the stack's convention; see the module documentation).
pub fn flat_to_state(vehicle: &Vehicle, y: &FlatOutput) -> Result<FlatState, FlatnessError> {
    let g = vehicle.gravity;
    let dh = 0.5 * (vehicle.drag.x + vehicle.drag.y);
    let v = vec_jet([y.v, y.a, y.jerk, y.snap]);
    let a = vec_jet([y.a, y.jerk, y.snap, y.crackle]);
    let zero = Jet::constant(0.0);
    let alpha: Jet3<K> = std::array::from_fn(|i| {
        a[i] + if i == 2 { Jet::constant(g) } else { zero } + v[i].scale(dh)
    });
    let gamma: Jet3<K> = std::array::from_fn(|i| {
        a[i] + if i == 2 { Jet::constant(g) } else { zero } + v[i].scale(vehicle.drag.z)
    });
    let n = dot(&alpha, &alpha).value().sqrt();
    if n < 1e-9 * (1.0 + g) {
        return Err(FlatnessError::SingularAttitude);
    }
    let z = normalize(&alpha);
    let one_plus = z[2] + Jet::constant(1.0);
    if one_plus.value() < 1e-9 {
        return Err(FlatnessError::SingularAttitude);
    }
    let s = (one_plus.scale(2.0)).sqrt();
    let tilt = [one_plus / s, -(z[1] / s), z[0] / s, zero];
    let (sy, cy) = Jet::new(y.yaw).scale(0.5).sin_cos();
    // q = tilt ⊗ [cos ψ/2, 0, 0, sin ψ/2]
    let q = [
        tilt[0] * cy - tilt[3] * sy,
        tilt[1] * cy + tilt[2] * sy,
        tilt[2] * cy - tilt[1] * sy,
        tilt[0] * sy + tilt[3] * cy,
    ];
    let (w, x1, y1, z1) = (q[0], q[1], q[2], q[3]);
    let two = |j: Jet<K>| j.scale(2.0);
    let x_b = [
        w * w + x1 * x1 - y1 * y1 - z1 * z1,
        two(x1 * y1 + w * z1),
        two(x1 * z1 - w * y1),
    ];
    let y_b = [
        two(x1 * y1 - w * z1),
        w * w - x1 * x1 + y1 * y1 - z1 * z1,
        two(y1 * z1 + w * x1),
    ];
    let r = rotation_from_columns(&x_b, &y_b, &z);
    let thrust = dot(&z, &gamma);
    finish(vehicle, y, r, thrust)
}

/// Map flat outputs with the heading attached as `x_B ⊥ y_C` (Faessler et al.), exact for any
/// diagonal drag.
pub fn flat_to_state_lateral(
    vehicle: &Vehicle,
    y: &FlatOutput,
) -> Result<FlatState, FlatnessError> {
    let g = vehicle.gravity;
    let v = vec_jet([y.v, y.a, y.jerk, y.snap]);
    let a = vec_jet([y.a, y.jerk, y.snap, y.crackle]);
    let psi = Jet::new(y.yaw);
    let (s, c) = psi.sin_cos();
    let zero = Jet::constant(0.0);
    let y_c = [-s, c, zero];

    let lift = |d: f64| -> Jet3<K> {
        std::array::from_fn(|i| {
            let gi = if i == 2 { Jet::constant(g) } else { zero };
            a[i] + gi + v[i].scale(d)
        })
    };
    let alpha = lift(vehicle.drag.x);
    let beta = lift(vehicle.drag.y);
    let gamma = lift(vehicle.drag.z);

    let xb_raw = cross(&y_c, &alpha);
    let scale = alpha.iter().map(|j| j.value().abs()).fold(1.0, f64::max);
    if dot(&xb_raw, &xb_raw).value().sqrt() < 1e-9 * scale {
        return Err(FlatnessError::SingularAttitude);
    }
    let x_b = normalize(&xb_raw);
    let yb_raw = cross(&beta, &x_b);
    if dot(&yb_raw, &yb_raw).value().sqrt() < 1e-9 * scale {
        return Err(FlatnessError::SingularAttitude);
    }
    let y_b = normalize(&yb_raw);
    let z_b = cross(&x_b, &y_b);
    let thrust = dot(&z_b, &gamma);
    finish(vehicle, y, rotation_from_columns(&x_b, &y_b, &z_b), thrust)
}

/// Body rates, torques and rotor thrusts from the rotation jet and the collective-thrust jet.
fn finish(
    vehicle: &Vehicle,
    y: &FlatOutput,
    r: [Matrix3<f64>; K],
    thrust: Jet<K>,
) -> Result<FlatState, FlatnessError> {
    // [ω]×^(k) = Σ_i C(k,i) R^(i)ᵀ R^(k−i+1)
    let binom = |n: usize, k: usize| -> f64 {
        (0..k).fold(1.0, |acc, i| acc * (n - i) as f64 / (i + 1) as f64)
    };
    let w: [Vector3<f64>; 3] = std::array::from_fn(|k| {
        let mut m = Matrix3::zeros();
        for i in 0..=k {
            m += r[i].transpose() * r[k - i + 1] * binom(k, i);
        }
        Vector3::new(m[(2, 1)], m[(0, 2)], m[(1, 0)])
    });

    let jm = vehicle.inertia_matrix();
    let tau = jm * w[1] + w[0].cross(&(jm * w[0]));
    let tau_dot = jm * w[2] + w[1].cross(&(jm * w[0])) + w[0].cross(&(jm * w[1]));
    let inv = vehicle
        .allocation_inverse()
        .ok_or(FlatnessError::DegenerateAllocation)?;
    let m = vehicle.mass;
    let f = inv * Vector4::new(m * thrust.d[0], tau.x, tau.y, tau.z);
    let f_dot = inv * Vector4::new(m * thrust.d[1], tau_dot.x, tau_dot.y, tau_dot.z);

    Ok(FlatState {
        state: State {
            p: y.p,
            q: quat_from_rotation(&r[0]),
            v: y.v,
            w: w[0],
            f,
        },
        rotation: r[0],
        w_dot: w[1],
        collective_acc: thrust.d[0],
        collective_acc_rate: thrust.d[1],
        thrust_rates: f_dot,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dynamics::{Dynamics, Input};
    use crate::math::rotation;
    use crate::state::idx;
    use crate::vehicle::fixtures::rpg;

    /// A smooth aggressive flat trajectory (a tilted Lissajous with varying yaw) and its derivatives.
    fn lissajous(t: f64) -> FlatOutput {
        let (wx, wy, wz) = (1.3, 2.1, 0.7);
        let amp = Vector3::new(4.0, 3.0, 1.0);
        let d = |n: i32| -> Vector3<f64> {
            let f = |w: f64, a: f64, phase: f64| -> f64 {
                // n-th derivative of a sin(w t + phase)
                a * w.powi(n) * (w * t + phase + n as f64 * std::f64::consts::FRAC_PI_2).sin()
            };
            Vector3::new(f(wx, amp.x, 0.0), f(wy, amp.y, 0.5), f(wz, amp.z, 1.0))
        };
        let p = d(0) + Vector3::new(0.0, 0.0, 3.0);
        let yaw_w: f64 = 0.8;
        let yaw = [
            0.6 * (yaw_w * t).sin(),
            0.6 * yaw_w * (yaw_w * t).cos(),
            -0.6 * yaw_w.powi(2) * (yaw_w * t).sin(),
            -0.6 * yaw_w.powi(3) * (yaw_w * t).cos(),
        ];
        FlatOutput {
            p,
            v: d(1),
            a: d(2),
            jerk: d(3),
            snap: d(4),
            crackle: d(5),
            yaw,
        }
    }

    #[test]
    fn round_trip_reproduces_acceleration_and_jerk() {
        let vehicle = rpg();
        let dyn_ = Dynamics::new(vehicle.clone());
        for i in 0..50 {
            let t = 0.13 * i as f64;
            let y = lissajous(t);
            let fs = flat_to_state(&vehicle, &y).unwrap();
            let x = fs.state.to_vector();
            let u = Input::from(fs.thrust_rates);
            let xdot = dyn_.derivative(&x, &u);
            let acc = xdot.fixed_rows::<3>(idx::V).into_owned();
            assert!(
                (acc - y.a).norm() < 1e-6,
                "acceleration at t={t}: {acc} vs {}",
                y.a
            );
            // Jerk: d/dt of v̇ along the dynamics, ∂v̇/∂x · ẋ.
            let (a_mat, _) = dyn_.jacobians(&x, &u);
            let jerk = (a_mat * xdot).fixed_rows::<3>(idx::V).into_owned();
            assert!(
                (jerk - y.jerk).norm() < 1e-6,
                "jerk at t={t}: {jerk} vs {}",
                y.jerk
            );
            // Body-rate derivative is consistent with the torque the thrusts produce.
            let wdot = xdot.fixed_rows::<3>(idx::W).into_owned();
            assert!((wdot - fs.w_dot).norm() < 1e-6);
            assert!((rotation(&fs.state.q) - fs.rotation).norm() < 1e-12);
        }
    }

    #[test]
    fn body_rates_match_numerical_attitude_derivative() {
        let vehicle = rpg();
        let t = 1.1;
        let h = 1e-5;
        let r0 = flat_to_state(&vehicle, &lissajous(t - h)).unwrap().rotation;
        let r1 = flat_to_state(&vehicle, &lissajous(t + h)).unwrap().rotation;
        let fs = flat_to_state(&vehicle, &lissajous(t)).unwrap();
        let rdot = (r1 - r0) / (2.0 * h);
        let wx = fs.rotation.transpose() * rdot;
        let w = Vector3::new(wx[(2, 1)], wx[(0, 2)], wx[(1, 0)]);
        assert!((w - fs.state.w).norm() < 1e-5);
    }

    #[test]
    fn hover_gives_hover_thrust_and_level_attitude() {
        let vehicle = rpg();
        let y = FlatOutput {
            p: Vector3::new(0.0, 0.0, 1.0),
            ..Default::default()
        };
        let fs = flat_to_state(&vehicle, &y).unwrap();
        let hover = vehicle.hover_thrusts().unwrap();
        assert!((fs.state.f - hover).norm() < 1e-12);
        assert!((fs.state.q - Vector4::new(1.0, 0.0, 0.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn singular_attitudes_are_reported() {
        let vehicle = rpg();
        // Lateral convention: thrust along y_C.
        let y = FlatOutput {
            a: Vector3::new(0.0, 5.0, -vehicle.gravity),
            ..Default::default()
        };
        assert_eq!(
            flat_to_state_lateral(&vehicle, &y),
            Err(FlatnessError::SingularAttitude)
        );
        assert!(
            flat_to_state(&vehicle, &y).is_ok(),
            "the tilt convention handles a sideways thrust"
        );
        // Tilt convention: upside down.
        let y = FlatOutput {
            a: Vector3::new(0.0, 0.0, -2.0 * vehicle.gravity),
            ..Default::default()
        };
        assert_eq!(
            flat_to_state(&vehicle, &y),
            Err(FlatnessError::SingularAttitude)
        );
    }

    #[test]
    fn lateral_convention_round_trips_with_anisotropic_drag() {
        let mut vehicle = rpg();
        vehicle.drag = Vector3::new(0.2, 0.45, 0.1);
        let dyn_ = Dynamics::new(vehicle.clone());
        for i in 0..20 {
            let y = lissajous(0.21 * i as f64);
            let fs = flat_to_state_lateral(&vehicle, &y).unwrap();
            let x = fs.state.to_vector();
            let xdot = dyn_.derivative(&x, &Input::from(fs.thrust_rates));
            let (a_mat, _) = dyn_.jacobians(&x, &Input::from(fs.thrust_rates));
            assert!((xdot.fixed_rows::<3>(idx::V).into_owned() - y.a).norm() < 1e-6);
            assert!(((a_mat * xdot).fixed_rows::<3>(idx::V).into_owned() - y.jerk).norm() < 1e-6);
        }
    }
}
