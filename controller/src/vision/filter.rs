//! The visual-inertial filter: an error-state-free extended Kalman filter on position,
//! velocity, the accelerometer's bias and its scale-factor and misalignment error, propagated
//! by the accelerometer and corrected by the camera's position fixes.
//!
//! The accelerometer reads a_m = (I + S) f + b + n for the true specific force f (body
//! frame). The filter carries E with f ≈ (I − E)(a_m − b), so E = I − (I + S)⁻¹ ≈ S: the
//! world acceleration is a = R (I − E)(a_m − b) + g. E's column j multiplies the reading's
//! axis j: in a race the thrust axis (z) swings from hover to several g, which is what makes
//! E's third column observable apart from the bias; its first two columns multiply small
//! lateral readings (drag) and stay near their prior, where they matter little.
//!
//! Fixed sizes, no allocation. The state is 18 long: p (0..3), v (3..6), b (6..9) and E row by
//! row (9..18).

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

pub const NX: usize = 18;
pub type StateVector = SVector<f64, NX>;
pub type Covariance = SMatrix<f64, NX, NX>;

/// Offsets into the state.
pub mod idx {
    pub const P: usize = 0;
    pub const V: usize = 3;
    pub const B: usize = 6;
    pub const E: usize = 9;
}

/// Noise model and priors, with defaults for a racing quadrotor's MEMS IMU.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VioSettings {
    /// Accelerometer white noise per reading [m/s²] (default 0.2: frame vibration at 100 Hz;
    /// one reading per `predict`, whatever its dt).
    pub accel_noise: f64,
    /// Random walk of the accelerometer bias [m/s² per √s] (default 0.01).
    pub bias_walk: f64,
    /// Random walk of each scale and misalignment entry [1/√s] (default 1e-4).
    pub scale_walk: f64,
    /// Prior standard deviations of the position [m], velocity [m/s], bias [m/s²] and of each
    /// scale and misalignment entry (defaults 0.05, 0.05, 0.15, 0.02: the start is surveyed,
    /// the IMU is not calibrated better than 2%).
    pub position_prior: f64,
    pub velocity_prior: f64,
    pub bias_prior: f64,
    pub scale_prior: f64,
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
            scale_walk: 1e-4,
            position_prior: 0.05,
            velocity_prior: 0.05,
            bias_prior: 0.15,
            scale_prior: 0.02,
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

/// One accelerometer reading over `dt`, with the attitude (body → world) at the interval's
/// middle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImuInput {
    pub accel: Vector3<f64>,
    pub r_wb: Matrix3<f64>,
    pub dt: f64,
}

/// The filter's estimate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Estimate {
    pub x: StateVector,
    pub p: Covariance,
}

impl Estimate {
    /// At `position` with `velocity`, the IMU's errors at their priors.
    pub fn new(settings: &VioSettings, position: Vector3<f64>, velocity: Vector3<f64>) -> Self {
        let mut x = StateVector::zeros();
        x.fixed_rows_mut::<3>(idx::P).copy_from(&position);
        x.fixed_rows_mut::<3>(idx::V).copy_from(&velocity);
        let mut p = Covariance::zeros();
        for i in 0..3 {
            p[(idx::P + i, idx::P + i)] = settings.position_prior.powi(2);
            p[(idx::V + i, idx::V + i)] = settings.velocity_prior.powi(2);
            p[(idx::B + i, idx::B + i)] = settings.bias_prior.powi(2);
        }
        for i in idx::E..NX {
            p[(i, i)] = settings.scale_prior.powi(2);
        }
        Estimate { x, p }
    }

    pub fn position(&self) -> Vector3<f64> {
        self.x.fixed_rows::<3>(idx::P).into_owned()
    }

    pub fn velocity(&self) -> Vector3<f64> {
        self.x.fixed_rows::<3>(idx::V).into_owned()
    }

    pub fn bias(&self) -> Vector3<f64> {
        self.x.fixed_rows::<3>(idx::B).into_owned()
    }

    /// E: the learnt scale-factor and misalignment error.
    pub fn scale_error(&self) -> Matrix3<f64> {
        Matrix3::from_fn(|i, j| self.x[idx::E + 3 * i + j])
    }

    /// The position's standard deviation, √(trace / 3) [m].
    pub fn position_sigma(&self) -> f64 {
        (self.p.fixed_view::<3, 3>(idx::P, idx::P).trace() / 3.0).sqrt()
    }

    pub fn is_finite(&self) -> bool {
        self.x.iter().chain(self.p.iter()).all(|v| v.is_finite())
    }
}

