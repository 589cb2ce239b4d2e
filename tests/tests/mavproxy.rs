//! MAVProxy (PyPI `MAVProxy`, installed by `.ci/run`) as the ground station of `flightd run`
//! in real-time SITL, on one link: it sees the vehicle's PX4 heartbeat (routed by flightd
//! from the flight controller) and flightd's component and STATUSTEXT, and arms and starts
//! the race through flightd as a user types the commands.

use std::process::{Command, Stdio};
use tests::{ChildGuard, binary, config, free_udp_port, workspace};

fn mavproxy_missing() -> bool {
    let mut probe = Command::new("mavproxy.py");
    probe.arg("--version");
    tests::client_missing("MAVProxy", probe, "pip install MAVProxy")
}

#[test]
fn mavproxy_sees_the_vehicle_and_flightd_on_one_link_and_starts_the_race() {
    if mavproxy_missing() {
        return;
    }
    let _ = binary("planner-worker", "planner-worker");
    let _ = binary("controller", "controller");
    let (fc_port, gs_port) = (free_udp_port(), free_udp_port());
    let sim = binary("sim", "sim")
        .arg("--vehicle")
        .arg(config("vehicles/rpg.toml"))
        .arg("--track")
        .arg(config("tracks/split_s.toml"))
        .args(["--mavlink", &format!("udpin:127.0.0.1:{fc_port}")])
        .args(["--until-disarmed", "--json", "--exit-with-parent"])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .expect("sim starts");
    let mut sim = ChildGuard(sim);
    let instance = format!("mavproxy-{}", std::process::id());
    let daemon = binary("flightd", "flightd")
        .args(["run", "--instance", &instance])
        .args(["--perception", "none", "--stage", "poly"])
        .args(["--mavlink", &format!("udpout:127.0.0.1:{fc_port}")])
        .args(["--ground-station", &format!("udpout:127.0.0.1:{gs_port}")])
        .env("RUST_LOG", "info")
        .stderr(Stdio::null())
        .spawn()
        .expect("flightd starts");
    let _daemon = ChildGuard(daemon);
    let out = Command::new("python3")
        .arg(workspace().join("tests/python/mavproxy_gs.py"))
        .args([&gs_port.to_string(), "120"])
        .output()
        .expect("python3 runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let seen: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON object");
    for what in [
        "vehicle",
        "flightd",
        "plan_ready",
        "armed",
        "race_started",
        "landed",
    ] {
        assert_eq!(seen[what], true, "MAVProxy did not see `{what}`: {seen:#}");
    }
    // The simulator saw the whole flight: every gate, and landed.
    let status = sim.0.wait().expect("sim exits");
    assert!(status.success());
    let mut json = String::new();
    std::io::Read::read_to_string(sim.0.stdout.as_mut().expect("stdout"), &mut json).unwrap();
    let outcome: serde_json::Value = serde_json::from_str(json.trim()).expect("sim's JSON");
    assert_eq!(outcome["gates_passed"], outcome["gates_total"], "{outcome}");
    assert_eq!(outcome["crashed"], false, "{outcome}");
}
