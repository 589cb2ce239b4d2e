//! `flightd run --fly` end to end in lockstep SITL: the daemon starts the planner worker, the
//! plan goes to the controller over shared memory, the controller flies split_s against
//! `sim`, and a ground station listening on UDP sees the daemon's heartbeat, events, the
//! vehicle's attitude and position, and the tracking error.

use hal::wire::{self, RxStats};
use mavlink::dialects::common::MavMessage;
use std::time::{Duration, Instant};

mod common;

/// One flight at a time: several lockstep flights at once share 2 cores with their planner
/// workers, and a starved controller looks hung to its daemon.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn daemon_flies_split_s_and_a_ground_station_sees_it() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let flight = common::DaemonFlight::start("flight", true);
    let ground = &flight.ground;
    let (mut heartbeat, mut attitude, mut position, mut contour) = (0, 0, 0, 0);
    let mut texts = Vec::new();
    let mut max_altitude = 0.0f32;
    let mut north = (f32::INFINITY, f32::NEG_INFINITY);
    let mut stats = RxStats::default();
    let mut frames = Vec::new();
    let mut buf = [0u8; 2048];
    let deadline = Instant::now() + Duration::from_secs(120);
    while Instant::now() < deadline
        && !texts
            .iter()
            .any(|t: &String| t.starts_with("flight finished"))
    {
        let Ok(n) = ground.recv(&mut buf) else {
            continue;
        };
        frames.clear();
        wire::decode(&buf[..n], false, &mut stats, &mut frames);
        for f in &frames {
            match &f.message {
                MavMessage::HEARTBEAT(_) => heartbeat += 1,
                MavMessage::ATTITUDE(_) => attitude += 1,
                MavMessage::LOCAL_POSITION_NED(p) => {
                    position += 1;
                    max_altitude = max_altitude.max(-p.z);
                    north.0 = north.0.min(p.x);
                    north.1 = north.1.max(p.x);
                }
                MavMessage::NAMED_VALUE_FLOAT(v)
                    if v.name.to_str().unwrap_or("") == "contour_m" =>
                {
                    contour += 1;
                }
                MavMessage::STATUSTEXT(t) => {
                    texts.push(t.text.to_str().unwrap_or("").to_string());
                }
                _ => {}
            }
        }
    }
    eprintln!(
        "heartbeats {heartbeat}, attitude {attitude}, position {position}, contour {contour}, texts {texts:?}"
    );
    assert!(texts.iter().any(|t| t.contains("ready")), "{texts:?}");
    assert!(
        texts.iter().any(|t| t.starts_with("plan 1 ready: ")),
        "{texts:?}"
    );
    // Every gate, in order, from the positions the controller reported.
    let gates: Vec<&String> = texts.iter().filter(|t| t.starts_with("gate ")).collect();
    assert_eq!(gates.len(), 14, "{texts:?}");
    assert_eq!(gates[0], "gate g1 passed (1/14)", "{texts:?}");
    assert!(gates[13].ends_with("passed (14/14)"), "{texts:?}");
    assert!(
        texts.iter().any(|t| t == "flight finished: landed"),
        "{texts:?}"
    );
    // Lockstep flies faster than real time: a second of wall clock is telemetry enough.
    assert!(heartbeat >= 1 && attitude >= 3 && position >= 3 && contour >= 3);
    // It flew the track (split_s spans 17 m north-south), not a hover at the start.
    assert!(max_altitude > 0.5, "highest {max_altitude} m");
    assert!(north.1 - north.0 > 2.0, "north extent {north:?}");
    assert_eq!(stats.errors(), 0, "{stats:?}");
}

