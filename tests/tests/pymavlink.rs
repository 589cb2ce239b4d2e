//! `sim` and flightd's ground-station port against pymavlink, an independent MAVLink
//! implementation (installed by `.ci/run`).

use std::process::Command;
use tests::{free_udp_port, spawn_sim, workspace};

mod common;

/// The daemon flight below shares 2 cores with its planner worker: the other tests of this
/// binary wait for it (a starved controller looks hung to its daemon).
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn pymavlink_missing() -> bool {
    tests::client_missing(
        "pymavlink",
        tests::python_probe("import pymavlink"),
        "pip install pymavlink",
    )
}

#[test]
fn pymavlink_reads_heartbeat_and_position_arms_and_switches_mode() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    if pymavlink_missing() {
        return;
    }
    let port = free_udp_port();
    let _sim = spawn_sim(port, &[]);
    let out = Command::new("python3")
        .arg(workspace().join("tests/python/pymavlink_interop.py"))
        .args(["sim", &port.to_string()])
        .env("MAVLINK20", "1")
        .output()
        .expect("python3 runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "pymavlink interop failed:\n{stdout}");
    assert!(stdout.contains("all checks passed"));
}

/// flightd's ground-station link with MAVLink 2 signing on: pymavlink verifies what flightd
/// sends, flightd accepts pymavlink's signed command and ignores the same command unsigned;
/// and after flightd restarts, the signed command recorded in the first run is refused (it
/// is seconds old, inside the spec's one-minute window for a new stream: only the streams
/// saved in the state directory refuse it).
#[test]
fn pymavlink_verifies_flightd_signatures_flightd_only_obeys_signed_commands_and_no_replay_after_a_restart()
 {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    if pymavlink_missing() {
        return;
    }
    let _ = tests::binary("planner-worker", "planner-worker");
    let key = "5a".repeat(32);
    let dir = std::env::temp_dir().join(format!("flightd-signing-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let configs = workspace().join("configs");
    let config = dir.join("flightd.toml");
    let text = std::fs::read_to_string(configs.join("flightd.toml"))
        .unwrap()
        .replace("\"vehicles/", &format!("\"{}/vehicles/", configs.display()))
        .replace("\"cameras/", &format!("\"{}/cameras/", configs.display()))
        .replace("\"tracks/", &format!("\"{}/tracks/", configs.display()))
        .replace(
            "signing_key_hex = \"\"",
            &format!("signing_key_hex = \"{key}\""),
        );
    std::fs::write(&config, text).unwrap();
    // A key in a file others can read is refused: the config holding it is such a file.
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&config, std::fs::Permissions::from_mode(0o600)).unwrap();
    let instance = format!("test-signing-{}", std::process::id());
    let recorded = dir.join("user_1.bin");
    for mode in ["record", "replay"] {
        let port = free_udp_port();
        let script = Command::new("python3")
            .arg(workspace().join("tests/python/gs_signing.py"))
            .args([&port.to_string(), &key, mode])
            .arg(&recorded)
            .env("MAVLINK20", "1")
            .stdout(std::process::Stdio::piped())
            .spawn()
            .expect("python3 runs");
        std::thread::sleep(std::time::Duration::from_millis(500));
        let mut daemon = tests::ChildGuard(
            tests::binary("flightd", "flightd")
                .args(["run", "--perception", "none"])
                .arg("--config")
                .arg(&config)
                .args(["--instance", &instance])
                .args(["--ground-station", &format!("udpout:127.0.0.1:{port}")])
                .args([
                    "--mavlink",
                    &format!("udpout:127.0.0.1:{}", free_udp_port()),
                ])
                // The signing streams go here (XDG_STATE_HOME/flightd/INSTANCE.signing).
                .env("XDG_STATE_HOME", &dir)
                .env_remove("STATE_DIRECTORY")
                .spawn()
                .unwrap(),
        );
        let out = script.wait_with_output().unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        eprintln!("{mode}: {stdout}");
        assert!(
            out.status.success(),
            "signing interop ({mode}) failed:\n{stdout}"
        );
        assert!(stdout.contains("all checks passed"));
        // A clean stop (SIGTERM), as systemd restarts it.
        // SAFETY: signalling our own child.
        unsafe { libc::kill(daemon.0.id() as i32, libc::SIGTERM) };
        let _ = daemon.0.wait();
    }
    let saved = std::fs::read_to_string(dir.join("flightd").join(format!("{instance}.signing")))
        .expect("the signing streams were saved");
    assert!(saved.lines().any(|l| l.starts_with("255 190 ")), "{saved}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// pymavlink as flightd's ground station during a lockstep daemon flight: it hears flightd's
/// heartbeat, its command from an unlisted system id is refused, it arms and starts the race
/// through flightd, and it follows positions and attitude up into the race and down to the
/// landing.
#[test]
fn a_pymavlink_ground_station_arms_starts_and_follows_a_lockstep_daemon_flight() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    if pymavlink_missing() {
        return;
    }
    let mut flight = common::DaemonFlight::start_with("pymavlink", true, false);
    // Hand the ground station's port to pymavlink (flightd's datagrams bounce meanwhile).
    let port = flight.ground.local_addr().unwrap().port();
    flight.ground = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let out = Command::new("python3")
        .arg(workspace().join("tests/python/pymavlink_interop.py"))
        .args(["flightd", &port.to_string()])
        .env("MAVLINK20", "1")
        .output()
        .expect("python3 runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(
        out.status.success(),
        "pymavlink ground station failed:\n{stdout}"
    );
    assert!(stdout.contains("all checks passed"));
    let outcome = flight.outcome();
    assert_eq!(outcome["crashed"], false, "{outcome}");
    assert_eq!(outcome["gates_passed"], 14, "{outcome}");
}
