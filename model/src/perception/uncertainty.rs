//! Position uncertainty from camera observations of known landmarks (paper Sec. IV).
//!
//! Two sources of information are combined (Fig. 5):
//! - the relative geometry of several landmarks, each reduced to its centroid: the
//!   position-only Fisher information of their bearing vectors (eqs. 37–39, 47);
//! - the apparent size of each landmark, which fixes the distance to it (eqs. 42–46).
//!
//! The metric L_PUM = −ln det(I_c + Σ v_i Σ̃_i⁻¹ + ε I) (eq. 48) is the log-determinant of
//! the fused covariance (the covariance-update principle of eq. 41); `uncertainty_m` turns
//! it into metres as det(Σ)^{1/6}, the geometric mean of the standard deviations along the
//! covariance's principal axes.
//!
//! Reconstructed from the OCR'd text (written down in `docs/PERCEPTION.md`):
//! - eq. (44): σ_d = √2 σ d² / (L cos α f): d = f L cos α / l (eq. 42) with the image
//!   length l measured between two points, each with pixel noise σ, so σ_l = √2 σ and
//!   σ_d = |∂d/∂l| σ_l;
//! - eq. (45): σ̃_d² = σ_d² + κ exp(−d / d_c), the close-range correction that "grows
//!   exponentially as the distance decreases" (a landmark too close is only partly seen);
//! - cos α (eq. 43) is taken as |z_cᵀ z_g| smoothed with a floor, since a gate seen from
//!   behind has the same apparent size and a gate seen edge-on has none;
//! - ε of eq. (48) is an information floor [1/m²]: with nothing visible the metric is the
//!   regularised worst case −3 ln ε, never NaN.

use super::dual::{Dual, M3, Real, V3, constant3, det3, dot3, norm3, scale3, sub3};
use super::visibility::{CameraPose, depth_visibility, smooth_visibility};
use crate::camera::Camera;
use crate::track::Landmark;
use nalgebra::{Matrix3, Vector3, Vector4};

/// Constants of the metric, with defaults.
#[derive(Clone, Debug, PartialEq)]
pub struct UncertaintySettings {
    /// γ of eqs. (31)–(33) [1/rad and 1/m] (default 10: a 0.1 rad transition).
    pub sharpness: f64,
    /// ε of eq. (48) [1/m²] (default 0.01: a worst case of 10 m).
    pub information_floor: f64,
    /// κ of eq. (45) [m²] (default 1).
    pub close_range_variance: f64,
    /// d_c of eq. (45) [m] (default 0.5).
    pub close_range_distance: f64,
    /// Floor of cos α in eq. (44) (default 0.1).
    pub min_facing_cos: f64,
}

impl Default for UncertaintySettings {
    fn default() -> Self {
        UncertaintySettings {
            sharpness: 10.0,
            information_floor: 0.01,
            close_range_variance: 1.0,
            close_range_distance: 0.5,
            min_facing_cos: 0.1,
        }
    }
}

/// What the metric looks at: a camera and the landmarks of the track.
#[derive(Clone, Debug)]
pub struct Scene<'a> {
    pub camera: &'a Camera,
    pub landmarks: &'a [Landmark],
    pub settings: UncertaintySettings,
}

/// Eq. (28), isotropic form: the bearing vector's noise standard deviation σ / f [rad]
/// (σ_u = σ_v = σ and f_x ≈ f_y: their mean is used).
pub fn bearing_sigma(camera: &Camera) -> f64 {
    camera.pixel_noise / (0.5 * (camera.fx + camera.fy))
}

