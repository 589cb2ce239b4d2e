//! MAVSDK (the PX4 project's own client library, PyPI `mavsdk` >= 4, installed by `.ci/run`)
//! flies `sim` in real time on PX4 SITL's default ports exactly as it flies PX4: health and
//! armable, arm, take-off, offboard position and attitude-rate setpoints, land, disarmed. What
//! MAVSDK reports is compared with the simulator's ground truth.

use std::process::{Command, Stdio};
use tests::{ChildGuard, binary, config, workspace};

fn mavsdk_missing() -> bool {
    tests::client_missing(
        "MAVSDK",
        tests::python_probe("import mavsdk; from mavsdk.plugins.offboard import Offboard"),
        "pip install mavsdk",
    )
}

/// The ground-truth row of the flight log nearest to `t` [s]: NED position and quaternion.
fn truth_at(log: &str, t: f64) -> ([f64; 3], [f64; 4]) {
    let row = log
        .lines()
        .skip(1)
        .map(|l| {
            l.split(',')
                .map(|x| x.parse::<f64>().unwrap_or(f64::NAN))
                .collect::<Vec<_>>()
        })
        .min_by(|a, b| (a[0] - t).abs().total_cmp(&(b[0] - t).abs()))
        .expect("a log row");
    // World x north, y west, z up → NED; body FLU → FRD flips the quaternion's y and z.
    (
        [row[1], -row[2], -row[3]],
        [row[4], row[5], -row[6], -row[7]],
    )
}

#[test]
fn mavsdk_flies_the_sim_on_px4_sitl_default_ports_as_it_flies_px4() {
    if mavsdk_missing() {
        return;
    }
    let vehicle = model::config::load_vehicle(&config("vehicles/rpg.toml")).unwrap();
    let hover_thrust = vehicle.mass * vehicle.gravity / (4.0 * vehicle.thrust_max);
    let log_path = std::env::temp_dir().join(format!("mavsdk-sitl-{}.csv", std::process::id()));
    // No link flags: PX4 SITL's offboard-API link (14580 → 14540) and ground-station link.
    let sim = binary("sim", "sim")
        .arg("--vehicle")
        .arg(config("vehicles/rpg.toml"))
        .arg("--log")
        .arg(&log_path)
        .args(["--until-disarmed", "--json", "--exit-with-parent"])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .expect("sim starts");
    let mut sim = ChildGuard(sim);
    let out = Command::new("python3")
        .arg(workspace().join("tests/python/mavsdk_sitl.py"))
        .arg(hover_thrust.to_string())
        .output()
        .expect("python3 runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "the MAVSDK script failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON object");
    // The simulator stops by itself once the vehicle is disarmed again.
    let status = sim.0.wait().expect("sim exits");
    assert!(status.success());
    let log = std::fs::read_to_string(&log_path).expect("the flight log");
    let _ = std::fs::remove_file(&log_path);

    for (check, ok) in report["health"].as_object().expect("health") {
        assert_eq!(ok, true, "MAVSDK health {check}: {report}");
    }
    assert_eq!(report["flight_mode_offboard"], "OFFBOARD", "{report}");
    assert_eq!(report["disarmed"], true);
    assert_eq!(report["in_air_after_rates"], true);
    let home = report["home"].as_array().expect("home");
    assert!(
        (home[0].as_f64().unwrap() - 47.397742).abs() < 1e-6,
        "{home:?}"
    );

    let samples = report["samples"].as_array().expect("samples");
    for s in samples {
        let label = s["label"].as_str().unwrap_or("?");
        let t = s["t_us"].as_f64().expect("time stamp") * 1e-6;
        let (p, q) = truth_at(&log, t);
        let ned: Vec<f64> = s["ned"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        let quat: Vec<f64> = s["q"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        // LOCAL_POSITION_NED streams at 30 Hz on this link: up to 33 ms older than the
        // attitude's time stamp, at the slow speeds of these samples.
        let dp = ned
            .iter()
            .zip(p)
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
            .sqrt();
        let dq = quat
            .iter()
            .zip(q)
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(dp < 0.1, "{label}: MAVSDK position {ned:?}, truth {p:?}");
        assert!(dq < 0.02, "{label}: MAVSDK attitude {quat:?}, truth {q:?}");
        let airborne = label != "on the ground" && label != "landed";
        assert_eq!(s["in_air"], airborne, "{label}: in_air");
    }
    let at = |label: &str| {
        samples
            .iter()
            .find(|s| s["label"] == label)
            .map(|s| {
                s["ned"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect::<Vec<_>>()
            })
            .unwrap_or_else(|| panic!("no sample {label}"))
    };
    let (took_off, point) = (at("took off"), at("at the point"));
    assert!(
        (took_off[2] + 2.0).abs() < 0.15,
        "take-off to 2 m: {took_off:?}"
    );
    assert!(
        (point[0] - took_off[0] - 3.0).abs() < 0.15,
        "3 m north: {point:?}"
    );
}
