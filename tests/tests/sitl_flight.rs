//! `flightd sim`: the full software-in-the-loop flight through separate `sim` and
//! `controller` processes over MAVLink/UDP: take-off, the split_s race, hover, landing.

mod common;
use common::{assert_clean_race, sitl};

#[test]
fn lockstep_flight_in_rate_mode_passes_every_gate_and_lands() {
    assert_clean_race(&sitl(&["--lockstep"]));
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
