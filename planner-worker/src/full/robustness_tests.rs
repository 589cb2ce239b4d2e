//! Stage 3 on generated tracks it once failed on, one per failure class (issue 22), and its
//! time limit.

use super::{FullSettings, SolverStatus, Stage3Fallback, plan_full};
use crate::poly::planner::{PolySettings, plan};
use model::track::Mode;
use model::track_gen::mixed_track;
use std::path::Path;

fn cpc() -> model::Vehicle {
    model::config::load_vehicle(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/cpc.toml"),
    )
    .expect("the shipped CPC vehicle loads")
}

/// Mixed track 7 (11 gates, TOGT): stage 2 starts at rest with one rotor 0.007 N below
/// f_min = 0 (the torque of its first turn). Taken as stage 3's fixed initial state, that
/// thrust contradicted the node's bound: the bound's multiplier grew to 1e7 and the solver
/// crawled to its time limit. Within the bound it converges.
#[test]
fn a_start_thrust_below_f_min_is_clamped_so_stage_3_converges_on_mixed_track_7() {
    let v = cpc();
    let track = mixed_track(7);
    let poly = plan(&v, &track, Mode::Togt, &PolySettings::default()).expect("stage 2");
    let f0 = poly.stage2.sample(&v, poly.yaw, 0.01).samples[0].state.f;
    assert!(
        f0.min() < v.thrust_min,
        "the class: stage 2 starts below f_min ({f0:?})"
    );
    let full = stage3_taken(&v, &track, Mode::Togt, &FullSettings::default());
    let start = &full.trajectory.samples[0].state;
    assert!(start.f.min() >= v.thrust_min, "{:?}", start.f);
}

/// Stage 3 of `track` in `mode` with `settings`, which must be taken (no fallback),
/// shorter than stage 2 and within the limits.
fn stage3_taken(
    v: &model::Vehicle,
    track: &model::track::Track,
    mode: Mode,
    settings: &FullSettings,
) -> super::FullPlan {
    let poly = plan(v, track, mode, &PolySettings::default()).expect("stage 2");
    let full = plan_full(v, track, mode, &poly, settings, Vec::new()).expect("stage 3 runs");
    assert!(
        full.fallback.is_none(),
        "{:?}",
        full.fallback.as_ref().map(|f| f.to_string())
    );
    assert!(full.total_time < full.stage2_time);
    assert!(full.verification.holds(v.thrust_min, v.thrust_max).is_ok());
    full
}

/// Mixed track 78 (7 gates, TOWP): stage 2 starts with one rotor 0.006 N below f_min = 0,
/// clamped onto the bound. With bounds on the first node's given state, that row had no
/// interior: its multiplier reached 4e4 by the sixth iteration and the solve crawled at
/// 1/1000 steps to the 300-iteration cap. The first node bounds nothing now.
#[test]
fn a_start_clamped_onto_its_thrust_bound_leaves_stage_3_an_interior_on_mixed_track_78() {
    let v = cpc();
    let track = mixed_track(78);
    let full = stage3_taken(&v, &track, Mode::Towp, &FullSettings::default());
    let start = &full.trajectory.samples[0].state;
    assert!(
        start.f.min() <= v.thrust_min + 1e-12,
        "the class: the start sits on f_min ({:?})",
        start.f
    );
    assert!(full.iterations < 100, "{} iterations", full.iterations);
}

/// Mixed track 39 (11 gates, TOWP): the rates overshoot 2.2% between the nodes at the 3%
/// margin and still 0.15% at the first retry's 6.2%; a second retry holds.
#[test]
fn a_rate_overshoot_left_after_one_retry_is_solved_again_on_mixed_track_39() {
    let v = cpc();
    let track = mixed_track(39);
    let full = stage3_taken(&v, &track, Mode::Towp, &FullSettings::default());
    let first_retry = super::race::RaceSettings::default().rate_margin + 0.022 + 0.01;
    assert!(
        full.rate_margin > first_retry,
        "the class: a second retry widened the margin past {first_retry} (got {})",
        full.rate_margin
    );
}

/// Mixed track 99 (8 gates flown twice, TOWP): the Hessian of the Lagrangian is indefinite
/// on a few stages for most of the solve, and one δ_w on every stage held it at 1e-3 to
/// 1e-2: 300 iterations without converging. Projecting those stages' blocks instead
/// (`IpmSettings::project_stages`) converges in 130. No time limit: the test counts
/// iterations.
#[test]
fn a_two_lap_towp_race_converges_with_its_indefinite_stages_projected_on_mixed_track_99() {
    let v = cpc();
    let track = mixed_track(99);
    let mut settings = FullSettings::default();
    settings.solver.time_limit = None;
    let full = stage3_taken(&v, &track, Mode::Towp, &settings);
    assert!(
        full.iterations < 200,
        "{} iterations (300, the cap, without)",
        full.iterations
    );
}

#[test]
fn past_its_time_limit_stage_3_returns_the_stage_2_plan_with_time_limit() {
    let v = cpc();
    let track = mixed_track(7);
    let poly = plan(&v, &track, Mode::Togt, &PolySettings::default()).expect("stage 2");
    let mut settings = FullSettings::default();
    settings.solver.time_limit = Some(0.05);
    let full = plan_full(&v, &track, Mode::Togt, &poly, &settings, Vec::new()).expect("runs");
    assert_eq!(full.status, SolverStatus::TimeLimit);
    assert_eq!(
        full.fallback,
        Some(Stage3Fallback::SolverStopped(SolverStatus::TimeLimit))
    );
    assert_eq!(full.total_time, poly.stage2.duration());
    assert!(full.compute_time < 2.0, "{} s", full.compute_time);
    // The flown trajectory is stage 2's, sampled: its lap and its end at the track's end.
    let last = full.trajectory.samples.last().expect("samples");
    assert!((last.state.p - track.end.position).norm() < 1e-3);
    assert!(
        FullSettings::default().solver.time_limit == Some(model::spec::DEFAULT_STAGE3_TIME_LIMIT_S)
    );
}

/// split_s, TOWP, time only (RPG): the second barrier level's error crept towards 10 μ for
/// tens of iterations that the next level undoes. Left once it stops improving
/// (`IpmSettings::barrier_stall_iterations`), the plan takes fewer iterations to the same lap.
#[test]
fn a_barrier_problem_that_stopped_improving_is_left_for_the_next_on_split_s_towp() {
    let configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    let v = model::config::load_vehicle(&configs.join("vehicles/rpg.toml")).expect("RPG");
    let track = model::config::load_track(&configs.join("tracks/split_s.toml")).expect("split_s");
    let with_rule = stage3_taken(&v, &track, Mode::Towp, &FullSettings::default());
    let mut without = FullSettings::default();
    without.solver.barrier_stall_iterations = None;
    let monotone = stage3_taken(&v, &track, Mode::Towp, &without);
    assert!(
        with_rule.iterations < monotone.iterations,
        "{} iterations, {} without the rule",
        with_rule.iterations,
        monotone.iterations
    );
    let laps = (with_rule.total_time, monotone.total_time);
    assert!((laps.0 - laps.1).abs() < 1e-4 * laps.1, "{laps:?}");
}
