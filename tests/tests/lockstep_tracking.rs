//! `flightd fly --lockstep`: the controller flying a planned split_s trajectory in the
//! in-process lockstep simulator, as a user runs it.

use std::ffi::OsStr;
use tests::flightd_json;

fn fly(extra: &[&str]) -> serde_json::Value {
    let args: Vec<&OsStr> = ["fly", "--lockstep", "--json"]
        .iter()
        .chain(extra)
        .map(OsStr::new)
        .collect();
    flightd_json(&args)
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

/// The controller issue's run: mass +10%, drag ×1.5, 30 ms motor lag and measurement noise
/// along the stage-2 split_s TOGT plan with an 8% margin. MPCTC clears every gate and stays
/// closer to the path than the standard MPC, which cuts the corners.
#[test]
fn with_model_mismatch_mpctc_clears_every_gate_and_contours_closer_than_mpc() {
    let tc = fly(&[]);
    let mpc = fly(&["--baseline", "mpc"]);
    eprintln!("mpctc {tc}\nmpc {mpc}");
    assert_eq!(tc["crashed"], false, "{tc}");
    assert_eq!(tc["gates_passed"], tc["gates_total"], "{tc}");
    assert!(tc["min_frame_clearance_m"].as_f64().unwrap() > 0.0, "{tc}");
    let (c_tc, c_mpc) = (
        tc["mean_contour_err_m"].as_f64().unwrap(),
        mpc["mean_contour_err_m"].as_f64().unwrap(),
    );
    assert!(c_tc < 0.07, "{tc}");
    assert!(c_tc < c_mpc, "MPCTC {c_tc} m vs MPC {c_mpc} m");
    // The adaptive model found the heavier, draggier vehicle (0.7 kg × 1.1).
    let mass = tc["estimated_mass_kg"].as_f64().unwrap();
    assert!((mass - 0.77).abs() < 0.02, "{tc}");
}
