//! `flightd bench controller --json`: the contract fields, and no allocation in the loop.

#[test]
fn bench_controller_reports_ticks_and_zero_allocations() {
    let args = [
        "bench",
        "controller",
        "--ticks",
        "300",
        "--runs",
        "2",
        "--json",
    ];
    let v = tests::flightd_json(&args.map(std::ffi::OsStr::new));
    for key in [
        "tick_median_ms",
        "tick_p99_ms",
        "tick_max_ms",
        "allocations_after_init",
    ] {
        assert!(v.get(key).is_some(), "missing {key}: {v}");
    }
    assert_eq!(v["allocations_after_init"], 0, "{v}");
    assert_eq!(v["runs"], 2, "{v}");
    assert_eq!(
        v["tick_median_ms_per_run"].as_array().map(Vec::len),
        Some(2),
        "{v}"
    );
}

/// `flightd bench plan --stage full --peer ipopt`: the peer baseline solves the very race of
/// our stage 3 (multishape_7g, the smallest) and lands on the same lap; the ratio is a
/// benchmark's (docs/results.md), not asserted here.
#[test]
fn the_ipopt_peer_solves_the_same_stage_3_race_to_the_same_lap() {
    let mut probe = std::process::Command::new("python3");
    probe.args(["-c", "import casadi"]);
    if tests::client_missing("CasADi", probe, "pip install casadi") {
        return;
    }
    let args = [
        "bench",
        "plan",
        "--stage",
        "full",
        "--runs",
        "1",
        "--only",
        "multishape_7g",
        "--peer",
        "ipopt",
        "--json",
    ];
    let rows = tests::flightd_json(&args.map(std::ffi::OsStr::new));
    let row = &rows[0];
    let peer = &row["peer"];
    assert_eq!(row["track"], "multishape_7g", "{row}");
    assert_eq!(peer["solved"], true, "{row}");
    let (ours, theirs) = (
        row["total_time_s"].as_f64().unwrap(),
        peer["lap_s"].as_f64().unwrap(),
    );
    // The same problem from the same start: the same local optimum, to the tolerances.
    assert!((ours - theirs).abs() < 0.01 * ours, "{row}");
    assert!(peer["ratio_to_stage3"].as_f64().unwrap() > 0.0, "{row}");
}

/// `flightd bench replan`: the worker's replan of the shipped stage-3 plan is the
/// full-model one and lands on the cold solve's rest of the race; its speed is a
/// benchmark's (docs/results.md), not asserted here.
#[test]
fn bench_replan_replans_on_the_full_model_to_the_cold_solve_s_lap() {
    let args = [
        "bench",
        "replan",
        "--runs",
        "1",
        "--switches",
        "1",
        "--json",
    ];
    let r = tests::flightd_json(&args.map(std::ffi::OsStr::new));
    assert_eq!(r["full_model"], 1, "{r}");
    let row = &r["switches"][0];
    assert!(row["warm_iterations"].as_u64().unwrap() > 0, "{r}");
    assert!(r["rest_excess_max_pct"].as_f64().unwrap() < 0.5, "{r}");
    let (warm, flown) = (
        row["warm_rest_s"].as_f64().unwrap(),
        row["flown_rest_s"].as_f64().unwrap(),
    );
    assert!((warm - flown).abs() < 0.005 * flown, "{r}");
}
