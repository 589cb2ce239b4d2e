//! The accelerometer a visual-inertial estimator integrates: the specific force over one
//! control tick, in the body frame at the tick's start, with a constant bias, scale-factor
//! and misalignment error per flight and white noise per reading. The bias a filter learns
//! in the hover before the race; the scale and misalignment error grows with the thrust
//! and turns with it, so in a race it is a bias that keeps changing. Computed from the simulated truth's velocity change, so it is
//! what a delta-velocity IMU with coning compensation reports over the tick.

use model::rng::Rng;
use nalgebra::{Matrix3, Vector3};

/// The accelerometer's errors, with defaults for a racing quadrotor's MEMS part.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImuSettings {
    /// Standard deviation of the constant bias, per axis [m/s²] (default 0.1, 10 mg).
    pub bias_sigma: f64,
    /// White noise per reading [m/s²] (default 0.2: frame vibration at 100 Hz).
    pub noise: f64,
    /// Standard deviation of each entry of the scale-factor and misalignment matrix
    /// (default 0.005: 0.5%, a well calibrated MEMS part; an uncalibrated one is off by
    /// 1–3%).
    pub scale_sigma: f64,
}

impl Default for ImuSettings {
    fn default() -> Self {
        ImuSettings {
            bias_sigma: 0.1,
            noise: 0.2,
            scale_sigma: 0.005,
        }
    }
}

/// One flight's accelerometer: the bias is drawn once from the seed.
#[derive(Clone, Debug)]
pub struct Imu {
    bias: Vector3<f64>,
    /// I + S: the scale-factor and misalignment error.
    scale: Matrix3<f64>,
    noise: f64,
    gravity: Vector3<f64>,
    rng: Rng,
}

impl Imu {
    pub fn new(settings: ImuSettings, gravity: f64, seed: u64) -> Imu {
        let mut rng = Rng::new(seed ^ 0x1_4d5);
        let bias =
            Vector3::new(rng.gaussian(), rng.gaussian(), rng.gaussian()) * settings.bias_sigma;
        let scale =
            Matrix3::identity() + Matrix3::from_fn(|_, _| rng.gaussian() * settings.scale_sigma);
        Imu {
            bias,
            scale,
            noise: settings.noise,
            gravity: Vector3::new(0.0, 0.0, -gravity),
            rng,
        }
    }

    pub fn bias(&self) -> Vector3<f64> {
        self.bias
    }

    /// The reading for a tick of `dt` in which the world-frame velocity went from `v0` to
    /// `v1`, the body at attitude `r_wb` at its start.
    pub fn read(
        &mut self,
        r_wb: &Matrix3<f64>,
        v0: &Vector3<f64>,
        v1: &Vector3<f64>,
        dt: f64,
    ) -> Vector3<f64> {
        let specific_force = (v1 - v0) / dt - self.gravity;
        self.corrupt(&(r_wb.transpose() * specific_force))
    }

    /// I + S, this flight's scale-factor and misalignment error.
    pub fn scale(&self) -> Matrix3<f64> {
        self.scale
    }

    /// What the accelerometer reports for the true specific force `f_body` (body frame).
    pub fn corrupt(&mut self, f_body: &Vector3<f64>) -> Vector3<f64> {
        let noise = Vector3::new(
            self.rng.gaussian(),
            self.rng.gaussian(),
            self.rng.gaussian(),
        ) * self.noise;
        self.scale * f_body + self.bias + noise
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hovering_accelerometer_reads_gravity_up_plus_its_bias() {
        let settings = ImuSettings {
            noise: 0.0,
            scale_sigma: 0.0,
            ..ImuSettings::default()
        };
        let mut imu = Imu::new(settings, 9.81, 3);
        let v = Vector3::new(1.0, 2.0, 0.0);
        let reading = imu.read(&Matrix3::identity(), &v, &v, 0.01);
        assert!((reading - Vector3::new(0.0, 0.0, 9.81) - imu.bias()).norm() < 1e-12);
        assert!(imu.bias().norm() > 0.0);
    }

    #[test]
    fn the_scale_error_grows_with_the_thrust() {
        let settings = ImuSettings {
            noise: 0.0,
            bias_sigma: 0.0,
            scale_sigma: 0.02,
        };
        let mut imu = Imu::new(settings, 9.81, 3);
        let mut error = |up: f64| {
            let v1 = Vector3::new(0.0, 0.0, (up - 9.81) * 0.01);
            let reading = imu.read(&Matrix3::identity(), &Vector3::zeros(), &v1, 0.01);
            (reading - Vector3::new(0.0, 0.0, up)).norm()
        };
        let (hover, race) = (error(9.81), error(40.0));
        assert!(
            hover > 0.0 && (race / hover - 40.0 / 9.81).abs() < 1e-6,
            "{hover} {race}"
        );
    }

    #[test]
    fn the_same_seed_gives_the_same_readings() {
        let read = |seed| {
            let mut imu = Imu::new(ImuSettings::default(), 9.81, seed);
            let v0 = Vector3::zeros();
            let v1 = Vector3::new(0.1, 0.0, 0.0);
            (0..5)
                .map(|_| imu.read(&Matrix3::identity(), &v0, &v1, 0.01))
                .collect::<Vec<_>>()
        };
        assert_eq!(read(7), read(7));
        assert_ne!(read(7), read(8));
    }
}
