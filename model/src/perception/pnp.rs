//! Monte-Carlo PnP position uncertainty (paper Sec. VI-B, the sampling approach of its
//! ref. [55]): project the visible gate corners through the fisheye model, add pixel noise
//! of the camera's σ, solve the camera pose by Gauss-Newton on the reprojection error, and
//! take the spread of the position over many draws.

use super::visibility::CameraPose;
use crate::camera::Camera;
use crate::rng::Rng;
use nalgebra::{Matrix3, SMatrix, SVector, Vector2, Vector3};

/// Corners that the camera at `pose` sees (eq. 11) and that land inside the image.
pub fn visible_corners<'a>(
    camera: &Camera,
    pose: &CameraPose<f64>,
    corners: impl Iterator<Item = &'a Vector3<f64>>,
) -> Vec<(Vector3<f64>, Vector2<f64>)> {
    let (w, h) = (f64::from(camera.width_px), f64::from(camera.height_px));
    corners
        .filter_map(|c| {
            let pc = Vector3::from(pose.to_camera([c.x, c.y, c.z]));
            if !camera.is_visible(&pc) {
                return None;
            }
            let px = camera.project(&pc)?;
            (px.x >= 0.0 && px.x <= w && px.y >= 0.0 && px.y <= h).then_some((*c, px))
        })
        .collect()
}

/// Rodrigues: exp([w]×).
fn exp_so3(w: &Vector3<f64>) -> Matrix3<f64> {
    let angle = w.norm();
    let k = crate::math::skew(w);
    if angle < 1e-12 {
        return Matrix3::identity() + k;
    }
    Matrix3::identity()
        + k * (angle.sin() / angle)
        + k * k * ((1.0 - angle.cos()) / (angle * angle))
}

/// Pixels of the points for the camera at (p, R_wc); `None` if one cannot be projected.
fn project_all(
    camera: &Camera,
    p: &Vector3<f64>,
    r: &Matrix3<f64>,
    points: &[(Vector3<f64>, Vector2<f64>)],
    out: &mut Vec<Vector2<f64>>,
) -> Option<()> {
    out.clear();
    for (point, _) in points {
        out.push(camera.project(&(r.transpose() * (point - p)))?);
    }
    Some(())
}

/// Gauss-Newton on the reprojection error from the pose (p, R) (the true one: PnP's
/// initialisation is not what is measured here); the estimated camera position.
pub fn solve_position(
    camera: &Camera,
    points: &[(Vector3<f64>, Vector2<f64>)],
    measured: &[Vector2<f64>],
    mut p: Vector3<f64>,
    mut r: Matrix3<f64>,
) -> Option<Vector3<f64>> {
    let mut base = Vec::with_capacity(points.len());
    let mut moved = Vec::with_capacity(points.len());
    let mut columns = vec![Vector2::zeros(); points.len() * 6];
    let h = 1e-6;
    for _ in 0..8 {
        project_all(camera, &p, &r, points, &mut base)?;
        // Forward-difference Jacobian of the pixels in (δp world, δθ camera).
        let mut jtj = SMatrix::<f64, 6, 6>::zeros();
        let mut jtr = SVector::<f64, 6>::zeros();
        for k in 0..6 {
            let mut d = SVector::<f64, 6>::zeros();
            d[k] = h;
            let pk = p + d.fixed_rows::<3>(0);
            let rk = r * exp_so3(&d.fixed_rows::<3>(3).into_owned());
            project_all(camera, &pk, &rk, points, &mut moved)?;
            for (i, (m, b)) in moved.iter().zip(&base).enumerate() {
                columns[i * 6 + k] = (m - b) / h;
            }
        }
        for i in 0..points.len() {
            let j = SMatrix::<f64, 2, 6>::from_fn(|row, col| columns[i * 6 + col][row]);
            let res = base[i] - measured[i];
            jtj += j.transpose() * j;
            jtr += j.transpose() * res;
        }
        let step = jtj.cholesky()?.solve(&(-jtr));
        if !step.iter().all(|x| x.is_finite()) {
            return None;
        }
        p += step.fixed_rows::<3>(0);
        r *= exp_so3(&step.fixed_rows::<3>(3).into_owned());
        if step.norm() < 1e-9 {
            break;
        }
    }
    Some(p)
}

