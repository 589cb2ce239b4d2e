//! Value checks shared by the config loaders; the first failure becomes a located error.

use super::ConfigError;
use super::Source;
use super::span::KeyPath;

pub(crate) struct Validator<'s, 'a> {
    pub source: &'s Source<'a>,
}

impl Validator<'_, '_> {
    pub fn fail(&self, path: &KeyPath, msg: impl Into<String>) -> ConfigError {
        self.source.error(path, msg)
    }

    pub fn finite(&self, path: &KeyPath, v: f64) -> Result<f64, ConfigError> {
        if v.is_finite() {
            Ok(v)
        } else {
            Err(self.fail(path, format!("must be a finite number, got {v}")))
        }
    }

    pub fn positive(&self, path: &KeyPath, v: f64) -> Result<f64, ConfigError> {
        self.finite(path, v)?;
        if v > 0.0 {
            Ok(v)
        } else {
            Err(self.fail(path, format!("must be positive, got {v}")))
        }
    }

    pub fn non_negative(&self, path: &KeyPath, v: f64) -> Result<f64, ConfigError> {
        self.finite(path, v)?;
        if v >= 0.0 {
            Ok(v)
        } else {
            Err(self.fail(path, format!("must not be negative, got {v}")))
        }
    }

    pub fn in_range(&self, path: &KeyPath, v: f64, lo: f64, hi: f64) -> Result<f64, ConfigError> {
        self.finite(path, v)?;
        if (lo..=hi).contains(&v) {
            Ok(v)
        } else {
            Err(self.fail(path, format!("must be within [{lo}, {hi}], got {v}")))
        }
    }

    pub fn vec3(&self, path: &KeyPath, v: [f64; 3]) -> Result<nalgebra::Vector3<f64>, ConfigError> {
        for (i, x) in v.iter().enumerate() {
            self.finite(&path.index(i), *x)?;
        }
        Ok(nalgebra::Vector3::from(v))
    }

    pub fn positive3(
        &self,
        path: &KeyPath,
        v: [f64; 3],
    ) -> Result<nalgebra::Vector3<f64>, ConfigError> {
        for (i, x) in v.iter().enumerate() {
            self.positive(&path.index(i), *x)?;
        }
        Ok(nalgebra::Vector3::from(v))
    }

    /// A unit quaternion `[w, x, y, z]` (to 1e-6; it is then normalised exactly).
    pub fn unit_quaternion(
        &self,
        path: &KeyPath,
        q: [f64; 4],
    ) -> Result<nalgebra::Vector4<f64>, ConfigError> {
        for (i, x) in q.iter().enumerate() {
            self.finite(&path.index(i), *x)?;
        }
        let q = nalgebra::Vector4::from(q);
        let n = q.norm();
        if (n - 1.0).abs() > 1e-6 {
            return Err(self.fail(
                path,
                format!("must be a unit quaternion [w, x, y, z], its norm is {n}"),
            ));
        }
        Ok(q / n)
    }

    pub fn non_empty(&self, path: &KeyPath, s: &str) -> Result<(), ConfigError> {
        if s.trim().is_empty() {
            Err(self.fail(path, "must not be empty"))
        } else {
            Ok(())
        }
    }
}
