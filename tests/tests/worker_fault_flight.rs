//! `flightd sim` when its planner worker fails in flight: the race flies on without
//! replans. A hung worker (stopped) leaves a lockstep replan unanswered, and the held world
//! waits only the worker's heartbeat timeout; a crashed one is reported by name.

mod common;
use common::assert_clean_race;
use std::io::Read;
use std::time::{Duration, Instant};
use tests::binary;

/// Run `flightd sim --json` with `extra` flags and logs kept in `keep`; once the controller
/// reports (it flies plan 1, so the worker has answered), send the planner worker `signal`.
fn sim_with_worker_signal(
    extra: &[&str],
    keep: &std::path::Path,
    signal: i32,
) -> serde_json::Value {
    for (package, bin) in [("sim", "sim"), ("controller", "controller")] {
        let _ = binary(package, bin);
    }
    let _ = binary("planner-worker", "planner-worker");
    let child = binary("flightd", "flightd")
        .args(["sim", "--json", "--keep"])
        .arg(keep)
        .arg("--out")
        .arg(keep.join("out"))
        .args(extra)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("flightd runs");
    let mut child = tests::ChildGuard(child);
    // Read the pipes beside the flight, so that neither fills.
    let pipe = |r: Option<Box<dyn std::io::Read + Send>>| {
        std::thread::spawn(move || {
            let mut text = String::new();
            if let Some(mut r) = r {
                let _ = r.read_to_string(&mut text);
            }
            text
        })
    };
    let stdout = pipe(child.0.stdout.take().map(|p| Box::new(p) as _));
    let stderr = pipe(child.0.stderr.take().map(|p| Box::new(p) as _));
    // flightd sim names its instance after its process id.
    let instance = format!("sim-{}", child.0.id());
    let node = ipc::node("test-worker-fault").unwrap();
    let (mut status, mut beats) = (None, None);
    let (mut worker, mut sent) = (None, false);
    let deadline = Instant::now() + Duration::from_secs(120);
    while Instant::now() < deadline {
        // Opened (or made, if the test comes first) once the instance's name is known.
        if status.is_none() {
            status = ipc::status_subscriber(&node, &instance).ok();
        }
        if beats.is_none() {
            beats = ipc::heartbeat_subscriber(&node, &instance).ok();
        }
        if let Some(b) = &beats {
            while let Ok(Some(beat)) = b.receive() {
                if beat.process == ipc::PROCESS_PLANNER_WORKER {
                    worker = Some(beat.pid);
                }
            }
        }
        let flying = status
            .as_ref()
            .is_some_and(|s| matches!(s.receive(), Ok(Some(_))));
        if let (true, Some(pid)) = (flying, worker) {
            // SAFETY: a plain signal to the worker flightd started for this test.
            assert_eq!(unsafe { libc::kill(pid as i32, signal) }, 0);
            sent = true;
            break;
        }
        if matches!(child.0.try_wait(), Ok(Some(_))) {
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    assert!(worker.is_some(), "no heartbeat from the planner worker");
    assert!(sent, "flightd sim ended before the controller reported");
    let ok = child.0.wait().is_ok_and(|s| s.success());
    let (stdout, stderr) = (stdout.join().unwrap(), stderr.join().unwrap());
    assert!(ok, "{stderr}\n{stdout}");
    serde_json::from_str(stdout.trim()).expect("one JSON object")
}

/// A lockstep flight of the stage-2 plan with the model mismatch, which has the controller
/// measure the heavier vehicle and ask for a replan in the take-off.
const MISMATCH_FLIGHT: &[&str] = &[
    "--lockstep",
    "--mismatch",
    "--perception",
    "none",
    "--stage",
    "poly",
];

/// The model mismatch has the controller ask for a replan for the measured mass in the
/// take-off, and the lockstep world waits for it; the worker is stopped (hung) before it
/// can answer, its heartbeats end, and the world flies on the stage-2 plan after the
/// heartbeat timeout (1 s), not after the 30 s a silent answer would otherwise get.
#[test]
fn a_hung_planner_worker_ends_the_lockstep_replan_hold_and_the_race_flies_on() {
    let keep = std::env::temp_dir().join(format!("flightd-worker-hang-{}", std::process::id()));
    let r = sim_with_worker_signal(MISMATCH_FLIGHT, &keep, libc::SIGSTOP);
    assert_clean_race(&r);
    assert_eq!(r["replans_flown"], 0, "{r}");
    assert_eq!(r["measured_mass_kg"], serde_json::Value::Null, "{r}");
    let log = std::fs::read_to_string(keep.join("controller.log")).unwrap_or_default();
    assert!(
        log.contains("has sent no heartbeat") && log.contains("flying on without the replan"),
        "{log}"
    );
    let _ = std::fs::remove_dir_all(&keep);
}

/// A worker killed in flight is named in the report, the mass replan the mismatch would ask
/// for is not asked of it (the world is not held for it), and the race is flown to the end.
#[test]
fn a_planner_worker_killed_in_flight_is_reported_and_the_race_flies_on() {
    let keep = std::env::temp_dir().join(format!("flightd-worker-kill-{}", std::process::id()));
    let r = sim_with_worker_signal(MISMATCH_FLIGHT, &keep, libc::SIGKILL);
    assert_clean_race(&r);
    assert_eq!(r["replans_flown"], 0, "{r}");
    assert_eq!(r["measured_mass_kg"], serde_json::Value::Null, "{r}");
    let log = std::fs::read_to_string(keep.join("controller.log")).unwrap_or_default();
    assert!(!log.contains("flying on without the replan"), "{log}");
    let exit = r["planner_worker_exit"].as_str().unwrap_or_default();
    assert!(exit.contains("SIGKILL") || exit.contains("9"), "{r}");
    let _ = std::fs::remove_dir_all(&keep);
}
