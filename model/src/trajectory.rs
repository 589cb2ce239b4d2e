//! A sampled trajectory with full state and input, shared by the planner stages, the
//! controller and the IPC messages.

use crate::state::State;
use nalgebra::{Vector3, Vector4};
use std::fmt::Write;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrajectorySample {
    /// Time since the start of the trajectory [s].
    pub t: f64,
    pub state: State,
    /// Rotor thrust rates ḟ [N/s].
    pub input: Vector4<f64>,
}

#[derive(Clone, Debug, PartialEq, Default)]
pub struct Trajectory {
    /// Equally spaced samples from t = 0 to the end.
    pub samples: Vec<TrajectorySample>,
    /// Sample spacing [s].
    pub dt: f64,
    /// Duration of each segment (start → first traversal point → … → end) [s].
    pub segment_durations: Vec<f64>,
    /// Where each gate (traversal set) is crossed.
    pub traversal_points: Vec<Vector3<f64>>,
}

/// CSV header written by [`Trajectory::to_csv`].
pub const CSV_HEADER: &str = "t,px,py,pz,qw,qx,qy,qz,vx,vy,vz,wx,wy,wz,f1,f2,f3,f4,u1,u2,u3,u4";

impl Trajectory {
    /// A trajectory of bare samples (no segments or traversal points): references built in
    /// tests and benchmarks.
    pub fn from_samples(samples: Vec<TrajectorySample>, dt: f64) -> Trajectory {
        Trajectory {
            samples,
            dt,
            segment_durations: Vec::new(),
            traversal_points: Vec::new(),
        }
    }

    pub fn duration(&self) -> f64 {
        self.samples.last().map_or(0.0, |s| s.t)
    }

    /// Path length along the samples.
    pub fn length(&self) -> f64 {
        self.samples
            .windows(2)
            .map(|w| (w[1].state.p - w[0].state.p).norm())
            .sum()
    }

    /// The sample at or just before `t` (clamped).
    pub fn sample_at(&self, t: f64) -> Option<&TrajectorySample> {
        if self.samples.is_empty() || self.dt <= 0.0 {
            return None;
        }
        let i = ((t / self.dt).floor().max(0.0) as usize).min(self.samples.len() - 1);
        self.samples.get(i)
    }

    /// The trajectory at time `t` (clamped to its span), linearly interpolated between the two
    /// neighbouring samples, quaternion renormalised. Unlike [`Self::sample_at`] it does not
    /// quantise time to the sample spacing: a controller that re-anchors its reference every
    /// tick would otherwise see the reference jump by whole samples (0.15 m at 15 m/s).
    pub fn interpolate(&self, t: f64) -> Option<TrajectorySample> {
        let n = self.samples.len();
        if n == 0 || self.dt <= 0.0 || !t.is_finite() {
            return None;
        }
        if n == 1 {
            return Some(self.samples[0]);
        }
        let u = ((t - self.samples[0].t) / self.dt).clamp(0.0, (n - 1) as f64);
        let i = (u.floor() as usize).min(n - 2);
        let w = u - i as f64;
        let (a, b) = (&self.samples[i], &self.samples[i + 1]);
        let (xa, xb) = (a.state.to_vector(), b.state.to_vector());
        let mut x = xa * (1.0 - w) + xb * w;
        let q = crate::math::quat_nlerp(&a.state.q, &b.state.q, w);
        x.fixed_rows_mut::<4>(3).copy_from(&q);
        Some(TrajectorySample {
            t: a.t + w * (b.t - a.t),
            state: State::from_vector(&x),
            input: a.input * (1.0 - w) + b.input * w,
        })
    }

    pub fn to_csv(&self) -> String {
        let mut out = String::with_capacity(self.samples.len() * 200);
        out.push_str(CSV_HEADER);
        out.push('\n');
        for s in &self.samples {
            let x = s.state.to_vector();
            let _ = write!(out, "{:.6}", s.t);
            for v in x.iter().chain(s.input.iter()) {
                let _ = write!(out, ",{v:.9}");
            }
            out.push('\n');
        }
        out
    }

    /// Parse a CSV written by [`Self::to_csv`] (segments and traversal points are not in it).
    pub fn from_csv(text: &str) -> Result<Trajectory, String> {
        let mut lines = text.lines();
        let header = lines.next().ok_or("empty file")?;
        if header.trim() != CSV_HEADER {
            return Err(format!("unexpected header; expected `{CSV_HEADER}`"));
        }
        let mut samples = Vec::new();
        for (n, line) in lines.enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let vals: Result<Vec<f64>, _> =
                line.split(',').map(|v| v.trim().parse::<f64>()).collect();
            let vals = vals.map_err(|e| format!("line {}: {e}", n + 2))?;
            if vals.len() != 22 || vals.iter().any(|v| !v.is_finite()) {
                return Err(format!("line {}: expected 22 finite numbers", n + 2));
            }
            let x = crate::dynamics::StateVector::from_iterator(vals[1..18].iter().copied());
            samples.push(TrajectorySample {
                t: vals[0],
                state: State::from_vector(&x),
                input: Vector4::new(vals[18], vals[19], vals[20], vals[21]),
            });
        }
        if samples.len() < 2 {
            return Err("a trajectory needs at least two samples".into());
        }
        let dt = samples[1].t - samples[0].t;
        if dt <= 0.0
            || samples
                .windows(2)
                .any(|w| ((w[1].t - w[0].t) - dt).abs() > 1e-6 + 1e-6 * dt)
        {
            return Err("samples must be equally spaced in time".into());
        }
        Ok(Trajectory {
            samples,
            dt,
            segment_durations: Vec::new(),
            traversal_points: Vec::new(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_round_trip() {
        let samples = (0..5)
            .map(|i| TrajectorySample {
                t: i as f64 * 0.01,
                state: State::at_rest(Vector3::new(i as f64, 2.0, 3.0), Vector4::repeat(1.5)),
                input: Vector4::new(1.0, -2.0, 3.0, 0.5),
            })
            .collect();
        let t = Trajectory::from_samples(samples, 0.01);
        let csv = t.to_csv();
        assert!(csv.starts_with(CSV_HEADER));
        let back = Trajectory::from_csv(&csv).unwrap();
        assert_eq!(back.samples.len(), 5);
        assert!((back.samples[4].state.p.x - 4.0).abs() < 1e-9);
        assert!((back.length() - 4.0).abs() < 1e-9);
        assert!(Trajectory::from_csv("t,x\n1,2\n").is_err());
    }

    #[test]
    fn interpolation_is_continuous_in_time_and_clamped_at_the_ends() {
        let samples = (0..5)
            .map(|i| TrajectorySample {
                t: i as f64 * 0.01,
                state: State::at_rest(Vector3::new(i as f64, 0.0, 1.0), Vector4::repeat(1.0)),
                input: Vector4::repeat(i as f64),
            })
            .collect();
        let t = Trajectory {
            samples,
            dt: 0.01,
            ..Trajectory::default()
        };
        let mid = t.interpolate(0.025).unwrap();
        assert!((mid.state.p.x - 2.5).abs() < 1e-12);
        assert!((mid.input[0] - 2.5).abs() < 1e-12);
        assert!((mid.state.q.norm() - 1.0).abs() < 1e-12);
        assert_eq!(t.interpolate(-1.0).unwrap().state.p.x, 0.0);
        assert_eq!(t.interpolate(9.0).unwrap().state.p.x, 4.0);
        assert!(t.interpolate(f64::NAN).is_none());
    }
}
