//! Small rotation helpers on raw (not necessarily unit) quaternions `[w, x, y, z]`.
//!
//! The dynamics treat the four quaternion entries as free states (the optimisers see them
//! that way), so the rotation matrix is the homogeneous quadratic form of q; it equals the
//! usual rotation matrix when ‖q‖ = 1 and its derivatives below are exact for any q.

use nalgebra::{Matrix3, Matrix3x4, Quaternion, Vector3, Vector4};

/// Skew-symmetric matrix `[a]×` with `[a]× b = a × b`.
pub fn skew(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a.z, a.y, a.z, 0.0, -a.x, -a.y, a.x, 0.0)
}

/// `R(q)` as the quadratic form `(w² − vᵀv) I + 2 v vᵀ + 2 w [v]×`.
pub fn rotation(q: &Vector4<f64>) -> Matrix3<f64> {
    let (w, v) = (q[0], Vector3::new(q[1], q[2], q[3]));
    Matrix3::identity() * (w * w - v.dot(&v)) + v * v.transpose() * 2.0 + skew(&v) * (2.0 * w)
}

/// Jacobian of `R(q) a` with respect to `q = [w, x, y, z]` (3×4), for a fixed vector `a`.
pub fn d_rotate_dq(q: &Vector4<f64>, a: &Vector3<f64>) -> Matrix3x4<f64> {
    let (w, v) = (q[0], Vector3::new(q[1], q[2], q[3]));
    let dw = (a * w + v.cross(a)) * 2.0;
    let dv = (Matrix3::identity() * v.dot(a) + v * a.transpose() - a * v.transpose() - skew(a) * w)
        * 2.0;
    let mut j = Matrix3x4::zeros();
    j.set_column(0, &dw);
    j.fixed_view_mut::<3, 3>(0, 1).copy_from(&dv);
    j
}

/// Jacobian of `R(q)ᵀ a` with respect to `q` (3×4), for a fixed vector `a`.
pub fn d_rotate_transpose_dq(q: &Vector4<f64>, a: &Vector3<f64>) -> Matrix3x4<f64> {
    // R(q)ᵀ = R(q*) with q* = [w, −v]; apply the chain rule through the conjugation.
    let conj = Vector4::new(q[0], -q[1], -q[2], -q[3]);
    let mut j = d_rotate_dq(&conj, a);
    for c in 1..4 {
        let col = -j.column(c);
        j.set_column(c, &col);
    }
    j
}

/// Hamilton product `p ⊗ r` of quaternions stored as `[w, x, y, z]`.
/// The attitude a share `w` of the way from `a` to `b` (normalised linear interpolation, the
/// shorter way round: q and −q are one attitude); `a` when the blend vanishes.
pub fn quat_nlerp(a: &Vector4<f64>, b: &Vector4<f64>, w: f64) -> Vector4<f64> {
    let sign = if a.dot(b) < 0.0 { -1.0 } else { 1.0 };
    let q = a * (1.0 - w) + b * (w * sign);
    let n = q.norm();
    if n > 0.0 { q / n } else { *a }
}

pub fn quat_mul(p: &Vector4<f64>, r: &Vector4<f64>) -> Vector4<f64> {
    let a = Quaternion::new(p[0], p[1], p[2], p[3]);
    let b = Quaternion::new(r[0], r[1], r[2], r[3]);
    let c = a * b;
    Vector4::new(c.w, c.i, c.j, c.k)
}

/// Rotation matrix to quaternion `[w, x, y, z]` with `w ≥ 0` (Shepperd's method via nalgebra).
pub fn quat_from_rotation(r: &Matrix3<f64>) -> Vector4<f64> {
    let rot = nalgebra::Rotation3::from_matrix_unchecked(*r);
    let q = nalgebra::UnitQuaternion::from_rotation_matrix(&rot);
    let mut out = Vector4::new(q.w, q.i, q.j, q.k);
    if out[0] < 0.0 {
        out = -out;
    }
    out
}

/// Rotation from roll, pitch, yaw (radians) in the Z-Y-X convention: `R = Rz(yaw) Ry(pitch) Rx(roll)`.
pub fn rotation_from_rpy(roll: f64, pitch: f64, yaw: f64) -> Matrix3<f64> {
    *nalgebra::Rotation3::from_euler_angles(roll, pitch, yaw).matrix()
}

/// Roll, pitch, yaw (radians) of a rotation matrix, inverse of [`rotation_from_rpy`].
pub fn rpy_from_rotation(r: &Matrix3<f64>) -> Vector3<f64> {
    let (roll, pitch, yaw) = nalgebra::Rotation3::from_matrix_unchecked(*r).euler_angles();
    Vector3::new(roll, pitch, yaw)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn numeric_jacobian(
        f: impl Fn(&Vector4<f64>) -> Vector3<f64>,
        q: &Vector4<f64>,
    ) -> Matrix3x4<f64> {
        let mut j = Matrix3x4::zeros();
        let h = 1e-6;
        for c in 0..4 {
            let mut qp = *q;
            let mut qm = *q;
            qp[c] += h;
            qm[c] -= h;
            j.set_column(c, &((f(&qp) - f(&qm)) / (2.0 * h)));
        }
        j
    }

    #[test]
    fn rotation_matches_nalgebra_for_unit_quaternions() {
        let uq = nalgebra::UnitQuaternion::from_euler_angles(0.3, -0.7, 2.1);
        let q = Vector4::new(uq.w, uq.i, uq.j, uq.k);
        let diff = rotation(&q) - uq.to_rotation_matrix().matrix();
        assert!(diff.norm() < 1e-14);
    }

    #[test]
    fn rotation_jacobians_match_finite_differences() {
        let q = Vector4::new(0.8, -0.3, 0.4, 0.2);
        let a = Vector3::new(0.5, -1.5, 2.0);
        let num = numeric_jacobian(|q| rotation(q) * a, &q);
        assert!((d_rotate_dq(&q, &a) - num).norm() < 1e-8);
        let num_t = numeric_jacobian(|q| rotation(q).transpose() * a, &q);
        assert!((d_rotate_transpose_dq(&q, &a) - num_t).norm() < 1e-8);
    }

    #[test]
    fn rpy_round_trip() {
        let r = rotation_from_rpy(0.1, -0.4, 2.5);
        let rpy = rpy_from_rotation(&r);
        assert!((rpy - Vector3::new(0.1, -0.4, 2.5)).norm() < 1e-12);
        let q = quat_from_rotation(&r);
        assert!((rotation(&q) - r).norm() < 1e-12);
    }
}
