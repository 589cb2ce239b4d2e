//! The camera's pose from the vehicle's, the angular coordinates of a landmark (eqs. 8–10)
//! and its smooth visibility (eqs. 30–33), generic over [`Real`] so that the optimiser gets
//! exact gradients with respect to position and attitude.

use super::dual::{M3, Real, V3, constant_m3, constant3, mul_mm, mul_mtv, mul_mv, rotation, sub3};
use crate::camera::Camera;

/// The camera's position and orientation (columns: camera axes in the world) for the
/// vehicle at `p` with attitude `q` (eq. 8's R_wb R_bc and p + R_wb t_bc).
#[derive(Clone, Copy, Debug)]
pub struct CameraPose<S> {
    pub position: V3<S>,
    pub rotation: M3<S>,
}

impl<S: Real> CameraPose<S> {
    pub fn of_vehicle(camera: &Camera, p: V3<S>, q: [S; 4]) -> CameraPose<S> {
        let r_wb = rotation(q);
        let r_bc: M3<S> = constant_m3(&camera.body_to_camera_rotation());
        let t_bc: V3<S> = constant3(&camera.position_body);
        let offset = mul_mv(&r_wb, t_bc);
        CameraPose {
            position: [p[0] + offset[0], p[1] + offset[1], p[2] + offset[2]],
            rotation: mul_mm(&r_wb, &r_bc),
        }
    }

    /// Eq. (8): a world point in the camera frame.
    pub fn to_camera(&self, point: V3<S>) -> V3<S> {
        mul_mtv(&self.rotation, sub3(point, self.position))
    }

    /// The optical axis z_c in the world frame (eq. 14).
    pub fn optical_axis(&self) -> V3<S> {
        [
            self.rotation[0][2],
            self.rotation[1][2],
            self.rotation[2][2],
        ]
    }
}

impl CameraPose<f64> {
    /// A pose given directly (the heat maps of Fig. 8 fix the optical axis).
    pub fn new(position: nalgebra::Vector3<f64>, rotation: nalgebra::Matrix3<f64>) -> Self {
        CameraPose {
            position: constant3(&position),
            rotation: constant_m3(&rotation),
        }
    }
}

/// Eqs. (9)–(10): azimuth θ = atan2(X, Z) and elevation φ = atan2(Y, √(X² + Z²)).
pub fn view_angles<S: Real>(pc: V3<S>) -> (S, S) {
    let azimuth = pc[0].atan2(pc[2]);
    let elevation = pc[1].atan2((pc[0] * pc[0] + pc[2] * pc[2]).sqrt());
    (azimuth, elevation)
}

/// |x| smoothed over 1 mrad, so that the visibility is differentiable on the optical axis.
fn smooth_abs<S: Real>(x: S) -> S {
    (x * x + 1e-6).sqrt()
}

/// Eqs. (30)–(33): v = v_θ v_φ v_z with v_θ = ½ + ½ tanh(γ (θ_max − |θ|)), the same for φ,
/// and v_z = ½ + ½ tanh(γ (Z − Z_min)). γ is the sharpness [1/rad for the angles, 1/m for
/// the depth]; as γ grows, v tends to the hard test of eq. (11).
pub fn smooth_visibility<S: Real>(camera: &Camera, pc: V3<S>, sharpness: f64) -> S {
    let (azimuth, elevation) = view_angles(pc);
    let step = |margin: S| (margin * sharpness).tanh() * 0.5 + 0.5;
    step(-smooth_abs(azimuth) + camera.azimuth_max)
        * step(-smooth_abs(elevation) + camera.elevation_max)
        * step(pc[2] - camera.depth_min)
}

/// v_z of [`smooth_visibility`] alone, at depth `z` [m]: the visibility is at most this.
pub fn depth_visibility(camera: &Camera, z: f64, sharpness: f64) -> f64 {
    ((z - camera.depth_min) * sharpness).tanh() * 0.5 + 0.5
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::fixtures::rpg;

    #[test]
    fn the_smooth_visibility_tends_to_the_hard_test_as_the_sharpness_grows() {
        let cam = rpg();
        let mut rng = crate::rng::Rng::new(7);
        let mut worst = [0.0f64; 3];
        for (n, sharpness) in [10.0, 100.0, 1000.0].into_iter().enumerate() {
            let mut disagreement = 0.0;
            for _ in 0..2000 {
                let pc = [
                    rng.uniform() * 20.0 - 10.0,
                    rng.uniform() * 20.0 - 10.0,
                    rng.uniform() * 20.0 - 5.0,
                ];
                let hard = if cam.is_visible(&nalgebra::Vector3::from(pc)) {
                    1.0
                } else {
                    0.0
                };
                let soft = smooth_visibility(&cam, pc, sharpness);
                assert!((0.0..=1.0).contains(&soft));
                disagreement += (soft - hard).abs();
            }
            worst[n] = disagreement / 2000.0;
        }
        assert!(worst[0] > worst[1] && worst[1] > worst[2], "{worst:?}");
        assert!(worst[2] < 0.005, "{worst:?}");
    }

    #[test]
    fn the_camera_pose_of_a_level_vehicle_looks_ahead_and_tilted_up() {
        let cam = rpg();
        let pose = CameraPose::of_vehicle(&cam, [1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0]);
        let z = pose.optical_axis();
        assert!((z[2].atan2(z[0]) - cam.tilt).abs() < 1e-12);
        // A point straight along the optical axis is at azimuth and elevation 0.
        let ahead = [1.0 + 5.0 * z[0], 2.0 + 5.0 * z[1], 3.0 + 5.0 * z[2]];
        let (az, el) = view_angles(pose.to_camera(ahead));
        assert!(az.abs() < 1e-12 && el.abs() < 1e-12);
    }
}
