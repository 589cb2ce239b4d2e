//! Stage 3 (paper Sec. V-A step 3, eq. 53): multi-stage multiple shooting on the full
//! model, solved by a structure-exploiting interior-point method of our own.
//!
//! - [`ocp`]: the staged NLP the solver sees (local, link and inequality rows per stage).
//! - [`step`]: the discrete dynamics F (RK4 with substeps, q renormalised), exact Jacobians.
//! - [`race`]: the race as a staged NLP: nodes, gates, limits, scaling, the warm start.
//! - [`ldl`], [`kkt`]: the stage-ordered KKT system and its envelope LDLᵀ.
//! - [`bfgs`]: the partitioned damped-BFGS Hessian.
//! - [`settings`], [`ipm`]: the interior-point method and its documented defaults.
//! - [`verify`]: re-integration at 0.1 ms, limits between nodes, sampling for output.
//!
//! [`plan_full`] runs it from a stage-2 plan and returns stage 2 (with the reason) on
//! anything but a verified converged solution that is no slower.

// Stage-indexed loops over several parallel arrays read clearer than zipped iterators, and
// `!(x <= tol)` is the NaN-safe form of `x > tol` on purpose: a NaN must fail every check.
#![allow(clippy::needless_range_loop, clippy::neg_cmp_op_on_partial_ord)]

pub mod bfgs;
pub mod fallback;
pub mod ipm;
pub mod kkt;
pub mod ldl;
pub mod ocp;
pub mod peer;
pub mod psd;
pub mod race;
pub mod replan;
pub mod settings;
pub mod step;
pub mod verify;

use crate::poly::planner::PolyPlan;
pub use fallback::Stage3Fallback;
use model::Vehicle;
use model::dynamics::{Dynamics, Input, StateVector};
use model::flatness::flat_to_state;
use model::track::{Mode, Track};
use model::trajectory::Trajectory;
use race::{GateRows, RaceProblem, RaceSettings, RaceSpec, StageCost};
pub use replan::{ReplanSeed, Stage3Solution, WarmReplan, replan_warm};
pub use settings::{IpmSettings, SolverStatus};
use std::time::Instant;
pub use verify::Verification;

/// Settings of stage 3.
#[derive(Clone, Debug, PartialEq)]
pub struct FullSettings {
    pub race: RaceSettings,
    /// The solver's; its `time_limit` bounds a time-only plan (default
    /// [`model::spec::DEFAULT_STAGE3_TIME_LIMIT_S`], 8 s) ...
    pub solver: IpmSettings,
    /// ... and this one a plan with perception costs (default
    /// [`model::spec::DEFAULT_PERCEPTION_TIME_LIMIT_S`], 60 s). Past it the verified
    /// stage-2 plan is returned with the status `time_limit`.
    pub perception_time_limit: Option<f64>,
    /// Sample spacing of the output trajectory [s] (default 0.01 when zero).
    pub output_dt: f64,
    /// The warm start's heading: `None` (default) keeps stage 2's constant yaw; `Some(H)`
    /// turns it, after the start, towards where the path is H seconds ahead, so that a
    /// forward camera starts out facing the way the vehicle flies (perception plans).
    pub warm_start_heading: Option<f64>,
    /// The acceptable stop of a plan's first solve waits for this many flat iterations
    /// instead of `solver.acceptable_iterations` (default 3). Measured with `flightd bench
    /// plan --stage full` against 10: multishape_7g 22 iterations instead of 30, cpc_19wp 24
    /// instead of 32, uzh_19g 23 instead of 36, split_s TOGT 35 instead of 46, the laps the
    /// same to 1 ms; 48 random tracks (`--random 12 --style classic,mixed --mode togt,towp`)
    /// the same laps. Perception plans (`flightd bench perception`, split_s): PUM TOGT 81
    /// instead of 91 (with `IpmSettings::nonmonotone_after` 0: 65 instead of 81), their
    /// objectives within 3e-5 relative and the mean uncertainty within 0.001 m. The rate
    /// retry keeps the solver's 10: it starts flat from the first solution, and with 3 the
    /// retry of random track 1 stopped before its rates came inside the wider margin.
    pub first_solve_acceptable_iterations: usize,
}

impl Default for FullSettings {
    fn default() -> Self {
        FullSettings {
            race: RaceSettings::default(),
            solver: IpmSettings {
                time_limit: Some(model::spec::DEFAULT_STAGE3_TIME_LIMIT_S),
                ..IpmSettings::default()
            },
            perception_time_limit: Some(model::spec::DEFAULT_PERCEPTION_TIME_LIMIT_S),
            output_dt: 0.0,
            warm_start_heading: None,
            first_solve_acceptable_iterations: 3,
        }
    }
}

