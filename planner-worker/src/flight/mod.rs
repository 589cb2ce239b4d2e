//! The plan a flight tracks, as flightd, the worker process and the tests request it: stage
//! 2 with a thrust and rate margin for the controller, and the gates shrunk (and their frames
//! cleared) by more than the vehicle's radius. A trajectory at the limits leaves the
//! controller nothing to correct with; one that only crosses the gate planes can clip a frame
//! just before or after (`Track::with_frame_clearance`). Every plan is then checked along its
//! whole path among the real gates (`model::solid_gate::path_fault`): a plan that would touch
//! a frame or go round a gate is an error (stage 3: a fallback to stage 2), never flown.

use crate::poly::planner::{PlanError, PolySettings, PolyTrajectory, PolyWarmStart, plan};
use model::Vehicle;
use model::solid_gate::{frame_contact, path_fault};
use model::spec::{Objectives, Stage};
use model::track::TrackState;
use model::track::{Mode, Track};
use model::trajectory::Trajectory;
use std::sync::Arc;

mod full_replan;
pub use full_replan::{Stage3Replan, replan_stage3};

pub use model::spec::{
    DEFAULT_FLIGHT_STAGE3_TIME_LIMIT_S, DEFAULT_GATE_CLEARANCE, DEFAULT_MARGIN,
    DEFAULT_PERCEPTION_TIME_LIMIT_S,
};

/// The configured vehicle with the mass a plan request asks for (0: its own): a replan for
/// the mass the controller measured in flight. Only the mass changes (the rotors, their
/// limits and the inertia are what they were); outside half to twice the configured mass
/// the request is refused, naming both.
pub fn vehicle_of_mass(vehicle: &Vehicle, mass_kg: f64) -> Result<Vehicle, String> {
    if mass_kg == 0.0 {
        return Ok(vehicle.clone());
    }
    if !(mass_kg.is_finite() && (0.5 * vehicle.mass..=2.0 * vehicle.mass).contains(&mass_kg)) {
        return Err(format!(
            "a plan for {mass_kg} kg: the vehicle is configured at {} kg, and a measured mass must be within half to twice that",
            vehicle.mass
        ));
    }
    Ok(Vehicle {
        mass: mass_kg,
        ..vehicle.clone()
    })
}

/// How to plan for flight, with the defaults `flightd fly` and `flightd sim` use.
#[derive(Clone, Debug)]
pub struct FlightPlanSettings {
    /// Fraction of the rotor-thrust and body-rate limits kept in reserve (default 0.08).
    pub margin: f64,
    /// Clearance beyond the collision radius from gate frames [m] (default 0.1).
    pub gate_clearance: f64,
    /// Output sample spacing [s] (default 0.01: the controller's rate).
    pub dt: f64,
    /// Stage 3's wall-clock budget in a time-only plan (default 30 s, as `[flightd.planner]`)
    /// and in a perception plan (default 60 s) [s]; past it the stage-2 plan is flown.
    pub stage3_time_limit_s: f64,
    pub perception_time_limit_s: f64,
    /// A full-model replan's budget in flight (warm stage 3 of a time-only stage-3 plan,
    /// default 1 s, as `[flightd.planner] replan_time_limit_s`): past it, or when its
    /// plan fails a check, the stage-2 replan planned beside it is flown [s].
    pub replan_time_limit_s: f64,
    pub poly: PolySettings,
}

impl Default for FlightPlanSettings {
    fn default() -> Self {
        FlightPlanSettings {
            margin: DEFAULT_MARGIN,
            gate_clearance: DEFAULT_GATE_CLEARANCE,
            dt: 0.01,
            stage3_time_limit_s: DEFAULT_FLIGHT_STAGE3_TIME_LIMIT_S,
            perception_time_limit_s: DEFAULT_PERCEPTION_TIME_LIMIT_S,
            replan_time_limit_s: model::spec::DEFAULT_REPLAN_TIME_LIMIT_S,
            poly: PolySettings::default(),
        }
    }
}

