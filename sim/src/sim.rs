//! The simulator as a flight controller on the wire: physics + autopilot + its MAVLink
//! endpoint on one or more links, as PX4 SITL runs them (an offboard-API link and a
//! ground-station link). Byte buffers in and out, tagged with their link; no sockets: the
//! binary owns those. The command, parameter and mission protocols are in [`crate::protocol`],
//! the telemetry in [`crate::telemetry`], the per-link stream rates in [`crate::link`].

use crate::fc::FlightController;
use crate::link::{Link, LinkMode, id};
use crate::params::Params;
use crate::physics::Physics;
use crate::settings::SimSettings;
use crate::telemetry::{Geodetic, Snapshot};
use hal::messages::{self, ReportedState, SetpointError};
use hal::wire::{self, Frame, RxStats, UnknownCommand};
use mavlink::dialects::common::*;
use mavlink::{MavHeader, Message};
use model::Vehicle;
use model::rng::Rng;
use model::track::Track;
use nalgebra::{Vector3, Vector4};

/// What one batch of received bytes contained.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Received {
    pub setpoints: usize,
    pub commands: usize,
    /// Frames of any kind from whoever sent the last setpoint (a lockstep client holding
    /// the world still speaks: its heartbeat).
    pub from_setpoint_sender: usize,
}

/// One datagram (or stream chunk) to send, and the link it goes out on.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Outgoing {
    pub link: usize,
    pub bytes: Vec<u8>,
}

/// Flight time a full battery lasts in the simulator [s] (BATTERY_STATUS, SYS_STATUS).
const BATTERY_ENDURANCE_S: f64 = 900.0;

pub struct Sim {
    pub physics: Physics,
    pub fc: FlightController,
    pub settings: SimSettings,
    noise: Rng,
    pub rx: RxStats,
    frames: Vec<Frame>,
    unknown: Vec<UnknownCommand>,
    /// (system, component) of the last setpoint's sender (or of a command from the
    /// vehicle's own system): the lockstep client.
    setpoint_sender: Option<(u32, u8)>,
    links: Vec<Link>,
    due: Vec<u32>,
    statustext: Vec<String>,
    crash_reported: bool,
    gates_reported: usize,
    reported: ReportedState,
    origin: Geodetic,
    /// Armed time so far [s], which drains the battery.
    armed_time: f64,
    log: Option<crate::flight_log::FlightLog>,
    /// The accelerometer's errors, when they are simulated (else HIGHRES_IMU is the truth).
    imu: Option<crate::imu::Imu>,
    /// ∫ specific force dt (body frame) and the time since the last HIGHRES_IMU: what a
    /// delta-velocity IMU reports as the mean over its interval.
    imu_sum: (Vector3<f64>, f64),
    camera: Option<crate::camera::CameraSim>,
    /// Camera frames released and not yet taken by the host ([`Sim::take_detections`]).
    detections: Vec<ipc::detections::GateDetections>,
}

fn quaternion_noise(q: &Vector4<f64>, rot: &Vector3<f64>) -> Vector4<f64> {
    let half = rot * 0.5;
    let dq = Vector4::new(1.0, half.x, half.y, half.z);
    model::math::quat_mul(q, &dq).normalize()
}

impl Sim {
    /// A simulator whose vehicle sits on the ground below the track's start (or the origin),
    /// with one link in PX4's onboard mode (link 0; [`Sim::add_link`] adds more).
    pub fn new(vehicle: &Vehicle, track: Option<&Track>, settings: SimSettings) -> Sim {
        let spawn = track
            .map(|t| t.start.position)
            .unwrap_or_else(Vector3::zeros);
        let physics = Physics::new(vehicle, track, spawn, &settings);
        let params = Params::px4_defaults(
            settings.offboard_timeout,
            settings.disarm_preflight,
            settings.system_id,
        );
        let fc = FlightController::new(
            vehicle,
            settings.motor_time_constant,
            params,
            settings.hold_before_land,
            physics.state().p,
        );
        let noise = Rng::new(settings.seed);
        let origin = Geodetic {
            lat_deg: settings.origin[0],
            lon_deg: settings.origin[1],
            alt_m: settings.origin[2],
        };
        let mut sim = Sim {
            physics,
            fc,
            settings,
            noise,
            rx: RxStats::default(),
            frames: Vec::new(),
            unknown: Vec::new(),
            setpoint_sender: None,
            links: vec![Link::new(LinkMode::Onboard)],
            due: Vec::new(),
            statustext: Vec::new(),
            crash_reported: false,
            gates_reported: 0,
            reported: ReportedState {
                time: 0.0,
                p: Vector3::zeros(),
                q: Vector4::new(1.0, 0.0, 0.0, 0.0),
                v: Vector3::zeros(),
                w: Vector3::zeros(),
            },
            origin,
            armed_time: 0.0,
            log: None,
            imu: None,
            imu_sum: (Vector3::zeros(), 0.0),
            camera: None,
            // Room for a few frames: a lockstep flight's loop allocates nothing for them.
            detections: Vec::with_capacity(16),
        };
        sim.sample_report();
        sim
    }

