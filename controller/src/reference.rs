//! Reference selection of the MPCTC (paper Sec. VI-B–C): the closest point on the reference
//! (eq. 50) by incremental sampling from the previous closest point, the reference states of
//! the prediction nodes from there (eq. 55), and the split of the position error into
//! progress (lag) and contouring parts (eqs. 56–59). No allocation: fixed-size outputs.

use model::trajectory::{Trajectory, TrajectorySample};
use nalgebra::Vector3;

/// Keeps the index of the previous closest sample, so that the search is local: on a track
/// flown several times it never jumps to another lap that passes the same place.
#[derive(Clone, Copy, Debug, Default)]
pub struct ClosestPoint {
    index: usize,
}

impl ClosestPoint {
    pub fn new() -> ClosestPoint {
        ClosestPoint { index: 0 }
    }

    pub fn index(&self) -> usize {
        self.index
    }

    /// Restart the search at a sample (e.g. when a new trajectory takes over).
    pub fn reset(&mut self, index: usize) {
        self.index = index;
    }

    /// Eq. (50) by sampling: step backwards while the distance to `p` falls (the vehicle may
    /// lag behind), then forwards while it falls, at most `window` samples each way.
    pub fn update(
        &mut self,
        samples: &[TrajectorySample],
        p: &Vector3<f64>,
        window: usize,
    ) -> usize {
        if samples.is_empty() {
            return 0;
        }
        let mut i = self.index.min(samples.len() - 1);
        let dist = |k: usize| (samples[k].state.p - p).norm_squared();
        let mut best = dist(i);
        for _ in 0..window {
            if i == 0 || dist(i - 1) >= best {
                break;
            }
            i -= 1;
            best = dist(i);
        }
        for _ in 0..window {
            if i + 1 >= samples.len() || dist(i + 1) >= best {
                break;
            }
            i += 1;
            best = dist(i);
        }
        self.index = i;
        i
    }
}

