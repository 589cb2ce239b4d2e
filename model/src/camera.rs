//! Equidistant fisheye camera (paper Sec. IV-A, eqs. 21–27), body→camera extrinsics and the
//! azimuth / elevation / depth visibility test of eqs. (8)–(11).
//!
//! Camera frame: z along the optical axis, x to the right of the image, y down.
//! The camera is mounted at `t_bc` (body frame) and pitched **up** by the tilt angle, as on a
//! racing drone, so that it looks ahead when the vehicle pitches forward.

use nalgebra::{Matrix3, Vector2, Vector3};

/// Intrinsics, field of view, mounting and image noise of one camera.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    pub name: String,
    pub width_px: u32,
    pub height_px: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Half-angles of the field of view used by eq. (11) [rad].
    pub azimuth_max: f64,
    pub elevation_max: f64,
    /// Minimum depth of a visible landmark [m].
    pub depth_min: f64,
    /// Upward tilt of the optical axis about body y [rad].
    pub tilt: f64,
    /// Camera position in the body frame [m].
    pub position_body: Vector3<f64>,
    /// Image noise standard deviation σ [px] (isotropic, eq. 28).
    pub pixel_noise: f64,
}

/// Angular coordinates of a point in the camera frame (eqs. 9–10).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ViewAngles {
    /// θ = atan2(X, Z)
    pub azimuth: f64,
    /// φ = atan2(Y, √(X² + Z²))
    pub elevation: f64,
    /// Z
    pub depth: f64,
}

impl Camera {
    /// Rotation body→camera frame axes: columns are the camera axes expressed in the body.
    pub fn body_to_camera_rotation(&self) -> Matrix3<f64> {
        let (s, c) = self.tilt.sin_cos();
        let x_c = Vector3::new(0.0, -1.0, 0.0);
        let z_c = Vector3::new(c, 0.0, s);
        let y_c = z_c.cross(&x_c);
        Matrix3::from_columns(&[x_c, y_c, z_c])
    }

    /// Eq. (8): a world point in the camera frame, for the vehicle at `p` with attitude `r_wb`.
    pub fn world_to_camera(
        &self,
        p: &Vector3<f64>,
        r_wb: &Matrix3<f64>,
        point: &Vector3<f64>,
    ) -> Vector3<f64> {
        self.body_to_camera_rotation().transpose()
            * (r_wb.transpose() * (point - p) - self.position_body)
    }

    /// Camera position and optical axis (z_c) in the world frame.
    pub fn pose_in_world(
        &self,
        p: &Vector3<f64>,
        r_wb: &Matrix3<f64>,
    ) -> (Vector3<f64>, Matrix3<f64>) {
        (
            p + r_wb * self.position_body,
            r_wb * self.body_to_camera_rotation(),
        )
    }

    /// Eqs. (21)–(24): project a camera-frame point to pixels; `None` for the point at the
    /// camera centre or on the optical axis behind it (θ = π).
    pub fn project(&self, pc: &Vector3<f64>) -> Option<Vector2<f64>> {
        let rho = (pc.x * pc.x + pc.y * pc.y).sqrt();
        let incidence = rho.atan2(pc.z);
        if pc.norm() == 0.0 || (rho == 0.0 && pc.z < 0.0) {
            return None;
        }
        let (xn, yn) = if rho > 0.0 {
            (incidence * pc.x / rho, incidence * pc.y / rho)
        } else {
            (0.0, 0.0)
        };
        Some(Vector2::new(self.fx * xn + self.cx, self.fy * yn + self.cy))
    }

    /// Eqs. (25)–(27): unit bearing vector of a pixel.
    pub fn bearing(&self, px: &Vector2<f64>) -> Vector3<f64> {
        let xn = (px.x - self.cx) / self.fx;
        let yn = (px.y - self.cy) / self.fy;
        let incidence = (xn * xn + yn * yn).sqrt();
        let k = if incidence > 1e-12 {
            incidence.sin() / incidence
        } else {
            1.0
        };
        Vector3::new(k * xn, k * yn, incidence.cos())
    }

    /// Eqs. (9)–(10).
    pub fn view_angles(pc: &Vector3<f64>) -> ViewAngles {
        ViewAngles {
            azimuth: pc.x.atan2(pc.z),
            elevation: pc.y.atan2((pc.x * pc.x + pc.z * pc.z).sqrt()),
            depth: pc.z,
        }
    }