    /// Add a link in `mode`; its index tags what it receives and what goes out on it.
    pub fn add_link(&mut self, mode: LinkMode) -> usize {
        self.links.push(Link::new(mode));
        self.links.len() - 1
    }

    pub fn link_count(&self) -> usize {
        self.links.len()
    }

    pub(crate) fn link_mut(&mut self, link: usize) -> &mut Link {
        &mut self.links[link]
    }

    pub fn time(&self) -> f64 {
        self.physics.time()
    }

    /// Keep a ground-truth flight log from now on, one row per `period` of simulated time.
    pub fn enable_log(&mut self, period: f64) {
        self.log = Some(crate::flight_log::FlightLog::new(period));
    }

    /// The flight log as CSV, if one is kept.
    pub fn log_csv(&self) -> Option<&str> {
        self.log.as_ref().map(|l| l.csv())
    }

    /// One physics step with the autopilot in the loop.
    /// Simulate the accelerometer's errors from now on (HIGHRES_IMU).
    pub fn set_imu(&mut self, imu: crate::imu::Imu) {
        self.imu = Some(imu);
    }

    /// Mount a camera with its gate detector; its frames wait in [`Sim::take_detections`].
    pub fn set_camera(&mut self, camera: crate::camera::CameraSim) {
        self.camera = Some(camera);
    }

    /// The camera frames released since the last call, oldest first.
    pub fn take_detections(&mut self, out: &mut Vec<ipc::detections::GateDetections>) {
        out.append(&mut self.detections);
    }

    pub fn step(&mut self) {
        let now = self.physics.time();
        let before = self.physics.state();
        let cmd = self.fc.update(now, &before, self.physics.on_ground());
        self.physics.command_motors(&cmd);
        self.physics.step();
        let after = self.physics.state();
        // The specific force over the step in the body frame at its middle attitude.
        let dt = self.physics.dt();
        let gravity = Vector3::new(0.0, 0.0, -self.physics.gravity());
        let mid = model::math::rotation(&(before.q + after.q).normalize());
        self.imu_sum.0 += mid.transpose() * (after.v - before.v - gravity * dt);
        self.imu_sum.1 += dt;
        if let Some(camera) = &mut self.camera {
            camera.step(
                self.physics.time(),
                &after.p,
                &after.q,
                &mut self.detections,
            );
        }
        if self.fc.armed() {
            self.armed_time += self.physics.dt();
        }
        if let Some(log) = &mut self.log {
            log.record(&self.physics, &self.fc);
        }
        for e in self.fc.take_events() {
            tracing::info!(time = now, "{e}");
            self.statustext.push(e);
        }
        if let Some(c) = self.physics.crash()
            && !self.crash_reported
        {
            self.crash_reported = true;
            tracing::warn!(time = now, "crash: {c}");
            self.statustext.push(format!("crash: {c}"));
        }
        while self.gates_reported < self.physics.gates_passed().len() {
            let Some((name, t)) = self.physics.gates_passed().nth(self.gates_reported) else {
                break;
            };
            tracing::info!(
                time = t,
                "gate {} passed ({}/{})",
                name,
                self.gates_reported + 1,
                self.physics.gates_total()
            );
            self.gates_reported += 1;
        }
    }

    /// Advance by `dt` (rounded to whole physics steps), then sample the reported state.
    pub fn advance(&mut self, dt: f64) {
        let n = (dt / self.physics.dt()).round().max(1.0) as usize;
        for _ in 0..n {
            self.step();
        }
        self.sample_report();
    }

    /// Draw the measurement noise once per report so a run does not depend on how often the
    /// state is read.
    pub fn sample_report(&mut self) {
        let s = self.physics.state();
        let st = &self.settings;
        self.reported = ReportedState {
            time: self.physics.time(),
            p: s.p + self.noise.gaussian3(st.position_noise),
            q: quaternion_noise(&s.q, &self.noise.gaussian3(st.attitude_noise)),
            v: s.v + self.noise.gaussian3(st.velocity_noise),
            w: s.w + self.noise.gaussian3(st.rate_noise),
        };
    }

