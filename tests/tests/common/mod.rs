//! Shared by the `flightd sim` test binaries.

use tests::binary;

/// Run `flightd sim --json` with extra flags and parse its one JSON object.
#[allow(dead_code)] // not every test binary that includes this module uses it
pub fn sitl(extra: &[&str]) -> serde_json::Value {
    // flightd finds `sim`, `controller` and `planner-worker` next to itself: build them.
    let _ = binary("sim", "sim");
    let _ = binary("controller", "controller");
    let _ = binary("planner-worker", "planner-worker");
    static RUN: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let record = std::env::temp_dir().join(format!(
        "flightd-sim-test-{}-{}",
        std::process::id(),
        RUN.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    ));
    let out = binary("flightd", "flightd")
        .args(["sim", "--json", "--out"])
        .arg(&record)
        .args(extra)
        .output()
        .expect("flightd runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        failure_summary(&stdout, &String::from_utf8_lossy(&out.stderr))
    );
    assert_eq!(stdout.trim().lines().count(), 1, "{stdout}");
    // The flight's record: the plan, the simulator's truth at 100 Hz, the picture.
    let log = std::fs::read_to_string(record.join("flight.csv")).expect("flight.csv");
    assert!(
        log.starts_with("t,px,py,pz,"),
        "{}",
        &log[..80.min(log.len())]
    );
    assert!(log.lines().count() > 500, "{} rows", log.lines().count());
    let png = std::fs::read(record.join("flight.png")).expect("flight.png");
    assert_eq!(&png[1..4], b"PNG");
    assert!(record.join("race.csv").exists());
    let _ = std::fs::remove_dir_all(&record);
    serde_json::from_str(stdout.trim()).expect("one JSON object")
}

/// A failed `flightd sim` as CI shows it (the middle of a long output is cut): the outcome
/// first, then the last lines of the kept logs, then stderr and the whole report.
#[allow(dead_code)]
fn failure_summary(stdout: &str, stderr: &str) -> String {
    let outcome = serde_json::from_str::<serde_json::Value>(stdout.trim())
        .map(|r| {
            [
                "crash",
                "gates_passed",
                "landed",
                "link_degraded",
                "controller_error",
            ]
            .map(|k| format!("{k}: {}", r[k]))
            .join(", ")
        })
        .unwrap_or_else(|_| "no report".into());
    let mut tails = String::new();
    let logs = stderr
        .split("(logs in ")
        .nth(1)
        .and_then(|rest| rest.split(')').next());
    for log in ["sim.log", "controller.log"] {
        let Some(dir) = logs else { break };
        let text = std::fs::read_to_string(std::path::Path::new(dir).join(log)).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        tails += &format!("--- the last lines of {log}\n");
        for line in &lines[lines.len().saturating_sub(12)..] {
            tails += line;
            tails += "\n";
        }
    }
    format!("flight failed: {outcome}\n{tails}--- stderr\n{stderr}\n--- report\n{stdout}")
}

