//! Discrete sensitivities of one prediction interval: `A_d = e^{A h}` and
//! `B_d = (∫₀ʰ e^{A s} ds) B`, by their power series to fifth order (the thrust → rate →
//! attitude → velocity → position chain is four integrators deep, so lower orders lose the
//! thrust's effect on position within the interval).
//!
//! Why a file of its own: with dense 17 × 17 products the series costs ten 4 913-flop
//! matrix products per node, more than half of a control tick. The model's Jacobian has a
//! fixed block pattern (paper eq. 3; rows ← columns):
//!
//! ```text
//!   p ← v (identity)      q ← q, w      v ← q, v, f      w ← w, f      f ← (none)
//! ```
//!
//! so `M · A` only needs the nonzero blocks of `A`: about 1 450 flops instead of 4 913. And
//! `B` is `[0; I]` on the thrust rows, so `B_d` is just the thrust columns of the integral.

use model::state::{NX, idx};
use nalgebra::SMatrix;

pub type Square = SMatrix<f64, NX, NX>;

/// The skyline of `A_d` (leading nonzero rows per column) that follows from the pattern:
/// position feeds nothing; attitude feeds position, attitude and velocity; velocity feeds
/// position and velocity; body rates feed all but the thrusts; thrusts feed everything.
pub fn skyline() -> [usize; NX] {
    let mut rows = [NX; NX];
    for (j, r) in rows.iter_mut().enumerate() {
        *r = match j {
            j if j < idx::Q => idx::Q,
            j if j < idx::W => idx::W,
            j if j < idx::F => idx::F,
            _ => NX,
        };
    }
    rows
}
pub type InputMatrix = SMatrix<f64, NX, 4>;

/// `m · a` for an `a` with the block pattern of the model's Jacobian (entries outside the
/// pattern are ignored).
pub fn mul_model_pattern(m: &Square, a: &Square) -> Square {
    mul_model_pattern_scaled(m, a, 1.0)
}

/// `(m · a) · s`, the scale applied to the small block products (not to a 17 × 17 result).
fn mul_model_pattern_scaled(m: &Square, a: &Square, s: f64) -> Square {
    let (p, q, v, w, f) = (idx::P, idx::Q, idx::V, idx::W, idx::F);
    let mut out = Square::zeros();
    // Columns of q: from rows q and v of a.
    let cq = m.fixed_columns::<4>(q) * a.fixed_view::<4, 4>(q, q)
        + m.fixed_columns::<3>(v) * a.fixed_view::<3, 4>(v, q);
    out.fixed_columns_mut::<4>(q).copy_from(&(cq * s));
    // Columns of v: from rows p (ṗ = v) and v (drag).
    let cv = m.fixed_columns::<3>(p) * a.fixed_view::<3, 3>(p, v)
        + m.fixed_columns::<3>(v) * a.fixed_view::<3, 3>(v, v);
    out.fixed_columns_mut::<3>(v).copy_from(&(cv * s));
    // Columns of ω: from rows q (q̇ depends on ω) and ω (gyroscopic term).
    let cw = m.fixed_columns::<4>(q) * a.fixed_view::<4, 3>(q, w)
        + m.fixed_columns::<3>(w) * a.fixed_view::<3, 3>(w, w);
    out.fixed_columns_mut::<3>(w).copy_from(&(cw * s));
    // Columns of f: from rows v (thrust → acceleration) and ω (thrust → torque).
    let cf = m.fixed_columns::<3>(v) * a.fixed_view::<3, 4>(v, f)
        + m.fixed_columns::<3>(w) * a.fixed_view::<3, 4>(w, f);
    out.fixed_columns_mut::<4>(f).copy_from(&(cf * s));
    out
}

/// `(A_d, B_d)` for the continuous Jacobian `a` (model pattern) and `B = [0; I]` on the thrust
/// rows, over an interval `h`. The first term of the series is `A h` itself (no product), and
/// of the integral only the thrust columns are summed: they are `B_d`.
pub fn discretize(a: &Square, h: f64) -> (Square, InputMatrix) {
    let ah = a * h;
    let mut term = ah;
    let mut ad = Square::identity() + term;
    // Σ (A h)^n h / (n + 1)!, thrust columns: h I on the thrust rows, then the series.
    let mut bd = term.fixed_columns::<4>(idx::F) * (h / 2.0);
    for i in 0..4 {
        bd[(idx::F + i, i)] += h;
    }
    for n in 2..=5 {
        term = mul_model_pattern_scaled(&term, &ah, 1.0 / n as f64);
        ad += term;
        bd += term.fixed_columns::<4>(idx::F) * (h / (n + 1) as f64);
    }
    (ad, bd)
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::config;
    use model::dynamics::{Dynamics, Input};
    use model::state::State;
    use nalgebra::{Vector3, Vector4};
    use std::path::Path;

    #[test]
    fn pattern_product_equals_the_dense_product_on_model_jacobians() {
        let v = config::load_vehicle(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml"),
        )
        .unwrap();
        let d = Dynamics::new(v);
        let mut s = State::at_rest(
            Vector3::new(1.0, 2.0, 3.0),
            Vector4::new(2.0, 2.5, 1.5, 3.0),
        );
        s.q = Vector4::new(0.9, 0.1, -0.3, 0.2).normalize();
        s.v = Vector3::new(8.0, -3.0, 1.0);
        s.w = Vector3::new(2.0, -1.0, 0.5);
        let (a, b) = d.jacobians(&s.to_vector(), &Input::zeros());
        let m = Square::from_fn(|i, j| ((i * 7 + j * 3) % 11) as f64 - 5.0);
        assert!((mul_model_pattern(&m, &a) - m * a).amax() < 1e-9);

        // The series against the dense one, term by term.
        let h = 0.05;
        let (ad, bd) = discretize(&a, h);
        let ah = a * h;
        let (mut term, mut ad_dense) = (Square::identity(), Square::identity());
        let mut phi = term * h;
        for n in 1..=5 {
            term = term * ah / n as f64;
            ad_dense += term;
            phi += term * (h / (n + 1) as f64);
        }
        assert!((ad - ad_dense).amax() < 1e-9);
        // Zero below the skyline, exactly (the QP skips those entries).
        for (j, &r) in skyline().iter().enumerate() {
            for i in r..NX {
                assert_eq!(ad[(i, j)], 0.0, "A_d[{i}, {j}]");
            }
        }
        assert!((bd - phi * b).amax() < 1e-12);
    }
}