    /// The accelerometer's reading over the time since the last one: the mean specific
    /// force, with this flight's errors when they are simulated.
    pub fn imu_reading(&mut self) -> Vector3<f64> {
        let (sum, t) = std::mem::replace(&mut self.imu_sum, (Vector3::zeros(), 0.0));
        let truth = if t > 0.0 {
            sum / t
        } else {
            self.physics.specific_force()
        };
        match &mut self.imu {
            Some(imu) => imu.corrupt(&truth),
            None => truth,
        }
    }

    pub fn reported_state(&self) -> ReportedState {
        self.reported
    }

    /// What the telemetry is built from now.
    pub fn snapshot(&self) -> Snapshot {
        Snapshot {
            state: self.reported,
            specific_force: self.physics.specific_force(),
            armed: self.fc.armed(),
            mode: self.fc.mode(),
            failsafe: self.fc.in_failsafe(),
            crashed: self.physics.crash().is_some(),
            on_ground: self.physics.on_ground(),
            home: self.fc.home(),
            origin: self.origin,
            rx_errors: self.rx.errors().min(u64::from(u16::MAX)) as u16,
            battery: (1.0 - self.armed_time / BATTERY_ENDURANCE_S).max(0.0),
        }
    }

    /// Encode `msg` as ours (system id, component 1) for `link`.
    pub(crate) fn push(&mut self, link: usize, msg: &MavMessage, out: &mut Vec<Outgoing>) {
        let header = MavHeader {
            system_id: self.settings.system_id.into(),
            component_id: 1,
            sequence: self.links[link].next_sequence(),
        };
        let mut bytes = Vec::with_capacity(64);
        wire::encode(header, msg, &mut bytes);
        out.push(Outgoing { link, bytes });
    }

    fn push_all(&mut self, msg: &MavMessage, out: &mut Vec<Outgoing>) {
        for link in 0..self.links.len() {
            self.push(link, msg, out);
        }
    }

    fn allowed(&self, sender: u32) -> bool {
        self.settings.allowed_system_ids.is_empty()
            || self
                .settings
                .allowed_system_ids
                .iter()
                .any(|id| u32::from(*id) == sender)
    }

    /// Take in one datagram (or stream chunk) on link 0; replies are appended to `out`.
    pub fn receive(&mut self, bytes: &[u8], out: &mut Vec<Outgoing>) -> Received {
        self.receive_on(0, bytes, out)
    }

    /// Whether a client has commanded us (a setpoint, or a command from a companion).
    pub fn has_client(&self) -> bool {
        self.setpoint_sender.is_some()
    }

    /// Take in one datagram (or stream chunk) that arrived on `link`. Replies go out on the
    /// same link; what is not for this flight controller alone is forwarded to the others
    /// (PX4's `-f`), so a ground station sees a companion computer's component.
    pub fn receive_on(&mut self, link: usize, bytes: &[u8], out: &mut Vec<Outgoing>) -> Received {
        let mut frames = std::mem::take(&mut self.frames);
        let mut unknown = std::mem::take(&mut self.unknown);
        frames.clear();
        unknown.clear();
        let before = self.rx;
        wire::decode_all(bytes, false, &mut self.rx, &mut frames, &mut unknown);
        let mut got = Received::default();
        for f in &frames {
            let raw = &bytes[f.span.0..f.span.0 + f.span.1];
            self.handle(link, f, raw, out, &mut got);
        }
        for u in &unknown {
            crate::protocol::unknown_command(self, link, u, out);
        }
        self.frames = frames;
        self.unknown = unknown;
        let errors = self.rx.errors() - before.errors();
        if errors > 0 {
            tracing::debug!(
                errors,
                total = self.rx.errors(),
                "refused bad MAVLink input"
            );
        }
        got
    }

