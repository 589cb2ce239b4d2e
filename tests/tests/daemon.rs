//! `flightd run` as systemd runs it: readiness and watchdog notifications on NOTIFY_SOCKET,
//! a killed planner worker restarted, a clean stop on SIGTERM; and the shipped unit file
//! passes `systemd-analyze verify`.

use std::os::unix::net::UnixDatagram;
use std::process::Command;
use std::time::{Duration, Instant};
use tests::{ChildGuard, binary, binary_path, workspace};

mod common;

/// Notifications received until `want` arrives (or the timeout).
fn wait_for(socket: &UnixDatagram, want: &str, timeout: Duration, seen: &mut Vec<String>) {
    let deadline = Instant::now() + timeout;
    let mut buf = [0u8; 256];
    while Instant::now() < deadline {
        if let Ok(n) = socket.recv(&mut buf) {
            let msg = String::from_utf8_lossy(&buf[..n]).to_string();
            let done = msg.contains(want);
            seen.push(msg);
            if done {
                return;
            }
        }
    }
    panic!("no {want} within {timeout:?}; got {seen:?}");
}

fn worker_pid(instance: &str, not: Option<u32>) -> u32 {
    let node = ipc::node("test-heartbeats").unwrap();
    let beats = ipc::heartbeat_subscriber(&node, instance).unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    while Instant::now() < deadline {
        while let Some(b) = beats.receive().unwrap() {
            if b.process == ipc::PROCESS_PLANNER_WORKER && Some(b.pid) != not {
                return b.pid;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    panic!("no heartbeat from a (new) planner worker");
}

fn alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks that the process exists.
    unsafe { libc::kill(pid as i32, 0) == 0 }
}

/// A flight-controller address where nobody answers (the daemon routes it from its start).
fn no_flight_controller() -> String {
    format!("udpout:127.0.0.1:{}", tests::free_udp_port())
}

#[test]
fn daemon_notifies_systemd_restarts_a_killed_worker_and_stops_on_sigterm() {
    let _ = binary("planner-worker", "planner-worker");
    let dir = std::env::temp_dir().join(format!("flightd-notify-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("notify.sock");
    let _ = std::fs::remove_file(&path);
    let socket = UnixDatagram::bind(&path).unwrap();
    socket
        .set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let instance = format!("test-daemon-{}", std::process::id());
    let mut daemon = ChildGuard(
        binary("flightd", "flightd")
            .args(["run", "--instance", &instance, "--perception", "none"])
            // flightd owns the flight controller's link from its start: one of its own, so
            // parallel tests do not contend for the shipped 14540.
            .args(["--mavlink", &no_flight_controller()])
            .env("NOTIFY_SOCKET", &path)
            .env("WATCHDOG_USEC", "400000")
            .spawn()
            .unwrap(),
    );
    let mut seen = Vec::new();
    wait_for(&socket, "READY=1", Duration::from_secs(10), &mut seen);
    wait_for(&socket, "WATCHDOG=1", Duration::from_secs(3), &mut seen);

    let first = worker_pid(&instance, None);
    // SAFETY: SIGKILL to the worker the daemon started for this test.
    unsafe {
        libc::kill(first as i32, libc::SIGKILL);
    }
    let second = worker_pid(&instance, Some(first));
    assert_ne!(first, second);

    // SAFETY: SIGTERM to our own child.
    unsafe {
        libc::kill(daemon.0.id() as i32, libc::SIGTERM);
    }
    // Generous: under the whole suite's load the stop (the worker's cancelled plan, the
    // children's exit) has taken over 3 s.
    wait_for(&socket, "STOPPING=1", Duration::from_secs(15), &mut seen);
    let deadline = Instant::now() + Duration::from_secs(5);
    let status = loop {
        if let Some(s) = daemon.0.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < deadline, "the daemon did not stop");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "{status}");
    std::thread::sleep(Duration::from_millis(200));
    assert!(!alive(second), "the worker outlived the daemon");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_shipped_unit_file_passes_systemd_analyze_verify() {
    let unit =
        std::fs::read_to_string(workspace().join("configs/systemd/flightd.service")).unwrap();
    assert!(unit.contains("Type=notify") && unit.contains("WatchdogSec="));
    // Verify against the binary we built (the unit names the installed path).
    let flightd = binary_path("flightd", "flightd");
    let dir = std::env::temp_dir().join(format!("flightd-unit-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let copy = dir.join("flightd.service");
    std::fs::write(
        &copy,
        unit.replace("/usr/local/bin/flightd", &flightd.to_string_lossy()),
    )
    .unwrap();
    let out = Command::new("systemd-analyze")
        .arg("verify")
        .arg(&copy)
        .output()
        .expect("systemd-analyze is installed (CI needs it)");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    // It only warns about unknown keys and values: any output is a finding.
    assert!(stderr.trim().is_empty(), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Commands from the ground station: only from listed system ids, always answered.
#[test]
fn ground_station_commands_are_acknowledged_and_unlisted_senders_refused() {
    use hal::wire;
    use mavlink::dialects::common::*;
    let _ = binary("planner-worker", "planner-worker");
    let ground = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    ground
        .set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let gs_port = ground.local_addr().unwrap().port();
    let instance = format!("test-gs-{}", std::process::id());
    let _daemon = ChildGuard(
        binary("flightd", "flightd")
            .args(["run", "--instance", &instance, "--perception", "none"])
            .args(["--mavlink", &no_flight_controller()])
            .args(["--ground-station", &format!("udpout:127.0.0.1:{gs_port}")])
            .spawn()
            .unwrap(),
    );
    let mut stats = wire::RxStats::default();
    let mut buf = [0u8; 2048];
    // Wait until the daemon is ready (its STATUSTEXT) and learn its address.
    let deadline = Instant::now() + Duration::from_secs(15);
    let daemon_addr = loop {
        assert!(Instant::now() < deadline, "no ready message");
        let Ok((n, from)) = ground.recv_from(&mut buf) else {
            continue;
        };
        let mut frames = Vec::new();
        wire::decode(&buf[..n], false, &mut stats, &mut frames);
        if frames.iter().any(|f| matches!(&f.message, MavMessage::STATUSTEXT(t) if t.text.to_str().unwrap_or("").contains("ready"))) {
            break from;
        }
    };
    let send = |system_id: u8, command: MavCmd| {
        common::send_command(&ground, daemon_addr, system_id, command)
    };
    let ack = |command: MavCmd| -> (MavResult, u8) {
        let deadline = Instant::now() + Duration::from_secs(5);
        let mut stats = wire::RxStats::default();
        let mut buf = [0u8; 2048];
        while Instant::now() < deadline {
            let Ok(n) = ground.recv(&mut buf) else {
                continue;
            };
            let mut frames = Vec::new();
            wire::decode(&buf[..n], false, &mut stats, &mut frames);
            for f in frames {
                if let MavMessage::COMMAND_ACK(a) = f.message
                    && a.command == command
                {
                    return (a.result, a.target_system);
                }
            }
        }
        panic!("no COMMAND_ACK for {command:?}");
    };
    send(42, MavCmd::MAV_CMD_USER_1);
    assert_eq!(
        ack(MavCmd::MAV_CMD_USER_1),
        (MavResult::MAV_RESULT_DENIED, 42)
    );
    send(255, MavCmd::MAV_CMD_USER_1);
    assert_eq!(
        ack(MavCmd::MAV_CMD_USER_1),
        (MavResult::MAV_RESULT_ACCEPTED, 255)
    );
    // No flight to end: landing is refused for now, not unknown.
    send(255, MavCmd::MAV_CMD_NAV_LAND);
    assert_eq!(
        ack(MavCmd::MAV_CMD_NAV_LAND),
        (MavResult::MAV_RESULT_TEMPORARILY_REJECTED, 255)
    );
    // Disarming with nothing armed is already done (param1 0: disarm).
    send(255, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM);
    assert_eq!(
        ack(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM),
        (MavResult::MAV_RESULT_ACCEPTED, 255)
    );
    send(255, MavCmd::MAV_CMD_DO_FLIGHTTERMINATION);
    assert_eq!(
        ack(MavCmd::MAV_CMD_DO_FLIGHTTERMINATION),
        (MavResult::MAV_RESULT_UNSUPPORTED, 255)
    );
    // COMMAND_INT is answered as COMMAND_LONG is; a command for the flight controller
    // (component 1) is routed to it, not taken by flightd: the next ack is the one for the
    // command after it.
    let send_raw = |msg: MavMessage| {
        let mut out = Vec::new();
        let header = mavlink::MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        };
        wire::encode(header, &msg, &mut out);
        ground.send_to(&out, daemon_addr).unwrap();
    };
    send_raw(MavMessage::COMMAND_INT(COMMAND_INT_DATA {
        target_system: 1,
        target_component: 191,
        command: MavCmd::MAV_CMD_NAV_LAND,
        ..Default::default()
    }));
    assert_eq!(
        ack(MavCmd::MAV_CMD_NAV_LAND),
        (MavResult::MAV_RESULT_TEMPORARILY_REJECTED, 255)
    );
    send_raw(MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        target_system: 1,
        target_component: 1,
        command: MavCmd::MAV_CMD_DO_FLIGHTTERMINATION,
        ..Default::default()
    }));
    send(255, MavCmd::MAV_CMD_DO_FLIGHTTERMINATION);
    assert_eq!(
        ack(MavCmd::MAV_CMD_DO_FLIGHTTERMINATION),
        (MavResult::MAV_RESULT_UNSUPPORTED, 255)
    );
    let deadline = Instant::now() + Duration::from_millis(600);
    while Instant::now() < deadline {
        let Ok(n) = ground.recv(&mut buf) else {
            continue;
        };
        let mut frames = Vec::new();
        wire::decode(&buf[..n], false, &mut stats, &mut frames);
        assert!(
            !frames
                .iter()
                .any(|f| matches!(f.message, MavMessage::COMMAND_ACK(_))),
            "flightd answered a command for the flight controller"
        );
    }
    // The STATUSTEXTs that arrive until one holds `needle`.
    let texts_until = |needle: &str, secs: u64| -> Vec<String> {
        let deadline = Instant::now() + Duration::from_secs(secs);
        let (mut texts, mut stats, mut buf) = (Vec::new(), wire::RxStats::default(), [0u8; 2048]);
        while !texts.iter().any(|t: &String| t.contains(needle)) {
            assert!(Instant::now() < deadline, "no `{needle}` in {texts:?}");
            let Ok(n) = ground.recv(&mut buf) else {
                continue;
            };
            let mut frames = Vec::new();
            wire::decode(&buf[..n], false, &mut stats, &mut frames);
            for f in frames {
                if let MavMessage::STATUSTEXT(t) = &f.message {
                    texts.push(t.text.to_str().unwrap_or("").to_string());
                }
            }
        }
        texts
    };
    // ARM with no flight controller connected: the controller waits for its heartbeat (20 s),
    // reading no commands; a DISARM cancels it at once, and the ground station hears so.
    // ARM (param1 = 1), accepted.
    let arm_accepted = || {
        common::send_command_with(
            &ground,
            daemon_addr,
            255,
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            1.0,
        );
        assert_eq!(
            ack(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM),
            (MavResult::MAV_RESULT_ACCEPTED, 255)
        );
    };
    arm_accepted();
    std::thread::sleep(Duration::from_millis(500));
    let cancelled_at = Instant::now();
    send(255, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM);
    assert_eq!(
        ack(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM),
        (MavResult::MAV_RESULT_ACCEPTED, 255)
    );
    let texts = texts_until("arming cancelled: disarmed", 10);
    assert!(cancelled_at.elapsed() < Duration::from_secs(5), "{texts:?}");
    // A second daemon on this instance is refused, naming it.
    let second = binary("flightd", "flightd")
        .args(["run", "--instance", &instance, "--perception", "none"])
        .args(["--mavlink", &no_flight_controller()])
        .args(["--ground-station", "udpout:127.0.0.1:9"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&second.stderr);
    assert!(!second.status.success(), "{stderr}");
    assert!(stderr.contains("in use by another flightd"), "{stderr}");
    // A replan on the ground that cannot be made (a 2 m gate clearance: no opening is left)
    // leaves the last good plan the one to fly: ARM is accepted.
    send(255, MavCmd::MAV_CMD_USER_1);
    texts_until("plan 3 ready", 60);
    common::send_command_params(
        &ground,
        daemon_addr,
        255,
        MavCmd::MAV_CMD_USER_1,
        [0.0, 2.0],
    );
    let texts = texts_until("plan 3 stays the plan to fly", 120);
    assert!(
        texts.iter().any(|t| t.contains("plan 4 failed")),
        "{texts:?}"
    );
    arm_accepted();
    send(255, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM);
    assert_eq!(
        ack(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM),
        (MavResult::MAV_RESULT_ACCEPTED, 255)
    );
}
