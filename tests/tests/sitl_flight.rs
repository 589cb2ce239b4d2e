//! `flightd sim`: the full software-in-the-loop flight through separate `sim` and
//! `controller` processes over MAVLink/UDP: take-off, the split_s race, hover, landing.

mod common;
use common::{assert_clean_race, sitl};

#[test]
fn lockstep_flight_in_rate_mode_passes_every_gate_and_lands() {
    assert_clean_race(&sitl(&["--lockstep", "--perception", "none"]));
}

#[test]
fn lockstep_flight_with_rotor_thrusts_and_model_mismatch_passes_every_gate() {
    assert_clean_race(&sitl(&[
        "--lockstep",
        "--mismatch",
        "--config",
        "configs/flightd_rotor_thrusts.toml",
    ]));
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
