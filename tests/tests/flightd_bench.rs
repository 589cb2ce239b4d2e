//! `flightd bench controller --json`: the contract fields, and no allocation in the loop.

use tests::binary;

#[test]
fn bench_controller_reports_ticks_and_zero_allocations() {
    let out = binary("flightd", "flightd")
        .args(["bench", "controller", "--ticks", "300", "--json"])
        .output()
        .expect("flightd runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).expect("one JSON object");
    for key in [
        "tick_median_ms",
        "tick_p99_ms",
        "tick_max_ms",
        "allocations_after_init",
    ] {
        assert!(v.get(key).is_some(), "missing {key}: {v}");
    }
    assert_eq!(v["allocations_after_init"], 0, "{v}");
}