/// The world acceleration a = R (I − E)(a_m − b) + g of `x` for `input`, and its Jacobian
/// with respect to (b, E) (3 × 12).
pub fn acceleration(
    x: &StateVector,
    input: &ImuInput,
    gravity: &Vector3<f64>,
) -> (Vector3<f64>, SMatrix<f64, 3, 12>) {
    let b = x.fixed_rows::<3>(idx::B).into_owned();
    let e = Matrix3::from_fn(|i, j| x[idx::E + 3 * i + j]);
    let u = input.accel - b;
    let r = &input.r_wb;
    let a = r * (u - e * u) + gravity;
    let mut jac = SMatrix::<f64, 3, 12>::zeros();
    jac.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(-r * (Matrix3::identity() - e)));
    // ∂(E u)/∂E_ij = e_i u_j.
    for i in 0..3 {
        for j in 0..3 {
            jac.fixed_view_mut::<3, 1>(0, 3 + 3 * i + j)
                .copy_from(&(-r.column(i) * u[j]));
        }
    }
    (a, jac)
}

/// The filter's law: propagation and correction of an [`Estimate`].
#[derive(Clone, Copy, Debug)]
pub struct Vio {
    pub settings: VioSettings,
    gravity: Vector3<f64>,
}

impl Vio {
    /// `gravity` [m/s²] points down −z.
    pub fn new(settings: VioSettings, gravity: f64) -> Vio {
        Vio {
            settings,
            gravity: Vector3::new(0.0, 0.0, -gravity),
        }
    }

    /// The state after `input` (constant acceleration over its dt) and the transition's
    /// Jacobian.
    pub fn transition(&self, x: &StateVector, input: &ImuInput) -> (StateVector, Covariance) {
        let dt = input.dt;
        let (a, jac) = acceleration(x, input, &self.gravity);
        let mut next = *x;
        let (p, v) = (
            x.fixed_rows::<3>(idx::P).into_owned(),
            x.fixed_rows::<3>(idx::V).into_owned(),
        );
        next.fixed_rows_mut::<3>(idx::P)
            .copy_from(&(p + v * dt + a * (0.5 * dt * dt)));
        next.fixed_rows_mut::<3>(idx::V).copy_from(&(v + a * dt));
        let mut f = Covariance::identity();
        f.fixed_view_mut::<3, 3>(idx::P, idx::V)
            .copy_from(&(Matrix3::identity() * dt));
        f.fixed_view_mut::<3, 12>(idx::P, idx::B)
            .copy_from(&(jac * (0.5 * dt * dt)));
        f.fixed_view_mut::<3, 12>(idx::V, idx::B)
            .copy_from(&(jac * dt));
        (next, f)
    }

    /// Propagate by one reading; a non-finite or non-positive input changes nothing.
    pub fn predict(&self, est: &mut Estimate, input: &ImuInput) {
        let finite = input
            .accel
            .iter()
            .chain(input.r_wb.iter())
            .all(|a| a.is_finite());
        if !(input.dt > 0.0 && input.dt.is_finite() && finite) {
            return;
        }
        let (next, f) = self.transition(&est.x, input);
        let dt = input.dt;
        // The accelerometer's noise enters as the acceleration does; the errors walk.
        let mut g = SMatrix::<f64, NX, 3>::zeros();
        g.fixed_view_mut::<3, 3>(idx::P, 0)
            .copy_from(&(input.r_wb * (0.5 * dt * dt)));
        g.fixed_view_mut::<3, 3>(idx::V, 0)
            .copy_from(&(input.r_wb * dt));
        let mut q = g * g.transpose() * self.settings.accel_noise.powi(2);
        for i in idx::B..idx::E {
            q[(i, i)] += self.settings.bias_walk.powi(2) * dt;
        }
        for i in idx::E..NX {
            q[(i, i)] += self.settings.scale_walk.powi(2) * dt;
        }
        est.x = next;
        est.p = f * est.p * f.transpose() + q;
    }

    /// Correct with a position fix of covariance `covariance` taken `ahead` seconds after the
    /// estimate's time (z = p + v·ahead; Joseph form, so that the covariance stays symmetric
    /// and positive definite).
    pub fn correct(
        &self,
        est: &mut Estimate,
        position: &Vector3<f64>,
        covariance: &Matrix3<f64>,
        ahead: f64,
    ) -> FixOutcome {
        if !position
            .iter()
            .chain(covariance.iter())
            .all(|x| x.is_finite())
            || !ahead.is_finite()
        {
            return FixOutcome::Rejected;
        }
        let mut h = SMatrix::<f64, 3, NX>::zeros();
        h.fixed_view_mut::<3, 3>(0, idx::P)
            .copy_from(&Matrix3::identity());
        h.fixed_view_mut::<3, 3>(0, idx::V)
            .copy_from(&(Matrix3::identity() * ahead));
        let innovation = position - h * est.x;
        let ph: SMatrix<f64, NX, 3> = est.p * h.transpose();
        let s = h * ph + covariance;
        let Some(s_inv) = s.try_inverse() else {
            return FixOutcome::Rejected;
        };
        if (innovation.transpose() * s_inv * innovation)[0] > self.settings.outlier_chi2 {
            return FixOutcome::Rejected;
        }
        let k = ph * s_inv;
        est.x += k * innovation;
        let i_kh = Covariance::identity() - k * h;
        est.p = i_kh * est.p * i_kh.transpose() + k * covariance * k.transpose();
        FixOutcome::Taken
    }
}
