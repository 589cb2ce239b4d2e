//! The shipped daemon as a user runs it, for benchmarks that need it whole: `flightd run`
//! (router, planner worker, controller per flight) in front of `sim`, a ground station on
//! its own UDP socket, and optionally the impairment proxy on the flight controller's link.
//! One daemon flies flight after flight; each flight gets a fresh `sim` on the same port (a
//! flight controller rebooted between flights), started by the ground station's
//! MISSION_START.

use crate::link_impairment::{Impairment, LinkProxy};
use crate::sitl::{Guard, free_udp_port};
use anyhow::{Context, Result, bail};
use flightd::children::sibling;
use hal::wire;
use mavlink::MavHeader;
use mavlink::dialects::common::*;
use std::net::{SocketAddr, UdpSocket};
use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

/// How the daemon is started.
pub struct SessionOptions {
    /// Names the instance and the log folder.
    pub name: String,
    pub lockstep: bool,
    /// `flightd run --perception` (none plans in seconds; the shipped pum in tens).
    pub perception: String,
    /// Put the impairment proxy on the flight controller's link (perfect until set).
    pub proxy: bool,
    /// The shipped daemon configuration, or another.
    pub config: PathBuf,
    /// Parameters the ground station sets on the vehicle before each flight (PARAM_SET
    /// through flightd, as QGroundControl does), e.g. COM_OF_LOSS_T.
    pub vehicle_params: Vec<(String, f32)>,
}

/// What the ground station saw of one flight, and how it ended.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct FlightOutcome {
    pub gates_passed: u64,
    pub gates_total: u64,
    pub crashed: bool,
    pub crash: Option<String>,
    /// The simulator stopped with the vehicle disarmed, not crashed: on the ground.
    pub landed: bool,
    /// flightd's last word on the flight ("flight finished: landed", ...).
    pub ended: Option<String>,
    /// The controller's summary (`flight-N.json`), if it wrote one.
    pub summary: Option<serde_json::Value>,
    /// Frames the ground station received while the simulator ran, and of those the
    /// heartbeats (the vehicle's, flightd's and the controller's).
    pub telemetry_frames: u64,
    pub heartbeats: u64,
    pub race_s: f64,
}

impl FlightOutcome {
    /// A figure of the controller's summary (`tick_compute_p99_ms`, ...); NaN when the
    /// controller wrote none (it failed) or the summary lacks it.
    pub fn summary_figure(&self, key: &str) -> f64 {
        self.summary
            .as_ref()
            .and_then(|s| s[key].as_f64())
            .unwrap_or(f64::NAN)
    }

    /// Every gate, no crash, landed.
    pub fn passed(&self) -> bool {
        self.landed
            && !self.crashed
            && self.gates_total > 0
            && self.gates_passed == self.gates_total
    }
}

/// A running daemon and its ground station.
pub struct Session {
    pub dir: PathBuf,
    pub instance: String,
    pub daemon: Guard,
    ground: UdpSocket,
    /// flightd's ground-station port, once it has spoken.
    pub flightd: Option<SocketAddr>,
    sim_port: u16,
    pub proxy: Option<LinkProxy>,
    lockstep: bool,
    flights: u64,
    texts: Vec<String>,
    rx: wire::RxStats,
    /// The ground station's own port while it is away.
    ground_port: Option<SocketAddr>,
    /// The vehicle's heartbeat: armed, as last heard.
    vehicle_armed: Option<bool>,
    /// PARAM_VALUEs the vehicle sent (name, value).
    params_heard: Vec<(String, f32)>,
    vehicle_params: Vec<(String, f32)>,
}