/// A ground station's LAND in flight (lockstep): flightd acknowledges it and tells the
/// controller, which ends the race where the vehicle is; the flight controller lands it.
#[test]
fn a_land_command_from_the_ground_station_ends_the_race_and_lands() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    use mavlink::dialects::common::*;
    let mut flight = common::DaemonFlight::start("land", true);
    let ground = flight.ground.try_clone().unwrap();
    let (mut sent, mut ack, mut texts) = (false, None, Vec::<String>::new());
    let mut stats = RxStats::default();
    let mut frames = Vec::new();
    let mut buf = [0u8; 2048];
    let deadline = Instant::now() + Duration::from_secs(120);
    while Instant::now() < deadline && !texts.iter().any(|t| t.starts_with("flight finished")) {
        let Ok((n, from)) = ground.recv_from(&mut buf) else {
            continue;
        };
        frames.clear();
        wire::decode(&buf[..n], false, &mut stats, &mut frames);
        for f in &frames {
            match &f.message {
                // The controller reports: it flies. Land now.
                MavMessage::NAMED_VALUE_FLOAT(v)
                    if v.name.to_str().unwrap_or("") == "contour_m" && !sent =>
                {
                    sent = true;
                    common::send_command(&ground, from, 255, MavCmd::MAV_CMD_NAV_LAND);
                }
                MavMessage::COMMAND_ACK(a) if a.command == MavCmd::MAV_CMD_NAV_LAND => {
                    ack = Some(a.result);
                }
                MavMessage::STATUSTEXT(t) => texts.push(t.text.to_str().unwrap_or("").to_string()),
                _ => {}
            }
        }
    }
    assert_eq!(ack, Some(MavResult::MAV_RESULT_ACCEPTED), "{texts:?}");
    assert!(texts.iter().any(|t| t == "landing on command"), "{texts:?}");
    assert!(
        texts.iter().any(|t| t == "flight finished: landed"),
        "{texts:?}"
    );
    let outcome = flight.outcome();
    assert_eq!(outcome["crashed"], false, "{outcome}");
    assert!(
        outcome["gates_passed"].as_u64().unwrap() < 14,
        "it raced on: {outcome}"
    );
}

/// Ground-station datagrams until `done` says stop (or two minutes pass): every frame goes to
/// `seen`, and `texts` collects the STATUSTEXTs.
fn listen(
    ground: &std::net::UdpSocket,
    texts: &mut Vec<String>,
    mut seen: impl FnMut(&MavMessage, &[String]) -> bool,
) {
    let mut stats = RxStats::default();
    let mut frames = Vec::new();
    let mut buf = [0u8; 2048];
    let deadline = Instant::now() + Duration::from_secs(120);
    while Instant::now() < deadline {
        let Ok(n) = ground.recv(&mut buf) else {
            continue;
        };
        frames.clear();
        wire::decode(&buf[..n], false, &mut stats, &mut frames);
        for f in &frames {
            if let MavMessage::STATUSTEXT(t) = &f.message {
                texts.push(t.text.to_str().unwrap_or("").to_string());
            }
            if seen(&f.message, texts) {
                return;
            }
        }
    }
}

fn is_contour(m: &MavMessage) -> bool {
    matches!(m, MavMessage::NAMED_VALUE_FLOAT(v) if v.name.to_str().unwrap_or("") == "contour_m")
}

