//! `flightd fly --vision`: the controller flies on a visual-inertial estimate (accelerometer
//! and the gate corners the camera sees) instead of the simulator's measurement.

use tests::flightd_json;

fn fly_vision(extra: &[&str]) -> serde_json::Value {
    let mut args = vec!["fly", "--lockstep", "--ideal", "--vision", "--json"];
    args.extend_from_slice(extra);
    let args: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_ref()).collect();
    flightd_json(&args)
}

/// The flight's figures without the wall clock's (the loop's computation times).
fn without_timing(mut r: serde_json::Value) -> serde_json::Value {
    if let Some(flight) = r["flight"].as_object_mut() {
        flight.retain(|key, _| !key.starts_with("tick_compute") && key != "compute_overruns");
    }
    r
}

/// The same seed draws the same bias and the same noise: the flight repeats exactly.
#[test]
fn a_vision_flight_repeats_exactly_for_its_seed() {
    let args = ["--stage", "poly", "--seed", "4"];
    let (first, second) = (fly_vision(&args), fly_vision(&args));
    assert_eq!(without_timing(first.clone()), without_timing(second));
    let other = fly_vision(&["--stage", "poly", "--seed", "5"]);
    assert_ne!(first["vision"], other["vision"]);
}

/// The PUM plan keeps gates in view: more camera fixes, a shorter blind stretch and a
/// tighter estimate than the time-optimal plan on the same seed, and both fly the track.
#[test]
fn the_pum_plan_keeps_the_estimate_tighter_than_the_time_optimal_plan() {
    let time_only = fly_vision(&["--stage", "full", "--seed", "1"]);
    let pum = fly_vision(&["--perception", "pum", "--seed", "1"]);
    let fixes = |r: &serde_json::Value| {
        r["vision"]["fixes_taken"].as_f64().unwrap()
            / r["vision"]["camera_frames"].as_f64().unwrap()
    };
    let vision = |r: &serde_json::Value, key: &str| r["vision"][key].as_f64().unwrap();
    for r in [&time_only, &pum] {
        assert_eq!(r["gates_passed"], 14, "{r}");
        assert_eq!(r["crashed"], false, "{r}");
    }
    assert!(fixes(&pum) > fixes(&time_only) + 0.2, "{pum}\n{time_only}");
    assert!(
        vision(&pum, "longest_blind_s") < 0.5 * vision(&time_only, "longest_blind_s"),
        "{pum}\n{time_only}"
    );
    assert!(
        vision(&pum, "max_estimate_err_m") < vision(&time_only, "max_estimate_err_m"),
        "{pum}\n{time_only}"
    );
}
