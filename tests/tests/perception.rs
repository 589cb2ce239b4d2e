//! Perception-aware planning as users run it: `flightd plan --camera --perception` and
//! `flightd evaluate`, their JSON fields, the paper's PUM trade on split_s, and clear errors.

use tests::{binary, config, flightd_json};

fn plan_split_s(perception: &str) -> serde_json::Value {
    let (track, vehicle, camera) = (
        config("tracks/split_s.toml"),
        config("vehicles/rpg.toml"),
        config("cameras/rpg.toml"),
    );
    flightd_json(&[
        "plan".as_ref(),
        "--track".as_ref(),
        track.as_os_str(),
        "--vehicle".as_ref(),
        vehicle.as_os_str(),
        "--camera".as_ref(),
        camera.as_os_str(),
        "--mode".as_ref(),
        "togt".as_ref(),
        "--perception".as_ref(),
        perception.as_ref(),
        "--json".as_ref(),
    ])
}

/// The target on split_s (RPG): PUM lowers the mean analytical uncertainty by at
/// least 40% against time-only at a lap-time cost of at most 10%, with a median of at least
/// two gates in view (paper: TOGT 13.33 s → 14.20 s, median 2 gates).
#[test]
fn pum_sees_more_gates_and_lowers_the_uncertainty_at_a_small_lap_time_cost() {
    let none = plan_split_s("none");
    let pum = plan_split_s("pum");
    for v in [&none, &pum] {
        for key in [
            "mean_uncertainty_m",
            "median_uncertainty_m",
            "mean_pnp_uncertainty_m",
            "median_visible_gates",
            "perception",
        ] {
            assert!(v.get(key).is_some(), "missing {key}: {v}");
        }
    }
    assert_eq!(pum["perception"], "pum");
    assert!(pum.get("fallback").is_none(), "stage 3 converged: {pum}");
    let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap();
    let (t0, t1) = (f(&none, "total_time_s"), f(&pum, "total_time_s"));
    let (u0, u1) = (
        f(&none, "mean_uncertainty_m"),
        f(&pum, "mean_uncertainty_m"),
    );
    assert!(t1 <= 1.10 * t0, "lap {t0} → {t1}");
    assert!(u1 <= 0.6 * u0, "mean uncertainty {u0} → {u1}");
    assert!(f(&pum, "median_visible_gates") >= 2.0, "{pum}");
    assert!(f(&pum, "max_defect_m") <= 1e-4, "{pum}");
}

#[test]
fn evaluate_reads_a_planned_csv_and_draws_its_pictures() {
    let dir = std::env::temp_dir().join(format!("flightd-evaluate-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let csv = dir.join("traj.csv");
    let out = binary("flightd", "flightd")
        .args(["plan", "--track"])
        .arg(config("tracks/split_s.toml"))
        .arg("--vehicle")
        .arg(config("vehicles/rpg.toml"))
        .args([
            "--stage",
            "poly",
            "--profile",
            "fast",
            "--dt",
            "0.01",
            "--out",
        ])
        .arg(&csv)
        .output()
        .expect("flightd runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (track, camera, plots) = (
        config("tracks/split_s.toml"),
        config("cameras/rpg.toml"),
        dir.join("plots"),
    );
    let v = flightd_json(&[
        "evaluate".as_ref(),
        csv.as_os_str(),
        "--track".as_ref(),
        track.as_os_str(),
        "--camera".as_ref(),
        camera.as_os_str(),
        "--json".as_ref(),
        "--plot".as_ref(),
        plots.as_os_str(),
    ]);
    let mean = v["mean_uncertainty_m"].as_f64().unwrap();
    let pnp = v["mean_pnp_uncertainty_m"].as_f64().unwrap();
    assert!(mean > 0.0 && mean < 10.0 && pnp > 0.0, "{v}");
    assert!(v["median_visible_gates"].as_f64().unwrap() >= 0.0);
    // A 13 s race sampled every 0.05 s.
    assert!(v["samples"].as_u64().unwrap() > 150, "{v}");
    for png in ["uncertainty.png", "heat_maps.png"] {
        let bytes = std::fs::read(plots.join(png)).expect(png);
        assert_eq!(&bytes[1..4], b"PNG");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_bad_objective_or_a_missing_camera_is_a_clear_error() {
    let run = |extra: &[&str]| {
        binary("flightd", "flightd")
            .args(["plan", "--track"])
            .arg(config("tracks/split_s.toml"))
            .arg("--vehicle")
            .arg(config("vehicles/rpg.toml"))
            .args(extra)
            .output()
            .expect("flightd runs")
    };
    let out = run(&["--perception", "fov-sum"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("`sum`"), "{err}");
    let out = run(&["--perception", "pum"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--camera"), "{err}");
}
