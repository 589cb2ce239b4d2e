//! Warm-started stage 3 for the rest of a race: a replan in flight on the full model.
//!
//! A time-only stage-3 plan keeps what its solve ended with ([`Stage3Solution`]: the race,
//! its nodes, steps and scaled variables, and the multipliers). A replan from node j of
//! that solution is the same race with its first j nodes cut off: by the principle of
//! optimality the old solution's remaining nodes are already optimal for it (up to the
//! freed time step of the segment in progress and a changed mass), so the interior-point
//! method starts there, with the old multipliers and the barrier at its floor, and takes a
//! few Newton steps instead of the tens a solve from stage 2 needs.
//!
//! - The switch moves to the first node at or after the asked time: the new start is the
//!   old solution's state there exactly, and the new nodes are the old ones (a segment keeps
//!   its node count; its nominal step becomes the solved one, so η = 1 is the old solution).
//! - The multipliers map stage by stage. The new first stage has no height row and no gate,
//!   and its initial-state rows take the costate the old link rows into it had (both have
//!   the identity as their Jacobian in x_j).
//! - The answer is checked exactly as a cold plan's ([`super::verify`]); anything short of
//!   a verified converged solution is a [`Stage3Fallback`] for the caller (stage 2).

use super::fallback::Stage3Fallback;
use super::ipm::{self, Duals, IpmResult};
use super::race::{GateRows, NV, RaceProblem, RaceSettings, RaceSpec, STATE_BOUND_ROWS};
use super::settings::{IpmSettings, SolverStatus};
use super::verify::{self, Verification};
use model::Vehicle;
use model::dynamics::{Dynamics, Input, StateVector};
use model::state::NX;
use model::trajectory::Trajectory;
use nalgebra::SVector;
use std::time::Instant;

/// What a replan of a time-only stage-3 plan needs of its solve.
#[derive(Clone, Debug)]
pub struct Stage3Solution {
    pub spec: RaceSpec,
    /// The settings it was solved with (its body-rate margin, widened by a retry if one ran).
    pub race: RaceSettings,
    /// Nodes per segment and the nominal step h̄_s of each.
    pub nodes: Vec<usize>,
    pub h_ref: Vec<f64>,
    /// Physical value per scaled unit of the stage variables.
    pub scale: SVector<f64, NV>,
    /// Scaled stage variables and multipliers at the solution.
    pub y: Vec<Vec<f64>>,
    pub duals: Duals,
}

impl Stage3Solution {
    pub fn of(problem: &RaceProblem<'_>, result: &IpmResult) -> Stage3Solution {
        Stage3Solution {
            spec: problem.spec.clone(),
            race: problem.settings.clone(),
            nodes: problem.nodes.clone(),
            h_ref: problem.h_ref.clone(),
            scale: problem.scale,
            y: result.y.clone(),
            duals: result.duals.clone(),
        }
    }

    /// Number of intervals N.
    pub fn intervals(&self) -> usize {
        self.nodes.iter().sum()
    }

    /// Segment of each interval k < N.
    fn segment_of(&self) -> Vec<usize> {
        self.nodes
            .iter()
            .enumerate()
            .flat_map(|(s, n)| std::iter::repeat_n(s, *n))
            .collect()
    }

    /// Segment of the interval that starts at node k < N (the last one's past it).
    pub fn segment_of_node(&self, k: usize) -> usize {
        let mut end = 0;
        for (s, n) in self.nodes.iter().enumerate() {
            end += n;
            if k < end {
                return s;
            }
        }
        self.nodes.len().saturating_sub(1)
    }

    /// Time of every node 0..=N on the solution's clock (the solved steps h̄_s η_k).
    pub fn node_times(&self) -> Vec<f64> {
        let mut times = Vec::with_capacity(self.y.len());
        let mut t = 0.0;
        times.push(t);
        for (k, s) in self.segment_of().into_iter().enumerate() {
            t += self.h_ref[s] * self.y[k][NX] * self.scale[NX];
            times.push(t);
        }
        times
    }

    /// The solved duration of every segment: its nodes' span of [`Self::node_times`].
    pub fn segment_durations(&self) -> Vec<f64> {
        let times = self.node_times();
        let mut start = 0;
        self.nodes
            .iter()
            .map(|n| {
                let span = times[start + n] - times[start];
                start += n;
                span
            })
            .collect()
    }

    /// Physical state and input of node k.
    fn node(&self, k: usize) -> (StateVector, Input) {
        let x = StateVector::from_fn(|i, _| self.y[k][i] * self.scale[i]);
        let u = if self.y[k].len() == NV {
            Input::from_fn(|i, _| self.y[k][NX + 1 + i] * self.scale[NX + 1 + i])
        } else {
            Input::zeros()
        };
        (x, u)
    }
}

