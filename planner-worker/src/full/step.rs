//! The discrete dynamics of the multiple-shooting problem (eq. 53's `x_{k+1} = F(x_k, u_k,
//! h)`): `substeps` classical RK4 steps of the full model (eq. 3) with the thrust rate held,
//! then the quaternion renormalised, with the exact first derivatives in x, u and the step h.
//!
//! The renormalisation is part of F on purpose: with a thrust-rate input and a tiny
//! inertia, an optimiser that may let ‖q‖ drift exploits the integrator and reports laps
//! 20–30% too fast. With it, F maps unit quaternions to unit quaternions and the
//! re-integration check in [`super::verify`] sees any other exploit.

use model::dynamics::{Dynamics, Input, InputJacobian, StateJacobian, StateVector};
use model::state::idx;
use nalgebra::{Matrix4, SMatrix, Vector4};

/// F and its Jacobians at one node.
#[derive(Clone, Debug)]
pub struct StepJacobian {
    pub next: StateVector,
    pub dx: StateJacobian,
    pub du: InputJacobian,
    pub dh: StateVector,
}

impl Default for StepJacobian {
    fn default() -> Self {
        StepJacobian {
            next: StateVector::zeros(),
            dx: StateJacobian::zeros(),
            du: InputJacobian::zeros(),
            dh: StateVector::zeros(),
        }
    }
}

/// ∂f/∂u of eq. 3 (the thrust rates drive the thrusts).
fn input_matrix() -> InputJacobian {
    let mut b = InputJacobian::zeros();
    b.fixed_view_mut::<4, 4>(idx::F, 0)
        .copy_from(&Matrix4::identity());
    b
}

/// One RK4 step of length h without renormalisation, with its sensitivities.
fn rk4_sensitivity(d: &Dynamics, x: &StateVector, u: &Input, h: f64) -> StepJacobian {
    let b = input_matrix();
    let eye = StateJacobian::identity();
    let mut sum_k = StateVector::zeros();
    let mut sum_kx = StateJacobian::zeros();
    let mut sum_ku = InputJacobian::zeros();
    let mut sum_kh = StateVector::zeros();
    // Stage i evaluates at x + c_i h k_{i−1}; c = (0, ½, ½, 1), weights (1, 2, 2, 1)/6.
    let (mut k, mut kx, mut ku, mut kh) = (
        StateVector::zeros(),
        StateJacobian::zeros(),
        InputJacobian::zeros(),
        StateVector::zeros(),
    );
    for (i, (c, weight)) in [(0.0, 1.0), (0.5, 2.0), (0.5, 2.0), (1.0, 1.0)]
        .into_iter()
        .enumerate()
    {
        let (xi, dxi_dx, dxi_du, dxi_dh) = if i == 0 {
            (*x, eye, InputJacobian::zeros(), StateVector::zeros())
        } else {
            (
                x + k * (c * h),
                eye + kx * (c * h),
                ku * (c * h),
                k * c + kh * (c * h),
            )
        };
        let (a, _) = d.jacobians(&xi, u);
        k = d.derivative(&xi, u);
        kx = a * dxi_dx;
        ku = a * dxi_du + b;
        kh = a * dxi_dh;
        sum_k += k * weight;
        sum_kx += kx * weight;
        sum_ku += ku * weight;
        sum_kh += kh * weight;
    }
    StepJacobian {
        next: x + sum_k * (h / 6.0),
        dx: eye + sum_kx * (h / 6.0),
        du: sum_ku * (h / 6.0),
        dh: sum_k / 6.0 + sum_kh * (h / 6.0),
    }
}

/// F(x, u, h) with `substeps` RK4 steps of h / substeps, then q / ‖q‖; and its Jacobians.
pub fn step_with_jacobian(
    d: &Dynamics,
    x: &StateVector,
    u: &Input,
    h: f64,
    substeps: usize,
) -> StepJacobian {
    let n = substeps.max(1);
    let hs = h / n as f64;
    let mut acc = StepJacobian {
        next: *x,
        dx: StateJacobian::identity(),
        du: InputJacobian::zeros(),
        dh: StateVector::zeros(),
    };
    for _ in 0..n {
        let s = rk4_sensitivity(d, &acc.next, u, hs);
        // Chain: the sub-step's h is h / n.
        acc = StepJacobian {
            next: s.next,
            dx: s.dx * acc.dx,
            du: s.dx * acc.du + s.du,
            dh: s.dx * acc.dh + s.dh / n as f64,
        };
    }
    // q ← q / ‖q‖: ∂(q/‖q‖)/∂q = (I − q̂ q̂ᵀ) / ‖q‖.
    let q: Vector4<f64> = acc.next.fixed_rows::<4>(idx::Q).into_owned();
    let norm = q.norm();
    let qh = q / norm;
    let dn: Matrix4<f64> = (Matrix4::identity() - qh * qh.transpose()) / norm;
    let mut project = StateJacobian::identity();
    project
        .fixed_view_mut::<4, 4>(idx::Q, idx::Q)
        .copy_from(&dn);
    acc.next.fixed_rows_mut::<4>(idx::Q).copy_from(&qh);
    StepJacobian {
        next: acc.next,
        dx: project * acc.dx,
        du: project * acc.du,
        dh: project * acc.dh,
    }
}