/// A planned flight: the sampled trajectory, its duration and the computation time, and
/// what a replan from it needs (the polynomial and the flown gate of each segment's end).
#[derive(Clone, Debug)]
pub struct FlightPlan {
    pub trajectory: Trajectory,
    pub total_time: f64,
    pub compute_time: f64,
    pub poly: PolyTrajectory,
    pub yaw: f64,
    /// The gates still to fly when this plan starts (its track's sequence, laps unrolled).
    pub gates: Vec<model::track::Gate>,
    /// Per segment end (traversal set), the index into `gates` it belongs to.
    pub set_gates: Vec<usize>,
    /// The trajectory is stage 3's (a perception plan, or a time-only one on the full model),
    /// not the polynomial's: a replan starts from the flown trajectory's state and keeps its
    /// heading.
    pub stage3: bool,
    /// The stage-3 solve behind `trajectory` when it is a time-only full-model plan: a
    /// replan of it is a warm stage-3 solve first ([`replan_stage3`]).
    pub solution: Option<Arc<crate::full::Stage3Solution>>,
    /// Stage 2's time over this plan's for the same race (1 for a stage-2 plan): what a
    /// stage-2 replan of it is measured against.
    pub stage_ratio: f64,
}

/// What a flight's plan is asked for: mode, stage, perception objectives and how much
/// room it leaves the controller. The one specification every process plans with.
#[derive(Clone, Debug)]
pub struct PlanSpec {
    pub mode: Mode,
    /// How far the planner goes (objectives plan with stage 3 whatever this says).
    pub stage: Stage,
    pub objectives: Objectives,
    pub settings: FlightPlanSettings,
}

/// The planner's one entry point for a flight from the track's start: stage 2, or stage 3
/// on the same limits when `spec.stage` is `Full` or objectives ask for it (they need the
/// camera). Returns the plan and, when stage 3 was asked for and its plan is not flown,
/// why (the plan is then stage 2's).
pub fn plan_flight(
    vehicle: &Vehicle,
    track: &Track,
    camera: Option<&model::Camera>,
    spec: &PlanSpec,
    weights: &crate::perception::PerceptionWeights,
) -> Result<(FlightPlan, Option<crate::full::Stage3Fallback>), PlanError> {
    match spec.stage.for_objectives(spec.objectives) {
        Stage::Poly => {
            plan_for_flight(vehicle, track, spec.mode, &spec.settings).map(|p| (p, None))
        }
        Stage::Full => plan_perception_for_flight(
            vehicle,
            track,
            spec.mode,
            &spec.settings,
            camera,
            spec.objectives,
            weights,
        ),
    }
}

/// Stage 2 for flight (the replans' planner).
pub(crate) fn plan_for_flight(
    vehicle: &Vehicle,
    track: &Track,
    mode: Mode,
    settings: &FlightPlanSettings,
) -> Result<FlightPlan, PlanError> {
    plan_poly_for_flight(vehicle, track, mode, settings).map(|(plan, _)| plan)
}

