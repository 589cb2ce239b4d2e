//! The perception figures of a trajectory (paper Sec. VI-B): sampled every 0.05 s, the
//! analytical uncertainty (eq. 48), the number of visible gates and the Monte-Carlo PnP
//! uncertainty; where an uncertainty exceeds 2 m the estimate is taken as lost and the last
//! valid value grows by 0.1 m per further sample, as in the paper.

use super::pnp::{pnp_uncertainty, visible_corners};
use super::uncertainty::{Scene, pum_metric, uncertainty_m};
use super::visibility::CameraPose;
use crate::rng::Rng;
use crate::trajectory::Trajectory;
use nalgebra::Vector3;

/// How a trajectory is evaluated, with the paper's defaults.
#[derive(Clone, Debug, PartialEq)]
pub struct EvaluationSettings {
    /// Sample spacing [s] (default 0.05).
    pub sample_dt: f64,
    /// Monte-Carlo draws per sample (default 100).
    pub draws: usize,
    /// Above this the estimate is lost [m] (default 2).
    pub lost_above_m: f64,
    /// Growth per sample while lost [m] (default 0.1).
    pub lost_growth_m: f64,
    /// Seed of the pixel noise (default 1).
    pub seed: u64,
}

impl Default for EvaluationSettings {
    fn default() -> Self {
        EvaluationSettings {
            sample_dt: 0.05,
            draws: 100,
            lost_above_m: 2.0,
            lost_growth_m: 0.1,
            seed: 1,
        }
    }
}

/// One sample's figures (uncertainties after the lost-estimate rule).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PerceptionSample {
    pub t: f64,
    pub position: Vector3<f64>,
    pub uncertainty_m: f64,
    pub pnp_uncertainty_m: f64,
    pub visible_gates: usize,
}

/// Mean, median and standard deviation.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Stats {
    pub mean: f64,
    pub median: f64,
    pub std: f64,
}

impl Stats {
    pub fn of(values: &[f64]) -> Stats {
        if values.is_empty() {
            return Stats::default();
        }
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        let m = sorted.len();
        let median = if m % 2 == 1 {
            sorted[m / 2]
        } else {
            0.5 * (sorted[m / 2 - 1] + sorted[m / 2])
        };
        Stats {
            mean,
            median,
            std: var.sqrt(),
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Evaluation {
    pub samples: Vec<PerceptionSample>,
    pub uncertainty: Stats,
    pub pnp_uncertainty: Stats,
    pub visible_gates: Stats,
}

/// Gates whose every corner the camera sees (eq. 11, inside the image).
pub fn visible_gates(scene: &Scene<'_>, pose: &CameraPose<f64>) -> usize {
    scene
        .landmarks
        .iter()
        .filter(|l| {
            !l.corners.is_empty()
                && visible_corners(scene.camera, pose, l.corners.iter()).len() == l.corners.len()
        })
        .count()
}

/// The lost-estimate rule over a sequence of raw values (`None`: no estimate at all).
pub fn with_lost_growth(raw: &[Option<f64>], settings: &EvaluationSettings) -> Vec<f64> {
    let mut last = settings.lost_above_m;
    raw.iter()
        .map(|v| {
            last = match v {
                Some(v) if *v <= settings.lost_above_m => *v,
                _ => last + settings.lost_growth_m,
            };
            last
        })
        .collect()
}

/// Evaluate a trajectory; the samples are spread over the machine's cores.
pub fn evaluate(
    trajectory: &Trajectory,
    scene: &Scene<'_>,
    settings: &EvaluationSettings,
) -> Evaluation {
    let n = if settings.sample_dt > 0.0 {
        (trajectory.duration() / settings.sample_dt).floor() as usize + 1
    } else {
        0
    };
    let corners: Vec<Vector3<f64>> = scene
        .landmarks
        .iter()
        .flat_map(|l| l.corners.iter().copied())
        .collect();
    // (t, position, analytic, pnp, visible gates) per sample.
    type Raw = (f64, Vector3<f64>, f64, Option<f64>, usize);
    let one = |k: usize| -> Option<Raw> {
        let t = k as f64 * settings.sample_dt;
        let s = trajectory.interpolate(t)?;
        let (p, q) = (s.state.p, s.state.q);
        let pose = CameraPose::of_vehicle(scene.camera, [p.x, p.y, p.z], [q[0], q[1], q[2], q[3]]);
        let analytic = uncertainty_m(pum_metric(scene, &pose));
        // Each sample its own noise stream: the result does not depend on the threads.
        let mut rng = Rng::new(settings.seed ^ (k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let pnp = pnp_uncertainty(scene.camera, &pose, &corners, settings.draws, &mut rng);
        Some((t, p, analytic, pnp, visible_gates(scene, &pose)))
    };
    let threads = std::thread::available_parallelism()
        .map_or(1, |c| c.get())
        .min(8);
    let mut raw: Vec<Option<Raw>> = vec![None; n];
    std::thread::scope(|s| {
        let chunk = n.div_ceil(threads.max(1)).max(1);
        for (c, out) in raw.chunks_mut(chunk).enumerate() {
            let one = &one;
            s.spawn(move || {
                for (i, slot) in out.iter_mut().enumerate() {
                    *slot = one(c * chunk + i);
                }
            });
        }
    });
    let raw: Vec<Raw> = raw.into_iter().flatten().collect();
    let analytic = with_lost_growth(&raw.iter().map(|r| Some(r.2)).collect::<Vec<_>>(), settings);
    let pnp = with_lost_growth(&raw.iter().map(|r| r.3).collect::<Vec<_>>(), settings);
    let samples: Vec<PerceptionSample> = raw
        .iter()
        .zip(analytic.iter().zip(&pnp))
        .map(|(r, (a, p))| PerceptionSample {
            t: r.0,
            position: r.1,
            uncertainty_m: *a,
            pnp_uncertainty_m: *p,
            visible_gates: r.4,
        })
        .collect();
    let gates: Vec<f64> = samples.iter().map(|s| s.visible_gates as f64).collect();
    Evaluation {
        uncertainty: Stats::of(&analytic),
        pnp_uncertainty: Stats::of(&pnp),
        visible_gates: Stats::of(&gates),
        samples,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_lost_estimate_grows_from_the_last_valid_value() {
        let s = EvaluationSettings::default();
        let out = with_lost_growth(&[Some(0.5), Some(3.0), None, Some(1.0), Some(2.5)], &s);
        let want = [0.5, 0.6, 0.7, 1.0, 1.1];
        for (o, w) in out.iter().zip(want) {
            assert!((o - w).abs() < 1e-12, "{out:?}");
        }
        // Lost from the start: from the threshold.
        assert!((with_lost_growth(&[None], &s)[0] - 2.1).abs() < 1e-12);
    }

    #[test]
    fn stats_of_a_small_sample() {
        let s = Stats::of(&[1.0, 3.0, 2.0, 10.0]);
        assert_eq!(s.median, 2.5);
        assert_eq!(s.mean, 4.0);
        assert!((s.std - (12.5f64).sqrt()).abs() < 1e-12);
    }
}
