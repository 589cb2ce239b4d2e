//! `[flightd]` files: what the daemon flies and how it talks to the vehicle and the ground.

use super::span::KeyPath;
use super::{ConfigError, Source, Validator, load_camera, load_track, load_vehicle, resolve};
use crate::spec::{CommandKind, Mode, Objectives, SpecError, Stage, StateSourceKind};
use crate::{Camera, Track, Vehicle};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    flightd: Section,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct Section {
    /// The vehicle file, relative to this file; loaded and checked too (required).
    vehicle: String,
    /// The camera file, relative to this file (required).
    camera: String,
    /// The track file, relative to this file (required).
    track: String,
    /// `towp` (waypoint passing) or `togt` (gate traversing) (default `togt`).
    #[serde(default = "default_mode")]
    mode: String,
    /// The objectives the planner worker plans a flight for, always with stage 3: `none`,
    /// `la`, `fov`, `pum`, `fov-pum`, `la-fov`, `la-pum`, `la-fov-pum`; the shipped file
    /// plans `pum` (default `none`).
    #[serde(default = "default_perception")]
    perception: String,
    /// A time-only flight plan's planner: `full` (stage 3 on the full model; stage 2, with a
    /// warning in the worker's log, when it does not converge to a verified, faster plan in
    /// time) or `poly` (stages 1–2); a replan in flight of a `full` plan is warm stage 3
    /// (`[flightd.planner] replan_time_limit_s`), of a perception plan stage 2; a stage-3
    /// plan leaves the controller only the margin (results.md, *Plan stage of a flight*)
    /// (default `full`).
    #[serde(default = "default_stage")]
    stage: String,
    #[serde(default)]
    planner: PlannerSettings,
    #[serde(default)]
    controller: ControllerSettings,
    #[serde(default)]
    link: LinkSettings,
    #[serde(default)]
    ground_station: GroundStationSettings,
    #[serde(default)]
    supervisor: SupervisorSettings,
}

pub(super) fn default_mode() -> String {
    "togt".into()
}

pub(super) fn default_perception() -> String {
    "none".into()
}

pub(super) fn default_stage() -> String {
    "full".into()
}

/// The planner worker's budgets, `[flightd.planner]`.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerSettings {
    /// Stage 3's wall-clock budget in a time-only plan, 0.1–600 s: past it the verified
    /// stage-2 plan is flown, and the worker's log names the status `time_limit`; the planner's own default, for `flightd plan` and the
    /// benchmarks, is 8 s (default 30).
    pub stage3_time_limit_s: f64,
    /// ... in a perception plan, 0.1–600 s (default 60).
    pub perception_time_limit_s: f64,
    /// A replan in flight of a time-only stage-3 plan is solved on the full model, warm from
    /// the flown plan's solution, within this budget, 0.05–10 s; past it, or when it fails a
    /// check, the stage-2 replan planned beside it is flown. Keep it below
    /// `[flightd.supervisor] replan_switch_ahead_s`. A replan whose switch lies further
    /// ahead (asked for in the take-off: the race's start) may take all but 0.5 s of the
    /// time until it, up to `stage3_time_limit_s` (default 1).
    pub replan_time_limit_s: f64,
    /// The worker's niceness, 0–19: below the daemon and the simulator when the CPUs are
    /// contended (the controller runs SCHED_FIFO, above them all) (default 10).
    pub nice: i32,
    /// The CPUs the worker (and its planning threads) may run on, e.g. `[0, 1, 2]` to keep
    /// the controller's core free on a companion computer; empty: any (default `[]`).
    pub cpus: Vec<usize>,
}

impl Default for PlannerSettings {
    fn default() -> Self {
        PlannerSettings {
            stage3_time_limit_s: crate::spec::DEFAULT_FLIGHT_STAGE3_TIME_LIMIT_S,
            perception_time_limit_s: crate::spec::DEFAULT_PERCEPTION_TIME_LIMIT_S,
            replan_time_limit_s: crate::spec::DEFAULT_REPLAN_TIME_LIMIT_S,
            nice: 10,
            cpus: Vec::new(),
        }
    }
}

