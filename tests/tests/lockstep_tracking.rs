//! `flightd fly --lockstep`: the controller flying a planned split_s trajectory in the
//! in-process lockstep simulator, as a user runs it.

use tests::binary;

fn fly(extra: &[&str]) -> serde_json::Value {
    let out = binary("flightd", "flightd")
        .args(["fly", "--lockstep", "--json"])
        .args(extra)
        .output()
        .expect("flightd runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(stdout.trim().lines().count(), 1, "{stdout}");
    serde_json::from_str(stdout.trim()).expect("one JSON object")
}

#[test]
fn mpctc_and_mpc_fly_split_s_through_every_gate_without_mismatch() {
    for extra in [&["--ideal"][..], &["--ideal", "--baseline", "mpc"][..]] {
        let r = fly(extra);
        eprintln!("{extra:?}: {r}");
        for key in [
            "gates_passed",
            "gates_total",
            "crashed",
            "mean_err_m",
            "max_err_m",
            "mean_contour_err_m",
            "flown_time_s",
        ] {
            assert!(r.get(key).is_some(), "missing {key}");
        }
        assert_eq!(r["crashed"], false, "{r}");
        assert_eq!(r["gates_passed"], r["gates_total"], "{r}");
        assert!(r["mean_contour_err_m"].as_f64().unwrap() < 0.05, "{r}");
    }
}