/// Eqs. (38)–(39): AᵀA = (I − b bᵀ) / d² for a point at distance d in direction b, with
/// A = (I − b bᵀ) / d the bearing's Jacobian with respect to the position (the projector
/// I − b bᵀ is idempotent): the information per unit bearing variance. Also returns d.
fn bearing_information<S: Real>(offset: V3<S>) -> (M3<S>, S) {
    let d = norm3(offset);
    let b = scale3(offset, S::cst(1.0) / d);
    let inv_d2 = S::cst(1.0) / (d * d);
    let mut m = [[S::cst(0.0); 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            let identity = if i == j { 1.0 } else { 0.0 };
            m[i][j] = (-(b[i] * b[j]) + identity) * inv_d2;
        }
    }
    (m, d)
}

/// One landmark's contributions at a camera pose (v_i its visibility): its centroid's
/// information (v_i-weighted, eq. 47 term) and its single-landmark information v_i / σ̃_d²
/// (eqs. 42–46).
struct LandmarkTerms<S> {
    centroid_information: M3<S>,
    size_information: S,
}

/// Below this visibility a landmark is left out of the metric: its information is at most
/// 1e-15 / σ² / d² (about 1e-12 m⁻² at 1 m for the RPG camera), 1e-10 of the information
/// floor. Behind the camera (v ≈ e^{2γ(Z − Z_min)}) or far off its axis (beyond 1.7 rad
/// past the field of view) nothing is lost (past 1.9 rad the tanh rounds to −1 and v is 0
/// exactly), and the rest of the landmark's terms, with their dual-number derivatives, zero
/// or nearly, is not computed: on split_s about half the gates are behind the camera at
/// any time.
const NEGLIGIBLE_VISIBILITY: f64 = 1e-15;

fn landmark_terms<S: Real>(
    scene: &Scene<'_>,
    pose: &CameraPose<S>,
    landmark: &Landmark,
) -> Option<LandmarkTerms<S>> {
    let cam = scene.camera;
    let st = &scene.settings;
    let offset = sub3(constant3(&landmark.centroid), pose.position);
    let in_camera = pose.to_camera(constant3(&landmark.centroid));
    // The depth factor bounds the visibility: far enough behind the camera, the view
    // angles (two atan2s per evaluation) are not needed to know that the landmark is left
    // out.
    if depth_visibility(cam, in_camera[2].re(), st.sharpness) < NEGLIGIBLE_VISIBILITY {
        return None;
    }
    let visibility = smooth_visibility(cam, in_camera, st.sharpness);
    if visibility.re() < NEGLIGIBLE_VISIBILITY {
        return None;
    }
    let (mut info, d) = bearing_information(offset);
    let weight = visibility / (bearing_sigma(cam) * bearing_sigma(cam));
    for row in info.iter_mut() {
        for v in row.iter_mut() {
            *v = *v * weight;
        }
    }
    // Eq. (43): the angle between the landmark's facing and the optical axis.
    let cos = dot3(pose.optical_axis(), constant3(&landmark.facing));
    let cos = (cos * cos + st.min_facing_cos * st.min_facing_cos).sqrt();
    let f = 0.5 * (cam.fx + cam.fy);
    // Eq. (44), then the close-range correction of eq. (45).
    let sigma_d = d * d * (2f64.sqrt() * cam.pixel_noise) / (cos * (landmark.size * f));
    let variance =
        sigma_d * sigma_d + (-(d / st.close_range_distance)).exp() * st.close_range_variance;
    Some(LandmarkTerms {
        centroid_information: info,
        size_information: visibility / variance,
    })
}

/// Eq. (48): the fused information I_c + Σ v_i Σ̃_i⁻¹ + ε I at a camera pose.
pub fn fused_information<S: Real>(scene: &Scene<'_>, pose: &CameraPose<S>) -> M3<S> {
    let mut info = [[S::cst(0.0); 3]; 3];
    let mut isotropic = S::cst(scene.settings.information_floor);
    for t in scene
        .landmarks
        .iter()
        .filter_map(|l| landmark_terms(scene, pose, l))
    {
        for (row, add) in info.iter_mut().zip(&t.centroid_information) {
            for (v, a) in row.iter_mut().zip(add) {
                *v = *v + *a;
            }
        }
        isotropic = isotropic + t.size_information;
    }
    for (i, row) in info.iter_mut().enumerate() {
        row[i] = row[i] + isotropic;
    }
    info
}