/// Controller loop settings, `[flightd.controller]`.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerSettings {
    /// Control rate, 10–1000 Hz (default 100).
    pub rate_hz: f64,
    /// Request SCHED_FIFO and mlockall; a warning, not an error, when not permitted
    /// (default true).
    pub realtime: bool,
    /// SCHED_FIFO priority 1–99 (default 80).
    pub priority: u8,
    /// The CPUs the controller may run on, e.g. `[3]` for a core of its own on a companion
    /// computer (with the worker's `cpus` kept off it); empty: any (default `[]`).
    pub cpus: Vec<usize>,
    /// Command sent to the flight controller: `rates` (body rates + collective thrust, for a
    /// current PX4) or `rotor_thrusts` (per motor, for flight controllers that accept it)
    /// (default `rates`).
    pub command: CommandKind,
    /// What the controller flies on: `odometry` (the flight controller's estimate) or
    /// `vision` (the onboard visual-inertial estimate from HIGHRES_IMU and the gate
    /// detector's frames) (default `odometry`).
    pub state_source: StateSourceKind,
    /// The MPCTC weights, `[flightd.controller.weights]`.
    pub weights: TrackingWeights,
    /// When the vision estimate degrades and when it is lost,
    /// `[flightd.controller.vision]`.
    pub vision: VisionHealth,
}

/// The vision estimate's health limits, `[flightd.controller.vision]`: a degraded estimate
/// is flown and reported; a lost one ends the race, and the flight controller lands.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct VisionHealth {
    /// Position σ above which the estimate is degraded [m] (default 0.15).
    pub degraded_sigma_m: f64,
    /// Time without a camera fix after which it is degraded [s] (default 1).
    pub degraded_blind_s: f64,
    /// Position σ above which it is lost [m] (default 0.35).
    pub lost_sigma_m: f64,
}

impl Default for VisionHealth {
    fn default() -> Self {
        VisionHealth {
            degraded_sigma_m: 0.15,
            degraded_blind_s: 1.0,
            lost_sigma_m: 0.35,
        }
    }
}

/// The MPCTC's cost weights (paper eq. 60) and its clock pull,
/// `[flightd.controller.weights]`; the controller's defaults are these
/// (`controller::mpctc::MpctcSettings`).
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackingWeights {
    /// Q_l, progress along the reference tangent (default 300).
    pub q_lag: f64,
    /// Q_c, contouring across it; the standard MPC weighs its whole position error with
    /// this (default 800).
    pub q_contour: f64,
    /// Q_q on the quaternion (default 200).
    pub q_attitude: f64,
    /// Q_v on the velocity (default 1).
    pub q_velocity: f64,
    /// Q_ω on the body rates (default 1).
    pub q_rate: f64,
    /// Q_f on the rotor thrusts (default 1).
    pub q_thrust: f64,
    /// Q_u on the rotor thrust rates (default 0.01).
    pub q_input: f64,
    /// Lag behind (or lead on) the clock, 0–1 s, up to which the progress target moves
    /// along the path to win it back; 0 is the paper's pure MPCTC, which keeps a delay
    /// (default 0.1).
    pub catch_up_s: f64,
}

impl TrackingWeights {
    /// Every weight lies within this range: the defaults span 1e-2 to 800, and far beyond
    /// the range the QP's Riccati recursion loses the small terms (a q_contour of 1e9 flies
    /// into the ground).
    pub const RANGE: (f64, f64) = (1e-6, 1e6);
}

impl Default for TrackingWeights {
    fn default() -> Self {
        TrackingWeights {
            q_lag: 300.0,
            q_contour: 800.0,
            q_attitude: 200.0,
            q_velocity: 1.0,
            q_rate: 1.0,
            q_thrust: 1.0,
            q_input: 1e-2,
            catch_up_s: 0.1,
        }
    }
}

impl Default for ControllerSettings {
    fn default() -> Self {
        ControllerSettings {
            rate_hz: 100.0,
            realtime: true,
            priority: 80,
            cpus: Vec::new(),
            command: CommandKind::Rates,
            state_source: StateSourceKind::Odometry,
            weights: TrackingWeights::default(),
            vision: VisionHealth::default(),
        }
    }
}