/// Heading (unwrapped) of the path `horizon` seconds ahead, every `step` seconds over
/// [0, total], starting from `yaw0`, eased in from `yaw0` over the first second.
fn look_ahead_headings(
    position: impl Fn(f64) -> nalgebra::Vector3<f64>,
    total: f64,
    horizon: f64,
    yaw0: f64,
    step: f64,
) -> Vec<f64> {
    let n = (total / step).ceil() as usize + 1;
    let mut out = Vec::with_capacity(n);
    let mut last = yaw0;
    for k in 0..n {
        let t = k as f64 * step;
        let d = position((t + horizon).min(total)) - position(t);
        let raw = if d.x.hypot(d.y) > 0.3 {
            d.y.atan2(d.x)
        } else {
            last
        };
        // Unwrap: the nearest equivalent of `raw` to the previous heading.
        let turns = ((last - raw) / std::f64::consts::TAU).round();
        last = raw + turns * std::f64::consts::TAU;
        out.push(last);
    }
    for (k, yaw) in out.iter_mut().enumerate() {
        let ease = (k as f64 * step).min(1.0);
        let ease = ease * ease * (3.0 - 2.0 * ease);
        *yaw = yaw0 + ease * (*yaw - yaw0);
    }
    out
}

/// Stage 3's answer: the trajectory to fly and how it was found.
#[derive(Clone, Debug)]
pub struct FullPlan {
    pub trajectory: Trajectory,
    /// Total time of `trajectory` [s].
    pub total_time: f64,
    /// Stage 2's total time (the warm start) [s].
    pub stage2_time: f64,
    /// The time of stage 3's own solution, flown or not (it is not, on a fallback) [s].
    pub stage3_time: f64,
    pub status: SolverStatus,
    pub iterations: usize,
    pub nodes: usize,
    pub compute_time: f64,
    pub verification: Verification,
    /// Why the trajectory is stage 2's, if it is.
    pub fallback: Option<Stage3Fallback>,
    /// The body-rate margin of the solve that was checked: `RaceSettings::rate_margin`, or
    /// wider after a retry.
    pub rate_margin: f64,
    /// The solve behind `trajectory` when it is a time-only stage-3 plan (what a warm
    /// replan in flight starts from); `None` on a fallback or with perception costs.
    pub solution: Option<std::sync::Arc<Stage3Solution>>,
}

/// Solves after the first one for a body-rate overshoot between the nodes (see
/// [`plan_full`]).
const RATE_RETRIES: usize = 2;

/// Stage 3's fixed initial state: the warm start's at t = 0 with its rotor thrusts within
/// [f_min, f_max].
///
/// Why: stage 2's polynomial starts at rest with its snap free, so its thrusts at t = 0
/// already differ per rotor (the torque of the first turn), and its 1 ms check lets them
/// dip 1% of f_max below f_min. Fixed as the initial state, such a thrust contradicts the
/// node's own bound f ≥ f_min: the problem has no feasible point, the bound's multiplier
/// grows without limit (to 1e7 on mixed track 7, TOGT), and the solver crawls until its
/// iteration or time limit. (Starting from hover instead also converges, but the first
/// 30 ms interval's linear thrust ramp then delays the first turn: on the reference tracks
/// 13 ms longer laps and twice the iterations.)
fn start_state(
    vehicle: &Vehicle,
    warm: model::dynamics::StateVector,
) -> model::dynamics::StateVector {
    use model::state::idx;
    let mut x = warm;
    for i in 0..4 {
        x[idx::F + i] = x[idx::F + i].clamp(vehicle.thrust_min, vehicle.thrust_max);
    }
    x
}

/// The state and rotor thrust rates of a flat output (at rest in hover at its position
/// where the flat map has no answer): a stage-3 warm start.
pub fn state_of_flat(
    vehicle: &Vehicle,
    flat: &model::flatness::FlatOutput,
) -> (StateVector, Input) {
    match flat_to_state(vehicle, flat) {
        Ok(s) => (s.state.to_vector(), s.thrust_rates),
        Err(_) => {
            let hover = vehicle.hover_thrusts().unwrap_or_default();
            (
                model::state::State::at_rest(flat.p, hover).to_vector(),
                Default::default(),
            )
        }
    }
}

/// The rows of the traversal sets in stage 2's order.
pub fn gate_rows(vehicle: &Vehicle, track: &Track, mode: Mode) -> Result<Vec<GateRows>, String> {
    let sets = track
        .traversal_sets(mode, vehicle.collision_radius)
        .map_err(|(gate, e)| format!("gate {gate}: {e}"))?;
    Ok(sets.iter().map(|s| GateRows::from_set(&s.set)).collect())
}