/// Eq. (48): L_PUM = ln det Σ = −ln det(information) (Algorithm 1).
pub fn pum_metric<S: Real>(scene: &Scene<'_>, pose: &CameraPose<S>) -> S {
    -det3(&fused_information(scene, pose)).ln()
}

/// Eqs. (29), (37) and (40): the FIM over every feature (the landmarks' corners), each
/// weighted by its smooth visibility, in the reduced position-only form of Prop. 1, and its
/// metric −ln det(I_FIM + ε I).
pub fn feature_fim(scene: &Scene<'_>, pose: &CameraPose<f64>) -> Matrix3<f64> {
    let sigma = bearing_sigma(scene.camera);
    let mut fim = Matrix3::zeros();
    for landmark in scene.landmarks {
        for corner in &landmark.corners {
            let v = smooth_visibility(
                scene.camera,
                pose.to_camera(constant3(corner)),
                scene.settings.sharpness,
            );
            let (info, _) = bearing_information(sub3(constant3(corner), pose.position));
            fim += Matrix3::from_fn(|i, j| info[i][j]) * (v / (sigma * sigma));
        }
    }
    fim
}

pub fn feature_fim_metric(scene: &Scene<'_>, pose: &CameraPose<f64>) -> f64 {
    let fim = feature_fim(scene, pose) + Matrix3::identity() * scene.settings.information_floor;
    -fim.determinant().ln()
}

/// Eq. (29) as written, before Prop. 1: Σ v Jᵀ Σ_f⁻¹ J with J the Jacobian of the
/// camera-frame bearing vector with respect to the camera position (eqs. 34–36) and Σ_f
/// the bearing noise covariance. Kept to check Prop. 1.
pub fn camera_frame_fim(
    pose: &CameraPose<f64>,
    points: &[(Vector3<f64>, f64)],
    bearing_covariance: &Matrix3<f64>,
) -> Option<Matrix3<f64>> {
    let r_wc = Matrix3::from_fn(|i, j| pose.rotation[i][j]);
    let p_c = Vector3::from(pose.position);
    let inv = bearing_covariance.try_inverse()?;
    let mut fim = Matrix3::zeros();
    for (point, v) in points {
        let pc = r_wc.transpose() * (point - p_c);
        let d = pc.norm();
        let f = pc / d;
        // ∂f/∂pᶜ = (I − f fᵀ)/d (eq. 35), ∂pᶜ/∂p_c = −R_wcᵀ (eq. 36).
        let j = -(Matrix3::identity() - f * f.transpose()) / d * r_wc.transpose();
        fim += j.transpose() * inv * j * *v;
    }
    Some(fim)
}

/// The metric in metres: det(Σ)^{1/6} = exp(L_PUM / 6).
pub fn uncertainty_m(metric: f64) -> f64 {
    (metric / 6.0).exp()
}

/// L_PUM and its gradient with respect to the vehicle's position and (unnormalised)
/// attitude quaternion, for the optimiser.
pub fn pum_with_gradient(scene: &Scene<'_>, p: &Vector3<f64>, q: &Vector4<f64>) -> (f64, [f64; 7]) {
    type D = Dual<7>;
    let pd = [D::seed(p.x, 0), D::seed(p.y, 1), D::seed(p.z, 2)];
    let qd = [
        D::seed(q[0], 3),
        D::seed(q[1], 4),
        D::seed(q[2], 5),
        D::seed(q[3], 6),
    ];
    let pose = CameraPose::of_vehicle(scene.camera, pd, qd);
    let l = pum_metric(scene, &pose);
    (l.v, l.g)
}