/// The MAVLink link to the flight controller (or to `sim`), `[flightd.link]`.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkSettings {
    /// Address in the mavlink crate's syntax: `udpin`, `udpout`, `tcpin`, `tcpout`,
    /// `serial:DEVICE:BAUD` (docs/px4.md); the default is where PX4 SITL's offboard-API link
    /// sends, as to MAVSDK (default `udpin:0.0.0.0:14540`).
    pub address: String,
    /// The controller's MAVLink system id: a companion uses the vehicle's (default 1).
    pub system_id: u8,
    /// The controller's component id, MAV_COMP_ID_ONBOARD_COMPUTER2; flightd itself is 191
    /// (default 192).
    pub component_id: u8,
    /// The flight controller's system id (default 1).
    pub target_system_id: u8,
    /// Link considered lost after this long without a message [s] (default 0.5).
    pub timeout_s: f64,
}

impl Default for LinkSettings {
    fn default() -> Self {
        LinkSettings {
            address: "udpin:0.0.0.0:14540".into(),
            system_id: 1,
            component_id: 192,
            target_system_id: 1,
            timeout_s: 0.5,
        }
    }
}

/// The ground-station link (QGroundControl, MAVProxy), `[flightd.ground_station]`.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct GroundStationSettings {
    /// Where a ground station listens: the one link it needs, flightd routes the vehicle's
    /// (default `udpout:127.0.0.1:14550`).
    pub address: String,
    /// flightd's own component id, MAV_COMP_ID_ONBOARD_COMPUTER: the one a ground station
    /// sends ARM, MISSION_START, LAND and USER_1 to (default 191).
    pub component_id: u8,
    /// System ids whose commands are accepted and whose frames the router passes on to
    /// the flight controller, QGroundControl's and MAVProxy's (default [255]).
    pub allowed_system_ids: Vec<u8>,
    /// MAVLink 2 signing secret as 64 hex characters, in a config file readable by its
    /// owner alone (mode 600; prefer `signing_key_file`); empty disables signing (default "").
    pub signing_key_hex: String,
    /// A file holding the signing secret (64 hex characters), relative to this file; it must
    /// be readable by its owner alone (mode 600, or 400); empty: none (default "").
    pub signing_key_file: String,
    /// Telemetry rate, 0.1–100 Hz: flightd's, and the flight controller's fast streams
    /// routed to the ground station (default 10).
    pub telemetry_hz: f64,
    /// At most this many of the ground station's frames a second, 10–100000, go on to the
    /// flight controller (commands for flightd do not count); the rest of a flood is
    /// dropped, counted and logged once a second (default 500).
    pub max_frames_per_s: f64,
}

impl Default for GroundStationSettings {
    fn default() -> Self {
        GroundStationSettings {
            address: "udpout:127.0.0.1:14550".into(),
            component_id: 191,
            allowed_system_ids: vec![255],
            signing_key_hex: String::new(),
            signing_key_file: String::new(),
            telemetry_hz: 10.0,
            max_frames_per_s: 500.0,
        }
    }
}

/// Child-process supervision and replanning in flight, `[flightd.supervisor]`.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorSettings {
    /// A child is restarted when its heartbeat is older than this [s] (default 1).
    pub heartbeat_timeout_s: f64,
    /// First restart delay, doubled on each consecutive failure [s] (default 0.2).
    pub restart_backoff_initial_s: f64,
    /// Longest restart delay [s] (default 5).
    pub restart_backoff_max_s: f64,
    /// Replan automatically when the tracking error stays above this bound [m] ...
    /// (default 0.5).
    pub replan_error_bound_m: f64,
    /// ... for this long [s] (default 0.3).
    pub replan_error_duration_s: f64,
    /// A replanned trajectory takes over this far ahead [s]; a replan that reaches the
    /// controller more than 50 ms past it is refused. A full-model replan takes at most
    /// `[flightd.planner] replan_time_limit_s`; a stage-2 replan of a stage-3 plan took up to
    /// 0.85 s here, and with 0.5 s the real-time replan test failed (default 1.2).
    pub replan_switch_ahead_s: f64,
    /// Replan the rest of the race for the measured mass once the controller's estimate
    /// exceeds the configured mass by more than this fraction: three quarters of the
    /// default plan margin; under load the estimate of a well-modelled vehicle has been seen
    /// 4% high at the race's start (results.md, *Replanning for the measured mass*) ...
    /// (default 0.06).
    pub replan_mass_error: f64,
    /// ... for this long of the race [s] (default 0.5).
    pub replan_mass_duration_s: f64,
}

