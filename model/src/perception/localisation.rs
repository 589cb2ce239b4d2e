//! One camera frame of gate-based visual localisation, as a simulated sensor: the inner
//! corners of the gates in view are projected through the fisheye model, blurred by the
//! camera's pixel noise σ, turned back into bearings (eqs. 25–27), and the position is
//! solved from them with the attitude known, as a visual-inertial estimator knows it from
//! its gyroscopes and gravity. The fix carries the covariance the features give it: the
//! inverse of eq. 29's Fisher information in its position-only form (Prop. 1), which is also
//! what the planner's PUM objective minimises.
//!
//! Why the attitude is taken as known: a full 6-DoF PnP on the four corners of one gate at
//! 10 px of noise trades position against rotation, and scatters 5 times wider than this
//! bound (2.6 m against 0.5 m at 5 m, with 28% of the solves running off). This is the
//! measurement the paper's closed-loop experiments depend on: where no gate is in view there
//! is no fix, and the vehicle flies on its inertial estimate alone.

use super::pnp::visible_corners;
use super::uncertainty::bearing_sigma;
use super::visibility::CameraPose;
use crate::camera::Camera;
use crate::math::rotation;
use crate::rng::Rng;
use nalgebra::{Matrix3, Vector2, Vector3, Vector4};

/// A position fix from one image.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VisualFix {
    /// The vehicle's (body origin's) position in the world [m].
    pub position: Vector3<f64>,
    /// Its covariance [m²]: the Cramér-Rao bound of the corners seen.
    pub covariance: Matrix3<f64>,
    /// Corners the fix was solved from.
    pub corners: usize,
}

/// The fix of the vehicle at `p` with attitude `q` (w, x, y, z), whose estimator believes
/// the attitude is `q_estimate`, from the `corners` (world frame) in view; `None` with
/// fewer than four in the image (of one gate or of several; nothing occludes) or a
/// degenerate geometry.
pub fn visual_fix(
    camera: &Camera,
    corners: &[Vector3<f64>],
    p: &Vector3<f64>,
    q: &Vector4<f64>,
    q_estimate: &Vector4<f64>,
    rng: &mut Rng,
) -> Option<VisualFix> {
    let pose = CameraPose::of_vehicle(camera, [p.x, p.y, p.z], [q[0], q[1], q[2], q[3]]);
    let points = visible_corners(camera, &pose, corners.iter());
    if points.len() < 4 {
        return None;
    }
    // The image is the true pose's; the bearings are turned into the world with the
    // attitude the estimator has.
    let believed = CameraPose::of_vehicle(
        camera,
        [p.x, p.y, p.z],
        [q_estimate[0], q_estimate[1], q_estimate[2], q_estimate[3]],
    );
    let r_wc = Matrix3::from_fn(|i, j| believed.rotation[i][j]);
    // World-frame bearings of the noisy pixels.
    let bearings: Vec<(Vector3<f64>, Vector3<f64>)> = points
        .iter()
        .map(|(c, px)| {
            let noisy = px + Vector2::new(rng.gaussian(), rng.gaussian()) * camera.pixel_noise;
            (*c, r_wc * camera.bearing(&noisy))
        })
        .collect();
    // Each bearing f from the camera at x to corner c says (I − f fᵀ)(c − x) = 0: linear
    // least squares in x, weighted by 1/(σ d)² (bearing noise is angular, so a far corner
    // pins the position less). The first solve gives the distances for the second.
    let sigma = bearing_sigma(camera);
    let mut x = None::<Vector3<f64>>;
    let mut information = Matrix3::zeros();
    for _ in 0..2 {
        let (mut a, mut b) = (Matrix3::zeros(), Vector3::zeros());
        for (c, f) in &bearings {
            let d2 = x.map_or(1.0, |x| (c - x).norm_squared().max(1e-6));
            let w = (Matrix3::identity() - f * f.transpose()) / (sigma * sigma * d2);
            a += w;
            b += w * c;
        }
        let solved = a.cholesky()?.solve(&b);
        if !solved.iter().all(|v| v.is_finite()) {
            return None;
        }
        x = Some(solved);
        information = a;
    }
    let p_cam = x?;
    let covariance = information.try_inverse()?;
    // The camera sits at t_bc in the body: the vehicle is that far back from it.
    let offset = rotation(q_estimate) * camera.position_body;
    Some(VisualFix {
        position: p_cam - offset,
        covariance: 0.5 * (covariance + covariance.transpose()),
        corners: points.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::fixtures::rpg;

    use crate::perception::fixtures::square_corners as square;

    /// Level, looking along x (the camera's 30° up-tilt keeps a gate ahead in view).
    fn level() -> Vector4<f64> {
        Vector4::new(1.0, 0.0, 0.0, 0.0)
    }

    #[test]
    fn fixes_scatter_about_the_true_position_as_their_covariance_says() {
        let camera = rpg();
        let gate = square(Vector3::new(5.0, 0.0, 2.5));
        let p = Vector3::new(0.0, 0.3, 1.0);
        let mut rng = Rng::new(3);
        let (mut sum_sq, mut sum_var, mut n) = (0.0, 0.0, 0);
        for _ in 0..400 {
            let Some(fix) = visual_fix(&camera, &gate, &p, &level(), &level(), &mut rng) else {
                continue;
            };
            assert_eq!(fix.corners, 4);
            sum_sq += (fix.position - p).norm_squared();
            sum_var += fix.covariance.trace();
            n += 1;
        }
        assert!(n == 400, "{n} of 400 images gave a fix");
        let (rms, predicted) = ((sum_sq / n as f64).sqrt(), (sum_var / n as f64).sqrt());
        // Least squares on the bearings attains the bound to first order.
        assert!(
            rms > 0.8 * predicted && rms < 1.25 * predicted,
            "scatter {rms} m, bound {predicted} m"
        );
    }

    #[test]
    fn there_is_no_fix_without_a_gate_in_view() {
        let camera = rpg();
        let behind = square(Vector3::new(-5.0, 0.0, 1.0));
        let mut rng = Rng::new(1);
        let p = Vector3::zeros();
        assert!(visual_fix(&camera, &behind, &p, &level(), &level(), &mut rng).is_none());
        assert!(visual_fix(&camera, &[], &p, &level(), &level(), &mut rng).is_none());
    }

    #[test]
    fn a_farther_gate_gives_a_wider_fix() {
        let camera = rpg();
        let mut rng = Rng::new(2);
        let p = Vector3::zeros();
        let spread = |d: f64, rng: &mut Rng| {
            let gate = square(Vector3::new(d, 0.0, 0.4 * d));
            visual_fix(&camera, &gate, &p, &level(), &level(), rng)
                .expect("seen")
                .covariance
                .trace()
        };
        assert!(spread(8.0, &mut rng) > 4.0 * spread(3.0, &mut rng));
    }
}