    /// Eq. (11): hard visibility test of a camera-frame point.
    pub fn is_visible(&self, pc: &Vector3<f64>) -> bool {
        let a = Self::view_angles(pc);
        a.azimuth.abs() <= self.azimuth_max
            && a.elevation.abs() <= self.elevation_max
            && a.depth >= self.depth_min
    }
}

#[cfg(test)]
pub(crate) mod fixtures {
    use super::*;

    /// The RPG camera of `configs/cameras/rpg.toml`.
    pub fn rpg() -> Camera {
        Camera {
            name: "rpg".into(),
            width_px: 640,
            height_px: 360,
            fx: 286.0,
            fy: 286.0,
            cx: 320.0,
            cy: 180.0,
            azimuth_max: (128.1f64 / 2.0).to_radians(),
            elevation_max: (72.9f64 / 2.0).to_radians(),
            depth_min: 0.3,
            tilt: 30f64.to_radians(),
            position_body: Vector3::zeros(),
            pixel_noise: 10.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn point_on_the_optical_axis_projects_to_the_principal_point() {
        let cam = fixtures::rpg();
        let px = cam.project(&Vector3::new(0.0, 0.0, 5.0)).unwrap();
        assert!((px - Vector2::new(cam.cx, cam.cy)).norm() < 1e-12);
    }

    #[test]
    fn equidistant_radius_is_proportional_to_the_incidence_angle() {
        let cam = fixtures::rpg();
        // 45° to the right of the axis: r = f θ = 286 π/4.
        let px = cam.project(&Vector3::new(1.0, 0.0, 1.0)).unwrap();
        assert!((px.x - (cam.cx + 286.0 * std::f64::consts::FRAC_PI_4)).abs() < 1e-9);
        assert!((px.y - cam.cy).abs() < 1e-12);
        // Beyond 90°: still projects (fisheye), further out.
        let behind = cam.project(&Vector3::new(0.0, 1.0, -0.2)).unwrap();
        assert!(behind.y - cam.cy > 286.0 * std::f64::consts::FRAC_PI_2);
    }

    #[test]
    fn bearing_inverts_projection() {
        let cam = fixtures::rpg();
        for p in [
            Vector3::new(0.3, -0.2, 2.0),
            Vector3::new(-4.0, 1.0, 1.5),
            Vector3::new(2.0, 2.0, -0.5),
        ] {
            let b = cam.bearing(&cam.project(&p).unwrap());
            assert!(
                (b - p.normalize()).norm() < 1e-12,
                "{b} vs {}",
                p.normalize()
            );
        }
    }

    #[test]
    fn tilted_camera_sees_ahead_and_up() {
        let cam = fixtures::rpg();
        let r = Matrix3::identity();
        let p = Vector3::zeros();
        // Straight ahead, slightly up: in view. Behind: not. Too close: not.
        assert!(cam.is_visible(&cam.world_to_camera(&p, &r, &Vector3::new(5.0, 0.0, 1.0))));
        assert!(!cam.is_visible(&cam.world_to_camera(&p, &r, &Vector3::new(-5.0, 0.0, 0.0))));
        assert!(!cam.is_visible(&cam.world_to_camera(&p, &r, &Vector3::new(0.2, 0.0, 0.1))));
        // The optical axis points 30° above the body x axis.
        let (_, r_wc) = cam.pose_in_world(&p, &r);
        let axis = r_wc.column(2);
        assert!((axis[2].atan2(axis[0]) - 30f64.to_radians()).abs() < 1e-12);
        // Field-of-view edges in the camera's own frame: half-angles 64.05° and 36.45°.
        let at = |az: f64, el: f64| {
            let (az, el) = (az.to_radians(), el.to_radians());
            Vector3::new(az.sin() * el.cos(), el.sin(), az.cos() * el.cos()) * 4.0
        };
        assert!(cam.is_visible(&at(63.0, 0.0)) && !cam.is_visible(&at(65.0, 0.0)));
        assert!(cam.is_visible(&at(0.0, -36.0)) && !cam.is_visible(&at(0.0, 37.0)));
    }
}