/// A stage-3 flight plan, perception-aware with any objectives (time-optimal with none; the
/// camera is then not needed): stage 3 on the planning vehicle of [`plan_for_flight`] with
/// its limits reduced by the margin (stage 3 flies at them), from that plan's stage 2.
/// Returns the plan and, if it is stage 2's after all, why.
fn plan_perception_for_flight(
    vehicle: &Vehicle,
    track: &Track,
    mode: Mode,
    settings: &FlightPlanSettings,
    camera: Option<&model::Camera>,
    objectives: Objectives,
    weights: &crate::perception::PerceptionWeights,
) -> Result<(FlightPlan, Option<crate::full::Stage3Fallback>), PlanError> {
    if objectives.any() && camera.is_none() {
        return Err(PlanError::NoCamera(objectives.to_string()));
    }
    let started = std::time::Instant::now();
    let (mut flight, poly) = plan_poly_for_flight(vehicle, track, mode, settings)?;
    let planning = stage3_vehicle(vehicle, settings);
    let cleared = track.with_frame_clearance(planning.collision_radius);
    let landmarks = track.landmarks();
    // Bounded: stage 3 stops at its time limit (checked at each iteration, after stages 1–2
    // took their seconds); a newer request cancels it, as it does stages 1–2.
    let base = crate::full::FullSettings {
        output_dt: settings.dt,
        perception_time_limit: Some(settings.perception_time_limit_s),
        solver: crate::full::IpmSettings {
            time_limit: Some(settings.stage3_time_limit_s),
            cancel: settings
                .poly
                .lbfgs
                .cancel
                .clone()
                .map(crate::full::settings::CancelFlag),
            ..Default::default()
        },
        ..Default::default()
    };
    let full_settings = crate::perception::stage3_settings(objectives, weights, base);
    // Time only: no costs, and stage 3 must then beat stage 2 to be taken.
    let costs = camera
        .filter(|_| objectives.any())
        .map(|camera| {
            crate::perception::race_costs(
                model::perception::Scene {
                    camera,
                    landmarks: &landmarks,
                    settings: Default::default(),
                },
                objectives,
                weights.clone(),
                &planning,
                &cleared,
                mode,
                &poly,
                full_settings.race.dt,
            )
        })
        .transpose();
    let outcome = costs.and_then(|costs| {
        let list: Vec<&dyn crate::full::race::StageCost> = match &costs {
            Some(c) => vec![c],
            None => Vec::new(),
        };
        crate::full::plan_full(&planning, &cleared, mode, &poly, &full_settings, list)
    });
    if let Ok(full) = &outcome
        && full.status == crate::full::SolverStatus::Cancelled
    {
        return Err(PlanError::Cancelled);
    }
    let fallback = match outcome {
        Ok(full) if full.fallback.is_none() => {
            match path_fault(track, &full.trajectory, vehicle.collision_radius) {
                Some(fault) => Some(crate::full::Stage3Fallback::PathFault(fault.to_string())),
                None => {
                    flight.stage_ratio = (flight.poly.duration() / full.total_time).max(1.0);
                    flight.trajectory = full.trajectory;
                    flight.total_time = full.total_time;
                    flight.stage3 = true;
                    flight.solution = full.solution;
                    None
                }
            }
        }
        Ok(full) => full.fallback,
        Err(e) => Some(crate::full::Stage3Fallback::Setup(e)),
    };
    flight.compute_time = started.elapsed().as_secs_f64();
    Ok((flight, fallback))
}

/// The vehicle stage 3 plans for: limits reduced by the margin (stage 3 flies at them) and
/// the radius grown by the gate clearance.
fn stage3_vehicle(vehicle: &Vehicle, settings: &FlightPlanSettings) -> Vehicle {
    let m = 1.0 - settings.margin;
    Vehicle {
        collision_radius: vehicle.collision_radius + settings.gate_clearance,
        thrust_max: vehicle.thrust_max * m,
        thrust_rate_max: vehicle.thrust_rate_max * m,
        body_rate_max: vehicle.body_rate_max * m,
        ..vehicle.clone()
    }
}

