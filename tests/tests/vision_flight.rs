//! `flightd fly --vision`: the controller flies on a visual-inertial estimate (accelerometer
//! and the gate corners the camera sees) instead of the simulator's measurement.

mod common;
use common::{assert_clean_race, sitl};

/// `flightd fly --vision` and its report. A flight that crashes exits 3 (as `flightd sim`)
/// with its report printed all the same: what some comparisons here measure.
fn fly_vision(extra: &[&str]) -> serde_json::Value {
    let out = tests::binary("flightd", "flightd")
        .args(["fly", "--lockstep", "--ideal", "--vision", "--json"])
        .args(extra)
        .output()
        .expect("flightd runs");
    let code = out.status.code().unwrap_or(-1);
    assert!(
        code == 0 || code == 3,
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(stdout.trim()).expect("one JSON object")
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
/// tighter estimate than the time-optimal plan on the same seed, and flies the track (the
/// time-optimal plan, blind for most of a second at a time, may touch a frame: half of its
/// flights do in `bench vision`). No margins on the comparison: a time-optimal flight that
/// hits a frame early has only flown the first gates, which it faces (its stage-3 plan
/// stopping after 3 flat iterations instead of 10, the same lap to 1 ms, hit g2 on this
/// seed with 80% of its frames fixed against PUM's 92%, and a longest blind stretch of
/// 0.51 s against 0.34 s).
#[test]
fn the_pum_plan_keeps_the_estimate_tighter_than_the_time_optimal_plan() {
    let time_only = fly_vision(&["--stage", "full", "--seed", "1"]);
    let pum = fly_vision(&["--perception", "pum", "--seed", "1"]);
    let fixes = |r: &serde_json::Value| {
        r["vision"]["fixes_taken"].as_f64().unwrap()
            / r["vision"]["camera_frames"].as_f64().unwrap()
    };
    let vision = |r: &serde_json::Value, key: &str| r["vision"][key].as_f64().unwrap();
    assert_eq!(pum["gates_passed"], 14, "{pum}");
    assert_eq!(pum["crashed"], false, "{pum}");
    assert_eq!(pum["flight"]["state_source"], "vision", "{pum}");
    assert!(fixes(&pum) > fixes(&time_only), "{pum}\n{time_only}");
    assert!(
        vision(&pum, "longest_blind_s") < vision(&time_only, "longest_blind_s"),
        "{pum}\n{time_only}"
    );
    assert!(
        vision(&pum, "max_estimate_err_m") < vision(&time_only, "max_estimate_err_m"),
        "{pum}\n{time_only}"
    );
}

/// `flightd sim --vision`: the `sim` process's camera and detector publish over iceoryx2,
/// the `controller` process flies on its visual-inertial estimate from HIGHRES_IMU and the
/// detections; in lockstep the flight is a function of its seed.
#[test]
fn a_vision_flight_on_the_real_processes_repeats_exactly_for_its_seed() {
    let args = [
        "--lockstep",
        "--vision",
        "--perception",
        "none",
        "--stage",
        "poly",
        "--seed",
        "4",
        "--imu-scale-sigma",
        "0.01",
    ];
    let (first, second) = (sitl(&args), sitl(&args));
    assert_clean_race(&first);
    assert_eq!(first["state_source"], "vision", "{first}");
    for key in [
        "estimate",
        "gates_passed",
        "flown_time_s",
        "mean_contour_err_m",
        "max_contour_err_m",
        "mean_estimate_err_m",
        "max_estimate_err_m",
    ] {
        assert_eq!(first[key], second[key], "{key}: {first}\n{second}");
    }
    let estimate = &first["estimate"];
    let taken = estimate["fixes_taken"].as_f64().unwrap();
    assert!(
        taken > 0.5 * estimate["camera_frames"].as_f64().unwrap(),
        "{first}"
    );
    // False detections are made (1% of the corners) and refused.
    assert!(estimate["corners_refused"].as_u64().unwrap() > 0, "{first}");
    assert!(
        first["max_estimate_err_m"].as_f64().unwrap() < 0.5,
        "{first}"
    );
}