/// A warm replan's answer.
#[derive(Clone, Debug)]
pub struct WarmReplan {
    pub trajectory: Trajectory,
    /// Total time of `trajectory` [s].
    pub total_time: f64,
    /// Where on the old plan's clock the new one takes over: the first node at or after the
    /// time asked for [s].
    pub switch_time: f64,
    /// The old plan's segment (traversal set) the new plan's first segment ends at.
    pub first_set: usize,
    pub status: SolverStatus,
    pub iterations: usize,
    pub compute_time: f64,
    pub verification: Verification,
    /// For the next replan.
    pub solution: Stage3Solution,
}

/// What a replan of the rest of a race starts from.
pub enum ReplanSeed<'a> {
    /// The old solution's remaining nodes, steps and multipliers (the in-flight replan).
    Warm,
    /// A cold solve of the same race from the same state, for comparison: nodes laid out
    /// over these segment durations (⌈T_s / dt⌉ each, as a plan from stage 2 has them) and
    /// the guess `(x, ḟ)` at time t, no multipliers, the barrier from its default.
    Cold {
        segment_durations: Vec<f64>,
        guess: &'a dyn Fn(f64) -> (StateVector, Input),
    },
}

/// Where a replan of `previous` asked for at `at` takes over: its first node at or after
/// `at` that leaves an interval and a traversal set ahead; the node's index and time.
pub fn switch_node(previous: &Stage3Solution, at: f64) -> Result<(usize, f64), Stage3Fallback> {
    let times = previous.node_times();
    let n = previous.intervals();
    times
        .iter()
        .position(|&t| t >= at - 1e-9)
        .filter(|&j| j < n && previous.segment_of_node(j) < previous.spec.gates.len())
        .map(|j| (j, times[j]))
        .ok_or_else(|| {
            Stage3Fallback::Setup(format!(
                "no node with a gate ahead at or after {at:.3} s (the plan lasts {:.3} s)",
                times[n]
            ))
        })
}

/// Replan the rest of the race of `previous` from its first node at or after `at` (on its
/// clock, [`switch_node`]), for `vehicle` (the planning vehicle: limits less the margin,
/// and the mass a replan asks for) and the traversal sets `gates` of the whole race from
/// its start (the replan's clearance: [`super::gate_rows`]; the rest is their tail), within
/// `solver`'s time limit and cancel flag, sampled every `output_dt`.
pub fn replan_warm(
    vehicle: &Vehicle,
    previous: &Stage3Solution,
    gates: &[GateRows],
    at: f64,
    solver: &IpmSettings,
    output_dt: f64,
    seed: ReplanSeed<'_>,
) -> Result<WarmReplan, Stage3Fallback> {
    let started = Instant::now();
    let (j, t_j) = switch_node(previous, at)?;
    let times = previous.node_times();
    let n_old = previous.intervals();
    let s = previous.segment_of_node(j);
    let end_s: usize = previous.nodes[..=s].iter().sum();
    let durations = previous.segment_durations();
    let first_duration = times[end_s] - t_j;
    // Its thrusts within this vehicle's limits: a replan for a measured mass may have a
    // narrower margin than the plan, and a fixed start outside the bounds has no feasible
    // point (see `super::start_state`).
    let (mut start, _) = previous.node(j);
    for i in 0..4 {
        let f = &mut start[model::state::idx::F + i];
        *f = f.clamp(vehicle.thrust_min, vehicle.thrust_max);
    }
    // The sets still to fly, as this replan asks for them (its clearance may differ).
    let Some(offset) = gates.len().checked_sub(previous.spec.gates.len()) else {
        return Err(Stage3Fallback::Setup(format!(
            "{} traversal sets for a plan with {} left",
            gates.len(),
            previous.spec.gates.len()
        )));
    };
    let gates = gates[offset + s..].to_vec();
    let mut spec = RaceSpec {
        start,
        end_position: previous.spec.end_position,
        end_velocity: previous.spec.end_velocity,
        gates,
        segment_durations: std::iter::once(first_duration)
            .chain(durations[s + 1..].iter().copied())
            .collect(),
    };
    // The old node nearest to time t of the new clock (the new nodes of a warm replan sit
    // exactly on old ones).
    let old_node = |t: f64| {
        let i = times[j..].partition_point(|&probe| probe < t + t_j);
        let i = (j + i).min(n_old);
        if i > j && (times[i] - (t + t_j)) > ((t + t_j) - times[i - 1]) {
            i - 1
        } else {
            i
        }
    };
    let warm_guess = |t: f64| previous.node(old_node(t));
    let dynamics = Dynamics::new(vehicle.clone());
    let race = previous.race.clone();
    let (problem, duals, settings) = match seed {
        ReplanSeed::Warm => {
            let mut nodes = vec![end_s - j];
            nodes.extend_from_slice(&previous.nodes[s + 1..]);
            let problem =
                RaceProblem::with_nodes(dynamics, spec, race, nodes, warm_guess, Vec::new());
            let duals = shifted_duals(previous, &problem, j);
            let settings = warm_settings(solver);
            (problem, Some(duals), settings)
        }
        ReplanSeed::Cold {
            segment_durations,
            guess,
        } => {
            if segment_durations.len() != spec.segment_durations.len() {
                return Err(Stage3Fallback::Setup(format!(
                    "the cold seed has {} segments for the {} left",
                    segment_durations.len(),
                    spec.segment_durations.len()
                )));
            }
            spec.segment_durations = segment_durations;
            let problem = RaceProblem::new(dynamics, spec, race, guess, Vec::new());
            (problem, None, solver.clone())
        }
    };
    let result = ipm::solve_from(&problem, &settings, duals.as_ref());
    if !matches!(
        result.status,
        SolverStatus::Converged | SolverStatus::Acceptable
    ) {
        return Err(Stage3Fallback::SolverStopped(result.status));
    }
    let (trajectory, verification) = verify::reintegrate(&problem, &result.y, output_dt);
    verification
        .holds(vehicle.thrust_min, vehicle.thrust_max)
        .map_err(Stage3Fallback::CheckFailed)?;
    let total_time = trajectory.segment_durations.iter().sum();
    Ok(WarmReplan {
        trajectory,
        total_time,
        switch_time: t_j,
        first_set: s,
        status: result.status,
        iterations: result.iterations,
        compute_time: started.elapsed().as_secs_f64(),
        verification,
        solution: Stage3Solution::of(&problem, &result),
    })
}

