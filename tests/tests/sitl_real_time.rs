//! The main job as a user runs it: `flightd sim` in real time, 100 Hz against the wall
//! clock. A test binary of its own so that no CPU-heavy lockstep flight runs beside it on
//! this 2-core machine (cargo runs test binaries one after another).

mod common;
use common::{assert_clean_race, sitl};

/// One real-time flight at a time: two at once on 2 cores starve each other.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn real_time_flight_passes_every_gate_and_lands() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // The defaults: the configuration's perception-aware (PUM) plan.
    let r = sitl(&[]);
    assert_clean_race(&r);
    assert_eq!(r["lockstep"], false);
    assert_eq!(r["perception"], "pum", "{r}");
    // Planned with PUM (a stage-2 fallback would be about 0.52 m; docs/PERCEPTION.md).
    let u = r["planned_mean_uncertainty_m"].as_f64().unwrap();
    assert!(u > 0.0 && u < 0.35, "{r}");
}

/// A bad controller ↔ flight-controller link, in real time: 5% loss and 20 ± 10 ms each
/// way (so reordered) is flown through every gate, the HAL measuring the latency by
/// TIMESYNC and the controller predicting over it (without the prediction the vehicle hits
/// g1's frame); at 20% loss the link counts as degraded and the race ends in a landing
/// through the flight controller, never a crash.
#[test]
fn a_lossy_late_link_is_flown_and_a_degraded_one_ends_in_a_landing() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let r = sitl(&["--link", "loss=0.05,delay_ms=20,jitter_ms=10,seed=1"]);
    assert_clean_race(&r);
    let latency = r["link_latency_ms"].as_f64().unwrap();
    assert!((15.0..35.0).contains(&latency), "{r}");
    assert!(r["link"]["counts"]["lost"].as_u64().unwrap() > 0, "{r}");
    assert!(r["link_degraded"].is_null(), "{r}");
    let (code, r) = common::sitl_outcome(&["--link", "loss=0.2,delay_ms=20,jitter_ms=10,seed=2"]);
    eprintln!("{r}");
    assert_eq!(code, 3, "not every gate: a failed race, though a safe one");
    assert_eq!(r["crashed"], false, "{r}");
    assert_eq!(r["landed"], true, "{r}");
    assert!(r["link_degraded"].as_str().unwrap().contains("lost"), "{r}");
}

/// A flood on flightd's ground-station port (10,000 datagrams a second of heartbeats,
/// forgeries, strangers' commands, bad checksums and garbage) for a whole real-time flight:
/// the race is flown and landed as the calm one before it, the ground station still hears
/// the vehicle and flightd, and the router reports the flood about once a second, not once
/// a frame. (The tick p99 against the calm flight is a benchmark's: docs/results.md.)
#[test]
fn a_flood_on_the_ground_station_port_is_counted_and_the_race_flown() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let r = tests::flightd_json(&[
        "bench".as_ref(),
        "flood".as_ref(),
        "--runs".as_ref(),
        "1".as_ref(),
        "--json".as_ref(),
    ]);
    eprintln!("{r}");
    assert_eq!(r["baseline_passed"], 1, "{r}");
    assert_eq!(r["flooded_passed"], 1, "{r}");
    assert!(r["flood_rate_kept_per_s"].as_f64().unwrap() > 9000.0, "{r}");
    let (lines, seconds) = (
        r["flood_log_lines"].as_f64().unwrap(),
        r["flooded_seconds"].as_f64().unwrap(),
    );
    assert!(lines >= 0.5 * seconds && lines <= seconds + 2.0, "{r}");
    let (calm, flooded) = (
        r["baseline_telemetry_per_s"].as_f64().unwrap(),
        r["flooded_telemetry_per_s"].as_f64().unwrap(),
    );
    assert!(flooded > 0.7 * calm, "{r}");
}

/// In-flight replanning, as a ground station asks for it: `flightd run --fly` in real time,
/// MAV_CMD_USER_1 a few seconds into the race; the worker replans the rest of the track from
/// the state `replan_switch_ahead_s` ahead, the controller switches at that time stamp, and
/// the flight still passes every gate and lands.
#[test]
fn a_replan_requested_in_flight_takes_over_and_the_race_is_finished() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut flight = common::DaemonFlight::start("replan", false);
    let texts = replan_from_the_ground(&flight, &[70]);
    assert!(texts.iter().any(|t| t == "flying plan 2"), "{texts:?}");
    assert!(
        !texts.iter().any(|t| t.starts_with("replan refused")),
        "{texts:?}"
    );
    flight.assert_finished(&texts);
}

/// A replan that reaches the controller after its switch time (here: asked for 1 ms ahead,
/// planned in about 0.1 s) is refused; the ground station is told, and the vehicle flies the
/// race on its first plan. A second replan asked for after the refusal is a replan of that
/// plan, and is refused in its turn (not dropped as a replan of the refused one).
#[test]
fn a_replan_that_arrives_after_its_switch_time_is_refused_and_the_race_flown_on() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut flight = common::DaemonFlight::start_configured(
        "late-replan",
        false,
        true,
        &[(
            "replan_switch_ahead_s = 1.2",
            "replan_switch_ahead_s = 0.001",
        )],
        &[],
    );
    let texts = replan_from_the_ground(&flight, &[70, 110]);
    let refused = texts
        .iter()
        .filter(|t| *t == "replan refused, late; flying plan 1 on")
        .count();
    assert_eq!(refused, 2, "{texts:?}");
    assert!(!texts.iter().any(|t| t == "flying plan 2"), "{texts:?}");
    flight.assert_finished(&texts);
}