/// L_PUM of the vehicle at `p` with attitude `q`.
pub fn pum_of_vehicle(scene: &Scene<'_>, p: &Vector3<f64>, q: &Vector4<f64>) -> f64 {
    let pose = CameraPose::of_vehicle(scene.camera, [p.x, p.y, p.z], [q[0], q[1], q[2], q[3]]);
    pum_metric(scene, &pose)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::fixtures::rpg;
    use crate::math::quat_from_rotation;

    /// A square gate of 1.45 m facing +x at `x` metres ahead, at the height of `z`.
    fn gate_ahead(x: f64, y: f64, z: f64) -> Landmark {
        let h = 0.725;
        let c = Vector3::new(x, y, z);
        Landmark {
            gate: 0,
            corners: vec![
                c + Vector3::new(0.0, h, h),
                c + Vector3::new(0.0, -h, h),
                c + Vector3::new(0.0, -h, -h),
                c + Vector3::new(0.0, h, -h),
            ],
            centroid: c,
            facing: Vector3::x(),
            size: 1.45,
        }
    }

    /// A camera pose whose optical axis is the world x axis (image x to −y, image y down).
    fn looking_along_x(p: Vector3<f64>) -> CameraPose<f64> {
        let r = Matrix3::from_columns(&[-Vector3::y(), -Vector3::z(), Vector3::x()]);
        CameraPose::new(p, r)
    }

    #[test]
    fn a_gate_ahead_at_3_m_gives_a_smaller_uncertainty_than_at_10_m() {
        let cam = rpg();
        let near = [gate_ahead(3.0, 0.0, 0.0)];
        let far = [gate_ahead(10.0, 0.0, 0.0)];
        let pose = looking_along_x(Vector3::zeros());
        let s = |l: &[Landmark]| {
            uncertainty_m(pum_metric(
                &Scene {
                    camera: &cam,
                    landmarks: l,
                    settings: UncertaintySettings::default(),
                },
                &pose,
            ))
        };
        let (u3, u10) = (s(&near), s(&far));
        assert!(u3 < u10, "{u3} vs {u10}");
        assert!(u3 < 0.5 && u10 < 5.0, "{u3} {u10}");
    }

    #[test]
    fn a_gate_behind_the_camera_is_left_out_without_changing_the_metric_or_its_gradient() {
        let cam = rpg();
        let ahead = [gate_ahead(4.0, 0.5, 0.2)];
        let both = [gate_ahead(4.0, 0.5, 0.2), gate_ahead(-3.0, 0.0, 0.0)];
        let scene = |landmarks| Scene {
            camera: &cam,
            landmarks,
            settings: UncertaintySettings::default(),
        };
        let pose = looking_along_x(Vector3::zeros());
        let behind = pose.to_camera([-3.0, 0.0, 0.0]);
        assert!(smooth_visibility(&cam, behind, 10.0) < NEGLIGIBLE_VISIBILITY);
        let q = quat_from_rotation(&Matrix3::from_columns(&[
            -Vector3::y(),
            -Vector3::z(),
            Vector3::x(),
        ]));
        let p = Vector3::new(0.1, -0.2, 0.3);
        let (l1, g1) = pum_with_gradient(&scene(&ahead[..]), &p, &q);
        let (l2, g2) = pum_with_gradient(&scene(&both[..]), &p, &q);
        assert_eq!(l1, l2);
        assert_eq!(g1, g2);
    }

    #[test]
    fn no_visible_gate_gives_the_regularised_worst_case() {
        let cam = rpg();
        let behind = [gate_ahead(-5.0, 0.0, 0.0), gate_ahead(-8.0, 2.0, 0.0)];
        let scene = Scene {
            camera: &cam,
            landmarks: &behind,
            settings: UncertaintySettings::default(),
        };
        let l = pum_metric(&scene, &looking_along_x(Vector3::zeros()));
        let worst = -3.0 * scene.settings.information_floor.ln();
        assert!(l.is_finite() && (l - worst).abs() < 1e-3, "{l} vs {worst}");
        let none = Scene {
            landmarks: &[],
            ..scene.clone()
        };
        assert!((pum_metric(&none, &looking_along_x(Vector3::zeros())) - worst).abs() < 1e-12);
        assert!((uncertainty_m(worst) - 10.0).abs() < 1e-9);
    }

    #[test]
    fn proposition_1_the_reduced_fim_equals_the_full_one_for_isotropic_noise() {
        let cam = rpg();
        let mut rng = crate::rng::Rng::new(11);
        for _ in 0..50 {
            let q = Vector4::new(
                rng.gaussian(),
                rng.gaussian(),
                rng.gaussian(),
                rng.gaussian(),
            )
            .normalize();
            let r = crate::math::rotation(&q);
            let pose = CameraPose::new(rng.gaussian3(3.0), r);
            let landmarks: Vec<Landmark> = (0..3)
                .map(|_| {
                    let c = rng.gaussian3(6.0);
                    gate_ahead(c.x, c.y, c.z)
                })
                .collect();
            let scene = Scene {
                camera: &cam,
                landmarks: &landmarks,
                settings: UncertaintySettings::default(),
            };
            let reduced = feature_fim(&scene, &pose);
            let sigma = bearing_sigma(&cam);
            let points: Vec<(Vector3<f64>, f64)> = landmarks
                .iter()
                .flat_map(|l| l.corners.iter())
                .map(|c| {
                    let v = smooth_visibility(&cam, pose.to_camera(constant3(c)), 10.0);
                    (*c, v)
                })
                .collect();
            let full =
                camera_frame_fim(&pose, &points, &(Matrix3::identity() * sigma * sigma)).unwrap();
            assert!(
                (full - reduced).norm() <= 1e-9 * (1.0 + full.norm()),
                "{full} vs {reduced}"
            );
            // Anisotropic noise breaks it: the test can tell the two forms apart.
            let aniso = Matrix3::from_diagonal(&Vector3::new(1.0, 4.0, 1.0)) * sigma * sigma;
            let other = camera_frame_fim(&pose, &points, &aniso).unwrap();
            if full.norm() > 1.0 {
                assert!((other - reduced).norm() > 1e-6 * full.norm());
            }
        }
    }

    #[test]
    fn the_metric_gradient_matches_finite_differences() {
        let cam = rpg();
        let landmarks = [
            gate_ahead(4.0, 1.0, 2.5),
            gate_ahead(9.0, -2.0, 1.0),
            gate_ahead(2.0, -3.0, 1.5),
        ];
        let scene = Scene {
            camera: &cam,
            landmarks: &landmarks,
            settings: UncertaintySettings::default(),
        };
        let r = crate::math::rotation_from_rpy(0.2, -0.3, 0.4);
        let q = quat_from_rotation(&r) * 1.03;
        let p = Vector3::new(0.3, -0.2, 1.1);
        let (l, g) = pum_with_gradient(&scene, &p, &q);
        assert!((l - pum_of_vehicle(&scene, &p, &q)).abs() < 1e-12);
        let eps = 1e-6;
        for i in 0..7 {
            let (mut pp, mut qp, mut pm, mut qm) = (p, q, p, q);
            if i < 3 {
                pp[i] += eps;
                pm[i] -= eps;
            } else {
                qp[i - 3] += eps;
                qm[i - 3] -= eps;
            }
            let fd =
                (pum_of_vehicle(&scene, &pp, &qp) - pum_of_vehicle(&scene, &pm, &qm)) / (2.0 * eps);
            assert!(
                (g[i] - fd).abs() < 1e-5 * (1.0 + fd.abs()),
                "{i}: {} vs {fd}",
                g[i]
            );
        }
        // Not a trivial gradient: the gates pull on both position and attitude.
        assert!(g[..3].iter().any(|x| x.abs() > 1e-2) && g[3..].iter().any(|x| x.abs() > 1e-2));
    }
}
