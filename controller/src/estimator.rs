//! Online estimate of the two model parameters a racing quadrotor gets most wrong: the
//! thrust-to-mass ratio (a battery sags, a camera is added) and the drag coefficients.
//!
//! Why: a controller that predicts 10% too much acceleration from every newton of thrust
//! falls behind on every straight and swings wide in every turn; integral action on the
//! position error reacts too late at 15 m/s. Both parameters enter the translational
//! dynamics (paper eq. 3) linearly,
//!
//! ```text
//!   v̇ − g = k · (f_T / m) R e_z  −  s · R D Rᵀ v
//! ```
//!
//! so recursive least squares over the velocity increments between ticks estimates the
//! thrust gain `k` (the true mass is m / k) and the drag scale `s` at a cost of a few dozen
//! flops per tick. Exponential forgetting tracks slow changes; the covariance is bounded by
//! its prior so it does not wind up while a direction is not excited (no drag information
//! in hover). Allocation-free.

use model::Vehicle;
use model::math::rotation;
use model::state::idx;
use nalgebra::{Matrix2, Vector2, Vector3, Vector4};

use model::dynamics::StateVector;

/// Tuning of the estimator, with defaults.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EstimatorSettings {
    /// Forgetting factor per update (default 0.997: a memory of about 3 s at 100 Hz).
    pub forgetting: f64,
    /// Standard deviation of one measured acceleration component [m/s²] (default 3, what
    /// differencing velocities with 2 cm/s noise over 10 ms gives). Only the ratio to the
    /// prior matters.
    pub acceleration_noise: f64,
    /// Prior standard deviation of the thrust gain (default 0.1).
    pub thrust_gain_prior: f64,
    /// Prior standard deviation of the drag scale (default 0.5).
    pub drag_scale_prior: f64,
    /// The estimates are clamped to these ranges (defaults [0.6, 1.4] and [0, 3]).
    pub thrust_gain_range: (f64, f64),
    pub drag_scale_range: (f64, f64),
    /// Updates are skipped for tick intervals outside (0, max_interval] [s] (default 0.05):
    /// a stalled loop's velocity difference is not an acceleration.
    pub max_interval: f64,
}

impl Default for EstimatorSettings {
    fn default() -> Self {
        EstimatorSettings {
            forgetting: 0.997,
            acceleration_noise: 3.0,
            thrust_gain_prior: 0.1,
            drag_scale_prior: 0.5,
            thrust_gain_range: (0.6, 1.4),
            drag_scale_range: (0.0, 3.0),
            max_interval: 0.05,
        }
    }
}

/// Recursive least-squares estimate of θ = (thrust gain k, drag scale s).
#[derive(Clone, Debug)]
pub struct ParameterEstimator {
    settings: EstimatorSettings,
    mass: f64,
    drag: Vector3<f64>,
    gravity: f64,
    theta: Vector2<f64>,
    covariance: Matrix2<f64>,
    prior: Matrix2<f64>,
}

impl ParameterEstimator {
    /// Starts at the nominal vehicle (k = s = 1).
    pub fn new(vehicle: &Vehicle, settings: EstimatorSettings) -> ParameterEstimator {
        let prior = Matrix2::new(
            settings.thrust_gain_prior.powi(2),
            0.0,
            0.0,
            settings.drag_scale_prior.powi(2),
        );
        ParameterEstimator {
            settings,
            mass: vehicle.mass,
            drag: vehicle.drag,
            gravity: vehicle.gravity,
            theta: Vector2::new(1.0, 1.0),
            covariance: prior,
            prior,
        }
    }

    pub fn reset(&mut self) {
        self.theta = Vector2::new(1.0, 1.0);
        self.covariance = self.prior;
    }

    /// Thrust gain k: the vehicle behaves as if its mass were m / k.
    pub fn thrust_gain(&self) -> f64 {
        self.theta[0]
    }

    pub fn drag_scale(&self) -> f64 {
        self.theta[1]
    }

    /// The mass the controller's model should use.
    pub fn mass(&self) -> f64 {
        self.mass / self.theta[0]
    }

    pub fn drag(&self) -> Vector3<f64> {
        self.drag * self.theta[1]
    }