/// `flightd sim --json` with extra flags whose flight may end short of the gates (exit 3,
/// its report printed all the same): the exit code and the report.
#[allow(dead_code)]
pub fn sitl_outcome(extra: &[&str]) -> (i32, serde_json::Value) {
    let _ = binary("sim", "sim");
    let _ = binary("controller", "controller");
    let _ = binary("planner-worker", "planner-worker");
    let out = binary("flightd", "flightd")
        .args(["sim", "--json"])
        .args(extra)
        .output()
        .expect("flightd runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let code = out.status.code().unwrap_or(-1);
    assert!(
        code == 0 || code == 3,
        "{}\n{stdout}",
        String::from_utf8_lossy(&out.stderr)
    );
    (
        code,
        serde_json::from_str(stdout.trim()).expect("one JSON object"),
    )
}

#[allow(dead_code)]
pub fn assert_clean_race(r: &serde_json::Value) {
    eprintln!("{r}");
    assert_eq!(r["crashed"], false, "{r}");
    assert_eq!(r["gates_passed"], 14, "{r}");
    assert_eq!(r["gates_total"], 14, "{r}");
    assert_eq!(r["landed"], true, "{r}");
    assert!(r["mean_contour_err_m"].as_f64().unwrap() < 0.1, "{r}");
    // The field names, the same figures.
    assert_eq!(r["mean_err_m"], r["mean_contour_err_m"], "{r}");
    assert_eq!(r["flown_time_s"], r["first_to_last_gate_s"], "{r}");
    let (planned, flown) = (
        r["planned_time_s"].as_f64().unwrap(),
        r["flown_time_s"].as_f64().unwrap(),
    );
    assert!((flown - planned).abs() < 0.1 * planned, "{r}");
    assert!(r["tick_p99_ms"].as_f64().unwrap() > 0.0, "{r}");
    if r["lockstep"] == true {
        // The control loop's thread allocates nothing once flying (real time may log a
        // late wake-up, which formats).
        assert_eq!(r["loop_allocations_per_tick"], 0.0, "{r}");
    }
    // The race took as long as planned (the vehicle did not stall or hover through it).
    let flown = r["first_to_last_gate_s"].as_f64().unwrap();
    assert!(
        flown > 5.0 && flown < r["planned_race_time_s"].as_f64().unwrap(),
        "{r}"
    );
}

/// A daemon flight as the tests stage it: `sim` on split_s (real time unless `lockstep`)
/// reporting its outcome to `dir/sim.json`, `flightd run --fly`, and a ground-station UDP
/// socket the daemon sends to.
#[allow(dead_code)] // not every test binary that includes this module flies
pub struct DaemonFlight {
    pub sim: tests::ChildGuard,
    pub daemon: tests::ChildGuard,
    pub ground: std::net::UdpSocket,
    pub instance: String,
    pub dir: std::path::PathBuf,
}

#[allow(dead_code)]
impl DaemonFlight {
    pub fn start(name: &str, lockstep: bool) -> DaemonFlight {
        DaemonFlight::start_with(name, lockstep, true)
    }

    /// `fly`: `flightd run --fly` (the race starts once planned); without, the daemon waits
    /// for the ground station's ARM and MISSION_START.
    pub fn start_with(name: &str, lockstep: bool, fly: bool) -> DaemonFlight {
        DaemonFlight::start_configured(name, lockstep, fly, &[], &[])
    }

    /// [`Self::start_with`] on the shipped daemon configuration with some of its lines
    /// replaced (`(line as shipped, replacement)`, each found exactly once), and `sim_args`
    /// for the simulator (a vehicle other than its model, say).
    pub fn start_configured(
        name: &str,
        lockstep: bool,
        fly: bool,
        replace: &[(&str, &str)],
        sim_args: &[&str],
    ) -> DaemonFlight {
        use std::time::Duration;
        use tests::{ChildGuard, config, free_udp_port};
        let _ = binary("planner-worker", "planner-worker");
        let _ = binary("controller", "controller");
        let ground = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        ground
            .set_read_timeout(Some(Duration::from_millis(200)))
            .unwrap();
        let gs_port = ground.local_addr().unwrap().port();
        let port = free_udp_port();
        let dir = std::env::temp_dir().join(format!("flightd-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut sim = binary("sim", "sim");
        sim.arg("--vehicle")
            .arg(config("vehicles/rpg.toml"))
            .arg("--track")
            .arg(config("tracks/split_s.toml"))
            .args(["--mavlink", &format!("udpin:127.0.0.1:{port}")])
            .args(["--until-disarmed", "--json", "--exit-with-parent"])
            .env("RUST_LOG", "warn")
            .stdout(std::fs::File::create(dir.join("sim.json")).unwrap());
        if lockstep {
            sim.arg("--lockstep");
        }
        sim.args(sim_args);
        let sim = ChildGuard(sim.spawn().unwrap());
        let instance = format!("test-{name}-{}", std::process::id());
        let mut daemon = binary("flightd", "flightd");
        daemon
            .args(["run", "--instance", &instance, "--perception", "none"])
            .args(["--mavlink", &format!("udpout:127.0.0.1:{port}")])
            .args(["--ground-station", &format!("udpout:127.0.0.1:{gs_port}")]);
        if fly {
            daemon.arg("--fly");
        }
        if lockstep {
            daemon.arg("--lockstep");
        }
        if !replace.is_empty() {
            // A copy in the test's folder, its files named by absolute paths.
            let shipped = config("flightd.toml");
            let mut text = std::fs::read_to_string(&shipped).unwrap();
            for (line, with) in replace {
                assert_eq!(text.matches(line).count(), 1, "{line} in {shipped:?}");
                text = text.replace(line, with);
            }
            for folder in ["vehicles/", "cameras/", "tracks/"] {
                let absolute = format!("\"{}", config(folder).display());
                text = text.replace(&format!("\"{folder}"), &absolute);
            }
            let copy = dir.join("flightd.toml");
            std::fs::write(&copy, text).unwrap();
            daemon.arg("--config").arg(&copy);
        }
        let daemon = ChildGuard(daemon.spawn().unwrap());
        DaemonFlight {
            sim,
            daemon,
            ground,
            instance,
            dir,
        }
    }

    /// The simulator's outcome once it has stopped by itself (vehicle disarmed or crashed).
    pub fn outcome(&mut self) -> serde_json::Value {
        use std::time::{Duration, Instant};
        let deadline = Instant::now() + Duration::from_secs(30);
        while self.sim.0.try_wait().unwrap().is_none() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(50));
        }
        let text = std::fs::read_to_string(self.dir.join("sim.json")).unwrap();
        serde_json::from_str(text.trim()).expect("the simulator stopped and reported")
    }

    /// The flight landed (the ground station's `texts` say so), and the simulator saw every
    /// gate passed and no crash.
    #[allow(dead_code)]
    pub fn assert_finished(&mut self, texts: &[String]) {
        assert!(
            texts.iter().any(|t| t == "flight finished: landed"),
            "{texts:?}"
        );
        let outcome = self.outcome();
        assert_eq!(outcome["crashed"], false, "{outcome}");
        assert_eq!(outcome["gates_passed"], 14, "{outcome}");
    }
}

impl Drop for DaemonFlight {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Send a ground station's COMMAND_LONG (from `system_id`) to flightd at `to`.
#[allow(dead_code)] // not every test binary that includes this module commands
pub fn send_command(
    socket: &std::net::UdpSocket,
    to: std::net::SocketAddr,
    system_id: u8,
    command: mavlink::dialects::common::MavCmd,
) {
    send_command_with(socket, to, system_id, command, 0.0)
}

/// [`send_command`] with COMMAND_LONG's param1 (ARM_DISARM: 1 arms, 0 disarms).
#[allow(dead_code)]
pub fn send_command_with(
    socket: &std::net::UdpSocket,
    to: std::net::SocketAddr,
    system_id: u8,
    command: mavlink::dialects::common::MavCmd,
    param1: f32,
) {
    send_command_params(socket, to, system_id, command, [param1, 0.0])
}

/// [`send_command`] with COMMAND_LONG's param1 and param2 (USER_1: margin, gate clearance).
#[allow(dead_code)]
pub fn send_command_params(
    socket: &std::net::UdpSocket,
    to: std::net::SocketAddr,
    system_id: u8,
    command: mavlink::dialects::common::MavCmd,
    [param1, param2]: [f32; 2],
) {
    use mavlink::dialects::common::{COMMAND_LONG_DATA, MavMessage};
    let mut out = Vec::new();
    let header = mavlink::MavHeader {
        system_id: system_id.into(),
        component_id: 190,
        sequence: 0,
    };
    let msg = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        target_system: 1,
        target_component: 191,
        command,
        param1,
        param2,
        ..Default::default()
    });
    hal::wire::encode(header, &msg, &mut out);
    socket.send_to(&out, to).expect("a datagram to flightd");
}

/// STATUSTEXTs as a ground station shows them: chunked ones (MAVLink 2 `id` ≠ 0, the last
/// chunk NUL-terminated) joined byte-wise, then decoded.
#[allow(dead_code)]
#[derive(Default, Debug)]
pub struct StatusTexts {
    pub texts: Vec<String>,
    partial: std::collections::HashMap<u16, Vec<u8>>,
}

#[allow(dead_code)]
impl StatusTexts {
    pub fn push(&mut self, t: &mavlink::dialects::common::STATUSTEXT_DATA) {
        let raw: &[u8; 50] = &t.text;
        let end = raw.iter().position(|b| *b == 0).unwrap_or(raw.len());
        if t.id == 0 {
            self.texts
                .push(String::from_utf8_lossy(&raw[..end]).into_owned());
            return;
        }
        let bytes = self.partial.entry(t.id).or_default();
        bytes.extend_from_slice(&raw[..end]);
        if end < raw.len()
            && let Some(whole) = self.partial.remove(&t.id)
        {
            self.texts
                .push(String::from_utf8_lossy(&whole).into_owned());
        }
    }

    pub fn any(&self, f: impl Fn(&str) -> bool) -> bool {
        self.texts.iter().any(|t| f(t))
    }
}
