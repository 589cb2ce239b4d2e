//! `sim` against pymavlink, an independent MAVLink implementation (installed by `.ci/run`).

use std::process::Command;
use tests::{free_udp_port, spawn_sim, workspace};

fn pymavlink_available() -> bool {
    Command::new("python3")
        .args(["-c", "import pymavlink"])
        .status()
        .is_ok_and(|s| s.success())
}

#[test]
fn pymavlink_reads_heartbeat_and_position_arms_and_switches_mode() {
    if !pymavlink_available() {
        // CI installs it; elsewhere say why nothing was checked.
        assert!(
            std::env::var("CI").is_err(),
            "pymavlink must be installed in CI (pip install pymavlink)"
        );
        eprintln!("skipped: pymavlink is not installed (pip install pymavlink)");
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