impl Default for SupervisorSettings {
    fn default() -> Self {
        SupervisorSettings {
            heartbeat_timeout_s: 1.0,
            restart_backoff_initial_s: 0.2,
            restart_backoff_max_s: 5.0,
            replan_error_bound_m: 0.5,
            replan_error_duration_s: 0.3,
            replan_switch_ahead_s: 1.2,
            replan_mass_error: 0.06,
            replan_mass_duration_s: 0.5,
        }
    }
}

/// A validated daemon configuration with the files it refers to loaded.
#[derive(Clone, Debug)]
pub struct DaemonConfig {
    pub vehicle_path: PathBuf,
    pub camera_path: PathBuf,
    pub track_path: PathBuf,
    pub vehicle: Vehicle,
    pub camera: Camera,
    pub track: Track,
    /// `[flightd] mode` (default `togt`).
    pub mode: Mode,
    /// `[flightd] perception` (default `none`).
    pub perception: Objectives,
    /// `[flightd] stage` (default `full`).
    pub stage: Stage,
    pub planner: PlannerSettings,
    pub controller: ControllerSettings,
    pub link: LinkSettings,
    pub ground_station: GroundStationSettings,
    pub supervisor: SupervisorSettings,
}

/// Check an address in the mavlink crate's connection syntax (and ours for `udpin` with a
/// default remote: `udpin:HOST:PORT,REMOTE_HOST:REMOTE_PORT`).
pub fn check_mavlink_address(addr: &str) -> Result<(), String> {
    if let Some((local, remote)) = addr.split_once(',') {
        if !local.starts_with("udpin:") {
            return Err(format!(
                "`{addr}`: only udpin takes a default remote (udpin:HOST:PORT,HOST:PORT)"
            ));
        }
        check_mavlink_address(local)?;
        return check_mavlink_address(&format!("udpout:{remote}"));
    }
    let Some((scheme, rest)) = addr.split_once(':') else {
        return Err(format!(
            "`{addr}` is not a MAVLink address like udpin:0.0.0.0:14550 or serial:/dev/ttyACM0:921600"
        ));
    };
    let (host, port) = rest
        .rsplit_once(':')
        .ok_or_else(|| format!("`{addr}` lacks a port (or baud rate)"))?;
    if host.is_empty() {
        return Err(format!("`{addr}` lacks a host (or device)"));
    }
    match scheme {
        "udpin" | "udpout" | "tcpin" | "tcpout" => {
            port.parse::<u16>()
                .map_err(|_| format!("`{port}` is not a UDP/TCP port"))?;
        }
        "serial" => {
            port.parse::<u32>()
                .map_err(|_| format!("`{port}` is not a baud rate"))?;
        }
        other => {
            return Err(format!(
                "unknown transport `{other}`; expected udpin, udpout, tcpin, tcpout or serial"
            ));
        }
    }
    Ok(())
}

/// Group or other permission bits on a file holding a secret.
#[cfg(unix)]
fn shared_mode(path: &std::path::Path) -> std::io::Result<Option<u32>> {
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(path)?.permissions().mode() & 0o777;
    Ok((mode & 0o077 != 0).then_some(mode))
}

#[cfg(not(unix))]
fn shared_mode(_: &std::path::Path) -> std::io::Result<Option<u32>> {
    Ok(None)
}