/// The race of stage 3 from the stage-2 plan `poly`: its data, and the warm start
/// `guess(t) = (x, ḟ)` from stage 2's flat outputs (with look-ahead headings when
/// `settings.warm_start_heading` asks for them).
#[allow(clippy::type_complexity)]
fn race_setup<'a>(
    vehicle: &'a Vehicle,
    track: &Track,
    mode: Mode,
    poly: &'a PolyPlan,
    settings: &FullSettings,
) -> Result<(RaceSpec, impl Fn(f64) -> (StateVector, Input) + 'a), String> {
    let stage2 = &poly.stage2;
    let (yaw, t2) = (poly.yaw, stage2.duration());
    let step = 0.01;
    let headings = settings.warm_start_heading.map(|horizon| {
        look_ahead_headings(
            |t| stage2.flat_output(t.clamp(0.0, t2), yaw).p,
            t2,
            horizon,
            yaw,
            step,
        )
    });
    let heading_at = move |t: f64| -> [f64; 4] {
        let Some(h) = &headings else {
            return [yaw, 0.0, 0.0, 0.0];
        };
        let at = |t: f64| {
            let x = (t / step).clamp(0.0, (h.len() - 1) as f64);
            let (i, f) = (x.floor() as usize, x.fract());
            let j = (i + 1).min(h.len() - 1);
            h[i] + f * (h[j] - h[i])
        };
        // The rate by a central difference over the span inside [0, t2]; higher derivatives
        // are left to the solver.
        let (t0, t1) = ((t - 0.05).max(0.0), (t + 0.05).min(t2));
        [at(t), (at(t1) - at(t0)) / (t1 - t0).max(1e-9), 0.0, 0.0]
    };
    let guess = move |t: f64| {
        let mut flat = stage2.flat_output(t.clamp(0.0, t2), yaw);
        // The start (t = 0) is the track's, at rest with stage 2's yaw.
        if t > 0.0 {
            flat.yaw = heading_at(t.min(t2));
        }
        state_of_flat(vehicle, &flat)
    };
    let spec = RaceSpec {
        start: start_state(vehicle, guess(0.0).0),
        end_position: track.end.position,
        end_velocity: track.end.velocity,
        gates: gate_rows(vehicle, track, mode)?,
        segment_durations: stage2.segment_durations(),
    };
    if spec.gates.len() + 1 != spec.segment_durations.len() {
        return Err(format!(
            "stage 2 has {} segments for {} traversal sets",
            spec.segment_durations.len(),
            spec.gates.len()
        ));
    }
    Ok((spec, guess))
}

/// The race stage 3 would solve from `poly`, as plain data for a peer solver
/// ([`peer::PeerProblem`]): the same nodes, rows and warm start.
pub fn peer_problem(
    vehicle: &Vehicle,
    track: &Track,
    mode: Mode,
    poly: &PolyPlan,
    settings: &FullSettings,
) -> Result<peer::PeerProblem, String> {
    let (spec, guess) = race_setup(vehicle, track, mode, poly, settings)?;
    let problem = RaceProblem::new(
        Dynamics::new(vehicle.clone()),
        spec,
        settings.race.clone(),
        guess,
        Vec::new(),
    );
    Ok(peer::PeerProblem::of(&problem))
}

