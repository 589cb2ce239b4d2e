//! `flightd plan` as scripts use it: one JSON object with the contracted fields.

use tests::{binary, config, flightd_json};

/// `flightd plan --json` of a shipped track and vehicle (paths under `configs/`).
fn plan_json(track: &str, vehicle: &str, mode: &str, stage: &str) -> serde_json::Value {
    let (track, vehicle) = (config(track), config(vehicle));
    flightd_json(&[
        "plan".as_ref(),
        "--track".as_ref(),
        track.as_os_str(),
        "--vehicle".as_ref(),
        vehicle.as_os_str(),
        "--mode".as_ref(),
        mode.as_ref(),
        "--stage".as_ref(),
        stage.as_ref(),
        "--json".as_ref(),
    ])
}

#[test]
fn plan_json_prints_exactly_one_object_with_the_contract_fields() {
    let v = plan_json(
        "tracks/multishape_7g.toml",
        "vehicles/cpc.toml",
        "togt",
        "poly",
    );
    for key in [
        "total_time_s",
        "compute_time_s",
        "length_m",
        "peak_thrust_frac",
        "peak_rate_frac",
        "status",
    ] {
        assert!(v.get(key).is_some(), "missing {key}: {v}");
    }
    let total = v["total_time_s"].as_f64().unwrap();
    assert!(
        total > 5.0 && total < 8.23,
        "multishape_7g in {total} s (TOGT-Planner: 8.23 s)"
    );
    assert!(
        v["peak_thrust_frac"].as_f64().unwrap() <= 1.01
            && v["peak_rate_frac"].as_f64().unwrap() <= 1.01
    );
}

/// Stage 3, the default: the full model beats stage 2 on multishape_7g, its nodes join up
/// on re-integration at 0.1 ms, the limits hold, and the CSV holds the flown trajectory.
#[test]
fn plan_stage_full_beats_stage_two_and_reports_its_accuracy() {
    let dir = std::env::temp_dir().join(format!("flightd-plan-full-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let csv = dir.join("traj.csv");
    let out = binary("flightd", "flightd")
        .args(["plan", "--track"])
        .arg(config("tracks/multishape_7g.toml"))
        .arg("--vehicle")
        .arg(config("vehicles/cpc.toml"))
        .args(["--mode", "togt", "--json", "--dt", "0.01", "--out"])
        .arg(&csv)
        .output()
        .expect("flightd runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON object");
    assert_eq!(v["stage"], "full", "{v}");
    assert!(v["fallback"].is_null(), "{v}");
    assert!(v["iterations"].as_u64().unwrap() > 0);
    assert!(v["max_defect_m"].as_f64().unwrap() <= 1e-4, "{v}");
    let (t3, t2) = (
        v["total_time_s"].as_f64().unwrap(),
        v["stage2_time_s"].as_f64().unwrap(),
    );
    assert!(
        t3 < t2 && t3 <= 7.05,
        "stage 3 {t3} s, stage 2 {t2} s (target 7.05 s)"
    );
    assert!(v["peak_thrust_frac"].as_f64().unwrap() <= 1.0 + 1e-4, "{v}");
    assert!(v["peak_rate_frac"].as_f64().unwrap() <= 1.0 + 1e-4, "{v}");
    let traj =
        model::trajectory::Trajectory::from_csv(&std::fs::read_to_string(&csv).unwrap()).unwrap();
    assert!(
        (traj.duration() - t3).abs() < 0.02,
        "{} vs {t3}",
        traj.duration()
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn plan_of_a_gate_the_vehicle_cannot_pass_names_it_and_exits_2() {
    let dir = std::env::temp_dir().join(format!("flightd-plan-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = std::fs::read_to_string(config("tracks/split_s.toml"))
        .unwrap()
        .replacen("side = 1.45", "side = 0.3", 1);
    let track = dir.join("narrow.toml");
    std::fs::write(&track, text).unwrap();
    let out = binary("flightd", "flightd")
        .args(["plan", "--track"])
        .arg(&track)
        .arg("--vehicle")
        .arg(config("vehicles/rpg.toml"))
        .args(["--mode", "togt"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("gate g1") && err.contains("collision radius"),
        "{err}"
    );
    std::fs::remove_dir_all(dir).ok();
}

/// The seed's Table III on its own Split-S (`split_s_seed.toml`, RPG vehicle): gate traversal
/// is at least 5% shorter than waypoint passing (seed: 6.3%), each beats the seed's figure,
/// and the path lengths agree with the seed's, which is what says the track is the seed's.
#[test]
fn on_the_seeds_split_s_gate_traversal_is_five_percent_shorter_than_waypoint_passing() {
    let plan = |mode: &str| {
        let v = plan_json(
            "tracks/split_s_seed.toml",
            "vehicles/rpg.toml",
            mode,
            "full",
        );
        assert!(v["fallback"].is_null(), "{mode}: {v}");
        assert!(v["max_defect_m"].as_f64().unwrap() <= 1e-4, "{mode}: {v}");
        (
            v["total_time_s"].as_f64().unwrap(),
            v["length_m"].as_f64().unwrap(),
        )
    };
    let ((towp, towp_len), (togt, togt_len)) = (plan("towp"), plan("togt"));
    assert!(
        towp <= 14.22 && togt <= 13.33,
        "TOWP {towp} s, TOGT {togt} s"
    );
    assert!(togt <= 0.95 * towp, "TOGT {togt} s against TOWP {towp} s");
    for (len, seed) in [(towp_len, 209.27), (togt_len, 192.82)] {
        assert!((len / seed - 1.0).abs() < 0.03, "{len} m (seed: {seed} m)");
    }
}