impl Session {
    pub fn start(o: &SessionOptions) -> Result<Session> {
        let dir = std::env::temp_dir().join(format!("flightd-{}-{}", o.name, std::process::id()));
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        let ground = UdpSocket::bind("127.0.0.1:0").context("the ground station's socket")?;
        ground.set_read_timeout(Some(Duration::from_millis(20)))?;
        let sim_port = free_udp_port()?;
        let sim_address: SocketAddr = format!("127.0.0.1:{sim_port}").parse()?;
        let proxy = if o.proxy {
            Some(LinkProxy::start(sim_address, Impairment::default())?)
        } else {
            None
        };
        let fc = proxy.as_ref().map_or(sim_address, |p| p.address);
        let instance = format!("{}-{}", o.name, std::process::id());
        let mut daemon = Command::new(sibling("flightd")?);
        daemon
            .arg("run")
            .arg("--config")
            .arg(&o.config)
            .args(["--instance", &instance, "--perception", &o.perception])
            .args(["--mavlink", &format!("udpout:{fc}")])
            .arg("--ground-station")
            .arg(format!("udpout:{}", ground.local_addr()?))
            .arg("--flight-summaries")
            .arg(dir.join("summaries"))
            .stdout(std::fs::File::create(dir.join("flightd.out"))?)
            .stderr(std::fs::File::create(dir.join("flightd.log"))?);
        if o.lockstep {
            daemon.arg("--lockstep");
        }
        let daemon = Guard(Some(daemon.spawn().context("cannot start flightd")?));
        Ok(Session {
            dir,
            instance,
            daemon,
            ground,
            flightd: None,
            sim_port,
            proxy,
            lockstep: o.lockstep,
            flights: 0,
            texts: Vec::new(),
            rx: wire::RxStats::default(),
            ground_port: None,
            vehicle_armed: None,
            params_heard: Vec::new(),
            vehicle_params: o.vehicle_params.clone(),
        })
    }

    pub fn daemon_pid(&self) -> Option<u32> {
        self.daemon.0.as_ref().map(|c| c.id())
    }

    /// Take in what arrived within `wait`: flightd's address, texts; (frames, heartbeats).
    fn pump(&mut self, wait: Duration) -> (u64, u64) {
        let (mut frames, mut beats) = (0, 0);
        let until = Instant::now() + wait;
        let mut buf = [0u8; 4096];
        let mut decoded = Vec::new();
        loop {
            let Ok((n, from)) = self.ground.recv_from(&mut buf) else {
                if Instant::now() >= until {
                    break;
                }
                continue;
            };
            decoded.clear();
            wire::decode(&buf[..n], false, &mut self.rx, &mut decoded);
            for f in &decoded {
                frames += 1;
                if f.header.component_id == 191 {
                    self.flightd.get_or_insert(from);
                }
                match &f.message {
                    MavMessage::HEARTBEAT(hb) => {
                        beats += 1;
                        if (f.header.system_id, f.header.component_id) == (1, 1) {
                            self.vehicle_armed = Some(
                                hb.base_mode
                                    .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
                            );
                        }
                    }
                    MavMessage::STATUSTEXT(t) => {
                        let raw: &[u8; 50] = &t.text;
                        let end = raw.iter().position(|b| *b == 0).unwrap_or(raw.len());
                        let text = String::from_utf8_lossy(&raw[..end]).into_owned();
                        tracing::debug!("flightd: {text}");
                        self.texts.push(text);
                    }
                    MavMessage::PARAM_VALUE(v) if f.header.system_id == 1 => {
                        let raw: &[u8; 16] = &v.param_id;
                        let end = raw.iter().position(|b| *b == 0).unwrap_or(raw.len());
                        let name = String::from_utf8_lossy(&raw[..end]).into_owned();
                        self.params_heard.push((name, v.param_value));
                    }
                    MavMessage::COMMAND_ACK(a) => {
                        self.texts
                            .push(format!("ack {:?} {:?}", a.command, a.result));
                    }
                    _ => {}
                }
            }
            if Instant::now() >= until {
                break;
            }
        }
        (frames, beats)
    }