/// `wᵀ ∂F/∂(x, h, u)` by reverse mode (one forward pass, one adjoint pass): the gradient
/// of `wᵀF` at a fraction of the cost of the full Jacobian; the exact Hessians of the
/// shooting problem are forward differences of it.
pub fn step_vjp(
    d: &Dynamics,
    x: &StateVector,
    u: &Input,
    h: f64,
    substeps: usize,
    w: &StateVector,
) -> (StateVector, f64, Input) {
    step_vjp_with_midpoint(d, x, u, h, substeps, w, None)
}

/// [`step_vjp`] of `wᵀF + w_midᵀ x_mid`, where x_mid is the state after the first half of
/// the sub-steps (an even count): one forward and one adjoint pass for both. With two
/// sub-steps x_mid is one RK4 step of h/2 from x, the half-way state of the body-rate rows,
/// so their term of the stage Hessian costs no pass of its own. The quaternion is
/// renormalised only at the end, so `w_mid` must not weigh q (the rows weigh only ω).
pub fn step_vjp_with_midpoint(
    d: &Dynamics,
    x: &StateVector,
    u: &Input,
    h: f64,
    substeps: usize,
    w: &StateVector,
    w_mid: Option<&StateVector>,
) -> (StateVector, f64, Input) {
    let n = substeps.max(1);
    debug_assert!(
        w_mid.is_none_or(|m| n.is_multiple_of(2) && m.fixed_rows::<4>(idx::Q).amax() == 0.0),
        "a midpoint seed needs an even sub-step count and no weight on q"
    );
    let hs = h / n as f64;
    // Forward: every sub-step's stage points and slopes.
    let mut points = Vec::with_capacity(n);
    let mut xj = *x;
    for _ in 0..n {
        let mut xi = [StateVector::zeros(); 4];
        let mut k = [StateVector::zeros(); 4];
        for (i, c) in [0.0, 0.5, 0.5, 1.0].into_iter().enumerate() {
            xi[i] = if i == 0 { xj } else { xj + k[i - 1] * (c * hs) };
            k[i] = d.derivative(&xi[i], u);
        }
        points.push((xi, k));
        xj += (k[0] + k[1] * 2.0 + k[2] * 2.0 + k[3]) * (hs / 6.0);
    }
    // Adjoint of q ← q/‖q‖ (its Jacobian is symmetric).
    let q: Vector4<f64> = xj.fixed_rows::<4>(idx::Q).into_owned();
    let norm = q.norm();
    let qh = q / norm;
    let mut bar = *w;
    let wq: Vector4<f64> = w.fixed_rows::<4>(idx::Q).into_owned();
    bar.fixed_rows_mut::<4>(idx::Q)
        .copy_from(&((wq - qh * qh.dot(&wq)) / norm));
    let (mut bar_hs, mut bar_u) = (0.0, Input::zeros());
    for (j, (xi, k)) in points.iter().enumerate().rev() {
        // `bar` is the adjoint of the state after sub-step j: the midpoint's seed joins it.
        if let Some(m) = w_mid
            && j + 1 == n / 2
        {
            bar += m;
        }
        let weights = [1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0];
        let mut bar_k = [StateVector::zeros(); 4];
        for i in 0..4 {
            bar_k[i] = bar * (hs * weights[i]);
            bar_hs += bar.dot(&k[i]) * weights[i];
        }
        let mut bar_x = bar;
        for (i, c) in [0.0, 0.5, 0.5, 1.0].into_iter().enumerate().rev() {
            let bar_xi = d.jacobian_transpose_times(&xi[i], &bar_k[i]);
            bar_u += bar_k[i].fixed_rows::<4>(idx::F);
            bar_x += bar_xi;
            if i > 0 {
                bar_k[i - 1] += bar_xi * (c * hs);
                bar_hs += c * bar_xi.dot(&k[i - 1]);
            }
        }
        bar = bar_x;
    }
    (bar, bar_hs / n as f64, bar_u)
}

/// F alone (the line search and the output sampling need no derivatives).
pub fn step(d: &Dynamics, x: &StateVector, u: &Input, h: f64, substeps: usize) -> StateVector {
    let n = substeps.max(1);
    let mut next = *x;
    for _ in 0..n {
        next = d.rk4_raw(&next, u, h / n as f64);
    }
    model::dynamics::normalize_quaternion(&mut next);
    next
}

