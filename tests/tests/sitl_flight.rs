//! `flightd sim`: the full software-in-the-loop flight through separate `sim` and
//! `controller` processes over MAVLink/UDP: take-off, the split_s race, hover, landing.

use tests::binary;

fn sitl(extra: &[&str]) -> serde_json::Value {
    // flightd finds `sim` and `controller` next to itself: build them first.
    let _ = binary("sim", "sim");
    let _ = binary("controller", "controller");
    let out = binary("flightd", "flightd")
        .args(["sim", "--json"])
        .args(extra)
        .output()
        .expect("flightd runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}\n{stdout}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(stdout.trim().lines().count(), 1, "{stdout}");
    serde_json::from_str(stdout.trim()).expect("one JSON object")
}

fn assert_clean_race(r: &serde_json::Value) {
    eprintln!("{r}");
    assert_eq!(r["crashed"], false, "{r}");
    assert_eq!(r["gates_passed"], 14, "{r}");
    assert_eq!(r["gates_total"], 14, "{r}");
    assert_eq!(r["landed"], true, "{r}");
    assert!(r["mean_contour_err_m"].as_f64().unwrap() < 0.1, "{r}");
    // The race took as long as planned (the vehicle did not stall or hover through it).
    let flown = r["first_to_last_gate_s"].as_f64().unwrap();
    assert!(
        flown > 5.0 && flown < r["planned_race_time_s"].as_f64().unwrap(),
        "{r}"
    );
}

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

/// The main job as a user runs it: real time, 100 Hz against the wall clock.
#[test]
fn real_time_flight_passes_every_gate_and_lands() {
    let r = sitl(&[]);
    assert_clean_race(&r);
    assert_eq!(r["lockstep"], false);
}
