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

/// Corners one image can give a fix from (the detection message's capacity).
pub const MAX_OBSERVATIONS: usize = 64;

/// Squared normalised bearing residual above which a corner is taken for a false detection
/// (13.8: the 99.9% point of χ² with 2 degrees of freedom).
pub const CORNER_OUTLIER_CHI2: f64 = 13.8;

/// A corner seen in an image: where the map has it and where the detector found it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Observation {
    pub corner: Vector3<f64>,
    pub pixel: Vector2<f64>,
}

/// What one image gave: the fix (if any) and the corners refused as outliers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImageFix {
    pub fix: Option<VisualFix>,
    pub outliers: usize,
}

/// The fix from the `observations` of one image taken at attitude `q_estimate`: bearings
/// turned into the world, position by weighted least squares (below), then the corner with
/// the largest normalised residual dropped while it exceeds [`CORNER_OUTLIER_CHI2`] and
/// three corners would be left (a false detection attributed to a gate, or a corner from
/// the wrong gate, lands far off the bearing the others agree on). No fix from fewer than
/// four corners, or when an outlier remains. No allocation: the first [`MAX_OBSERVATIONS`]
/// are used.
pub fn fix_from_pixels(
    camera: &Camera,
    observations: &[Observation],
    q_estimate: &Vector4<f64>,
) -> ImageFix {
    let observations = &observations[..observations.len().min(MAX_OBSERVATIONS)];
    let mut used = [false; MAX_OBSERVATIONS];
    used[..observations.len()].fill(true);
    let mut outliers = 0;
    let none = |outliers| ImageFix {
        fix: None,
        outliers,
    };
    if observations.len() < 4 {
        return none(0);
    }
    let r_wb = rotation(q_estimate);
    let r_wc = r_wb * camera.body_to_camera_rotation();
    let bearing = |o: &Observation| r_wc * camera.bearing(&o.pixel);
    let sigma = bearing_sigma(camera);
    loop {
        let Some((p_cam, information)) = solve_bearings(observations, &used, &bearing, sigma)
        else {
            return none(outliers);
        };
        let (worst_chi2, worst) = worst_corner(observations, &used, &bearing, sigma, &p_cam);
        let left = used.iter().filter(|u| **u).count();
        if worst_chi2 <= CORNER_OUTLIER_CHI2 {
            let Some(covariance) = information.try_inverse() else {
                return none(outliers);
            };
            // The camera sits at t_bc in the body: the vehicle is that far back from it.
            let offset = r_wb * camera.position_body;
            return ImageFix {
                fix: Some(VisualFix {
                    position: p_cam - offset,
                    covariance: 0.5 * (covariance + covariance.transpose()),
                    corners: left,
                }),
                outliers,
            };
        }
        if left <= 3 {
            return none(outliers + left);
        }
        // Among few corners one false detection pulls the solution towards itself, and an
        // honest corner may show the largest residual: drop the one whose absence leaves the
        // others agreeing best.
        let drop = if left <= 8 {
            let mut best = (f64::INFINITY, worst);
            for i in 0..observations.len() {
                if !used[i] {
                    continue;
                }
                used[i] = false;
                if let Some((x, _)) = solve_bearings(observations, &used, &bearing, sigma) {
                    let (chi2, _) = worst_corner(observations, &used, &bearing, sigma, &x);
                    if chi2 < best.0 {
                        best = (chi2, i);
                    }
                }
                used[i] = true;
            }
            best.1
        } else {
            worst
        };
        used[drop] = false;
        outliers += 1;
    }
}

/// The used corner whose bearing lies farthest (in σ², the angle from the bearing the camera
/// at `p_cam` would see it at) from its prediction, and that χ².
fn worst_corner(
    observations: &[Observation],
    used: &[bool; MAX_OBSERVATIONS],
    bearing: &impl Fn(&Observation) -> Vector3<f64>,
    sigma: f64,
    p_cam: &Vector3<f64>,
) -> (f64, usize) {
    let mut worst = (0.0, usize::MAX);
    for (i, o) in observations.iter().enumerate().filter(|(i, _)| used[*i]) {
        let to = o.corner - p_cam;
        let chi2 = (bearing(o).cross(&to.normalize()).norm() / sigma).powi(2);
        if chi2 > worst.0 {
            worst = (chi2, i);
        }
    }
    worst
}