/// The 17×22 Jacobian `[∂F/∂x, ∂F/∂h, ∂F/∂u]` in the order of a stage's variables.
pub fn stage_jacobian(j: &StepJacobian) -> SMatrix<f64, 17, 22> {
    let mut m = SMatrix::<f64, 17, 22>::zeros();
    m.fixed_view_mut::<17, 17>(0, 0).copy_from(&j.dx);
    m.fixed_view_mut::<17, 1>(0, 17).copy_from(&j.dh);
    m.fixed_view_mut::<17, 4>(0, 18).copy_from(&j.du);
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::state::State;
    use nalgebra::Vector3;

    fn dynamics() -> Dynamics {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml");
        Dynamics::new(model::config::load_vehicle(&path).unwrap())
    }

    fn agile_state() -> StateVector {
        let q = Vector4::new(0.9, 0.3, -0.2, 0.25).normalize();
        State {
            p: Vector3::new(1.0, -2.0, 3.0),
            q,
            v: Vector3::new(8.0, -3.0, 1.5),
            w: Vector3::new(4.0, -6.0, 1.0),
            f: Vector4::new(5.0, 6.5, 4.2, 7.0),
        }
        .to_vector()
    }

    #[test]
    fn step_jacobians_match_central_differences() {
        let d = dynamics();
        let x = agile_state();
        let u = Input::new(40.0, -25.0, 10.0, -60.0);
        let h = 0.02;
        for substeps in [1, 3] {
            let j = step_with_jacobian(&d, &x, &u, h, substeps);
            assert!((j.next - step(&d, &x, &u, h, substeps)).amax() < 1e-12);
            let e = 1e-6;
            for i in 0..17 {
                let mut a = x;
                let mut b = x;
                a[i] += e;
                b[i] -= e;
                let fd =
                    (step(&d, &a, &u, h, substeps) - step(&d, &b, &u, h, substeps)) / (2.0 * e);
                let err = (fd - j.dx.column(i)).amax();
                assert!(err < 1e-6, "d/dx{i}: {err}");
            }
            for i in 0..4 {
                let mut a = u;
                let mut b = u;
                a[i] += e;
                b[i] -= e;
                let fd =
                    (step(&d, &x, &a, h, substeps) - step(&d, &x, &b, h, substeps)) / (2.0 * e);
                assert!((fd - j.du.column(i)).amax() < 1e-7, "d/du{i}");
            }
            let fd =
                (step(&d, &x, &u, h + e, substeps) - step(&d, &x, &u, h - e, substeps)) / (2.0 * e);
            assert!((fd - j.dh).amax() < 1e-5, "d/dh {}", (fd - j.dh).amax());
        }
    }

    #[test]
    fn the_reverse_mode_gradient_is_the_jacobian_transposed() {
        let d = dynamics();
        let x = agile_state();
        let u = Input::new(40.0, -25.0, 10.0, -60.0);
        let w = StateVector::from_fn(|i, _| ((i * 7 % 5) as f64 - 2.0) * 0.3);
        for substeps in [1, 2, 3] {
            let j = step_with_jacobian(&d, &x, &u, 0.02, substeps);
            let (gx, gh, gu) = step_vjp(&d, &x, &u, 0.02, substeps, &w);
            assert!((gx - j.dx.tr_mul(&w)).amax() < 1e-10, "x");
            assert!((gh - j.dh.dot(&w)).abs() < 1e-9, "h");
            assert!((gu - j.du.tr_mul(&w)).amax() < 1e-12, "u");
        }
    }

    #[test]
    fn a_midpoint_seed_adds_the_half_step_gradient_in_the_same_pass() {
        let d = dynamics();
        let x = agile_state();
        let u = Input::new(40.0, -25.0, 10.0, -60.0);
        let w = StateVector::from_fn(|i, _| ((i * 7 % 5) as f64 - 2.0) * 0.3);
        let mut w_mid = StateVector::zeros();
        w_mid
            .fixed_rows_mut::<3>(idx::W)
            .copy_from(&Vector3::new(0.7, -1.1, 0.4));
        let h = 0.03;
        let (gx, gh, gu) = step_vjp_with_midpoint(&d, &x, &u, h, 2, &w, Some(&w_mid));
        let (ax, ah, au) = step_vjp(&d, &x, &u, h, 2, &w);
        // The half-way state: one RK4 step of h/2; its h derivative is half of h/2's.
        let (bx, bh, bu) = step_vjp(&d, &x, &u, 0.5 * h, 1, &w_mid);
        assert!((gx - ax - bx).amax() < 1e-10, "x");
        assert!((gh - ah - 0.5 * bh).abs() < 1e-9, "h");
        assert!((gu - au - bu).amax() < 1e-12, "u");
        assert!(
            bx.amax() > 0.1 && bh.abs() > 0.1,
            "the midpoint term is not negligible"
        );
    }

    #[test]
    fn the_step_keeps_the_quaternion_on_the_unit_sphere() {
        let d = dynamics();
        let next = step(&d, &agile_state(), &Input::zeros(), 0.05, 1);
        let q = next.fixed_rows::<4>(idx::Q);
        assert!((q.norm() - 1.0).abs() < 1e-14);
    }
}