/// The solver's settings for a warm replan: the barrier at the acceptable stop's level
/// (10 × its floor, the tolerance) and the acceptable stop after three flat iterations
/// instead of ten (the objective starts flat, near the old optimum). Measured on split_s's
/// flight plan (six switch points over the first lap, and the vehicle 9% heavier from 0.2 s
/// and 2 s): μ₀ = 1e-6 took 8 iterations, and 9–10 for the heavier vehicle, with laps 0.01%
/// longer than at 1e-7 (8, and 18 heavier), 1e-5 took 16–32 and 1e-4 42–49. Ten flat
/// iterations took 14. The slacks keep the default push-off from their bounds (1e-2): with
/// 1e-6 or 1e-9 (slacks on the wall beside the old multipliers, far off the central path)
/// 20 iterations, with 1e-3 10, with 1e-1 11.
fn warm_settings(solver: &IpmSettings) -> IpmSettings {
    IpmSettings {
        mu_init: solver.tolerance,
        acceptable_iterations: 3,
        ..solver.clone()
    }
}

/// The old solution's multipliers for the race cut at node j: stage k of the new race is
/// stage j + k of the old one. The first stage keeps only the rows it still has (its
/// interval's blocks: no state bounds, no height row, no gate), and its initial-state rows
/// take the old link multipliers into node j.
fn shifted_duals(previous: &Stage3Solution, problem: &RaceProblem<'_>, j: usize) -> Duals {
    use super::ocp::StagedNlp;
    let old = &previous.duals;
    let mut duals = Duals::default();
    for k in 0..problem.stages() {
        let dims = problem.dims(k);
        let o = j + k;
        let local = if k == 0 {
            let mut v = vec![0.0; dims.local];
            if j > 0 {
                let costate = &old.link[j - 1];
                let len = NX.min(costate.len()).min(dims.local);
                v[..len].copy_from_slice(&costate[..len]);
            }
            v
        } else {
            old.local[o].clone()
        };
        // Sized to the new stage's rows whatever the old one had: the solver ignores
        // multipliers that do not fit (and would start every row from zero).
        let sized = |mut v: Vec<f64>, len: usize| {
            v.resize(len, 0.0);
            v
        };
        duals.local.push(sized(local, dims.local));
        duals.link.push(sized(old.link[o].clone(), dims.link));
        // The old node j > 0 bounded its state; the new first node does not.
        let skip = if k == 0 && j > 0 { STATE_BOUND_ROWS } else { 0 };
        let inequality = old.inequality[o].get(skip..).unwrap_or_default().to_vec();
        duals.inequality.push(sized(inequality, dims.ineq));
    }
    duals
}