/// The planner worker SIGKILLed mid-flight: the controller flies the trajectory it has, the
/// daemon restarts the worker, and the race is finished.
#[test]
fn a_planner_worker_killed_in_flight_is_restarted_and_the_race_is_finished() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut flight = common::DaemonFlight::start("killworker", true);
    let node = ipc::node("test-killworker").unwrap();
    let beats = ipc::heartbeat_subscriber(&node, &flight.instance).unwrap();
    let ground = flight.ground.try_clone().unwrap();
    let mut texts = Vec::new();
    let mut killed = None;
    listen(&ground, &mut texts, |m, texts| {
        if killed.is_none() && is_contour(m) {
            // The controller flies: kill the worker whose heartbeats we hear.
            while let Ok(Some(b)) = beats.receive() {
                if b.process == ipc::PROCESS_PLANNER_WORKER {
                    // SAFETY: a plain signal to a process id we were told.
                    unsafe { libc::kill(b.pid as i32, libc::SIGKILL) };
                    killed = Some(b.pid);
                    break;
                }
            }
        }
        texts
            .iter()
            .any(|t| t.starts_with("flight finished") || t.starts_with("controller"))
    });
    let outcome = flight.outcome();
    assert!(killed.is_some(), "no worker heartbeat heard: {texts:?}");
    assert!(
        texts.iter().any(|t| t.contains("planner worker exited")),
        "{texts:?} {outcome}"
    );
    assert!(
        texts.iter().any(|t| t == "flight finished: landed"),
        "{texts:?} {outcome}"
    );
    assert_eq!(outcome["crashed"], false, "{outcome}");
    assert_eq!(outcome["gates_passed"], 14, "{outcome}");
}

/// The ground-station link dropped mid-flight (its port closed: flightd's datagrams bounce)
/// and restored on the same port: the flight is not affected and telemetry resumes.
#[test]
fn a_dropped_and_restored_ground_station_link_does_not_touch_the_flight() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut flight = common::DaemonFlight::start("gsdrop", true);
    let port = flight.ground.local_addr().unwrap().port();
    let mut texts = Vec::new();
    listen(&flight.ground, &mut texts, |m, _| is_contour(m));
    // Drop: the port closes; flightd keeps sending into nothing for half a second.
    flight.ground = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    std::thread::sleep(Duration::from_millis(500));
    flight.ground = std::net::UdpSocket::bind(("127.0.0.1", port)).unwrap();
    flight
        .ground
        .set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    // Restored: the daemon is still there and talking.
    let mut heartbeat = false;
    listen(&flight.ground, &mut texts, |m, _| {
        heartbeat |= matches!(m, MavMessage::HEARTBEAT(_));
        heartbeat
    });
    assert!(
        heartbeat,
        "no heartbeat after the link came back: {texts:?}"
    );
    let outcome = flight.outcome();
    assert_eq!(outcome["crashed"], false, "{outcome}");
    assert_eq!(outcome["gates_passed"], 14, "{outcome}");
}

/// What a ground station saw while it armed the vehicle through flightd (no `--fly`) and,
/// after `on_ground` position reports from the armed vehicle, sent `then` (repeated every
/// 0.3 s until accepted); a metre up in the air, `in_flight` once.
#[derive(Default, Debug)]
struct ArmedSession {
    texts: Vec<String>,
    arm: Option<mavlink::dialects::common::MavResult>,
    then: Option<mavlink::dialects::common::MavResult>,
    then_rejected: usize,
    in_flight: Option<mavlink::dialects::common::MavResult>,
    /// Highest altitude reported before `then` was accepted.
    waiting_altitude_max: f32,
    positions_waiting: usize,
    /// From `then` accepted to the daemon's closing text.
    then_to_end: Option<Duration>,
}