/// The signing secret, inline or from `signing_key_file`: 64 hex characters, not all zero,
/// kept where only its owner can read it.
fn signing_key(
    v: &Validator,
    g: &KeyPath,
    gs: &GroundStationSettings,
) -> Result<String, ConfigError> {
    let (key, at) = match (
        gs.signing_key_hex.is_empty(),
        gs.signing_key_file.is_empty(),
    ) {
        (true, true) => return Ok(String::new()),
        (false, false) => {
            return Err(v.fail(
                &g.key("signing_key_file"),
                "give the signing key inline (signing_key_hex) or in a file, not both",
            ));
        }
        (false, true) => {
            // Inline: the config file itself is the secret's file.
            // (`name` is the path it was loaded from; a text parsed from memory has no dir.)
            if v.source.dir.is_some()
                && let Ok(Some(mode)) = shared_mode(std::path::Path::new(v.source.name))
            {
                return Err(v.fail(
                    &g.key("signing_key_hex"),
                    format!(
                        "the signing key is in a file others can read (mode {mode:03o}): \
                         chmod 600 it, or move the key to signing_key_file"
                    ),
                ));
            }
            (gs.signing_key_hex.clone(), g.key("signing_key_hex"))
        }
        (true, false) => {
            let at = g.key("signing_key_file");
            let path = super::resolve(v.source.dir, &gs.signing_key_file);
            match shared_mode(&path) {
                Err(e) => {
                    return Err(v.fail(&at, format!("cannot read {}: {e}", path.display())));
                }
                Ok(Some(mode)) => {
                    return Err(v.fail(
                        &at,
                        format!(
                            "{} can be read by others (mode {mode:03o}): chmod 600 it",
                            path.display()
                        ),
                    ));
                }
                Ok(None) => {}
            }
            let text = std::fs::read_to_string(&path)
                .map_err(|e| v.fail(&at, format!("cannot read {}: {e}", path.display())))?;
            (text.trim().to_string(), at)
        }
    };
    if key.len() != 64 || !key.chars().all(|ch| ch.is_ascii_hexdigit()) {
        return Err(v.fail(
            &at,
            "must be empty or 64 hexadecimal characters (a 32-byte secret)",
        ));
    }
    if key.chars().all(|ch| ch == '0') {
        return Err(v.fail(&at, "an all-zero signing key is no secret"));
    }
    Ok(key)
}

