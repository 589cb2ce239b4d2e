//! Frame conventions on the wire. MAVLink uses NED (local) and FRD (body); the stack uses a
//! z-up world and FLU body. The world is taken as x = north, y = west, z = up, so both
//! conversions are the 180° rotation about x: `(x, y, z) ↦ (x, −y, −z)`, its own inverse.
//! A body→world quaternion `[w, x, y, z]` becomes `[w, x, −y, −z]` (conjugation by that
//! rotation), and body rates convert like body vectors.

use nalgebra::{Vector3, Vector4};

/// World (z up) ↔ NED, and body FLU ↔ FRD.
pub fn flip(v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.x, -v.y, -v.z)
}

/// Body→world quaternion (FLU→z-up) ↔ FRD→NED quaternion.
pub fn flip_quaternion(q: &Vector4<f64>) -> Vector4<f64> {
    Vector4::new(q[0], q[1], -q[2], -q[3])
}

pub fn to_f32<const N: usize>(v: &nalgebra::SVector<f64, N>) -> [f32; N] {
    std::array::from_fn(|i| v[i] as f32)
}

pub fn vec3(a: [f32; 3]) -> Vector3<f64> {
    Vector3::new(f64::from(a[0]), f64::from(a[1]), f64::from(a[2]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::math::rotation;

    #[test]
    fn quaternion_flip_is_consistent_with_vector_flips() {
        let q = Vector4::new(0.8, 0.1, -0.4, 0.3).normalize();
        let b = Vector3::new(0.3, -1.2, 2.0);
        // Rotating a flipped body vector with the flipped quaternion = flipping the world vector.
        let world = rotation(&q) * b;
        let ned = rotation(&flip_quaternion(&q)) * flip(&b);
        assert!((ned - flip(&world)).norm() < 1e-12);
        assert_eq!(flip(&flip(&b)), b);
    }

    #[test]
    fn up_is_minus_down() {
        assert_eq!(
            flip(&Vector3::new(1.0, 2.0, 3.0)),
            Vector3::new(1.0, -2.0, -3.0)
        );
    }
}