fn armed_session(
    ground: &std::net::UdpSocket,
    on_ground: usize,
    then: mavlink::dialects::common::MavCmd,
    in_flight: Option<mavlink::dialects::common::MavCmd>,
) -> ArmedSession {
    use mavlink::dialects::common::*;
    let mut r = ArmedSession::default();
    let (mut daemon, mut last_sent) = (None, Instant::now());
    let (mut in_flight_sent, mut stats) = (false, RxStats::default());
    let mut then_accepted: Option<Instant> = None;
    // The vehicle's own heartbeat says it is armed: the command after the ARM waits for it
    // (a DISARM before it cancels the arming instead of disarming).
    let mut vehicle_armed = false;
    let mut frames = Vec::new();
    let mut buf = [0u8; 2048];
    let then_param = if then == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM {
        0.0
    } else {
        1.0
    };
    let done = |t: &[String]| {
        t.iter().any(|t| {
            t.starts_with("flight finished")
                || t.starts_with("disarmed")
                || t.starts_with("controller")
        })
    };
    let deadline = Instant::now() + Duration::from_secs(120);
    while Instant::now() < deadline && !done(&r.texts) {
        if let (Some(to), Some(MavResult::MAV_RESULT_ACCEPTED), None) = (daemon, r.arm, r.then)
            && r.positions_waiting >= on_ground
            && vehicle_armed
            && last_sent.elapsed() > Duration::from_millis(300)
        {
            common::send_command_with(ground, to, 255, then, then_param);
            last_sent = Instant::now();
        }
        let Ok((n, from)) = ground.recv_from(&mut buf) else {
            continue;
        };
        frames.clear();
        wire::decode(&buf[..n], false, &mut stats, &mut frames);
        for f in &frames {
            match &f.message {
                MavMessage::STATUSTEXT(t) => {
                    let text = t.text.to_str().unwrap_or("").to_string();
                    if text.contains("ready") && daemon.is_none() {
                        daemon = Some(from);
                        common::send_command_with(
                            ground,
                            from,
                            255,
                            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                            1.0,
                        );
                    }
                    r.texts.push(text);
                }
                MavMessage::COMMAND_ACK(a) if a.command == then && r.arm.is_some() => {
                    if a.result == MavResult::MAV_RESULT_TEMPORARILY_REJECTED {
                        r.then_rejected += 1;
                    } else if r.then.is_none() {
                        r.then = Some(a.result);
                        then_accepted = Some(Instant::now());
                    } else {
                        r.in_flight = Some(a.result);
                    }
                }
                MavMessage::COMMAND_ACK(a)
                    if a.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM && r.arm.is_none() =>
                {
                    r.arm = Some(a.result);
                }
                MavMessage::COMMAND_ACK(a) if Some(a.command) == in_flight => {
                    r.in_flight = Some(a.result);
                }
                MavMessage::HEARTBEAT(h)
                    if f.header.system_id == 1 && f.header.component_id == 1 =>
                {
                    vehicle_armed = h
                        .base_mode
                        .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                }
                MavMessage::LOCAL_POSITION_NED(p) if r.then.is_none() && r.arm.is_some() => {
                    r.positions_waiting += 1;
                    r.waiting_altitude_max = r.waiting_altitude_max.max(-p.z);
                }
                // Up in the air (a metre above the ground): the in-flight command.
                MavMessage::LOCAL_POSITION_NED(p)
                    if r.then.is_some() && -p.z > 1.0 && !in_flight_sent =>
                {
                    if let (Some(cmd), Some(to)) = (in_flight, daemon) {
                        in_flight_sent = true;
                        common::send_command_with(ground, to, 255, cmd, 0.0);
                    }
                }
                _ => {}
            }
        }
    }
    r.then_to_end = then_accepted.map(|t| t.elapsed());
    eprintln!("{r:?}");
    r
}

/// The ground station arms (flightd starts the controller, which arms the flight controller
/// and waits on the ground, reporting), then starts the race: the plan is flown. A disarm in
/// flight is refused.
#[test]
fn the_ground_station_arms_then_starts_the_race_and_may_not_disarm_in_flight() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    use mavlink::dialects::common::*;
    let mut flight = common::DaemonFlight::start_with("armstart", true, false);
    let ground = flight.ground.try_clone().unwrap();
    let r = armed_session(
        &ground,
        5,
        MavCmd::MAV_CMD_MISSION_START,
        Some(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM),
    );
    assert_eq!(r.arm, Some(MavResult::MAV_RESULT_ACCEPTED), "{r:?}");
    assert_eq!(r.then, Some(MavResult::MAV_RESULT_ACCEPTED), "{r:?}");
    assert!(
        r.positions_waiting >= 5 && r.waiting_altitude_max < 0.1,
        "it took off before the start: {r:?}"
    );
    assert_eq!(r.in_flight, Some(MavResult::MAV_RESULT_DENIED), "{r:?}");
    assert!(
        r.texts
            .iter()
            .any(|t| t == "disarm refused in flight: land first"),
        "{r:?}"
    );
    assert!(
        r.texts.iter().any(|t| t == "flight finished: landed"),
        "{r:?}"
    );
    let outcome = flight.outcome();
    assert_eq!(outcome["crashed"], false, "{outcome}");
    assert_eq!(outcome["gates_passed"], 14, "{outcome}");
}

