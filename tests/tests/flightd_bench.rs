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
