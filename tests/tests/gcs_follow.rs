//! A second client on the simulator's ground-station link follows a `flightd sim` flight
//! (pymavlink, as QGroundControl or MAVProxy would), and the flight is the same flight as
//! without it: lockstep flights are deterministic, so gate times and tracking agree exactly.

use std::process::{Command, Stdio};
use tests::{free_udp_port, workspace};

mod common;

/// The two flights below share 2 cores with their planner workers: one at a time.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// What makes two flights the same flight: the simulator's gate times and the tracking.
fn fingerprint(r: &serde_json::Value) -> Vec<String> {
    [
        "first_to_last_gate_s",
        "flown_time_s",
        "mean_contour_err_m",
        "max_contour_err_m",
        "flight_time_s",
    ]
    .iter()
    .map(|k| format!("{k} = {}", r[k]))
    .collect()
}

#[test]
fn a_ground_station_on_the_sims_link_follows_the_flight_and_changes_nothing() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    if tests::client_missing(
        "pymavlink",
        tests::python_probe("import pymavlink"),
        "pip install pymavlink",
    ) {
        return;
    }
    let flight = ["--lockstep", "--perception", "none", "--stage", "poly"];
    let alone = common::sitl(&flight);

    let port = free_udp_port();
    let follower = Command::new("python3")
        .arg(workspace().join("tests/python/gcs_follow.py"))
        .args([&port.to_string(), "300"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("python3 runs");
    let gcs = format!("udpin:127.0.0.1:0,127.0.0.1:{port}");
    let mut with_gcs = flight.to_vec();
    with_gcs.extend(["--gcs-link", &gcs]);
    let followed = common::sitl(&with_gcs);
    let out = follower.wait_with_output().expect("the follower ends");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    let seen: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON object");

    assert_eq!(seen["autopilot_px4"], true, "{seen}");
    assert_eq!(seen["armed_seen"], true, "{seen}");
    assert!(
        seen["autopilot_heartbeats"].as_u64().unwrap() >= 5,
        "{seen}"
    );
    // The controller's heartbeat (1 Hz of wall-clock time, and a lockstep flight is quick),
    // forwarded by the simulator from the offboard link.
    assert!(
        seen["companion_heartbeats"].as_u64().unwrap() >= 1,
        "{seen}"
    );
    assert!(seen["positions"].as_u64().unwrap() > 500, "{seen}");
    assert!(seen["max_altitude_m"].as_f64().unwrap() > 1.0, "{seen}");
    let texts = seen["texts"].as_array().unwrap();
    assert!(
        texts
            .iter()
            .any(|t| t.as_str().unwrap_or("").contains("offboard")),
        "{seen}"
    );

    for r in [&alone, &followed] {
        assert_eq!(r["gates_passed"], r["gates_total"], "{r}");
        assert_eq!(r["landed"], true, "{r}");
    }
    assert_eq!(
        fingerprint(&alone),
        fingerprint(&followed),
        "the same flight"
    );
}