/// Each bearing f from the camera at x to corner c says (I − f fᵀ)(c − x) = 0: linear
/// least squares in x, weighted by 1/(σ d)² (bearing noise is angular, so a far corner
/// pins the position less); the first solve gives the distances for the second. That
/// pseudo-linear solution is biased in depth at this noise (its weights are held fixed while
/// x moves), so Gauss-Newton on the angles themselves, r = f × u(x) with u the unit vector
/// to the corner, takes it to the maximum-likelihood point. The camera's position and the
/// information matrix there.
fn solve_bearings(
    observations: &[Observation],
    used: &[bool; MAX_OBSERVATIONS],
    bearing: &impl Fn(&Observation) -> Vector3<f64>,
    sigma: f64,
) -> Option<(Vector3<f64>, Matrix3<f64>)> {
    let mut x = None::<Vector3<f64>>;
    let mut information = Matrix3::zeros();
    for _ in 0..2 {
        let (mut a, mut b) = (Matrix3::zeros(), Vector3::zeros());
        for (i, o) in observations.iter().enumerate() {
            if !used[i] {
                continue;
            }
            let f = bearing(o);
            let c = o.corner;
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
    let mut x = x?;
    for _ in 0..3 {
        // ∂r/∂x = −[f]× (I − u uᵀ) / d.
        let (mut h, mut g) = (Matrix3::zeros(), Vector3::zeros());
        for (i, o) in observations.iter().enumerate() {
            if !used[i] {
                continue;
            }
            let f = bearing(o);
            let to = o.corner - x;
            let d = to.norm().max(1e-3);
            let u = to / d;
            let r = f.cross(&u);
            let j = -crate::math::skew(&f) * (Matrix3::identity() - u * u.transpose()) / d;
            h += j.transpose() * j;
            g += j.transpose() * r;
        }
        let step = h.cholesky()?.solve(&(-g));
        if !step.iter().all(|v| v.is_finite()) {
            return None;
        }
        x += step;
        information = h / (sigma * sigma);
        if step.norm() < 1e-6 {
            break;
        }
    }
    Some((x, information))
}

/// The image a camera on the vehicle at `p` with attitude `q` takes of the `corners`
/// (world frame) in view: their pixels with the camera's noise.
pub fn simulated_image(
    camera: &Camera,
    corners: &[Vector3<f64>],
    p: &Vector3<f64>,
    q: &Vector4<f64>,
    rng: &mut Rng,
) -> Vec<Observation> {
    let pose = CameraPose::of_vehicle(camera, [p.x, p.y, p.z], [q[0], q[1], q[2], q[3]]);
    visible_corners(camera, &pose, corners.iter())
        .into_iter()
        .map(|(corner, px)| Observation {
            corner,
            pixel: px + Vector2::new(rng.gaussian(), rng.gaussian()) * camera.pixel_noise,
        })
        .collect()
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
    let image = simulated_image(camera, corners, p, q, rng);
    fix_from_pixels(camera, &image, q_estimate).fix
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

    /// The squared distance of the fix from the truth in its own covariance.
    fn mahalanobis(fix: &VisualFix, truth: &Vector3<f64>) -> f64 {
        let e = fix.position - truth;
        (e.transpose() * fix.covariance.try_inverse().expect("a covariance") * e)[0]
    }

    #[test]
    fn a_corner_detected_in_the_wrong_place_is_refused_and_the_fix_stays_true() {
        let camera = rpg();
        let gates: Vec<_> = [Vector3::new(6.0, -1.0, 3.0), Vector3::new(8.0, 2.0, 4.0)]
            .into_iter()
            .flat_map(square)
            .collect();
        let p = Vector3::new(0.0, 0.0, 1.0);
        let mut rng = Rng::new(11);
        let mut refused = 0;
        for k in 0..50 {
            let mut image = simulated_image(&camera, &gates, &p, &level(), &mut rng);
            assert_eq!(image.len(), 8);
            // A false detection: a corner of the first gate reported somewhere else in the
            // image, at least 100 px from where it is.
            let true_px = image[k % 8].pixel;
            let mut false_px = Vector2::new(
                rng.uniform() * f64::from(camera.width_px),
                rng.uniform() * f64::from(camera.height_px),
            );
            if (false_px - true_px).norm() < 100.0 {
                false_px = true_px + Vector2::new(150.0, 0.0);
            }
            image.push(Observation {
                corner: image[k % 8].corner,
                pixel: false_px,
            });
            let clean = fix_from_pixels(&camera, &image[..8], &level());
            let result = fix_from_pixels(&camera, &image, &level());
            let fix = result.fix.expect("seven honest corners are enough");
            refused += result.outliers;
            // Without the false corner, the fix of the honest ones.
            if result.outliers == 1 && clean.outliers == 0 {
                let clean = clean.fix.expect("eight honest corners");
                assert!((fix.position - clean.position).norm() < 1e-9);
            }
            assert!(mahalanobis(&fix, &p) < 16.3, "{}", fix.position);
        }
        // The false one every time; now and then an honest one at the χ² tail too.
        assert!(
            (50..=55).contains(&refused),
            "{refused} corners refused in 50 images"
        );
    }

    #[test]
    fn one_gate_with_a_false_corner_gives_no_fix_more_often_than_a_wrong_one() {
        let camera = rpg();
        let gate = square(Vector3::new(5.0, 0.0, 2.5));
        let p = Vector3::new(0.0, 0.3, 1.0);
        let mut rng = Rng::new(4);
        let (mut wrong_honest, mut wrong, mut given) = (0, 0, 0);
        for k in 0..200 {
            let mut image = simulated_image(&camera, &gate, &p, &level(), &mut rng);
            let honest = fix_from_pixels(&camera, &image, &level())
                .fix
                .expect("a fix");
            wrong_honest += usize::from(mahalanobis(&honest, &p) > 16.3);
            let angle = rng.uniform() * std::f64::consts::TAU;
            image[k % 4].pixel += Vector2::new(angle.cos(), angle.sin()) * 200.0;
            let result = fix_from_pixels(&camera, &image, &level());
            if let Some(fix) = result.fix {
                given += 1;
                wrong += usize::from(mahalanobis(&fix, &p) > 16.3);
            }
        }
        // Three honest corners still fix the position most of the time; a fix is wrong
        // hardly more often than an honest image's is.
        assert!(
            given >= 120,
            "{given} of 200 images with a false corner gave a fix"
        );
        assert!(
            wrong <= wrong_honest + 6,
            "{wrong} wrong fixes, {wrong_honest} honest ones"
        );
    }

    /// Many frames of one gate 6 m ahead: the fixes' mean lies within a tenth of their
    /// spread of the truth (a pseudo-linear solve alone is off in depth by half of it).
    #[test]
    fn fixes_of_a_far_gate_are_not_biased_in_depth() {
        let camera = rpg();
        let gate = square(Vector3::new(6.0, 0.0, 4.2));
        let p = Vector3::new(0.0, 0.0, 1.0);
        let mut rng = Rng::new(8);
        let (mut sum, mut var, mut n) = (Vector3::zeros(), 0.0, 0);
        for _ in 0..2000 {
            let image = simulated_image(&camera, &gate, &p, &level(), &mut rng);
            if let Some(fix) = fix_from_pixels(&camera, &image, &level()).fix {
                sum += fix.position - p;
                var += fix.covariance[(0, 0)];
                n += 1;
            }
        }
        assert!(n > 1900, "{n} fixes of 2000 frames");
        let (mean, sigma) = (sum / n as f64, (var / n as f64).sqrt());
        eprintln!("mean error {mean}, depth sigma {sigma}");
        assert!(
            mean.x.abs() < 0.1 * sigma,
            "depth bias {} m, σ {sigma} m",
            mean.x
        );
    }
}
