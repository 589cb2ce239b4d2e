//! The unconstrained objective of stages 1–2 (paper eq. 51–52): total time plus smoothed
//! penalties of the flatness-mapped limits, over free variables that the surjections and the
//! duration map turn into MINCO's points and durations.
//!
//! Variables: `[τ_0 … τ_{N−1} | ξ of each traversal set | free points of each segment]`,
//! N = segments × pieces per segment. MINCO's points, in order: for each segment its
//! `pieces − 1` free points, then (except after the last) its traversal point.

// Index loops mirror the equations (rows, columns, coefficient orders) and read clearer.
#![allow(clippy::needless_range_loop)]

use super::flat::FlatMap;
use super::minco::{Minco, NC, basis_from};
use super::surjection::{SetMap, duration};
use model::Vehicle;
use nalgebra::{Vector3, Vector4};

/// Penalty weights and limits (defaults in `PolySettings`).
#[derive(Clone, Debug)]
pub struct Penalties {
    pub time_weight: f64,
    pub thrust_weight: f64,
    pub rate_weight: f64,
    pub speed_weight: f64,
    pub height_weight: f64,
    /// Width of the smoothed ReLU (relative violation).
    pub smoothing: f64,
    /// Limits are penalised at (1 − margin) of their value.
    pub margin: f64,
    pub max_speed: f64,
    pub min_height: f64,
}

/// C²-smoothed ReLU and its derivative.
pub fn smoothed_relu(x: f64, mu: f64) -> (f64, f64) {
    if x <= 0.0 {
        (0.0, 0.0)
    } else if x < mu {
        let r = x / mu;
        (
            (mu - 0.5 * x) * r * r * r,
            (3.0 * mu - 2.0 * x) * x * x / (mu * mu * mu),
        )
    } else {
        (x - 0.5 * mu, 1.0)
    }
}

pub struct Problem {
    pub minco: Minco,
    map: FlatMap,
    pub sets: Vec<SetMap>,
    pub pieces_per_segment: usize,
    pub samples: usize,
    pen: Penalties,
    f_lo: f64,
    f_hi: f64,
    f_scale: f64,
    w_max: Vector3<f64>,
    // Scratch, reused across evaluations.
    points: Vec<Vector3<f64>>,
    durations: Vec<f64>,
    dtau: Vec<f64>,
    grad_c: Vec<f64>,
    grad_t: Vec<f64>,
    grad_p: Vec<Vector3<f64>>,
}

impl Problem {
    pub fn new(
        vehicle: &Vehicle,
        minco: Minco,
        map: FlatMap,
        sets: Vec<SetMap>,
        pieces_per_segment: usize,
        samples: usize,
        pen: Penalties,
    ) -> Problem {
        let m = pen.margin;
        Problem {
            minco,
            map,
            sets,
            pieces_per_segment,
            samples,
            f_lo: vehicle.thrust_min + m * vehicle.thrust_max,
            f_hi: vehicle.thrust_max * (1.0 - m),
            f_scale: vehicle.thrust_max,
            w_max: vehicle.body_rate_max,
            pen,
            points: Vec::new(),
            durations: Vec::new(),
            dtau: Vec::new(),
            grad_c: Vec::new(),
            grad_t: Vec::new(),
            grad_p: Vec::new(),
        }
    }

    pub fn segments(&self) -> usize {
        self.sets.len() + 1
    }

    pub fn pieces(&self) -> usize {
        self.segments() * self.pieces_per_segment
    }

    /// Offsets of each set's ξ and of the free points in the variable vector.
    fn layout(&self) -> (Vec<usize>, usize, usize) {
        let mut off = self.pieces();
        let mut set_off = Vec::with_capacity(self.sets.len());
        for s in &self.sets {
            set_off.push(off);
            off += s.dim();
        }
        let free = off;
        let total = free + 3 * self.segments() * (self.pieces_per_segment - 1);
        (set_off, free, total)
    }

    pub fn dim(&self) -> usize {
        self.layout().2
    }

    /// Decode the variables into MINCO points and durations (stored in the scratch).
    pub fn decode(&mut self, x: &[f64]) {
        let (set_off, free, _) = self.layout();
        let n = self.pieces();
        self.durations.clear();
        self.dtau.clear();
        for &tau in &x[..n] {
            let (t, dt) = duration(tau);
            self.durations.push(t);
            self.dtau.push(dt);
        }
        self.points.clear();
        let m = self.pieces_per_segment;
        for s in 0..self.segments() {
            for k in 0..m - 1 {
                let o = free + 3 * (s * (m - 1) + k);
                self.points.push(Vector3::new(x[o], x[o + 1], x[o + 2]));
            }
            if s < self.sets.len() {
                let o = set_off[s];
                self.points
                    .push(self.sets[s].forward(&x[o..o + self.sets[s].dim()]));
            }
        }
    }

    pub fn points(&self) -> &[Vector3<f64>] {
        &self.points
    }

