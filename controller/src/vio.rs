//! Visual-inertial position and velocity estimate: a Kalman filter on position, velocity and
//! the accelerometer's bias, propagated by the accelerometer at the loop rate and corrected
//! by the camera's position fixes from the gates in view
//! ([`model::perception::localisation`]).
//!
//! Why this is the part that fails: between fixes the estimate integrates the accelerometer,
//! so a bias the filter has not learnt yet moves it by ½ b t², 0.2 m after 2 s at 0.1 m/s².
//! A trajectory that keeps gates in view (the paper's PUM, FOV and LA objectives) keeps the
//! fixes coming and the bias observed; a time-optimal one looks away for seconds.
//!
//! The attitude is the caller's (an attitude estimate from gyroscopes and gravity, as is
//! usual in loosely coupled visual-inertial filters; `flightd fly --vision` passes the
//! simulator's measured attitude). Fixed sizes, no allocation.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

type Matrix9 = SMatrix<f64, 9, 9>;
type Vector9 = SVector<f64, 9>;

/// Noise model and priors, with defaults for a racing quadrotor's MEMS IMU.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VioSettings {
    /// Accelerometer white noise per reading [m/s²] (default 0.2: vibration at 100 Hz;
    /// one reading per `predict`, whatever its dt).
    pub accel_noise: f64,
    /// Random walk of the accelerometer bias [m/s² per √s] (default 0.01).
    pub bias_walk: f64,
    /// Prior standard deviations of the position [m], velocity [m/s] and bias [m/s²]
    /// (defaults 0.05, 0.05, 0.15: the start is surveyed, the bias is not).
    pub position_prior: f64,
    pub velocity_prior: f64,
    pub bias_prior: f64,
    /// Fixes whose squared Mahalanobis distance from the estimate exceeds this are rejected
    /// as outliers (default 16.3: the 99.9% point of χ² with 3 degrees of freedom, about
    /// 4 standard deviations).
    pub outlier_chi2: f64,
}

impl Default for VioSettings {
    fn default() -> Self {
        VioSettings {
            accel_noise: 0.2,
            bias_walk: 0.01,
            position_prior: 0.05,
            velocity_prior: 0.05,
            bias_prior: 0.15,
            outlier_chi2: 16.3,
        }
    }
}

/// What a fix did to the estimate.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FixOutcome {
    Taken,
    /// Outside the outlier gate, or its covariance was not usable.
    Rejected,
}

/// The filter: state (p, v, b) with p, v in the world and b in the body frame.
#[derive(Clone, Debug)]
pub struct Vio {
    settings: VioSettings,
    x: Vector9,
    p: Matrix9,
    gravity: Vector3<f64>,
}

impl Vio {
    /// Start at `position` with `velocity` (world frame); `gravity` [m/s²] points down −z.
    pub fn new(
        settings: VioSettings,
        position: Vector3<f64>,
        velocity: Vector3<f64>,
        gravity: f64,
    ) -> Vio {
        let mut x = Vector9::zeros();
        x.fixed_rows_mut::<3>(0).copy_from(&position);
        x.fixed_rows_mut::<3>(3).copy_from(&velocity);
        let mut p = Matrix9::zeros();
        for i in 0..3 {
            p[(i, i)] = settings.position_prior.powi(2);
            p[(3 + i, 3 + i)] = settings.velocity_prior.powi(2);
            p[(6 + i, 6 + i)] = settings.bias_prior.powi(2);
        }
        Vio {
            settings,
            x,
            p,
            gravity: Vector3::new(0.0, 0.0, -gravity),
        }
    }

    pub fn position(&self) -> Vector3<f64> {
        self.x.fixed_rows::<3>(0).into_owned()
    }

    pub fn velocity(&self) -> Vector3<f64> {
        self.x.fixed_rows::<3>(3).into_owned()
    }

    pub fn bias(&self) -> Vector3<f64> {
        self.x.fixed_rows::<3>(6).into_owned()
    }

    /// The position's standard deviation, √(trace / 3) [m].
    pub fn position_sigma(&self) -> f64 {
        (self.p.fixed_view::<3, 3>(0, 0).trace() / 3.0).sqrt()
    }