fn plan_poly_for_flight(
    vehicle: &Vehicle,
    track: &Track,
    mode: Mode,
    settings: &FlightPlanSettings,
) -> Result<(FlightPlan, crate::poly::planner::PolyPlan), PlanError> {
    let planning = Vehicle {
        collision_radius: vehicle.collision_radius + settings.gate_clearance,
        ..vehicle.clone()
    };
    let cleared = track.with_frame_clearance(planning.collision_radius);
    let planned = plan(
        &planning,
        &cleared,
        mode,
        &PolySettings {
            margin: settings.margin,
            ..settings.poly.clone()
        },
    )?;
    if let Some(how) = &planned.recovery {
        tracing::warn!("stages 1-2 planned {} by a recovery: {how}", track.name);
    }
    let set_gates = cleared
        .traversal_sets(mode, planning.collision_radius)
        .map_err(|(gate, e)| PlanError::Gate {
            gate,
            reason: e.to_string(),
        })?
        .iter()
        .map(|s| s.sequence_index)
        .collect();
    let trajectory = planned.stage2.sample(vehicle, planned.yaw, settings.dt);
    // The optimiser keeps the gates at its traversal points; in between, the path must not
    // clip a frame nor go round a gate (the real gates, at the vehicle's own radius).
    if let Some(fault) = path_fault(track, &trajectory, vehicle.collision_radius) {
        return Err(PlanError::Path(fault));
    }
    let flight = FlightPlan {
        trajectory,
        total_time: planned.stage2.duration(),
        compute_time: planned.compute_time,
        poly: planned.stage2.clone(),
        yaw: planned.yaw,
        gates: track.sequence().cloned().collect(),
        set_gates,
        stage3: false,
        solution: None,
        stage_ratio: 1.0,
    };
    Ok((flight, planned))
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReplanError {
    #[error("the switch time {0:.2} s is not within the plan (it lasts {1:.2} s)")]
    OutOfPlan(f64, f64),
    #[error("no gate left after {0:.2} s: nothing to replan")]
    NothingLeft(f64),
    #[error("the full-model replan: {0}")]
    Stage3(crate::full::Stage3Fallback),
    #[error(transparent)]
    Plan(#[from] PlanError),
}

/// How much later each retry of a failed or poor replan switches [s], and how many retries.
const REPLAN_RETRY_STEP: f64 = 0.1;
const REPLAN_RETRIES: usize = 2;

/// Replan the rest of `previous` from its state at time `at` (the switch time): the flat
/// output there (position to jerk) is the new start, so the new trajectory joins the old one
/// with continuous thrust; the gates not yet reached are the new track. A switch inside a
/// gate's slab is moved to where the slab ends (its exit must still be met). Returns the
/// plan and the switch time actually used (on `previous`'s clock).
///
/// The old plan's own remainder is a feasible answer, so a replan that fails, or takes more
/// than 10% longer than that remainder, is a poor local optimum of the short (fast-profile)
/// search from that start: it is tried again from a switch 0.1 s later, twice at most, and
/// the best plan found is returned. A plan whose path touches a gate's frame or goes round
/// a gate (`model::solid_gate::path_fault`, at the vehicle's own radius) counts as failed:
/// the optimiser keeps the gates only at its traversal points, and a replan from a fast
/// start can loop back through a frame (split_s 4.1 s into its stage-3 plan, g6).
///
/// A time-only stage-3 plan (one with a [`FlightPlan::solution`]) is replanned on the full
/// model first, warm from that solution ([`replan_stage3`]), while this stage-2 replan runs
/// beside it on the other core; the stage-2 plan is flown when the full-model one fails,
/// takes longer than `replan_time_limit_s`, or fails a check.
pub fn replan(
    vehicle: &Vehicle,
    track: &Track,
    mode: Mode,
    settings: &FlightPlanSettings,
    previous: &FlightPlan,
    at: f64,
) -> Result<(FlightPlan, f64), ReplanError> {
    if previous.solution.is_some() {
        full_replan::replan_beside_stage2(vehicle, track, mode, settings, previous, at)
    } else {
        replan_stage2(vehicle, track, mode, settings, previous, at)
    }
}

/// The stage-2 replan of [`replan`].
pub fn replan_stage2(
    vehicle: &Vehicle,
    track: &Track,
    mode: Mode,
    settings: &FlightPlanSettings,
    previous: &FlightPlan,
    at: f64,
) -> Result<(FlightPlan, f64), ReplanError> {
    let started = std::time::Instant::now();
    // The best plan so far, its switch time, and how much longer than the old remainder.
    let mut best: Option<(FlightPlan, f64, f64)> = None;
    let mut first_error = None;
    // A stage-2 replan is measured against what stage 2 needs for the rest: the remainder of
    // a stage-3 plan scaled by the whole plan's stage-2 / stage-3 ratio. Against the stage-3
    // remainder itself, stage 2 falls short wherever stage 3 gains most, and every retry
    // runs (each a full stage-2 plan) while the switch time approaches.
    let stage_ratio = previous.stage_ratio;
    for retry in 0..=REPLAN_RETRIES {
        let from = at + retry as f64 * REPLAN_RETRY_STEP;
        // `replan_once` checked the path among the gates still to fly; the ones behind
        // have frames too (split_s flies g4 and g5, one above the other, twice).
        let checked =
            replan_once(vehicle, track, mode, settings, previous, from).and_then(|(plan, used)| {
                match frame_contact(&track.gates, &plan.trajectory, vehicle.collision_radius) {
                    Some(fault) => Err(ReplanError::Plan(PlanError::Path(fault))),
                    None => Ok((plan, used)),
                }
            });
        match checked {
            Ok((plan, used)) => {
                let left = previous.total_time - used;
                let good = plan.total_time <= 1.1 * left * stage_ratio;
                let excess = plan.total_time - left;
                if best.as_ref().is_none_or(|(_, _, e)| excess < *e) {
                    best = Some((plan, used, excess));
                }
                // No wall-clock budget: one that cut the retries short made the result
                // depend on the host's load (on a loaded host the first, looping replan
                // of split_s 4 s in was kept and hit g6).
                if good {
                    break;
                }
            }
            Err(e @ ReplanError::Plan(PlanError::Cancelled)) => return Err(e),
            // Nothing to replan or a time outside the plan: later switches cannot help.
            Err(e @ (ReplanError::OutOfPlan(..) | ReplanError::NothingLeft(_))) => {
                if best.is_some() {
                    break;
                }
                return Err(e);
            }
            Err(e) => {
                first_error.get_or_insert(e);
            }
        }
    }
    match (best, first_error) {
        (Some((mut plan, used, _)), _) => {
            // The whole replan's time, retries and fallbacks included.
            plan.compute_time = started.elapsed().as_secs_f64();
            Ok((plan, used))
        }
        (None, Some(e)) => Err(e),
        (None, None) => Err(ReplanError::NothingLeft(at)),
    }
}

fn replan_once(
    vehicle: &Vehicle,
    track: &Track,
    mode: Mode,
    settings: &FlightPlanSettings,
    previous: &FlightPlan,
    at: f64,
) -> Result<(FlightPlan, f64), ReplanError> {
    let total = previous.total_time;
    if !(at.is_finite() && at >= 0.0 && at < total) {
        return Err(ReplanError::OutOfPlan(at, total));
    }
    let (at, k, next_gate) = switch_past_slabs(previous, at)?;
    let durations = flown_durations(previous);
    let ends = segment_ends(&durations);
    let (start, yaw) = if previous.stage3 {
        flown_start(vehicle, &previous.trajectory, at).ok_or(ReplanError::OutOfPlan(at, total))?
    } else {
        let y = previous.poly.flat_output(at, previous.yaw);
        (
            TrackState {
                position: y.p,
                velocity: y.v,
                acceleration: y.a,
                jerk: y.jerk,
                ..track.start.clone()
            },
            previous.yaw,
        )
    };
    let rest = Track {
        start,
        gates: previous.gates[next_gate..].to_vec(),
        laps: 1,
        ..track.clone()
    };
    // The new polynomial keeps the heading the vehicle has at the switch (at a constant yaw:
    // a stage-3 plan turning there sees its yaw rate reference step to zero), and starts
    // from the flown plan's timing and traversal points of what is left: the rest of the
    // current segment, then its segments (one per set, and the last to the end).
    let points = if previous.stage3 {
        &previous.trajectory.traversal_points
    } else {
        &previous.poly.traversal_points
    };
    let warm = PolyWarmStart {
        durations: std::iter::once(ends[k] - at)
            .chain(durations.iter().skip(k + 1).copied())
            .collect(),
        points: points.iter().skip(k).copied().collect(),
    };
    // No recoveries in flight: a replan that cannot be made from this state must fail in
    // a fraction of a second, so that the daemon asks again from a later switch time (the
    // recoveries' several stage 1-2 runs took a heavier vehicle's replan past its race).
    let settings = FlightPlanSettings {
        poly: PolySettings {
            yaw,
            warm_start: Some(warm),
            recover: false,
            ..settings.poly.clone()
        },
        ..settings.clone()
    };
    // The warm start fails where the flown state is at the limits stage 2 keeps inside
    // (split_s 0.2 s before g4, in a stage-3 plan's bang-bang): then from the speed guess.
    let plan = match plan_for_flight(vehicle, &rest, mode, &settings) {
        Err(e) if e != PlanError::Cancelled => {
            tracing::debug!(
                "replan from {at:.3} s: the warm start failed ({e}); from the speed guess"
            );
            let cold = FlightPlanSettings {
                poly: PolySettings {
                    warm_start: None,
                    ..settings.poly.clone()
                },
                ..settings.clone()
            };
            // The warm start's error names what went wrong first; a cancellation stays one.
            plan_for_flight(vehicle, &rest, mode, &cold).map_err(|cold| {
                if cold == PlanError::Cancelled {
                    cold
                } else {
                    e
                }
            })?
        }
        result => result?,
    };
    Ok((plan, at))
}

/// The segments of what is flown: stage 3's own timing for a stage-3 plan.
fn flown_durations(previous: &FlightPlan) -> Vec<f64> {
    if previous.stage3 {
        previous.trajectory.segment_durations.clone()
    } else {
        previous.poly.segment_durations()
    }
}

fn segment_ends(durations: &[f64]) -> Vec<f64> {
    durations
        .iter()
        .scan(0.0, |t, d| {
            *t += d;
            Some(*t)
        })
        .collect()
}

/// The switch time for a replan asked for at `at`, the first segment still ahead and the
/// gate it ends at: a switch inside a gate (past its first traversal set, not its last) is
/// moved to just after its last set.
fn switch_past_slabs(previous: &FlightPlan, at: f64) -> Result<(f64, usize, usize), ReplanError> {
    let ends = segment_ends(&flown_durations(previous));
    let mut at = at;
    let Some(mut k) = ends.iter().position(|&e| e > at + 1e-3) else {
        return Err(ReplanError::NothingLeft(at));
    };
    while k < previous.set_gates.len()
        && k > 0
        && previous.set_gates[k - 1] == previous.set_gates[k]
    {
        at = ends[k] + 1e-3;
        k += 1;
    }
    let Some(&next_gate) = previous.set_gates.get(k) else {
        return Err(ReplanError::NothingLeft(at));
    };
    Ok((at, k, next_gate))
}

/// Where a stage-3 trajectory is at `at`, as a polynomial start: position and velocity from
/// its state, acceleration from the model's derivative there, jerk from the derivative's
/// central difference over ±5 ms; and its heading.
fn flown_start(vehicle: &Vehicle, trajectory: &Trajectory, at: f64) -> Option<(TrackState, f64)> {
    let dynamics = model::Dynamics::new(vehicle.clone());
    let accel = |t: f64| {
        let s = trajectory.interpolate(t)?;
        let d = dynamics.derivative(&s.state.to_vector(), &s.input);
        Some(nalgebra::Vector3::new(
            d[model::state::idx::V],
            d[model::state::idx::V + 1],
            d[model::state::idx::V + 2],
        ))
    };
    let s = trajectory.interpolate(at)?;
    // The span actually sampled: interpolate clamps to the trajectory.
    let (t0, t1) = (
        (at - 0.005).max(0.0),
        (at + 0.005).min(trajectory.duration()),
    );
    let jerk = (accel(t1)? - accel(t0)?) / (t1 - t0).max(1e-9);
    let r = model::math::rotation(&s.state.q);
    let yaw = r[(1, 0)].atan2(r[(0, 0)]);
    Some((
        TrackState {
            position: s.state.p,
            velocity: s.state.v,
            acceleration: accel(at)?,
            jerk,
            ..TrackState::at_rest(s.state.p)
        },
        yaw,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::config;
    use std::path::Path;

    #[test]
    fn a_replan_starts_where_the_old_plan_is_at_the_switch_time_and_skips_passed_gates() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let v = config::load_vehicle(&root.join("vehicles/rpg.toml")).unwrap();
        let track = config::load_track(&root.join("tracks/split_s.toml")).unwrap();
        let settings = FlightPlanSettings {
            poly: PolySettings::fast(),
            ..FlightPlanSettings::default()
        };
        let first = plan_for_flight(&v, &track, Mode::Togt, &settings).unwrap();
        let (second, at) = replan(&v, &track, Mode::Togt, &settings, &first, 3.0).unwrap();
        assert!((3.0..4.0).contains(&at), "switch at {at}");
        let old = first.poly.flat_output(at, first.yaw);
        let new = second.poly.flat_output(0.0, second.yaw);
        assert!((old.p - new.p).norm() < 1e-6, "position jump");
        assert!((old.v - new.v).norm() < 1e-6, "velocity jump");
        assert!((old.a - new.a).norm() < 1e-6, "acceleration (thrust) jump");
        assert!(second.gates.len() < first.gates.len());
        assert!(second.gates.len() >= first.gates.len() - 5);
        // The rest of the race takes about as long as the old plan had left.
        let left = first.total_time - at;
        assert!(
            (second.total_time - left).abs() < 0.25 * left,
            "{} vs {left}",
            second.total_time
        );
        // From anywhere in the race (the daemon asks wherever the vehicle is), within 25%.
        for k in 0..12 {
            let from = 0.5 + 0.8 * k as f64;
            let (p, used) = replan(&v, &track, Mode::Togt, &settings, &first, from)
                .unwrap_or_else(|e| panic!("replan from {from}: {e}"));
            let left = first.total_time - used;
            assert!(
                p.total_time < 1.25 * left,
                "from {from}: {} vs {left}",
                p.total_time
            );
            // Clear of every frame, the gates already flown included.
            assert_eq!(
                frame_contact(&track.gates, &p.trajectory, v.collision_radius),
                None,
                "from {from}"
            );
        }
        assert!(matches!(
            replan(
                &v,
                &track,
                Mode::Togt,
                &settings,
                &first,
                first.total_time + 1.0
            ),
            Err(ReplanError::OutOfPlan(..))
        ));

        // A stage-3 plan is continued from its flown trajectory's state, not from the
        // polynomial: stand in for one with the sampled stage-2 trajectory turned 0.4 rad
        // about the thrust axis (what a perception plan would fly; the thrust direction and
        // the drag, symmetric in body x and y, are unchanged, so is the acceleration).
        let mut flown = first.clone();
        flown.stage3 = true;
        let turn = model::math::quat_from_rotation(&model::math::rotation_from_rpy(0.0, 0.0, 0.4));
        for sample in &mut flown.trajectory.samples {
            sample.state.q = model::math::quat_mul(&sample.state.q, &turn);
        }
        flown.poly = second.poly.clone(); // must not be used
        let (third, at) = replan(&v, &track, Mode::Togt, &settings, &flown, 3.0).unwrap();
        let old = first.poly.flat_output(at, first.yaw);
        let new = third.poly.flat_output(0.0, third.yaw);
        assert!(
            (old.p - new.p).norm() < 1e-3,
            "position jump {}",
            (old.p - new.p).norm()
        );
        assert!((old.v - new.v).norm() < 1e-2, "velocity jump");
        assert!(
            (old.a - new.a).norm() < 0.2,
            "acceleration jump {}",
            (old.a - new.a).norm()
        );
        // The new plan keeps the turned heading (0.4 rad exactly only when level).
        assert!(
            (third.yaw - (first.yaw + 0.4)).abs() < 0.15,
            "heading {}",
            third.yaw
        );
    }

    #[test]
    fn a_plan_for_a_measured_mass_changes_the_mass_only_and_refuses_nonsense() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let v = config::load_vehicle(&root.join("vehicles/rpg.toml")).unwrap();
        assert_eq!(vehicle_of_mass(&v, 0.0).unwrap(), v);
        let heavier = vehicle_of_mass(&v, 0.77).unwrap();
        assert_eq!(heavier.mass, 0.77);
        assert_eq!(
            Vehicle {
                mass: v.mass,
                ..heavier
            },
            v
        );
        for bad in [0.3, 1.5, f64::NAN, -0.7, f64::INFINITY] {
            let e = vehicle_of_mass(&v, bad).unwrap_err();
            assert!(e.contains("0.7 kg"), "{e}");
        }
    }

    #[test]
    fn a_time_only_stage_three_plan_needs_no_camera_and_a_perception_plan_does() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let v = config::load_vehicle(&root.join("vehicles/rpg.toml")).unwrap();
        let track = config::load_track(&root.join("tracks/split_s.toml")).unwrap();
        let settings = FlightPlanSettings::default();
        let pum = crate::perception::Objectives {
            pum: true,
            ..Default::default()
        };
        let weights = crate::perception::PerceptionWeights::default();
        let err =
            plan_perception_for_flight(&v, &track, Mode::Togt, &settings, None, pum, &weights)
                .unwrap_err();
        assert!(matches!(err, PlanError::NoCamera(_)), "{err}");
        assert!(err.to_string().contains("pum"), "{err}");
        let (plan, fallback) = plan_perception_for_flight(
            &v,
            &track,
            Mode::Togt,
            &settings,
            None,
            Default::default(),
            &weights,
        )
        .unwrap();
        assert_eq!(fallback, None);
        assert!(plan.stage3);
        assert_eq!(
            path_fault(&track, &plan.trajectory, v.collision_radius),
            None
        );
        // Faster than its own stage-2 warm start.
        assert!(
            plan.total_time < plan.poly.duration(),
            "{}",
            plan.total_time
        );
    }
}