    pub fn durations(&self) -> &[f64] {
        &self.durations
    }

    /// Penalty of one sample and its gradients with respect to (z, v, a, j, s).
    fn sample_penalty(&self, d: &[Vector3<f64>; 6], want_grad: bool) -> (f64, [Vector3<f64>; 5]) {
        let p = &self.pen;
        let mu = p.smoothing;
        let fs = self.map.forward(&d[1], &d[2], &d[3], &d[4]);
        let mut cost = 0.0;
        let mut fb = Vector4::zeros();
        for i in 0..4 {
            let (hi, dhi) = smoothed_relu((fs.f[i] - self.f_hi) / self.f_scale, mu);
            let (lo, dlo) = smoothed_relu((self.f_lo - fs.f[i]) / self.f_scale, mu);
            cost += p.thrust_weight * (hi + lo);
            fb[i] = p.thrust_weight * (dhi - dlo) / self.f_scale;
        }
        let mut wb = Vector3::zeros();
        for k in 0..3 {
            let lim = self.w_max[k] * (1.0 - p.margin);
            let scale = self.w_max[k] * self.w_max[k];
            let (pen, dpen) = smoothed_relu((fs.w[k] * fs.w[k] - lim * lim) / scale, mu);
            cost += p.rate_weight * pen;
            wb[k] = p.rate_weight * dpen * 2.0 * fs.w[k] / scale;
        }
        let vmax2 = p.max_speed * p.max_speed;
        let (sp, dsp) = smoothed_relu((d[1].norm_squared() - vmax2) / vmax2, mu);
        cost += p.speed_weight * sp;
        let (hp, dhp) = smoothed_relu(p.min_height - d[0].z, mu);
        cost += p.height_weight * hp;
        if !want_grad {
            return (cost, [Vector3::zeros(); 5]);
        }
        let mut g = [Vector3::zeros(); 5];
        g[0].z = -p.height_weight * dhp;
        let active = fb.iter().any(|v| *v != 0.0) || wb.iter().any(|v| *v != 0.0);
        if active {
            let [gv, ga, gj, gs] = self.map.backward(&fs, &fb, &wb);
            g[1] = gv;
            g[2] = ga;
            g[3] = gj;
            g[4] = gs;
        }
        g[1] += d[1] * (p.speed_weight * dsp * 2.0 / vmax2);
        (cost, g)
    }

    /// Cost and gradient at `x` (the L-BFGS callback). Infinite if MINCO fails.
    pub fn evaluate(&mut self, x: &[f64], grad: &mut [f64]) -> f64 {
        self.decode(x);
        let points = std::mem::take(&mut self.points);
        let durations = std::mem::take(&mut self.durations);
        let ok = self.minco.set(&points, &durations);
        self.points = points;
        self.durations = durations;
        if !ok {
            return f64::INFINITY;
        }
        let n = self.pieces();
        self.grad_c.clear();
        self.grad_c.resize(self.minco.c.len(), 0.0);
        self.grad_t.clear();
        self.grad_t.resize(n, 0.0);
        let mut grad_c = std::mem::take(&mut self.grad_c);
        let mut grad_t = std::mem::take(&mut self.grad_t);
        let mut cost = self.penalties(0..n, &mut grad_c, &mut grad_t);
        self.grad_c = grad_c;
        self.grad_t = grad_t;
        cost += self.pen.time_weight * self.durations.iter().sum::<f64>();
        for g in self.grad_t.iter_mut() {
            *g += self.pen.time_weight;
        }
        self.grad_p.clear();
        self.grad_p.resize(self.points.len(), Vector3::zeros());
        self.minco
            .propagate(&self.grad_c, &mut self.grad_t, &mut self.grad_p);

        grad.iter_mut().for_each(|v| *v = 0.0);
        for i in 0..n {
            grad[i] = self.grad_t[i] * self.dtau[i];
        }
        let (set_off, free, _) = self.layout();
        let m = self.pieces_per_segment;
        let mut p_idx = 0;
        for s in 0..self.segments() {
            for k in 0..m - 1 {
                let o = free + 3 * (s * (m - 1) + k);
                for c in 0..3 {
                    grad[o + c] = self.grad_p[p_idx][c];
                }
                p_idx += 1;
            }
            if s < self.sets.len() {
                let o = set_off[s];
                let dim = self.sets[s].dim();
                self.sets[s].backward(&x[o..o + dim], &self.grad_p[p_idx], &mut grad[o..o + dim]);
                p_idx += 1;
            }
        }
        cost
    }