/// Run stage 3 from the stage-2 plan `poly` of `track`.
pub fn plan_full(
    vehicle: &Vehicle,
    track: &Track,
    mode: Mode,
    poly: &PolyPlan,
    settings: &FullSettings,
    costs: Vec<&dyn StageCost>,
) -> Result<FullPlan, String> {
    // The budget of this kind of plan: perception costs take their own.
    let budget = IpmSettings {
        time_limit: if costs.is_empty() {
            settings.solver.time_limit
        } else {
            settings.perception_time_limit
        },
        ..settings.solver.clone()
    };
    budget.validate().map_err(|e| e.to_string())?;
    let settings = &FullSettings {
        solver: budget,
        ..settings.clone()
    };
    let started = Instant::now();
    let stage2 = &poly.stage2;
    let (yaw, t2) = (poly.yaw, stage2.duration());
    let output_dt = if settings.output_dt > 0.0 {
        settings.output_dt
    } else {
        0.01
    };
    let (spec, guess) = race_setup(vehicle, track, mode, poly, settings)?;
    // Perception costs trade lap time for seeing: only a time-only plan must beat stage 2.
    let costs_empty = costs.is_empty();
    let first_solve = IpmSettings {
        acceptable_iterations: settings.first_solve_acceptable_iterations.max(1),
        ..settings.solver.clone()
    };
    let solve = |race: RaceSettings, solver: &IpmSettings, from: Option<&ipm::IpmResult>| {
        let mut problem = RaceProblem::new(
            Dynamics::new(vehicle.clone()),
            spec.clone(),
            race,
            &guess,
            costs.clone(),
        );
        if let Some(first) = from {
            problem = problem.start_from(&first.y);
        }
        let result = ipm::solve_from(&problem, solver, from.map(|r| &r.duals));
        let (trajectory, verification) = verify::reintegrate(&problem, &result.y, output_dt);
        let solution = costs_empty.then(|| Stage3Solution::of(&problem, &result));
        (
            result,
            trajectory,
            verification,
            problem.intervals(),
            solution,
        )
    };
    let mut race = settings.race.clone();
    let (mut result, mut trajectory, mut verification, nodes, mut solution) =
        solve(race.clone(), &first_solve, None);
    let mut iterations = result.iterations;
    // The rates are bounded at the nodes and half-way between them; where they overshoot
    // further between, solve once more with the margin widened by the overshoot and 1%
    // (`RaceSettings::rate_retry`), in what is left of the time limit, up to
    // `RATE_RETRIES` times: mixed track 39 (TOWP) overshot 2.2% at a 3% margin and still
    // 0.15% at 6.2%, where a second retry at 7.4% holds.
    let solved =
        |r: &ipm::IpmResult| matches!(r.status, SolverStatus::Converged | SolverStatus::Acceptable);
    // What the first solve's check found (peak rate fraction, its margin), for the
    // message when a retry's answer is what gets checked.
    let first_check = (verification.peak_rate_frac, race.rate_margin);
    let mut retried = false;
    for _ in 0..RATE_RETRIES {
        let overshoot = verification.peak_rate_frac - 1.0;
        let remaining = settings
            .solver
            .time_limit
            .map(|t| t - started.elapsed().as_secs_f64());
        if !(race.rate_retry
            && solved(&result)
            && overshoot > 1e-4
            && verification.rate_overshoot_only(vehicle.thrust_min, vehicle.thrust_max)
            && remaining.is_none_or(|t| t > 0.0))
        {
            break;
        }
        race.rate_margin += overshoot + 0.01;
        retried = true;
        // From the last solution and its multipliers, which only overshoot the new margin
        // a little, with the barrier at its floor (tolerance / 10) as that solve ended:
        // on five mixed TOWP tracks the retry took 11-15 iterations so, 42-95 from stage 2's
        // warm start, and 13-24 from the solution at μ = 1e-6.
        let solver = IpmSettings {
            time_limit: remaining,
            mu_init: settings.solver.tolerance / 10.0,
            ..settings.solver.clone()
        };
        let again = solve(race.clone(), &solver, Some(&result));
        iterations += again.0.iterations;
        (result, trajectory, verification, _, solution) = again;
    }
    let total = trajectory.segment_durations.iter().sum::<f64>();
    let fallback = if !solved(&result) {
        Some(Stage3Fallback::SolverStopped(result.status))
    } else if let Err(e) = verification.holds(vehicle.thrust_min, vehicle.thrust_max) {
        Some(Stage3Fallback::CheckFailed(e))
    } else if costs_empty && total > t2 {
        Some(Stage3Fallback::SlowerThanStage2 {
            stage3_s: total,
            stage2_s: t2,
        })
    } else {
        None
    };
    // A failed retry names the first failure too (the retry's alone would hide it).
    let fallback = match fallback {
        Some(why) if retried => Some(Stage3Fallback::RetryFailed {
            peak_rate_frac: first_check.0,
            first_margin: first_check.1,
            retry_margin: race.rate_margin,
            then: Box::new(why),
        }),
        fallback => fallback,
    };
    let compute_time = started.elapsed().as_secs_f64();
    let (trajectory, flown, solution) = match &fallback {
        None => (trajectory, total, solution.map(std::sync::Arc::new)),
        Some(_) => (stage2.sample(vehicle, yaw, output_dt), t2, None),
    };
    Ok(FullPlan {
        trajectory,
        total_time: flown,
        stage2_time: t2,
        stage3_time: total,
        status: result.status,
        iterations,
        nodes,
        rate_margin: race.rate_margin,
        compute_time,
        verification,
        fallback,
        solution,
    })
}

#[cfg(test)]
mod robustness_tests;
#[cfg(test)]
mod tests;
