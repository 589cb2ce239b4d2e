//! The HAL against the `sim` binary over real UDP, as it would fly a flight controller.

use hal::{Command, FcMode, Hal, HalSettings, MavlinkHal};
use model::config;
use nalgebra::Vector3;
use std::time::{Duration, Instant};
use tests::hover::HoverLaw;
use tests::{config as cfg, free_udp_port, spawn_sim};

/// Seconds of position hold in the real-time hover test (the target is 60).
fn hover_seconds() -> f64 {
    std::env::var("SITL_HOVER_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60.0)
}

struct HoverResult {
    max_err: f64,
    mean_err: f64,
    late_ticks: usize,
    ticks: usize,
}

/// Take off to 1 m, hold for `hold` seconds at 100 Hz with the given command kind.
fn hover(rotors: bool, hold: f64) -> HoverResult {
    let port = free_udp_port();
    let _sim = spawn_sim(port, &["--seed", "3"]);
    let vehicle = config::load_vehicle(&cfg("vehicles/rpg.toml")).unwrap();
    let mut hal = MavlinkHal::open(
        &format!("udpout:127.0.0.1:{port}"),
        HalSettings::default(),
        &vehicle,
    )
    .unwrap();
    let neutral = if rotors {
        Command::RotorThrusts(nalgebra::Vector4::zeros())
    } else {
        Command::RatesThrust {
            rates: Vector3::zeros(),
            collective: 0.0,
        }
    };
    hal.handshake(&neutral, Duration::from_secs(20))
        .expect("handshake with sim");
    let start = hal.state().expect("state after handshake").p;
    let law = HoverLaw::new(&vehicle, start + Vector3::new(0.0, 0.0, 1.0));
    let period = Duration::from_millis(10);
    let t0 = Instant::now();
    let mut next = t0;
    let (mut max_err, mut sum, mut n, mut late, mut ticks) = (0.0f64, 0.0, 0usize, 0usize, 0usize);
    while t0.elapsed().as_secs_f64() < 6.0 + hold {
        next += period;
        let s = hal.state().expect("state");
        let cmd = if rotors {
            law.rotor_command(&s)
        } else {
            law.rates_command(&s)
        };
        hal.send(&cmd).unwrap();
        ticks += 1;
        if t0.elapsed().as_secs_f64() > 6.0 {
            let e = (s.p - law.target).norm();
            max_err = max_err.max(e);
            sum += e;
            n += 1;
        }
        let now = Instant::now();
        if now > next + period {
            late += 1;
            next = now;
        } else if next > now {
            std::thread::sleep(next - now);
        }
    }
    // Stop commanding: the flight controller's offboard-loss failsafe takes over.
    let stopped = Instant::now();
    while hal.link().mode != FcMode::Hold && stopped.elapsed() < Duration::from_secs(2) {
        let _ = hal.poll(Duration::from_millis(50));
    }
    assert_eq!(
        hal.link().mode,
        FcMode::Hold,
        "offboard loss must switch the sim to position hold"
    );
    assert!(
        hal.link().connected && hal.link().rx.errors() == 0,
        "{:?}",
        hal.link()
    );
    HoverResult {
        max_err,
        mean_err: sum / n.max(1) as f64,
        late_ticks: late,
        ticks,
    }
}

#[test]
fn real_time_hover_holds_position_with_rate_and_with_rotor_commands() {
    let hold = hover_seconds();
    let rates = std::thread::spawn(move || hover(false, hold));
    let rotors = std::thread::spawn(move || hover(true, hold));
    // Join both before asserting, so neither simulator outlives a failure of the other.
    let (rates, rotors) = (rates.join(), rotors.join());
    for (name, r) in [
        ("rates+thrust", rates.expect("rates hover")),
        ("rotor thrusts", rotors.expect("rotor hover")),
    ] {
        eprintln!(
            "hover {name}: {hold:.0} s, max error {:.4} m, mean {:.4} m, {} of {} ticks late",
            r.max_err, r.mean_err, r.late_ticks, r.ticks
        );
        assert!(
            r.max_err < 0.05,
            "{name}: position error {:.3} m",
            r.max_err
        );
    }
}

/// Fly a fixed command sequence through the lockstep sim; returns every reported position.
fn lockstep_run(seconds: f64) -> (Vec<[f64; 3]>, f64) {
    let port = free_udp_port();
    let _sim = spawn_sim(
        port,
        &[
            "--lockstep",
            "--seed",
            "11",
            "--gust-std",
            "0.5",
            "--position-noise",
            "0.01",
        ],
    );
    let vehicle = config::load_vehicle(&cfg("vehicles/rpg.toml")).unwrap();
    let mut hal = MavlinkHal::open(
        &format!("udpout:127.0.0.1:{port}"),
        // As the controller opens a lockstep simulator: no stream of its own, no TIMESYNC.
        HalSettings {
            lockstep: true,
            timesync: false,
            ..HalSettings::default()
        },
        &vehicle,
    )
    .unwrap();
    hal.handshake(
        &Command::RatesThrust {
            rates: Vector3::zeros(),
            collective: 0.0,
        },
        Duration::from_secs(20),
    )
    .unwrap();
    let mut s = hal.wait_state(-1.0, Duration::from_secs(5)).unwrap();
    let law = HoverLaw::new(&vehicle, s.p + Vector3::new(0.5, -0.5, 1.5));
    let mut track = Vec::new();
    let wall = Instant::now();
    let steps = (seconds / 0.01) as usize;
    for _ in 0..steps {
        hal.send(&law.rates_command(&s)).unwrap();
        s = hal
            .wait_state(s.time, Duration::from_secs(2))
            .expect("lockstep state after each setpoint");
        track.push([s.p.x, s.p.y, s.p.z]);
    }
    (track, wall.elapsed().as_secs_f64())
}

#[test]
fn lockstep_flight_over_mavlink_is_deterministic() {
    let (a, wall) = lockstep_run(60.0);
    let (b, _) = lockstep_run(60.0);
    eprintln!(
        "lockstep: 60 s of flight in {wall:.2} s of wall time ({:.0}x real time)",
        60.0 / wall
    );
    assert_eq!(a.len(), 6000);
    let first_difference = a.iter().zip(&b).position(|(x, y)| x != y);
    assert_eq!(
        first_difference, None,
        "same seed and commands must give the same flight"
    );
    let last = a[a.len() - 1];
    assert!(last[2] > 1.0, "it flew: {last:?}");
}

/// A simulator asked to stop (SIGTERM, as `flightd sim` asks one whose vehicle never lands)
/// still writes its account of the flight before it exits.
#[test]
fn a_simulator_asked_to_stop_still_reports_the_flight() {
    let port = free_udp_port();
    let mut sim = tests::binary("sim", "sim");
    let child = sim
        .arg("--vehicle")
        .arg(cfg("vehicles/rpg.toml"))
        .arg("--track")
        .arg(cfg("tracks/split_s.toml"))
        .arg("--mavlink")
        .arg(format!("udpin:127.0.0.1:{port}"))
        .args(["--json", "--exit-with-parent"])
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("sim starts");
    std::thread::sleep(Duration::from_millis(700));
    // SAFETY: a signal to the child this test started.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGTERM);
    }
    let started = Instant::now();
    let out = child.wait_with_output().expect("sim exits");
    assert!(started.elapsed() < Duration::from_secs(5));
    assert!(out.status.success(), "{:?}", out.status);
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON summary");
    assert_eq!(report["stopped_by_signal"], true, "{report}");
    assert_eq!(report["gates_passed"], 0, "{report}");
    assert!(report["sim_time_s"].as_f64().unwrap() > 0.3, "{report}");
}