    /// Sampled penalty integral of the pieces in `range`, accumulating ∂J/∂c into `grad_c`
    /// and ∂J/∂T into `grad_t` (both indexed from the range's first piece).
    fn penalties(
        &self,
        range: std::ops::Range<usize>,
        grad_c: &mut [f64],
        grad_t: &mut [f64],
    ) -> f64 {
        let n = self.pieces();
        let first = range.start;
        let mut cost = 0.0;
        for i in range {
            // The first and last pieces start and end at rest with zero acceleration and jerk;
            // their rates change fastest, so they get four times the samples.
            let k_max = if i == 0 || i + 1 == n {
                4 * self.samples
            } else {
                self.samples
            };
            let t_i = self.durations[i];
            let h = t_i / k_max as f64;
            for k in 0..=k_max {
                let frac = k as f64 / k_max as f64;
                let t = frac * t_i;
                let w = if k == 0 || k == k_max { 0.5 } else { 1.0 };
                let (d, pw) = self.minco.eval_all(i, t);
                let (pen, g) = self.sample_penalty(&d, true);
                if pen == 0.0 && g.iter().all(|v| *v == Vector3::zeros()) {
                    continue;
                }
                cost += w * h * pen;
                for (order, go) in g.iter().enumerate() {
                    if *go == Vector3::zeros() {
                        continue;
                    }
                    let b = basis_from(&pw, order);
                    for (j, bj) in b.iter().enumerate().skip(order) {
                        let r = (NC * (i - first) + j) * 3;
                        for c in 0..3 {
                            grad_c[r + c] += w * h * bj * go[c];
                        }
                    }
                }
                let drift: f64 = (0..5).map(|o| g[o].dot(&d[o + 1])).sum();
                grad_t[i - first] += w * pen / k_max as f64 + w * h * frac * drift;
            }
        }
        cost
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::poly::surjection::duration_inverse;
    use model::geometry::ConvexSet;

    fn vehicle() -> Vehicle {
        model::config::load_vehicle(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml"),
        )
        .unwrap()
    }

    #[test]
    fn smoothed_relu_is_c1_and_matches_its_derivative() {
        let mu = 0.1;
        for x in [-1.0, 0.0, 0.01, 0.05, 0.0999, 0.1, 0.3] {
            let (_, d) = smoothed_relu(x, mu);
            let fd = (smoothed_relu(x + 1e-7, mu).0 - smoothed_relu(x - 1e-7, mu).0) / 2e-7;
            assert!((d - fd).abs() < 1e-5, "{x}");
        }
    }

    #[test]
    fn objective_gradient_matches_finite_differences() {
        let v = vehicle();
        let z = Vector3::zeros();
        let minco = Minco::new(
            [Vector3::new(0.0, 0.0, 1.0), z, z, z],
            [Vector3::new(8.0, 3.0, 1.0), z, z, z],
        );
        let sets = vec![
            SetMap::from_set(&ConvexSet::Ball {
                center: Vector3::new(3.0, 1.0, 2.0),
                radius: 0.5,
            }),
            SetMap::Hull(vec![
                Vector3::new(5.0, -1.0, 0.5),
                Vector3::new(5.0, 1.0, 0.5),
                Vector3::new(5.0, 1.0, 2.5),
                Vector3::new(5.0, -1.0, 2.5),
            ]),
        ];
        let pen = Penalties {
            time_weight: 1.0,
            thrust_weight: 100.0,
            rate_weight: 100.0,
            speed_weight: 100.0,
            height_weight: 100.0,
            smoothing: 0.05,
            margin: 0.0,
            max_speed: 6.0,
            min_height: 0.8,
        };
        let mut prob = Problem::new(&v, minco, FlatMap::new(&v, 0.3).unwrap(), sets, 2, 8, pen);
        let mut x = vec![0.0; prob.dim()];
        // Short durations so that every penalty is active.
        for (i, t) in [0.5, 0.45, 0.6, 0.4, 0.55, 0.5].iter().enumerate() {
            x[i] = duration_inverse(*t);
        }
        let pieces = prob.pieces();
        x[pieces..pieces + 3].copy_from_slice(&[0.2, -0.3, 0.1]);
        for k in 0..4 {
            x[pieces + 3 + k] = 0.5 + 0.1 * k as f64;
        }
        let free = pieces + 7;
        let guesses = [1.5, 0.5, 1.2, 4.0, 0.0, 1.5, 6.5, 2.0, 0.6];
        x[free..free + 9].copy_from_slice(&guesses);
        let mut g = vec![0.0; x.len()];
        let f0 = prob.evaluate(&x, &mut g);
        assert!(
            f0.is_finite() && f0 > 3.0,
            "penalties should be active: {f0}"
        );
        let mut scratch = vec![0.0; x.len()];
        for i in 0..x.len() {
            let h = 1e-6 * (1.0 + x[i].abs());
            let (mut xp, mut xm) = (x.clone(), x.clone());
            xp[i] += h;
            xm[i] -= h;
            let fd =
                (prob.evaluate(&xp, &mut scratch) - prob.evaluate(&xm, &mut scratch)) / (2.0 * h);
            assert!(
                (g[i] - fd).abs() < 1e-4 * (1.0 + fd.abs()),
                "variable {i}: {} vs {fd}",
                g[i]
            );
        }
    }
}