    /// One update from the state estimates at the start and end of an interval of `dt`
    /// seconds. The thrust block of each state is the thrust the motors delivered (the
    /// controller's expectation), averaged over the interval like the attitude and velocity.
    /// Returns false when the interval was skipped.
    pub fn update(&mut self, start: &StateVector, end: &StateVector, dt: f64) -> bool {
        let s = self.settings;
        if !(dt > 0.0 && dt <= s.max_interval) {
            return false;
        }
        let v0: Vector3<f64> = start.fixed_rows::<3>(idx::V).into_owned();
        let v1: Vector3<f64> = end.fixed_rows::<3>(idx::V).into_owned();
        let measured = (v1 - v0) / dt + Vector3::new(0.0, 0.0, self.gravity);
        // Regressors at both ends, averaged (trapezoidal rule over the interval).
        let thrust_dir = |x: &StateVector| {
            let q: Vector4<f64> = x.fixed_rows::<4>(idx::Q).into_owned();
            let f: Vector4<f64> = x.fixed_rows::<4>(idx::F).into_owned();
            rotation(&q).column(2) * (f.sum() / self.mass)
        };
        let drag_acc = |x: &StateVector| {
            let q: Vector4<f64> = x.fixed_rows::<4>(idx::Q).into_owned();
            let r = rotation(&q);
            let v: Vector3<f64> = x.fixed_rows::<3>(idx::V).into_owned();
            r * (self.drag.component_mul(&(r.transpose() * v)))
        };
        let phi_thrust = (thrust_dir(start) + thrust_dir(end)) * 0.5;
        let phi_drag = -(drag_acc(start) + drag_acc(end)) * 0.5;
        if !(measured
            .iter()
            .chain(phi_thrust.iter())
            .chain(phi_drag.iter()))
        .all(|v| v.is_finite())
        {
            return false;
        }

        // Forgetting, bounded by the prior so unexcited directions do not wind up.
        self.covariance /= s.forgetting;
        let trace = self.covariance.trace();
        let limit = self.prior.trace();
        if trace > limit {
            self.covariance *= limit / trace;
        }
        // Three scalar measurements, normalised by their noise.
        for i in 0..3 {
            let h = Vector2::new(phi_thrust[i], phi_drag[i]) / s.acceleration_noise;
            let y = measured[i] / s.acceleration_noise;
            let ph = self.covariance * h;
            let gain = ph / (1.0 + h.dot(&ph));
            self.theta += gain * (y - h.dot(&self.theta));
            self.covariance -= gain * ph.transpose();
        }
        self.theta[0] = self.theta[0].clamp(s.thrust_gain_range.0, s.thrust_gain_range.1);
        self.theta[1] = self.theta[1].clamp(s.drag_scale_range.0, s.drag_scale_range.1);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::dynamics::{Dynamics, Input};
    use model::rng::Rng;

    use crate::test_support::rpg;

    /// Fly a tilted, accelerating vehicle whose true mass and drag differ from the nominal
    /// ones and feed the estimator noisy velocities.
    fn fly(truth: &Vehicle, nominal: &Vehicle, noise: f64, seconds: f64) -> ParameterEstimator {
        let dynamics = Dynamics::new(truth.clone());
        let mut est = ParameterEstimator::new(nominal, EstimatorSettings::default());
        let hover = nominal.hover_thrusts().unwrap();
        let mut x = model::State::at_rest(Vector3::new(0.0, 0.0, 5.0), hover).to_vector();
        let mut rng = Rng::new(3);
        let mut measured = x;
        let ticks = (seconds / 0.01) as usize;
        for k in 0..ticks {
            // Rotor thrust rates that weave: roll, pitch and collective all vary.
            let t = k as f64 * 0.01;
            let u = Input::new(
                8.0 * (3.0 * t).sin(),
                -8.0 * (3.0 * t).sin(),
                6.0 * (2.0 * t).cos(),
                -6.0 * (2.0 * t).cos(),
            );
            for _ in 0..10 {
                x = dynamics.rk4(&x, &u, 0.001);
            }
            let mut next = x;
            for i in 0..3 {
                next[idx::V + i] += noise * rng.gaussian();
            }
            est.update(&measured, &next, 0.01);
            measured = next;
        }
        est
    }

    #[test]
    fn nominal_vehicle_keeps_unit_parameters() {
        let v = rpg();
        let est = fly(&v, &v, 0.0, 3.0);
        assert!(
            (est.thrust_gain() - 1.0).abs() < 5e-3,
            "{}",
            est.thrust_gain()
        );
        assert!(
            (est.drag_scale() - 1.0).abs() < 2e-2,
            "{}",
            est.drag_scale()
        );
    }

    #[test]
    fn heavier_draggier_vehicle_is_identified_through_noise() {
        let v = rpg();
        let truth = v.scaled(1.1, 1.0, 1.5);
        let est = fly(&truth, &v, 0.02, 8.0);
        assert!(
            (est.mass() / v.mass - 1.1).abs() < 0.02,
            "mass ratio {}",
            est.mass() / v.mass
        );
        assert!(
            (est.drag_scale() - 1.5).abs() < 0.3,
            "drag scale {}",
            est.drag_scale()
        );
    }

    #[test]
    fn stalled_or_non_finite_intervals_are_skipped() {
        let v = rpg();
        let mut est = ParameterEstimator::new(&v, EstimatorSettings::default());
        let x = model::State::at_rest(Vector3::zeros(), v.hover_thrusts().unwrap()).to_vector();
        assert!(!est.update(&x, &x, 0.5));
        assert!(!est.update(&x, &x, 0.0));
        let mut bad = x;
        bad[idx::V] = f64::NAN;
        assert!(!est.update(&x, &bad, 0.01));
        assert_eq!(est.thrust_gain(), 1.0);
    }
}
