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
            Err(self.fail(path, format!("must be a finite number, got {v:?}")))
        }
    }

    pub fn positive(&self, path: &KeyPath, v: f64) -> Result<f64, ConfigError> {
        self.finite(path, v)?;
        if v > 0.0 {
            Ok(v)
        } else {
            Err(self.fail(path, format!("must be positive, got {v:?}")))
        }
    }

    pub fn non_negative(&self, path: &KeyPath, v: f64) -> Result<f64, ConfigError> {
        self.finite(path, v)?;
        if v >= 0.0 {
            Ok(v)
        } else {
            Err(self.fail(path, format!("must not be negative, got {v:?}")))
        }
    }

    pub fn in_range(&self, path: &KeyPath, v: f64, lo: f64, hi: f64) -> Result<f64, ConfigError> {
        self.finite(path, v)?;
        if (lo..=hi).contains(&v) {
            Ok(v)
        } else {
            Err(self.fail(path, format!("must be within [{lo:?}, {hi:?}], got {v:?}")))
        }
    }

    /// A list of CPU numbers for pinning a process: each at most once, each below 1024 (what
    /// the affinity system call can name; whether the machine has it is the process's to
    /// find out when it pins itself).
    pub fn cpu_list(&self, path: &KeyPath, cpus: &[usize]) -> Result<(), ConfigError> {
        for (i, &cpu) in cpus.iter().enumerate() {
            if cpu >= 1024 {
                return Err(self.fail(path, format!("CPU {cpu} is not a CPU number (0–1023)")));
            }
            if cpus[..i].contains(&cpu) {
                return Err(self.fail(path, format!("CPU {cpu} is listed twice")));
            }
        }
        Ok(())
    }

    /// Within `[lo, hi]` (a physically plausible range: a value far outside it is a typo or
    /// a unit error, and would reach the optimisers as inf or NaN), `unit` for the message.
    pub fn plausible(
        &self,
        path: &KeyPath,
        v: f64,
        lo: f64,
        hi: f64,
        unit: &str,
    ) -> Result<f64, ConfigError> {
        self.finite(path, v)?;
        if (lo..=hi).contains(&v) {
            Ok(v)
        } else {
            Err(self.fail(
                path,
                format!(
                    "must be within [{lo:?}, {hi:?}]{}{unit} (a plausible range), got {v:?}",
                    if unit.is_empty() { "" } else { " " }
                ),
            ))
        }
    }

    /// Positive and at most `hi`.
    pub fn positive_up_to(
        &self,
        path: &KeyPath,
        v: f64,
        hi: f64,
        unit: &str,
    ) -> Result<f64, ConfigError> {
        self.positive(path, v)?;
        self.plausible(path, v, 0.0, hi, unit)
    }

    /// Each component within ±`bound`.
    pub fn vec3_up_to(
        &self,
        path: &KeyPath,
        v: [f64; 3],
        bound: f64,
        unit: &str,
    ) -> Result<nalgebra::Vector3<f64>, ConfigError> {
        for (i, x) in v.iter().enumerate() {
            self.plausible(&path.index(i), *x, -bound, bound, unit)?;
        }
        Ok(nalgebra::Vector3::from(v))
    }

    pub fn vec3(&self, path: &KeyPath, v: [f64; 3]) -> Result<nalgebra::Vector3<f64>, ConfigError> {
        for (i, x) in v.iter().enumerate() {
            self.finite(&path.index(i), *x)?;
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

    /// A name: not blank, no control characters (names reach terminals and STATUSTEXT).
    pub fn non_empty(&self, path: &KeyPath, s: &str) -> Result<(), ConfigError> {
        if s.trim().is_empty() {
            Err(self.fail(path, "must not be empty"))
        } else if let Some(c) = s.chars().find(|c| c.is_control()) {
            Err(self.fail(
                path,
                format!("must not contain control characters, found {c:?}"),
            ))
        } else {
            Ok(())
        }
    }
}