    /// Propagate by `dt` with the accelerometer's specific force `accel` (body frame) at
    /// attitude `r_wb`: a = R (a_m − b) + g, constant over the step.
    pub fn predict(&mut self, accel: &Vector3<f64>, r_wb: &Matrix3<f64>, dt: f64) {
        if !(dt > 0.0 && dt.is_finite() && accel.iter().chain(r_wb.iter()).all(|a| a.is_finite())) {
            return;
        }
        let a = r_wb * (accel - self.bias()) + self.gravity;
        let (p, v) = (self.position(), self.velocity());
        self.x
            .fixed_rows_mut::<3>(0)
            .copy_from(&(p + v * dt + a * (0.5 * dt * dt)));
        self.x.fixed_rows_mut::<3>(3).copy_from(&(v + a * dt));
        let mut f = Matrix9::identity();
        f.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(Matrix3::identity() * dt));
        f.fixed_view_mut::<3, 3>(0, 6)
            .copy_from(&(-r_wb * (0.5 * dt * dt)));
        f.fixed_view_mut::<3, 3>(3, 6).copy_from(&(-r_wb * dt));
        // The accelerometer's noise enters like the bias; the bias walks.
        let mut g = SMatrix::<f64, 9, 3>::zeros();
        g.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(r_wb * (0.5 * dt * dt)));
        g.fixed_view_mut::<3, 3>(3, 0).copy_from(&(r_wb * dt));
        let mut q = g * g.transpose() * self.settings.accel_noise.powi(2);
        for i in 6..9 {
            q[(i, i)] += self.settings.bias_walk.powi(2) * dt;
        }
        self.p = f * self.p * f.transpose() + q;
    }

    /// Correct with a position fix of covariance `covariance` (Joseph form, so that the
    /// covariance stays symmetric and positive definite).
    pub fn correct(&mut self, position: &Vector3<f64>, covariance: &Matrix3<f64>) -> FixOutcome {
        if !position
            .iter()
            .chain(covariance.iter())
            .all(|x| x.is_finite())
        {
            return FixOutcome::Rejected;
        }
        let innovation = position - self.position();
        let s = self.p.fixed_view::<3, 3>(0, 0) + covariance;
        let Some(s_inv) = s.try_inverse() else {
            return FixOutcome::Rejected;
        };
        if (innovation.transpose() * s_inv * innovation)[0] > self.settings.outlier_chi2 {
            return FixOutcome::Rejected;
        }
        let k: SMatrix<f64, 9, 3> = self.p.fixed_view::<9, 3>(0, 0) * s_inv;
        self.x += k * innovation;
        let mut i_kh = Matrix9::identity();
        let left = i_kh.fixed_view::<9, 3>(0, 0) - k;
        i_kh.fixed_view_mut::<9, 3>(0, 0).copy_from(&left);
        self.p = i_kh * self.p * i_kh.transpose() + k * covariance * k.transpose();
        FixOutcome::Taken
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const G: f64 = 9.81;

    /// A vehicle hovering at the origin: the accelerometer reads +g up, plus `bias`.
    fn hover_reading(bias: &Vector3<f64>) -> Vector3<f64> {
        Vector3::new(0.0, 0.0, G) + bias
    }

    #[test]
    fn without_fixes_an_unknown_bias_drifts_the_estimate_by_half_b_t_squared() {
        let bias = Vector3::new(0.1, 0.0, 0.0);
        let mut vio = Vio::new(
            VioSettings::default(),
            Vector3::zeros(),
            Vector3::zeros(),
            G,
        );
        for _ in 0..200 {
            vio.predict(&hover_reading(&bias), &Matrix3::identity(), 0.01);
        }
        // 2 s: ½ · 0.1 · 2² = 0.2 m, and the filter knows it is that unsure.
        assert!((vio.position().x - 0.2).abs() < 1e-9, "{}", vio.position());
        assert!(vio.position_sigma() > 0.15, "{}", vio.position_sigma());
    }

    #[test]
    fn fixes_hold_the_position_and_teach_the_filter_the_bias() {
        let bias = Vector3::new(0.1, -0.05, 0.08);
        let mut vio = Vio::new(
            VioSettings::default(),
            Vector3::zeros(),
            Vector3::zeros(),
            G,
        );
        let mut rng = model::rng::Rng::new(5);
        let fix_cov = Matrix3::identity() * 0.1f64.powi(2);
        let mut taken = 0;
        for k in 0..999 {
            vio.predict(&hover_reading(&bias), &Matrix3::identity(), 0.01);
            if k % 3 == 0 {
                let noise = Vector3::new(rng.gaussian(), rng.gaussian(), rng.gaussian()) * 0.1;
                taken += usize::from(vio.correct(&noise, &fix_cov) == FixOutcome::Taken);
            }
        }
        // The outlier gate drops about one honest fix in a thousand.
        assert!(taken >= 330, "{taken} of 333 fixes taken");
        assert!(vio.position().norm() < 0.1, "{}", vio.position());
        assert!(
            (vio.bias() - bias).norm() < 0.03,
            "{} vs {bias}",
            vio.bias()
        );
        // The covariance stays symmetric and positive definite.
        assert!((vio.p - vio.p.transpose()).amax() < 1e-12);
        assert!(vio.p.cholesky().is_some());
    }

    #[test]
    fn a_fix_far_outside_the_estimate_is_rejected_and_changes_nothing() {
        let mut vio = Vio::new(
            VioSettings::default(),
            Vector3::zeros(),
            Vector3::zeros(),
            G,
        );
        let before = vio.position();
        let far = Vector3::new(5.0, 0.0, 0.0);
        let cov = Matrix3::identity() * 0.01;
        assert_eq!(vio.correct(&far, &cov), FixOutcome::Rejected);
        assert_eq!(vio.position(), before);
        let nan = Vector3::new(f64::NAN, 0.0, 0.0);
        assert_eq!(vio.correct(&nan, &cov), FixOutcome::Rejected);
        vio.predict(
            &Vector3::new(f64::NAN, 0.0, 0.0),
            &Matrix3::identity(),
            0.01,
        );
        assert!(vio.position().iter().all(|x| x.is_finite()));
    }
}