/// Armed from the ground station and disarmed again before any start: the vehicle never
/// leaves the ground and flightd says so.
#[test]
fn a_vehicle_armed_from_the_ground_station_is_disarmed_on_the_ground_without_flying() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    use mavlink::dialects::common::*;
    let mut flight = common::DaemonFlight::start_with("armdisarm", true, false);
    let ground = flight.ground.try_clone().unwrap();
    let r = armed_session(&ground, 3, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, None);
    assert_eq!(r.arm, Some(MavResult::MAV_RESULT_ACCEPTED), "{r:?}");
    assert_eq!(r.then, Some(MavResult::MAV_RESULT_ACCEPTED), "{r:?}");
    assert!(r.waiting_altitude_max < 0.1, "{r:?}");
    assert!(
        r.texts.iter().any(|t| t == "disarmed on the ground"),
        "{r:?}"
    );
    // By the disarm, not by the controller's 60 s start timeout.
    assert!(
        r.then_to_end.is_some_and(|d| d < Duration::from_secs(10)),
        "{r:?}"
    );
    let outcome = flight.outcome();
    assert_eq!(outcome["crashed"], false, "{outcome}");
    assert_eq!(outcome["gates_passed"], 0, "{outcome}");
}

/// A ground station's replan that cannot be flown (a gate clearance no gate can keep, in
/// MAV_CMD_USER_1's param2) during the take-off: flightd passes the planner's error, naming
/// the gate, to the ground station, and the vehicle flies on with the plan it has.
#[test]
fn an_infeasible_replan_in_flight_is_reported_and_the_vehicle_flies_on() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    use mavlink::dialects::common::*;
    let mut flight = common::DaemonFlight::start("infeasible", true);
    let ground = flight.ground.try_clone().unwrap();
    let (mut sent, mut ack) = (false, None);
    let mut texts = common::StatusTexts::default();
    let mut stats = RxStats::default();
    let mut frames = Vec::new();
    let mut buf = [0u8; 2048];
    let deadline = Instant::now() + Duration::from_secs(120);
    while Instant::now() < deadline && !texts.any(|t| t.starts_with("flight finished")) {
        let Ok((n, from)) = ground.recv_from(&mut buf) else {
            continue;
        };
        frames.clear();
        wire::decode(&buf[..n], false, &mut stats, &mut frames);
        for f in &frames {
            match &f.message {
                m if is_contour(m) && !sent => {
                    sent = true;
                    // param1 0: the configured margin; param2: the clearance.
                    common::send_command_params(
                        &ground,
                        from,
                        255,
                        MavCmd::MAV_CMD_USER_1,
                        [0.0, 0.6],
                    );
                }
                MavMessage::COMMAND_ACK(a) if a.command == MavCmd::MAV_CMD_USER_1 => {
                    ack = Some(a.result);
                }
                MavMessage::STATUSTEXT(t) => texts.push(t),
                _ => {}
            }
        }
    }
    eprintln!("{texts:?}");
    assert_eq!(ack, Some(MavResult::MAV_RESULT_ACCEPTED), "{texts:?}");
    let failure = texts
        .texts
        .iter()
        .find(|t| t.starts_with("plan 2 failed; flying on: "))
        .unwrap_or_else(|| panic!("no failure reported: {texts:?}"));
    assert!(failure.contains("gate g"), "{failure}");
    assert!(texts.any(|t| t == "flight finished: landed"), "{texts:?}");
    let outcome = flight.outcome();
    assert_eq!(outcome["crashed"], false, "{outcome}");
    assert_eq!(outcome["gates_passed"], 14, "{outcome}");
}