/// Eq. (50) between samples: the time of the point closest to `p` on the polyline through
/// the samples next to the closest sample `i` (the vehicle is rarely exactly at a sample).
pub fn closest_time(samples: &[TrajectorySample], i: usize, p: &Vector3<f64>) -> f64 {
    let Some(at) = samples.get(i) else {
        return 0.0;
    };
    let mut best = (f64::INFINITY, at.t);
    for (a, b) in [(i.wrapping_sub(1), i), (i, i + 1)] {
        let (Some(a), Some(b)) = (samples.get(a), samples.get(b)) else {
            continue;
        };
        let d = b.state.p - a.state.p;
        let len2 = d.norm_squared();
        let w = if len2 > 0.0 {
            ((p - a.state.p).dot(&d) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let dist = (a.state.p + d * w - p).norm_squared();
        if dist < best.0 {
            best = (dist, a.t + w * (b.t - a.t));
        }
    }
    best.1
}

/// Eq. (55): the reference at `t0 + k dt` for the N + 1 nodes, interpolated between samples
/// (clamped at the end).
///
/// The input of node k is the mean thrust rate from node k to node k + 1, `(f_{k+1} − f_k) / dt`,
/// not the rate sampled at `t0 + k dt`: the prediction holds each input for a whole `dt`, and a
/// time-optimal plan's thrust rates switch sign from node to node (stage 3's nodes are up
/// to 30 ms apart, the prediction's exactly 30 ms, and they do not line up). The sampled rate then contradicts the reference thrusts it is
/// meant to reach, and the input weight pulls the prediction off them (on split_s's stage-3
/// plan by up to 2.5 N per 10 ms). The last node keeps its sampled input.
pub fn reference_nodes<const M: usize>(
    traj: &Trajectory,
    t0: f64,
    dt: f64,
    out: &mut [TrajectorySample; M],
) {
    for (k, o) in out.iter_mut().enumerate() {
        if let Some(s) = traj.interpolate(t0 + k as f64 * dt) {
            *o = s;
        }
    }
    if dt > 0.0 {
        for k in 1..M {
            let rate = (out[k].state.f - out[k - 1].state.f) / dt;
            out[k - 1].input = rate;
        }
    }
}

/// Progress and contouring parts of a position error (eqs. 56–59).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ContouringError {
    /// Unit tangent of the reference (eq. 56).
    pub tangent: Vector3<f64>,
    /// e_l = (eᵀ t) t, the progress (lag) error (eq. 58).
    pub lag: Vector3<f64>,
    /// e_c = e − e_l, the contouring error (eq. 59).
    pub contour: Vector3<f64>,
}

/// Split `e = p_ref − p` (eq. 57) along the reference velocity. Below `min_speed` the last
/// valid tangent is kept (and updated otherwise), as the paper describes.
pub fn contouring_error(
    p: &Vector3<f64>,
    p_ref: &Vector3<f64>,
    v_ref: &Vector3<f64>,
    min_speed: f64,
    last_tangent: &mut Vector3<f64>,
) -> ContouringError {
    let speed = v_ref.norm();
    if speed > min_speed {
        *last_tangent = v_ref / speed;
    }
    let t = *last_tangent;
    let e = p_ref - p;
    let lag = t * e.dot(&t);
    ContouringError {
        tangent: t,
        lag,
        contour: e - lag,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::state::State;
    use nalgebra::Vector4;

    /// Two laps of a circle of radius 5 m at 1 rad/s, sampled every 10 ms.
    fn circle() -> Trajectory {
        let samples = (0..=1257)
            .map(|k| {
                let t = k as f64 * 0.01;
                let mut s = State::at_rest(
                    Vector3::new(5.0 * t.cos(), 5.0 * t.sin(), 2.0),
                    Vector4::zeros(),
                );
                s.v = Vector3::new(-5.0 * t.sin(), 5.0 * t.cos(), 0.0);
                TrajectorySample {
                    t,
                    state: s,
                    input: Vector4::zeros(),
                }
            })
            .collect();
        Trajectory::from_samples(samples, 0.01)
    }

    #[test]
    fn closest_point_search_follows_the_vehicle_and_stays_on_its_lap() {
        let traj = circle();
        let mut cp = ClosestPoint::new();
        // Fly the second lap with a 0.3 m radial offset: the index must track time, not jump
        // back to the first lap at the same place.
        let mut last = 0;
        for k in 0..1257 {
            let t = k as f64 * 0.01;
            let p = Vector3::new(5.3 * t.cos(), 5.3 * t.sin(), 2.0);
            let i = cp.update(&traj.samples, &p, 50);
            assert!(i >= last, "the search went backwards from {last} to {i}");
            assert!(
                (i as i64 - k as i64).abs() <= 1,
                "at sample {k} the closest is {i}"
            );
            last = i;
        }
        // A vehicle that falls behind is found behind the previous point.
        cp.reset(800);
        let t: f64 = 7.5;
        let i = cp.update(
            &traj.samples,
            &Vector3::new(5.0 * t.cos(), 5.0 * t.sin(), 2.0),
            100,
        );
        assert_eq!(i, 750);
    }

    /// A bang-bang thrust: up at 400 N/s for 30 ms, down for 30 ms, sampled every 10 ms with
    /// the rate of the interval each sample starts (as stage 3's samples carry their node's).
    #[test]
    fn node_inputs_are_the_mean_thrust_rates_the_reference_thrusts_imply() {
        let samples: Vec<TrajectorySample> = (0..=30)
            .map(|k| {
                let t = k as f64 * 0.01;
                let phase = (t / 0.03 + 1e-9).floor() as i64;
                let into = t - phase as f64 * 0.03;
                let (f, rate) = if phase % 2 == 0 {
                    (1.0 + 400.0 * into, 400.0)
                } else {
                    (13.0 - 400.0 * into, -400.0)
                };
                TrajectorySample {
                    t,
                    state: State::at_rest(Vector3::zeros(), Vector4::repeat(f)),
                    input: Vector4::repeat(rate),
                }
            })
            .collect();
        let traj = Trajectory::from_samples(samples, 0.01);
        let mut nodes = [traj.samples[0]; 5];
        let dt = 0.05;
        reference_nodes(&traj, 0.0, dt, &mut nodes);
        for k in 0..4 {
            let mean = (nodes[k + 1].state.f - nodes[k].state.f) / dt;
            assert!((nodes[k].input - mean).norm() < 1e-9, "node {k}");
        }
        // From 0 to 50 ms the thrust goes up 30 ms and down 20 ms: a mean of +80 N/s, where
        // the sample at 0 says +400 N/s.
        assert!(
            (nodes[0].input[0] - 80.0).abs() < 1e-6,
            "{}",
            nodes[0].input
        );
        // The last node has no successor and keeps the sampled rate (t = 0.2 s: rising).
        assert_eq!(nodes[4].input[0], 400.0);
    }

    #[test]
    fn closest_time_lies_between_samples() {
        let traj = circle();
        for t in [3.0041f64, 3.0068, 0.0003, 12.561] {
            let p = Vector3::new(5.1 * t.cos(), 5.1 * t.sin(), 2.0);
            let i = (t / 0.01).round() as usize;
            let found = closest_time(&traj.samples, i, &p);
            assert!((found - t).abs() < 2e-4, "{t}: found {found}");
        }
    }

    #[test]
    fn error_splits_into_lag_along_the_tangent_and_contour_across_it() {
        let mut tangent = Vector3::x();
        let e = contouring_error(
            &Vector3::new(1.0, 0.5, 0.0),
            &Vector3::new(2.0, 0.0, 0.3),
            &Vector3::new(0.0, 4.0, 0.0),
            0.1,
            &mut tangent,
        );
        assert_eq!(e.tangent, Vector3::y());
        assert!((e.lag - Vector3::new(0.0, -0.5, 0.0)).norm() < 1e-12);
        assert!((e.contour - Vector3::new(1.0, 0.0, 0.3)).norm() < 1e-12);
        assert!((e.lag + e.contour - Vector3::new(1.0, -0.5, 0.3)).norm() < 1e-12);
        // Hovering reference: the last tangent is kept.
        let e = contouring_error(
            &Vector3::zeros(),
            &Vector3::new(1.0, 1.0, 0.0),
            &Vector3::new(0.0, 0.01, 0.0),
            0.1,
            &mut tangent,
        );
        assert_eq!(e.tangent, Vector3::y());
    }

    #[test]
    fn reference_nodes_are_spaced_in_time_and_clamped_at_the_end() {
        let traj = circle();
        let mut out = [traj.samples[0]; 21];
        reference_nodes(&traj, 1.0, 0.05, &mut out);
        assert!((out[0].t - 1.0).abs() < 1e-9 && (out[20].t - 2.0).abs() < 1e-9);
        reference_nodes(&traj, 12.4, 0.05, &mut out);
        assert_eq!(out[20].t, traj.samples.last().unwrap().t);
    }
}
