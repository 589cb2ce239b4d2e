//! Full-model replans in flight: the rest of a time-only stage-3 plan solved again on the
//! full model, warm from the flown plan's solution (`crate::full::replan`), with the
//! stage-2 replan as the fallback, planned beside it on the other core.

use super::{
    FlightPlan, FlightPlanSettings, ReplanError, replan_once, replan_stage2, stage3_vehicle,
    switch_past_slabs,
};
use crate::full::settings::CancelFlag;
use crate::full::{IpmSettings, ReplanSeed, SolverStatus, Stage3Fallback, replan_warm};
use crate::poly::planner::PlanError;
use model::Vehicle;
use model::solid_gate::{frame_contact, path_fault};
use model::track::{Mode, Track};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// A full-model replan and how it was found.
#[derive(Clone, Debug)]
pub struct Stage3Replan {
    pub plan: FlightPlan,
    /// Where on the flown plan's clock it takes over (a node of the flown solution) [s].
    pub switch_time: f64,
    pub status: SolverStatus,
    pub iterations: usize,
}

/// Replan the rest of the time-only stage-3 plan `previous` on the full model from its first
/// node at or after `at` (moved past a gate the switch would fall inside, as every replan):
/// warm from its solution within `settings.replan_time_limit_s`, or with `cold` a solve of
/// the same rest from the same state seeded by the stage-2 replan from there, within the
/// stage-3 budget (the comparison `flightd bench replan` makes). The plan is checked as a
/// cold plan is (the solver's check, then its path among every gate's frame).
pub fn replan_stage3(
    vehicle: &Vehicle,
    track: &Track,
    mode: Mode,
    settings: &FlightPlanSettings,
    previous: &FlightPlan,
    at: f64,
    cold: bool,
) -> Result<Stage3Replan, ReplanError> {
    let started = Instant::now();
    let Some(solution) = &previous.solution else {
        return Err(ReplanError::Stage3(Stage3Fallback::Setup(
            "the flown plan is not a time-only stage-3 plan".into(),
        )));
    };
    let total = previous.total_time;
    if !(at.is_finite() && at >= 0.0 && at < total) {
        return Err(ReplanError::OutOfPlan(at, total));
    }
    let (at, _, _) = switch_past_slabs(previous, at)?;
    let planning = stage3_vehicle(vehicle, settings);
    // The traversal sets at this request's clearance (a ground station's replan may ask for
    // another than the flown plan's).
    let cleared = track.with_frame_clearance(planning.collision_radius);
    let gates = crate::full::gate_rows(&planning, &cleared, mode)
        .map_err(|e| ReplanError::Stage3(Stage3Fallback::Setup(e)))?;
    let cancel = settings.poly.lbfgs.cancel.clone().map(CancelFlag);
    let solver = IpmSettings {
        time_limit: Some(if cold {
            settings.stage3_time_limit_s
        } else {
            settings.replan_time_limit_s
        }),
        cancel,
        ..IpmSettings::default()
    };
    // A cold solve's seed: a polynomial, its yaw, the rest's durations on it and its time
    // at the switch.
    let seed = if cold {
        Some(cold_seed(vehicle, track, mode, settings, previous, at)?)
    } else {
        None
    };
    let guess = |t: f64| {
        let (poly, yaw, _, from) = seed.as_ref().expect("only a cold solve guesses");
        let flat = poly.flat_output((from + t).clamp(0.0, poly.duration()), *yaw);
        crate::full::state_of_flat(&planning, &flat)
    };
    let how = match &seed {
        Some((_, _, durations, _)) => ReplanSeed::Cold {
            segment_durations: durations.clone(),
            guess: &guess,
        },
        None => ReplanSeed::Warm,
    };
    let outcome = replan_warm(&planning, solution, &gates, at, &solver, settings.dt, how);
    let replanned = match outcome {
        Ok(r) => r,
        Err(Stage3Fallback::SolverStopped(SolverStatus::Cancelled)) => {
            return Err(ReplanError::Plan(PlanError::Cancelled));
        }
        Err(why) => return Err(ReplanError::Stage3(why)),
    };
    // Among the gates still to fly (passed, gone round) and every gate's frame (split_s
    // flies g4 and g5, one above the other, twice).
    let next_gate = previous.set_gates[replanned.first_set];
    let rest = Track {
        gates: previous.gates[next_gate..].to_vec(),
        laps: 1,
        ..track.clone()
    };
    let radius = vehicle.collision_radius;
    if let Some(fault) = path_fault(&rest, &replanned.trajectory, radius)
        .or_else(|| frame_contact(&track.gates, &replanned.trajectory, radius))
    {
        return Err(ReplanError::Stage3(Stage3Fallback::PathFault(
            fault.to_string(),
        )));
    }
    let plan = FlightPlan {
        trajectory: replanned.trajectory,
        total_time: replanned.total_time,
        compute_time: started.elapsed().as_secs_f64(),
        poly: previous.poly.clone(),
        yaw: previous.yaw,
        gates: previous.gates[next_gate..].to_vec(),
        set_gates: previous.set_gates[replanned.first_set..]
            .iter()
            .map(|g| g - next_gate)
            .collect(),
        stage3: true,
        solution: Some(Arc::new(replanned.solution)),
        stage_ratio: previous.stage_ratio,
    };
    Ok(Stage3Replan {
        plan,
        switch_time: replanned.switch_time,
        status: replanned.status,
        iterations: replanned.iterations,
    })
}