/// The vehicle 10% heavier than its model (the simulator's `--mass-scale 1.1`): in the
/// take-off the controller's estimate has the mass, the daemon tells the ground station and
/// replans the race for it, the controller takes the replan over (the lockstep
/// world waits for it), and the race is finished.
#[test]
fn a_vehicle_heavier_than_its_model_is_replanned_for_in_flight_and_finishes_the_race() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut flight = common::DaemonFlight::start_configured(
        "heavier",
        true,
        true,
        &[],
        &["--mass-scale", "1.1"],
    );
    let ground = flight.ground.try_clone().unwrap();
    let mut texts = Vec::new();
    listen(&ground, &mut texts, |_, texts| {
        texts
            .iter()
            .any(|t| t.starts_with("flight finished") || t.starts_with("controller"))
    });
    eprintln!("{texts:?}");
    let replanning = texts
        .iter()
        .find(|t| t.starts_with("mass 0.7") && t.ends_with("over plan: replanning"))
        .unwrap_or_else(|| panic!("no replan for the mass: {texts:?}"));
    let percent: f64 = replanning
        .split(", ")
        .nth(1)
        .and_then(|p| p.split('%').next())
        .and_then(|p| p.parse().ok())
        .unwrap_or(f64::NAN);
    // The estimate in the take-off: 0.77 kg within 4%.
    assert!((5.0..=15.0).contains(&percent), "{replanning}");
    assert!(texts.iter().any(|t| t == "flying plan 2"), "{texts:?}");
    flight.assert_finished(&texts);
}

/// The daemon configured to fly on the vision estimate (`state_source = "vision"`) with a
/// camera that detects nothing: the estimate's σ grows on the accelerometer alone until it is
/// lost; the controller ends the race there and the flight controller lands; the ground
/// station is told (STATUSTEXT and the `est_health` value), and no gate is flown into.
#[test]
fn a_lost_vision_estimate_is_reported_to_the_ground_and_the_vehicle_lands_untouched() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let instance = format!("test-vision-lost-{}", std::process::id());
    let camera = tests::config("cameras/rpg.toml");
    let mut flight = common::DaemonFlight::start_configured(
        "vision-lost",
        true,
        true,
        &[(
            "command = \"rates\"",
            "command = \"rates\"\nstate_source = \"vision\"",
        )],
        &[
            "--camera",
            camera.to_str().expect("a UTF-8 path"),
            "--ipc-instance",
            &instance,
            "--imu-errors",
            "--miss-probability",
            "1",
        ],
    );
    assert_eq!(flight.instance, instance);
    let ground = flight.ground.try_clone().unwrap();
    let mut texts = Vec::new();
    let mut lost_value = false;
    listen(&ground, &mut texts, |m, texts| {
        if let MavMessage::NAMED_VALUE_FLOAT(v) = m
            && v.name.to_str().unwrap_or("") == "est_health"
            && v.value == 3.0
        {
            lost_value = true;
        }
        texts
            .iter()
            .any(|t| t.starts_with("flight finished") || t.starts_with("controller"))
    });
    eprintln!("{texts:?}");
    assert!(
        texts.iter().any(|t| t.starts_with("vision LOST")),
        "{texts:?}"
    );
    assert!(lost_value, "est_health 3 never reached the ground station");
    assert!(
        texts.iter().any(|t| t == "flight finished: landed"),
        "{texts:?}"
    );
    let outcome = flight.outcome();
    assert_eq!(outcome["crashed"], false, "{outcome}");
    assert!(outcome["gates_passed"].as_u64().unwrap() < 14, "{outcome}");
}
