//! The accuracy check of a stage-3 solution and its sampled trajectory: every shooting
//! interval re-integrated from its node with RK4 at ≤ 0.1 ms, the jump at the next node
//! measured (`max_defect_m`), the limits checked along the fine integration (body rates
//! between the nodes too), the gates at their nodes.

use super::race::{GateRows, RaceProblem};
use model::dynamics::StateVector;
use model::state::{State, idx};
use model::trajectory::{Trajectory, TrajectorySample};
use nalgebra::Vector3;

/// Fine re-integration step [s] (the 0.1 ms).
pub const FINE_STEP: f64 = 1e-4;

/// What the re-integration found.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Verification {
    /// Largest position jump between a re-integrated interval's end and the next node [m].
    pub max_defect_m: f64,
    /// Peak single-rotor thrust / f_max.
    pub peak_thrust_frac: f64,
    /// Lowest single-rotor thrust [N].
    pub min_thrust: f64,
    /// Peak |ω_j| / ω_max,j anywhere, between the nodes included.
    pub peak_rate_frac: f64,
    /// Largest distance outside its (shrunk) gate set of a traversal point [m].
    pub gate_violation_m: f64,
}

impl Verification {
    /// True when the body rates are the only check that fails (a wider rate margin may then
    /// fix the plan; other failures it would not).
    pub fn rate_overshoot_only(&self, thrust_min: f64, thrust_max: f64) -> bool {
        let rates_within = Verification {
            peak_rate_frac: 1.0,
            ..self.clone()
        };
        self.holds(thrust_min, thrust_max).is_err()
            && rates_within.holds(thrust_min, thrust_max).is_ok()
    }

    /// Whether the solution meets the accuracy: defects ≤ 1e-4 m, thrust and rates
    /// within 1e-4 of their limits, gates within 1e-4 m.
    pub fn holds(&self, thrust_min: f64, thrust_max: f64) -> Result<(), String> {
        let tol = 1e-4;
        if !(self.max_defect_m <= tol) {
            return Err(format!(
                "a node jumps by {:.2e} m on re-integration",
                self.max_defect_m
            ));
        }
        if !(self.peak_thrust_frac <= 1.0 + tol)
            || !(self.min_thrust >= thrust_min - tol * thrust_max)
        {
            return Err(format!(
                "rotor thrust leaves its bounds ({:.4} of f_max, min {:.4} N)",
                self.peak_thrust_frac, self.min_thrust
            ));
        }
        if !(self.peak_rate_frac <= 1.0 + tol) {
            return Err(format!(
                "body rates reach {:.4} of their limit",
                self.peak_rate_frac
            ));
        }
        if !(self.gate_violation_m <= tol) {
            return Err(format!(
                "a traversal point is {:.2e} m outside its gate",
                self.gate_violation_m
            ));
        }
        Ok(())
    }
}

fn gate_violation(g: &GateRows, p: &Vector3<f64>) -> f64 {
    match g {
        GateRows::Halfspaces { planes, sides } => {
            let mut v: f64 = 0.0;
            for (a, b) in planes {
                v = v.max((a.dot(p) - b).abs());
            }
            for (a, b) in sides {
                v = v.max(a.dot(p) - b);
            }
            v
        }
        GateRows::Ball { center, radius } => (p - center).norm() - radius,
    }
}

/// Re-integrate the solution `y` (scaled stage variables) and sample it every `dt`.
pub fn reintegrate(
    problem: &RaceProblem<'_>,
    y: &[Vec<f64>],
    dt: f64,
) -> (Trajectory, Verification) {
    let d = &problem.dynamics;
    let v = &d.vehicle;
    let n = problem.intervals();
    let mut check = Verification {
        min_thrust: f64::INFINITY,
        ..Default::default()
    };
    let mut samples = Vec::new();
    let mut next_sample = 0.0;
    let mut t_node = 0.0;
    let mut durations = vec![0.0; problem.nodes.len()];
    let mut points = Vec::new();
    let rate = |x: &StateVector| {
        (0..3)
            .map(|j| x[idx::W + j].abs() / v.body_rate_max[j])
            .fold(0.0, f64::max)
    };
    for k in 0..=n {
        let (x, h, u) = problem.unscale(k, &y[k]);
        for i in 0..4 {
            check.peak_thrust_frac = check.peak_thrust_frac.max(x[idx::F + i] / v.thrust_max);
            check.min_thrust = check.min_thrust.min(x[idx::F + i]);
        }
        check.peak_rate_frac = check.peak_rate_frac.max(rate(&x));
        if let Some(g) = problem.gate_at(k) {
            let p: Vector3<f64> = x.fixed_rows::<3>(idx::P).into_owned();
            check.gate_violation_m = check
                .gate_violation_m
                .max(gate_violation(&problem.spec.gates[g], &p));
            points.push(p);
        }
        if k == n {
            // The end state holds from here on (the tracks end at rest).
            while samples.is_empty() || next_sample <= t_node + 1e-12 {
                samples.push(TrajectorySample {
                    t: next_sample,
                    state: State::from_vector(&x),
                    input: nalgebra::Vector4::zeros(),
                });
                next_sample = samples.len() as f64 * dt;
            }
            break;
        }
        durations[problem.segment_of(k)] += h;
        let m = ((h / FINE_STEP).ceil() as usize).max(1);
        let hs = h / m as f64;
        let mut xf = x;
        for i in 0..m {
            let ti = t_node + i as f64 * hs;
            while next_sample < ti + hs - 1e-12 {
                let part = next_sample - ti;
                let xs = if part > 0.0 { d.rk4(&xf, &u, part) } else { xf };
                samples.push(TrajectorySample {
                    t: next_sample,
                    state: State::from_vector(&xs),
                    input: u,
                });
                next_sample = samples.len() as f64 * dt;
            }
            xf = d.rk4(&xf, &u, hs);
            check.peak_rate_frac = check.peak_rate_frac.max(rate(&xf));
        }
        let (x_next, _, _) = problem.unscale(k + 1, &y[k + 1]);
        let jump = (xf.fixed_rows::<3>(idx::P) - x_next.fixed_rows::<3>(idx::P)).norm();
        check.max_defect_m = check.max_defect_m.max(jump);
        t_node += h;
    }
    (
        Trajectory {
            samples,
            dt,
            segment_durations: durations,
            traversal_points: points,
        },
        check,
    )
}
