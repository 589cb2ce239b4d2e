//! Shared by the `flightd sim` test binaries.

use tests::binary;

/// Run `flightd sim --json` with extra flags and parse its one JSON object.
pub fn sitl(extra: &[&str]) -> serde_json::Value {
    // flightd finds `sim`, `controller` and `planner-worker` next to itself: build them.
    let _ = binary("sim", "sim");
    let _ = binary("controller", "controller");
    let _ = binary("planner-worker", "planner-worker");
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

pub fn assert_clean_race(r: &serde_json::Value) {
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