/// The position spread √(E‖p̂ − p‖² / 3) [m] (per-axis RMS, comparable with det(Σ)^{1/6})
/// over `draws` noisy images; `None` when fewer than four corners are visible or most
/// draws give no estimate.
pub fn pnp_uncertainty(
    camera: &Camera,
    pose: &CameraPose<f64>,
    corners: &[Vector3<f64>],
    draws: usize,
    rng: &mut Rng,
) -> Option<f64> {
    let points = visible_corners(camera, pose, corners.iter());
    if points.len() < 4 || draws == 0 {
        return None;
    }
    let p = Vector3::from(pose.position);
    let r = Matrix3::from_fn(|i, j| pose.rotation[i][j]);
    let reach = points
        .iter()
        .map(|(c, _)| (c - p).norm())
        .fold(0.0, f64::max);
    let mut sum = 0.0;
    let mut solved = 0;
    let mut measured = Vec::with_capacity(points.len());
    for _ in 0..draws {
        measured.clear();
        for (_, px) in &points {
            measured.push(px + Vector2::new(rng.gaussian(), rng.gaussian()) * camera.pixel_noise);
        }
        // A draw whose estimate breaks down (a corner pushed behind the camera, a singular
        // step) is left out; mostly failing draws mean no usable estimate here.
        // So is an estimate farther off than the features are away: Gauss-Newton ran off
        // (a wide-angle corner near the field-of-view edge can send it there).
        if let Some(estimate) = solve_position(camera, &points, &measured, p, r)
            && (estimate - p).norm() <= reach
        {
            sum += (estimate - p).norm_squared();
            solved += 1;
        }
    }
    (2 * solved >= draws).then(|| (sum / solved as f64 / 3.0).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::fixtures::rpg;

    use crate::perception::fixtures::square_corners as square;

    fn along_x(p: Vector3<f64>) -> CameraPose<f64> {
        CameraPose::new(
            p,
            Matrix3::from_columns(&[-Vector3::y(), -Vector3::z(), Vector3::x()]),
        )
    }

    #[test]
    fn noise_free_pixels_give_back_the_true_position() {
        let cam = rpg();
        let pose = along_x(Vector3::new(0.0, 0.3, -0.2));
        let corners = square(Vector3::new(5.0, 0.0, 0.0));
        let points = visible_corners(&cam, &pose, corners.iter());
        assert_eq!(points.len(), 4);
        let truth = Vector3::from(pose.position);
        let r = Matrix3::from_fn(|i, j| pose.rotation[i][j]);
        let measured: Vec<Vector2<f64>> = points.iter().map(|(_, px)| *px).collect();
        // From a perturbed start, Gauss-Newton converges onto the truth.
        let start = truth + Vector3::new(0.2, -0.1, 0.1);
        let est = solve_position(
            &cam,
            &points,
            &measured,
            start,
            r * exp_so3(&Vector3::new(0.02, 0.0, -0.03)),
        )
        .unwrap();
        assert!((est - truth).norm() < 1e-6, "{est} vs {truth}");
    }

    #[test]
    fn the_spread_grows_with_distance_and_needs_four_corners() {
        let cam = rpg();
        let mut rng = Rng::new(3);
        let pose = along_x(Vector3::zeros());
        let near = pnp_uncertainty(
            &cam,
            &pose,
            &square(Vector3::new(3.0, 0.0, 0.0)),
            200,
            &mut rng,
        )
        .unwrap();
        let far = pnp_uncertainty(
            &cam,
            &pose,
            &square(Vector3::new(4.5, 0.0, 0.0)),
            200,
            &mut rng,
        )
        .unwrap();
        assert!(near < far, "{near} vs {far}");
        assert!(
            pnp_uncertainty(
                &cam,
                &pose,
                &square(Vector3::new(-5.0, 0.0, 0.0)),
                100,
                &mut rng
            )
            .is_none()
        );
    }
}