/// The seed of a cold stage-3 replan from the switch node at or after `at`: a polynomial,
/// its yaw, the rest's segment durations on it and the polynomial's time at the switch.
/// The stage-2 replan from the flown state there, as a cold replan in flight would have it;
/// where stage 2 cannot start from that state (at the limits of a bang-bang arc stage 2
/// keeps inside: split_s 0.45 s in), the flown plan's own stage-2 polynomial from the
/// same point of the same segment.
fn cold_seed(
    vehicle: &Vehicle,
    track: &Track,
    mode: Mode,
    settings: &FlightPlanSettings,
    previous: &FlightPlan,
    at: f64,
) -> Result<(crate::poly::planner::PolyTrajectory, f64, Vec<f64>, f64), ReplanError> {
    let Some(solution) = &previous.solution else {
        return Err(ReplanError::Stage3(Stage3Fallback::Setup(
            "the flown plan is not a time-only stage-3 plan".into(),
        )));
    };
    let (j, t_j) = crate::full::replan::switch_node(solution, at).map_err(ReplanError::Stage3)?;
    match replan_once(vehicle, track, mode, settings, previous, t_j) {
        Ok((seed, used)) if (used - t_j).abs() < 1e-9 => {
            let durations = seed.poly.segment_durations();
            return Ok((seed.poly, seed.yaw, durations, 0.0));
        }
        Err(e @ ReplanError::Plan(PlanError::Cancelled)) => return Err(e),
        other => tracing::debug!(
            "the cold replan from {t_j:.3} s: no stage-2 seed ({:?}); the flown plan's polynomial",
            other.err()
        ),
    }
    let (d3, d2) = (
        solution.segment_durations(),
        previous.poly.segment_durations(),
    );
    if d3.len() != d2.len() {
        return Err(ReplanError::Stage3(Stage3Fallback::Setup(
            "the flown plan's polynomial has other segments than its solution".into(),
        )));
    }
    let s = solution.segment_of_node(j);
    let frac = (t_j - d3[..s].iter().sum::<f64>()) / d3[s];
    let mut durations = vec![(1.0 - frac) * d2[s]];
    durations.extend_from_slice(&d2[s + 1..]);
    let from = d2[..s].iter().sum::<f64>() + frac * d2[s];
    Ok((previous.poly.clone(), previous.yaw, durations, from))
}