    fn handle(
        &mut self,
        link: usize,
        f: &Frame,
        raw: &[u8],
        out: &mut Vec<Outgoing>,
        got: &mut Received,
    ) {
        let ours = u32::from(self.settings.system_id);
        if f.header.system_id == ours && f.header.component_id == 1 {
            // Our own frame come back (a loop in the network): never act on it.
            return;
        }
        if !self.allowed(f.header.system_id) {
            self.rx.rejected += 1;
            return;
        }
        let sender = (f.header.system_id, f.header.component_id);
        if self.setpoint_sender == Some(sender) {
            got.from_setpoint_sender += 1;
        }
        let target_system = f.message.target_system_id().map(u32::from);
        let target_component = f.message.target_component_id();
        // PX4 forwards everything except what is addressed to itself alone.
        let for_us_alone = target_system == Some(ours) && target_component == Some(1);
        if !for_us_alone && self.links.len() > 1 {
            for other in (0..self.links.len()).filter(|&l| l != link) {
                out.push(Outgoing {
                    link: other,
                    bytes: raw.to_vec(),
                });
            }
        }
        let for_us = |t: Option<u32>| t.is_none_or(|t| t == 0 || t == ours);
        if !for_us(target_system) || target_component.is_some_and(|c| c != 0 && c != 1) {
            return;
        }
        if crate::protocol::handle(self, link, f, out, got) {
            // A companion of ours commanding (arming) is the lockstep client as much as the
            // one that sends setpoints.
            if f.header.system_id == ours && matches!(f.message, MavMessage::COMMAND_LONG(_)) {
                self.setpoint_sender = Some(sender);
            }
            return;
        }
        match messages::parse_setpoint(&f.message) {
            Ok(Some(sp)) => {
                got.setpoints += 1;
                self.setpoint_sender = Some(sender);
                let now = self.physics.time();
                self.fc.on_setpoint(sp, now);
            }
            Ok(None) => {}
            Err(e) => {
                self.rx.rejected += 1;
                let why = match e {
                    SetpointError::NonFinite => "non-finite",
                    SetpointError::OutOfRange => "out of range",
                    SetpointError::Unsupported => "unsupported",
                };
                tracing::debug!(
                    "refused a {why} setpoint from system {}",
                    f.header.system_id
                );
            }
        }
    }

    /// Send `message` once on `link` (a request or a stream); false if we have no such
    /// message.
    pub(crate) fn send_message(
        &mut self,
        link: usize,
        message: u32,
        out: &mut Vec<Outgoing>,
    ) -> bool {
        match self.snapshot().message(message) {
            Some(msg) => {
                self.push(link, &msg, out);
                true
            }
            None => false,
        }
    }

    /// Messages due at the current simulated time on every link. `force_state` (lockstep:
    /// a setpoint was just flown) sends ODOMETRY and HIGHRES_IMU now on the links that stream
    /// them, and only then: one state per step.
    pub fn telemetry(&mut self, out: &mut Vec<Outgoing>, force_state: bool) {
        let now = self.physics.time();
        let mut snapshot = self.snapshot();
        let mut imu_read = false;
        let mut due = std::mem::take(&mut self.due);
        for link in 0..self.links.len() {
            due.clear();
            self.links[link].due(now, &mut due);
            if force_state {
                due.retain(|m| *m != id::ODOMETRY && *m != id::HIGHRES_IMU);
                // The IMU first: a lockstep client takes the state as the step's end.
                for m in [id::HIGHRES_IMU, id::ODOMETRY] {
                    if self.links[link].streams(m) {
                        due.push(m);
                    }
                }
            }
            for &m in &due {
                if m == id::HIGHRES_IMU && !imu_read {
                    imu_read = true;
                    snapshot.specific_force = self.imu_reading();
                }
                if let Some(msg) = snapshot.message(m) {
                    self.push(link, &msg, out);
                }
            }
        }
        self.due = due;
        if !self.statustext.is_empty() {
            // Mode and arming changes show at once, not at the next 1 Hz heartbeat.
            self.push_all(&snapshot.heartbeat(), out);
            self.push_all(&snapshot.extended_sys_state(), out);
        }
        for text in std::mem::take(&mut self.statustext) {
            let severity = if text.starts_with("crash") {
                MavSeverity::MAV_SEVERITY_CRITICAL
            } else {
                MavSeverity::MAV_SEVERITY_INFO
            };
            let msg = MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                severity,
                text: text.as_str().into(),
                id: 0,
                chunk_seq: 0,
            });
            self.push_all(&msg, out);
        }
    }

    /// Heartbeat and state right now on every link (lockstep clients connecting while time
    /// stands still).
    pub fn announce(&mut self, out: &mut Vec<Outgoing>) {
        let snapshot = self.snapshot();
        self.push_all(&snapshot.heartbeat(), out);
        for link in 0..self.links.len() {
            for m in [id::ODOMETRY, id::LOCAL_POSITION_NED] {
                if self.links[link].streams(m) {
                    self.send_message(link, m, out);
                }
            }
        }
    }

    /// The heartbeat now on `link` (after a command changed the mode or arming).
    pub(crate) fn push_heartbeat(&mut self, link: usize, out: &mut Vec<Outgoing>) {
        let hb = self.snapshot().heartbeat();
        self.push(link, &hb, out);
    }
}