    /// A COMMAND_LONG from the ground station (255, 190) to flightd.
    pub fn command(&self, command: MavCmd, params: [f32; 2]) -> Result<()> {
        let to = self.flightd.context("flightd has not spoken yet")?;
        let mut out = Vec::new();
        let header = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        };
        let msg = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            target_system: 1,
            target_component: 191,
            command,
            param1: params[0],
            param2: params[1],
            ..Default::default()
        });
        wire::encode(header, &msg, &mut out);
        self.ground.send_to(&out, to)?;
        Ok(())
    }

    /// The vehicle's last heartbeat said armed.
    pub fn vehicle_armed(&self) -> bool {
        self.vehicle_armed == Some(true)
    }

    /// Gates passed in this flight, as flightd tells the ground station ("gate g3 passed
    /// (3/14)").
    pub fn gates_announced(&self) -> usize {
        self.texts
            .iter()
            .filter(|t| t.starts_with("gate ") && t.contains(" passed ("))
            .count()
    }

    /// PARAM_SET from the ground station to the vehicle (again until it echoes the value).
    pub fn set_vehicle_param(&mut self, name: &str, value: f32) -> Result<()> {
        let to = self.flightd.context("flightd has not spoken yet")?;
        let mut id = [0u8; 16];
        let n = name.len().min(16);
        id[..n].copy_from_slice(&name.as_bytes()[..n]);
        let msg = MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: value,
            target_system: 1,
            target_component: 1,
            param_id: id.into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        });
        let mut out = Vec::new();
        let header = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        };
        wire::encode(header, &msg, &mut out);
        self.params_heard.clear();
        let until = Instant::now() + Duration::from_secs(20);
        while !self
            .params_heard
            .iter()
            .any(|(n, v)| n == name && *v == value)
        {
            if Instant::now() > until {
                bail!("the vehicle did not take {name} = {value} within 20 s");
            }
            self.ground.send_to(&out, to)?;
            self.pump(Duration::from_millis(200));
        }
        Ok(())
    }

    /// Wait until flightd has a plan to fly (its "ready" text), at most `timeout`.
    pub fn wait_ready(&mut self, timeout: Duration) -> Result<()> {
        let until = Instant::now() + timeout;
        while Instant::now() < until {
            self.pump(Duration::from_millis(100));
            if self.texts.iter().any(|t| t.contains("ready")) && self.flightd.is_some() {
                return Ok(());
            }
        }
        bail!(
            "flightd had no plan ready within {timeout:?} (log: {})",
            self.dir.join("flightd.log").display()
        )
    }

    /// One flight: a fresh simulator, MISSION_START (again until accepted), `during` called
    /// about every 20 ms of the race with the seconds since the start, and the outcome once
    /// the simulator has stopped (disarmed or crashed) and flightd has said how it ended.
    pub fn fly(&mut self, during: &mut dyn FnMut(&mut Session, f64)) -> Result<FlightOutcome> {
        self.flights += 1;
        let n = self.flights;
        let sim_json = self.dir.join(format!("sim-{n}.json"));
        let mut sim = Command::new(sibling("sim")?);
        sim.arg("--vehicle")
            .arg("configs/vehicles/rpg.toml")
            .arg("--track")
            .arg("configs/tracks/split_s.toml")
            .args(["--mavlink", &format!("udpin:127.0.0.1:{}", self.sim_port)])
            .args(["--until-disarmed", "--json", "--exit-with-parent"])
            .env("RUST_LOG", "warn")
            .stdout(std::fs::File::create(&sim_json)?)
            .stderr(std::fs::File::create(
                self.dir.join(format!("sim-{n}.log")),
            )?);
        if self.lockstep {
            sim.arg("--lockstep");
        }
        let mut sim = Guard(Some(sim.spawn().context("cannot start sim")?));
        self.texts.clear();
        self.vehicle_armed = None;
        for (name, value) in self.vehicle_params.clone() {
            self.set_vehicle_param(&name, value)?;
        }
        // MISSION_START from the ground: a controller that arms, takes off and races.
        let until = Instant::now() + Duration::from_secs(60);
        let accepted = "ack MAV_CMD_MISSION_START MAV_RESULT_ACCEPTED";
        while !self.texts.iter().any(|t| t == accepted) {
            if Instant::now() > until {
                bail!("flight {n}: MISSION_START never accepted: {:?}", self.texts);
            }
            self.command(MavCmd::MAV_CMD_MISSION_START, [0.0, 0.0])?;
            self.pump(Duration::from_millis(500));
        }
        let started = Instant::now();
        let (mut frames, mut beats) = (0, 0);
        fn ended(texts: &[String]) -> Option<&String> {
            texts.iter().rev().find(|t| {
                t.starts_with("flight finished")
                    || t.starts_with("controller stopped")
                    || t.starts_with("disarmed on the ground")
                    || t.starts_with("not armed")
            })
        }
        let until = Instant::now() + Duration::from_secs(180);
        let sim_done = |sim: &mut Guard| {
            sim.0
                .as_mut()
                .is_some_and(|c| matches!(c.try_wait(), Ok(Some(_))))
        };
        // Over once the simulator has stopped and the flight's controller has exited (a
        // ground station that was away may have missed flightd's word on it).
        // A controller stopped before it armed leaves the vehicle disarmed on the ground and
        // the simulator waiting for a flight: that is over too.
        let controller_running = |s: &Session| s.children().iter().any(|(_, n)| n == "controller");
        let mut controller_gone: Option<Instant> = None;
        loop {
            if controller_running(self) {
                controller_gone = None;
            } else {
                let since = *controller_gone.get_or_insert_with(Instant::now);
                let on_ground = self.vehicle_armed == Some(false)
                    && since.elapsed() > Duration::from_millis(1500);
                if sim_done(&mut sim) || on_ground {
                    break;
                }
            }
            if Instant::now() > until {
                bail!(
                    "flight {n} did not end within 180 s (logs in {}): {:?}",
                    self.dir.display(),
                    self.texts
                );
            }
            let (f, b) = self.pump(Duration::from_millis(20));
            if !sim_done(&mut sim) {
                frames += f;
                beats += b;
            }
            during(self, started.elapsed().as_secs_f64());
        }
        let stopped_by_us = !sim_done(&mut sim);
        drop(sim);
        let race_s = started.elapsed().as_secs_f64();
        // flightd's word on how it ended follows the controller's exit.
        let until = Instant::now() + Duration::from_millis(500);
        while ended(&self.texts).is_none() && Instant::now() < until {
            self.pump(Duration::from_millis(20));
        }
        let text = std::fs::read_to_string(&sim_json).unwrap_or_default();
        let sim_report: serde_json::Value = match serde_json::from_str(text.trim()) {
            Ok(r) => r,
            // Stopped by us with the vehicle disarmed on the ground: no gates, no crash.
            Err(_) if stopped_by_us => serde_json::json!({"gates_passed": 0, "crashed": false}),
            Err(e) => bail!(
                "flight {n}: the simulator printed no report ({}): {e}",
                sim_json.display()
            ),
        };
        let summary = std::fs::read_to_string(self.dir.join(format!("summaries/flight-{n}.json")))
            .ok()
            .and_then(|t| serde_json::from_str(t.trim()).ok());
        let crashed = sim_report["crashed"].as_bool().unwrap_or(true);
        Ok(FlightOutcome {
            gates_passed: sim_report["gates_passed"].as_u64().unwrap_or(0),
            gates_total: sim_report["gates_total"].as_u64().unwrap_or(0),
            crashed,
            crash: sim_report["crash"].as_str().map(String::from),
            landed: !crashed,
            ended: ended(&self.texts).cloned(),
            summary,
            telemetry_frames: frames,
            heartbeats: beats,
            race_s,
        })
    }

    /// The ground station goes away: its socket closed (flightd's datagrams to its port
    /// find nobody) until [`Session::reopen_ground`].
    pub fn close_ground(&mut self) -> Result<()> {
        let port = self.ground.local_addr()?;
        self.ground_port = Some(port);
        // A placeholder on another port: nothing reaches it.
        self.ground = UdpSocket::bind("127.0.0.1:0")?;
        self.ground
            .set_read_timeout(Some(Duration::from_millis(20)))?;
        Ok(())
    }

    /// The ground station back on its port.
    pub fn reopen_ground(&mut self) -> Result<()> {
        let Some(port) = self.ground_port.take() else {
            return Ok(());
        };
        self.ground = UdpSocket::bind(port)
            .with_context(|| format!("the ground station cannot have its port {port} back"))?;
        self.ground
            .set_read_timeout(Some(Duration::from_millis(20)))?;
        Ok(())
    }

    /// Stop flightd as systemd does (SIGTERM, then SIGKILL after the grace period).
    /// Stop the daemon after run `run` (from 0) of a benchmark: a run whose flights were
    /// all `clean` leaves nothing behind, a failed one keeps its logs for the post-mortem
    /// and says where.
    pub fn finish_run(self, run: usize, clean: bool) -> Result<()> {
        let dir = self.dir.clone();
        self.stop()?;
        if clean {
            let _ = std::fs::remove_dir_all(dir);
        } else {
            eprintln!(
                "run {}: a flight failed; logs in {}",
                run + 1,
                dir.display()
            );
        }
        Ok(())
    }

    pub fn stop(mut self) -> Result<std::process::ExitStatus> {
        let mut daemon = self.daemon.0.take().context("flightd gone")?;
        flightd::children::request_stop(daemon.id());
        let until = Instant::now() + Duration::from_secs(15);
        loop {
            if let Some(status) = daemon.try_wait()? {
                return Ok(status);
            }
            if Instant::now() > until {
                let _ = daemon.kill();
                bail!("flightd did not stop within 15 s of SIGTERM");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The processes whose parent is flightd: (pid, name).
    pub fn children(&self) -> Vec<(u32, String)> {
        let Some(parent) = self.daemon_pid() else {
            return Vec::new();
        };
        children_of(parent)
    }

    /// The latest flightd log lines that contain `what`.
    pub fn log_lines(&self, what: &str) -> Vec<String> {
        std::fs::read_to_string(self.dir.join("flightd.log"))
            .unwrap_or_default()
            .lines()
            .filter(|l| l.contains(what))
            .map(String::from)
            .collect()
    }
}

/// (pid, name) of the processes whose parent is `parent`, from /proc.
pub fn children_of(parent: u32) -> Vec<(u32, String)> {
    let mut out = Vec::new();
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return out;
    };
    for e in entries.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        // pid (comm) state ppid ...: the name may hold spaces, so split after the last ')'.
        let (Some(open), Some(close)) = (stat.find('('), stat.rfind(')')) else {
            continue;
        };
        let ppid = stat[close + 1..]
            .split_whitespace()
            .nth(1)
            .and_then(|p| p.parse::<u32>().ok());
        if ppid == Some(parent) {
            out.push((pid, stat[open + 1..close].to_string()));
        }
    }
    out
}

/// A process's resident memory [kB] and open file descriptors, from /proc.
pub fn footprint(pid: u32) -> Option<(u64, u64)> {
    let rss = ipc::process::status_kb(&pid.to_string(), "VmRSS")?;
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count() as u64;
    Some((rss, fds))
}

/// iceoryx2's files now (shared memory and its folder), to compare before and after.
pub fn ipc_files() -> std::collections::BTreeSet<String> {
    let mut out = std::collections::BTreeSet::new();
    for dir in ["/dev/shm", "/tmp/iceoryx2"] {
        walk(std::path::Path::new(dir), &mut out);
    }
    out.retain(|p| p.contains("iox2") || p.starts_with("/tmp/iceoryx2"));
    out
}

fn walk(dir: &std::path::Path, out: &mut std::collections::BTreeSet<String>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let path = e.path();
        if path.is_dir() {
            walk(&path, out);
        } else {
            out.insert(path.display().to_string());
        }
    }
}