/// [`super::replan`] of a time-only stage-3 plan: the warm full-model replan here, the
/// stage-2 replan on a thread beside it under a cancel flag of its own (set once the
/// full-model plan is taken, or when the request is cancelled).
pub(super) fn replan_beside_stage2(
    vehicle: &Vehicle,
    track: &Track,
    mode: Mode,
    settings: &FlightPlanSettings,
    previous: &FlightPlan,
    at: f64,
) -> Result<(FlightPlan, f64), ReplanError> {
    let started = Instant::now();
    let request_cancel = settings.poly.lbfgs.cancel.clone();
    let cancelled = || {
        request_cancel
            .as_ref()
            .is_some_and(|c| c.load(Ordering::Relaxed))
    };
    let stage2_cancel = Arc::new(AtomicBool::new(false));
    let mut stage2_settings = settings.clone();
    stage2_settings.poly.lbfgs.cancel = Some(stage2_cancel.clone());
    std::thread::scope(|scope| {
        let fallback = std::thread::Builder::new()
            .name("replan-stage2".into())
            .spawn_scoped(scope, || {
                replan_stage2(vehicle, track, mode, &stage2_settings, previous, at)
            });
        let warm = replan_stage3(vehicle, track, mode, settings, previous, at, false);
        let Ok(fallback) = fallback else {
            // No thread for the fallback: the full-model answer is all there is.
            return warm.map(|r| (r.plan, r.switch_time));
        };
        let why = match warm {
            Ok(r) => {
                stage2_cancel.store(true, Ordering::Relaxed);
                let _ = fallback.join();
                tracing::info!(
                    switch_s = r.switch_time,
                    iterations = r.iterations,
                    status = r.status.as_str(),
                    total_time = r.plan.total_time,
                    "full-model replan"
                );
                let mut plan = r.plan;
                plan.compute_time = started.elapsed().as_secs_f64();
                return Ok((plan, r.switch_time));
            }
            Err(e) => e,
        };
        if cancelled() {
            stage2_cancel.store(true, Ordering::Relaxed);
            let _ = fallback.join();
            return Err(ReplanError::Plan(PlanError::Cancelled));
        }
        tracing::warn!("{why}; flying the stage-2 replan planned beside it");
        while !fallback.is_finished() {
            if cancelled() {
                stage2_cancel.store(true, Ordering::Relaxed);
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        match fallback.join() {
            Ok(result) => result.map(|(mut plan, used)| {
                plan.compute_time = started.elapsed().as_secs_f64();
                (plan, used)
            }),
            Err(panic) => std::panic::resume_unwind(panic),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::PerceptionWeights;
    use crate::poly::planner::PolySettings;
    use model::config;
    use std::path::Path;

    /// split_s's stage-3 flight plan replanned on the full model from switch points over its
    /// first lap: each warm replan starts on the flown plan, converges in a few iterations,
    /// and its rest of the race is the flown plan's remainder (the principle of optimality)
    /// and a cold solve's from the same state, to 0.5%.
    #[test]
    fn a_full_model_replan_continues_the_stage_three_plan_from_anywhere_in_the_first_lap() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let v = config::load_vehicle(&root.join("vehicles/rpg.toml")).unwrap();
        let track = config::load_track(&root.join("tracks/split_s.toml")).unwrap();
        let settings = FlightPlanSettings {
            poly: PolySettings::fast(),
            // Not the in-flight budget: this test runs beside others.
            replan_time_limit_s: 30.0,
            ..FlightPlanSettings::default()
        };
        let (plan, fallback) = super::super::plan_perception_for_flight(
            &v,
            &track,
            Mode::Togt,
            &settings,
            None,
            Default::default(),
            &PerceptionWeights::default(),
        )
        .unwrap();
        assert_eq!(fallback, None);
        assert!(plan.solution.is_some());
        for at in [0.4, 1.2, 2.0, 2.8, 3.6, 4.4] {
            let r = replan_stage3(&v, &track, Mode::Togt, &settings, &plan, at, false)
                .unwrap_or_else(|e| panic!("from {at}: {e}"));
            let left = plan.total_time - r.switch_time;
            eprintln!(
                "from {at}: switch {:.3}, {} it., {:.3} s, rest {:.4} s vs {:.4} s",
                r.switch_time, r.iterations, r.plan.compute_time, r.plan.total_time, left
            );
            assert!(
                r.switch_time >= at && r.switch_time < at + 0.5,
                "{}",
                r.switch_time
            );
            let old = plan.trajectory.interpolate(r.switch_time).unwrap().state.p;
            let new = r.plan.trajectory.samples[0].state.p;
            assert!(
                (old - new).norm() < 2e-3,
                "a jump of {}",
                (old - new).norm()
            );
            assert!(
                (r.plan.total_time - left).abs() < 0.005 * left,
                "from {at}: {} vs {left}",
                r.plan.total_time
            );
            assert!(r.plan.solution.is_some() && r.plan.stage3);
            if at == 2.0 {
                let cold = replan_stage3(&v, &track, Mode::Togt, &settings, &plan, at, true)
                    .expect("the cold replan");
                eprintln!(
                    "cold: {} it., {:.3} s, rest {:.4} s",
                    cold.iterations, cold.plan.compute_time, cold.plan.total_time
                );
                assert_eq!(cold.switch_time, r.switch_time);
                assert!(r.plan.total_time <= 1.005 * cold.plan.total_time);
                assert!(r.iterations < cold.iterations);
            }
        }
        // A vehicle 9% heavier (a replan for the measured mass): from before the race and
        // from within it, converged and slower than the old plan.
        let heavy = crate::flight::vehicle_of_mass(&v, 0.76).unwrap();
        for at in [0.2, 2.0] {
            let r = replan_stage3(&heavy, &track, Mode::Togt, &settings, &plan, at, false)
                .unwrap_or_else(|e| panic!("heavier, from {at}: {e}"));
            let left = plan.total_time - r.switch_time;
            eprintln!(
                "heavier from {at}: {} it., {:.3} s, rest {:.4} s vs {left:.4} s",
                r.iterations, r.plan.compute_time, r.plan.total_time
            );
            assert!(r.plan.total_time > left);
        }
        // `replan` flies it, and the stage-2 replan planned beside it when the full-model
        // one runs out of its budget.
        let (p, _) = super::super::replan(&v, &track, Mode::Togt, &settings, &plan, 2.0).unwrap();
        assert!(p.stage3 && p.solution.is_some());
        let hurried = FlightPlanSettings {
            replan_time_limit_s: 1e-3,
            ..settings.clone()
        };
        let (p, used) = super::super::replan(&v, &track, Mode::Togt, &hurried, &plan, 2.0).unwrap();
        assert!(!p.stage3 && p.solution.is_none());
        assert!((2.0..2.5).contains(&used), "{used}");
        // The request's clearance, not the flown plan's: one no gate can keep is an error
        // naming the gate (the solution's own gate rows would have flown it).
        let wide = FlightPlanSettings {
            gate_clearance: 0.6,
            ..settings.clone()
        };
        let e = replan_stage3(&v, &track, Mode::Togt, &wide, &plan, 2.0, false).unwrap_err();
        assert!(e.to_string().contains("gate g"), "{e}");
        let e = super::super::replan(&v, &track, Mode::Togt, &wide, &plan, 2.0).unwrap_err();
        assert!(e.to_string().contains("gate g"), "{e}");
    }
}
