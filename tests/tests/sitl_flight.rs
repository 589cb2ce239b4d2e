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
fn rotor_thrust_race(stage: &str, extra: &[&str]) -> serde_json::Value {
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
    r
}

/// The time-optimal stage-3 plan, without model mismatch: its thrusts ride the limits less
/// the 8% margin, and the controller follows them through every gate.
#[test]
fn lockstep_flight_of_the_time_optimal_stage_three_plan_with_rotor_thrusts_passes_every_gate() {
    rotor_thrust_race("full", &[]);
}

/// Mass +10%, drag ×1.5, 30 ms motors, noise, on the stage-2 plan at the default 8% margin
/// (the rest of the race is replanned for the measured mass, as in every flight of a vehicle
/// heavier than its model).
#[test]
fn lockstep_flight_with_rotor_thrusts_and_model_mismatch_passes_every_gate() {
    rotor_thrust_race("poly", &["--mismatch"]);
}

/// The same mismatch on the stage-3 plan: a time-optimal plan leaves the controller only the
/// margin, and at 8% the vehicle 10% heavier than its model hit g4's frame (it would need
/// 1.1 × 92% of the thrust limit). Now the controller measures the mass in take-off and
/// hover, and the rest of the race is replanned for it (the simulated world waits for the
/// replan in lockstep).
#[test]
fn lockstep_flight_of_the_stage_three_plan_with_model_mismatch_replans_for_the_measured_mass() {
    let r = rotor_thrust_race("full", &["--mismatch"]);
    assert_replanned_for_the_heavier_vehicle(&r);
}

/// The main job's plan (stage 3 with PUM, rate commands) under the same mismatch.
#[test]
fn lockstep_flight_of_the_pum_plan_with_model_mismatch_replans_for_the_measured_mass() {
    let r = sitl(&["--lockstep", "--mismatch"]);
    assert_clean_race(&r);
    assert_eq!(r["perception"], "pum", "{r}");
    assert_replanned_for_the_heavier_vehicle(&r);
}

/// The time-optimal plan with rate commands under the same mismatch: its first gate comes
/// 1.1 s into the race, before a replan asked for in the race could take over (it hit g1's
/// frame); the mass is measured in the take-off and the race replanned from its start.
#[test]
fn lockstep_flight_of_the_time_optimal_plan_in_rate_mode_with_model_mismatch_is_replanned_before_the_race()
 {
    let r = sitl(&["--lockstep", "--mismatch", "--perception", "none"]);
    assert_clean_race(&r);
    assert_eq!(r["planned_stage"], "full", "{r}");
    assert_replanned_for_the_heavier_vehicle(&r);
}

/// The simulated vehicle is 0.77 kg (0.7 × 1.1): the replan was for about that (measured in
/// the take-off, 0.76 kg here), and flown.
fn assert_replanned_for_the_heavier_vehicle(r: &serde_json::Value) {
    let measured = r["measured_mass_kg"].as_f64().unwrap_or(f64::NAN);
    assert!((measured - 0.77).abs() < 0.03, "{r}");
    assert_eq!(r["replans_flown"], 1, "{r}");
    assert_eq!(r["refused_replans"], 0, "{r}");
    // Which planner made it: the full model (warm) or stage 2 (its fallback, past the
    // budget; a perception plan's replan).
    let stage = r["replanned_stage"].as_str().unwrap_or_default();
    assert!(stage == "full" || stage == "poly", "{r}");
}

/// A perception-aware race (stage 3 with PUM, planned by the worker) is flown like any
/// other, and it was planned to see the gates better than the time-optimal one.
#[test]
fn lockstep_flight_of_a_pum_plan_passes_every_gate_and_lands() {
    let r = sitl(&["--lockstep", "--perception", "pum"]);
    assert_clean_race(&r);
    assert_eq!(r["perception"], "pum", "{r}");
    // The model is right: no replan for a measured mass (estimated within 2%).
    assert_eq!(r["measured_mass_kg"], serde_json::Value::Null, "{r}");
    let mass = r["estimated_mass_kg"].as_f64().unwrap_or(f64::NAN);
    assert!((mass - 0.7).abs() < 0.014, "{r}");
    // The time-optimal plan of the same track: about 0.52 m (docs/PERCEPTION.md).
    let u = r["planned_mean_uncertainty_m"].as_f64().unwrap();
    assert!(u > 0.0 && u < 0.35, "{r}");
}
