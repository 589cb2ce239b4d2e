//! `flightd sim`: the full software-in-the-loop flight through separate `sim` and
//! `controller` processes over MAVLink/UDP: take-off, the split_s race, hover, landing.

mod common;
use common::{assert_clean_race, sitl};

#[test]
fn lockstep_flight_in_rate_mode_passes_every_gate_and_lands() {
    let r = sitl(&["--lockstep", "--perception", "none", "--stage", "poly"]);
    assert_clean_race(&r);
    assert_eq!(r["planned_stage"], "poly", "{r}");
}

/// A clean lockstep race with rotor-thrust commands, planned by `stage` (`full` or `poly`),
/// with `extra` flags; the worker must have used that planner.
fn rotor_thrust_race(stage: &str, extra: &[&str]) {
    let mut args = vec![
        "--lockstep",
        "--stage",
        stage,
        "--config",
        "configs/flightd_rotor_thrusts.toml",
    ];
    args.extend_from_slice(extra);
    let r = sitl(&args);
    assert_clean_race(&r);
    assert_eq!(r["planned_stage"], stage, "{r}");
}

/// The time-optimal stage-3 plan, without model mismatch: its thrusts ride the limits less
/// the 8% margin, and the controller follows them through every gate.
#[test]
fn lockstep_flight_of_the_time_optimal_stage_three_plan_with_rotor_thrusts_passes_every_gate() {
    rotor_thrust_race("full", &[]);
}

/// Mass +10%, drag ×1.5, 30 ms motors, noise, on the stage-2 plan at the default 8% margin.
#[test]
fn lockstep_flight_with_rotor_thrusts_and_model_mismatch_passes_every_gate() {
    rotor_thrust_race("poly", &["--mismatch"]);
}

/// The same mismatch on the stage-3 plan: a time-optimal plan leaves the controller only the
/// margin, so it must exceed the mass error. At 8% the vehicle hits g4's frame (it would
/// need 1.1 × 92% of the thrust limit); at 20% it passes.
#[test]
fn lockstep_flight_of_the_stage_three_plan_with_model_mismatch_passes_at_a_20_percent_margin() {
    rotor_thrust_race("full", &["--mismatch", "--margin", "0.2"]);
}

/// A perception-aware race (stage 3 with PUM, planned by the worker) is flown like any
/// other, and it was planned to see the gates better than the time-optimal one.
#[test]
fn lockstep_flight_of_a_pum_plan_passes_every_gate_and_lands() {
    let r = sitl(&["--lockstep", "--perception", "pum"]);
    assert_clean_race(&r);
    assert_eq!(r["perception"], "pum", "{r}");
    // The time-optimal plan of the same track: about 0.52 m (docs/PERCEPTION.md).
    let u = r["planned_mean_uncertainty_m"].as_f64().unwrap();
    assert!(u > 0.0 && u < 0.35, "{r}");
}