pub(crate) fn parse(source: &Source) -> Result<DaemonConfig, ConfigError> {
    let file: File = source.deserialize()?;
    let s = file.flightd;
    let v = Validator { source };
    let root = KeyPath::default().key("flightd");
    let mode: Mode = s
        .mode
        .parse()
        .map_err(|e: SpecError| v.fail(&root.key("mode"), e.to_string()))?;
    let perception: Objectives = s
        .perception
        .parse()
        .map_err(|e: SpecError| v.fail(&root.key("perception"), e.to_string()))?;
    let stage: Stage = s
        .stage
        .parse()
        .map_err(|e: SpecError| v.fail(&root.key("stage"), e.to_string()))?;
    let p = root.key("planner");
    v.in_range(
        &p.key("stage3_time_limit_s"),
        s.planner.stage3_time_limit_s,
        0.1,
        600.0,
    )?;
    v.in_range(
        &p.key("perception_time_limit_s"),
        s.planner.perception_time_limit_s,
        0.1,
        600.0,
    )?;
    v.in_range(
        &p.key("replan_time_limit_s"),
        s.planner.replan_time_limit_s,
        0.05,
        10.0,
    )?;
    if !(0..=19).contains(&s.planner.nice) {
        return Err(v.fail(
            &p.key("nice"),
            format!("must be between 0 and 19, got {}", s.planner.nice),
        ));
    }
    v.cpu_list(&p.key("cpus"), &s.planner.cpus)?;
    let c = root.key("controller");
    v.in_range(&c.key("rate_hz"), s.controller.rate_hz, 10.0, 1000.0)?;
    v.cpu_list(&c.key("cpus"), &s.controller.cpus)?;
    if !(1..=99).contains(&s.controller.priority) {
        return Err(v.fail(
            &c.key("priority"),
            format!("must be between 1 and 99, got {}", s.controller.priority),
        ));
    }
    let vk = c.key("vision");
    let vision = &s.controller.vision;
    v.in_range(
        &vk.key("degraded_sigma_m"),
        vision.degraded_sigma_m,
        0.01,
        10.0,
    )?;
    v.in_range(
        &vk.key("degraded_blind_s"),
        vision.degraded_blind_s,
        0.05,
        60.0,
    )?;
    v.in_range(
        &vk.key("lost_sigma_m"),
        vision.lost_sigma_m,
        vision.degraded_sigma_m,
        10.0,
    )?;
    let w = c.key("weights");
    let weights = &s.controller.weights;
    for (name, val) in [
        ("q_lag", weights.q_lag),
        ("q_contour", weights.q_contour),
        ("q_attitude", weights.q_attitude),
        ("q_velocity", weights.q_velocity),
        ("q_rate", weights.q_rate),
        ("q_thrust", weights.q_thrust),
        ("q_input", weights.q_input),
    ] {
        let (lo, hi) = TrackingWeights::RANGE;
        v.plausible(&w.key(name), val, lo, hi, "")?;
    }
    v.in_range(&w.key("catch_up_s"), weights.catch_up_s, 0.0, 1.0)?;
    let l = root.key("link");
    check_mavlink_address(&s.link.address).map_err(|m| v.fail(&l.key("address"), m))?;
    v.positive(&l.key("timeout_s"), s.link.timeout_s)?;
    let g = root.key("ground_station");
    check_mavlink_address(&s.ground_station.address).map_err(|m| v.fail(&g.key("address"), m))?;
    v.in_range(
        &g.key("telemetry_hz"),
        s.ground_station.telemetry_hz,
        0.1,
        100.0,
    )?;
    v.in_range(
        &g.key("max_frames_per_s"),
        s.ground_station.max_frames_per_s,
        10.0,
        100_000.0,
    )?;
    if s.ground_station.component_id == 0 || s.ground_station.component_id == s.link.component_id {
        return Err(v.fail(
            &g.key("component_id"),
            format!(
                "must be a component id of its own (not 0, not link.component_id {}): flightd routes acks by component",
                s.link.component_id
            ),
        ));
    }
    let mut s = s;
    s.ground_station.signing_key_hex = signing_key(&v, &g, &s.ground_station)?;
    for (table, key, id) in [
        (&l, "system_id", s.link.system_id),
        (&l, "target_system_id", s.link.target_system_id),
        (&l, "component_id", s.link.component_id),
    ] {
        if id == 0 {
            return Err(v.fail(
                &table.key(key),
                "must not be 0 (MAVLink's broadcast address, no one's id)",
            ));
        }
    }
    if let Some(i) = s
        .ground_station
        .allowed_system_ids
        .iter()
        .position(|&id| id == 0)
    {
        return Err(v.fail(
            &g.key("allowed_system_ids").index(i),
            "0 is MAVLink's broadcast address, no ground station's id",
        ));
    }
    let sup = root.key("supervisor");
    for (name, val) in [
        ("heartbeat_timeout_s", s.supervisor.heartbeat_timeout_s),
        (
            "restart_backoff_initial_s",
            s.supervisor.restart_backoff_initial_s,
        ),
        ("restart_backoff_max_s", s.supervisor.restart_backoff_max_s),
        ("replan_error_bound_m", s.supervisor.replan_error_bound_m),
        (
            "replan_error_duration_s",
            s.supervisor.replan_error_duration_s,
        ),
        ("replan_switch_ahead_s", s.supervisor.replan_switch_ahead_s),
        ("replan_mass_error", s.supervisor.replan_mass_error),
        (
            "replan_mass_duration_s",
            s.supervisor.replan_mass_duration_s,
        ),
    ] {
        v.positive(&sup.key(name), val)?;
    }
    if s.supervisor.restart_backoff_max_s < s.supervisor.restart_backoff_initial_s {
        return Err(v.fail(
            &sup.key("restart_backoff_max_s"),
            "must not be below restart_backoff_initial_s",
        ));
    }

    let vehicle_path = resolve(source.dir, &s.vehicle);
    let camera_path = resolve(source.dir, &s.camera);
    let track_path = resolve(source.dir, &s.track);
    let referenced = |key: &str, e: ConfigError| {
        v.fail(
            &root.key(key),
            format!("the referenced file is not valid: {e}"),
        )
    };
    let vehicle = load_vehicle(&vehicle_path).map_err(|e| referenced("vehicle", e))?;
    let camera = load_camera(&camera_path).map_err(|e| referenced("camera", e))?;
    let track = load_track(&track_path).map_err(|e| referenced("track", e))?;
    Ok(DaemonConfig {
        vehicle_path,
        camera_path,
        track_path,
        vehicle,
        camera,
        track,
        mode,
        perception,
        stage,
        planner: s.planner,
        controller: s.controller,
        link: s.link,
        ground_station: s.ground_station,
        supervisor: s.supervisor,
    })
}