/// Send MAV_CMD_USER_1 at each of `at` (counts of 10 Hz contouring reports: 70 is about
/// 3.5 s into the race, after take-off and hover) and collect the ground station's texts
/// until the flight ends; every command must be accepted.
fn replan_from_the_ground(flight: &common::DaemonFlight, at: &[usize]) -> Vec<String> {
    use hal::wire::{self, RxStats};
    use mavlink::dialects::common::*;
    use std::time::{Duration, Instant};

    let ground = &flight.ground;
    let (mut contour, mut sent, mut accepted) = (0, 0, 0);
    let mut texts: Vec<String> = Vec::new();
    let mut stats = RxStats::default();
    let mut buf = [0u8; 2048];
    let deadline = Instant::now() + Duration::from_secs(120);
    while Instant::now() < deadline
        && !texts
            .iter()
            .any(|t| t.starts_with("flight finished") || t.starts_with("controller stopped"))
    {
        let Ok((n, from)) = ground.recv_from(&mut buf) else {
            continue;
        };
        let mut frames = Vec::new();
        wire::decode(&buf[..n], false, &mut stats, &mut frames);
        for f in frames {
            match f.message {
                MavMessage::NAMED_VALUE_FLOAT(v)
                    if v.name.to_str().unwrap_or("") == "contour_m" =>
                {
                    contour += 1;
                    if at.contains(&contour) {
                        sent += 1;
                        common::send_command(ground, from, 255, MavCmd::MAV_CMD_USER_1);
                    }
                }
                MavMessage::COMMAND_ACK(a) if a.command == MavCmd::MAV_CMD_USER_1 => {
                    accepted += usize::from(a.result == MavResult::MAV_RESULT_ACCEPTED);
                }
                MavMessage::STATUSTEXT(t) => texts.push(t.text.to_str().unwrap_or("").to_string()),
                _ => {}
            }
        }
    }
    eprintln!("{texts:?}");
    assert_eq!(
        (sent, accepted),
        (at.len(), at.len()),
        "replans not accepted: {texts:?}"
    );
    texts
}

/// A controller that stops mid-flight, frozen (`signal` SIGSTOP) or killed (SIGKILL): the
/// daemon says `reported` to the ground station, and the flight controller's failsafe lands
/// the vehicle (holds, then lands and disarms) instead of it falling.
fn controller_fault_in_take_off(name: &str, signal: i32, reported: &str) {
    use hal::wire::{self, RxStats};
    use mavlink::dialects::common::*;
    use std::time::{Duration, Instant};

    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut flight = common::DaemonFlight::start(name, false);
    let ground = &flight.ground;
    let instance = flight.instance.clone();
    let mut contour = 0;
    let mut stopped_pid = None;
    let mut texts: Vec<String> = Vec::new();
    let mut stats = RxStats::default();
    let mut buf = [0u8; 2048];
    let deadline = Instant::now() + Duration::from_secs(60);
    while Instant::now() < deadline && !texts.iter().any(|t| t.starts_with("controller stopped")) {
        let Ok(n) = ground.recv(&mut buf) else {
            continue;
        };
        let mut frames = Vec::new();
        wire::decode(&buf[..n], false, &mut stats, &mut frames);
        for f in frames {
            match f.message {
                MavMessage::NAMED_VALUE_FLOAT(v)
                    if v.name.to_str().unwrap_or("") == "contour_m" =>
                {
                    contour += 1;
                    // In the take-off climb: stop the controller.
                    if contour == 15 && stopped_pid.is_none() {
                        let out = std::process::Command::new("pgrep")
                            .args(["-f", &format!("controller.*--ipc-instance {instance}")])
                            .output()
                            .unwrap();
                        let pid: i32 = String::from_utf8_lossy(&out.stdout)
                            .lines()
                            .next()
                            .and_then(|l| l.trim().parse().ok())
                            .expect("the controller runs");
                        // SAFETY: a signal to the controller this test's daemon started.
                        unsafe {
                            libc::kill(pid, signal);
                        }
                        stopped_pid = Some(pid);
                    }
                }
                MavMessage::STATUSTEXT(t) => texts.push(t.text.to_str().unwrap_or("").to_string()),
                _ => {}
            }
        }
    }
    eprintln!("{texts:?}");
    assert!(stopped_pid.is_some(), "never stopped the controller");
    assert!(texts.iter().any(|t| t.starts_with(reported)), "{texts:?}");
    // Not restarted: no controller of this instance runs any more.
    std::thread::sleep(Duration::from_millis(500));
    let running = std::process::Command::new("pgrep")
        .args(["-f", &format!("controller.*--ipc-instance {instance}")])
        .output()
        .unwrap();
    assert!(
        String::from_utf8_lossy(&running.stdout).trim().is_empty(),
        "a controller runs again: {}",
        String::from_utf8_lossy(&running.stdout)
    );
    // The simulated PX4 holds, lands and disarms; the simulator then stops by itself.
    let outcome = flight.outcome();
    assert_eq!(outcome["crashed"], false, "{outcome}");
    assert_eq!(outcome["gates_passed"], 0, "{outcome}");
}

/// A hung controller (SIGSTOP mid-flight): the daemon notices its status has stopped, stops
/// it and tells the ground station; the failsafe lands the vehicle.
#[test]
fn a_hung_controller_is_stopped_and_the_flight_controller_lands_the_vehicle() {
    controller_fault_in_take_off("hung", libc::SIGSTOP, "controller silent");
}

/// A killed controller (SIGKILL mid-flight): the daemon reports it (and does not restart it:
/// a controller restarted in the air must not take off again); the failsafe lands the
/// vehicle.
#[test]
fn a_killed_controller_is_reported_and_the_flight_controller_lands_the_vehicle() {
    controller_fault_in_take_off(
        "killed",
        libc::SIGKILL,
        "controller stopped: flight controller failsafe",
    );
}
