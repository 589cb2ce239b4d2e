//! The simulator as a flight controller on the wire: physics + autopilot + the MAVLink
//! endpoint (commands, setpoints, TIMESYNC in; HEARTBEAT, ODOMETRY, HIGHRES_IMU, SYS_STATUS,
//! STATUSTEXT, COMMAND_ACK out). Byte buffers in and out, no sockets: the binary owns those.

use crate::fc::{FlightController, Mode};
use crate::physics::Physics;
use crate::settings::SimSettings;
use hal::messages::{self, ReportedState, SetpointError};
use hal::wire::{self, Frame, RxStats};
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
}

pub struct Sim {
    pub physics: Physics,
    pub fc: FlightController,
    pub settings: SimSettings,
    noise: Rng,
    sequence: u8,
    pub rx: RxStats,
    frames: Vec<Frame>,
    next_heartbeat: f64,
    next_state: f64,
    next_status: f64,
    statustext: Vec<String>,
    crash_reported: bool,
    gates_reported: usize,
    reported: ReportedState,
    log: Option<crate::flight_log::FlightLog>,
}

fn quaternion_noise(q: &Vector4<f64>, rot: &Vector3<f64>) -> Vector4<f64> {
    let half = rot * 0.5;
    let dq = Vector4::new(1.0, half.x, half.y, half.z);
    model::math::quat_mul(q, &dq).normalize()
}

impl Sim {
    /// A simulator whose vehicle sits on the ground below the track's start (or the origin).
    pub fn new(vehicle: &Vehicle, track: Option<&Track>, settings: SimSettings) -> Sim {
        let spawn = track
            .map(|t| t.start.position)
            .unwrap_or_else(Vector3::zeros);
        let physics = Physics::new(vehicle, track, spawn, &settings);
        let fc = FlightController::new(
            vehicle,
            settings.motor_time_constant,
            settings.offboard_timeout,
            settings.hold_before_land,
        );
        let noise = Rng::new(settings.seed);
        let mut sim = Sim {
            physics,
            fc,
            settings,
            noise,
            sequence: 0,
            rx: RxStats::default(),
            frames: Vec::new(),
            next_heartbeat: 0.0,
            next_state: 0.0,
            next_status: 0.0,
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
            log: None,
        };
        sim.sample_report();
        sim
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
    pub fn step(&mut self) {
        let now = self.physics.time();
        let cmd = self
            .fc
            .update(now, &self.physics.state(), self.physics.on_ground());
        self.physics.command_motors(&cmd);
        self.physics.step();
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
            let (name, t) = &self.physics.gates_passed()[self.gates_reported];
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

    pub fn reported_state(&self) -> ReportedState {
        self.reported
    }

    fn header(&mut self) -> MavHeader {
        self.sequence = self.sequence.wrapping_add(1);
        MavHeader {
            system_id: self.settings.system_id.into(),
            component_id: 1,
            sequence: self.sequence,
        }
    }

    fn push(&mut self, msg: &MavMessage, out: &mut Vec<Vec<u8>>) {
        let header = self.header();
        let mut bytes = Vec::with_capacity(64);
        wire::encode(header, msg, &mut bytes);
        out.push(bytes);
    }

    fn allowed(&self, sender: u32) -> bool {
        self.settings.allowed_system_ids.is_empty()
            || self
                .settings
                .allowed_system_ids
                .iter()
                .any(|id| u32::from(*id) == sender)
    }

    /// Take in one datagram (or stream chunk); replies are appended to `out`.
    pub fn receive(&mut self, bytes: &[u8], out: &mut Vec<Vec<u8>>) -> Received {
        let mut frames = std::mem::take(&mut self.frames);
        frames.clear();
        let before = self.rx;
        wire::decode(bytes, false, &mut self.rx, &mut frames);
        let mut got = Received::default();
        for f in &frames {
            self.handle(f, out, &mut got);
        }
        self.frames = frames;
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

    fn handle(&mut self, f: &Frame, out: &mut Vec<Vec<u8>>, got: &mut Received) {
        let ours = u32::from(self.settings.system_id);
        if !self.allowed(f.header.system_id) {
            self.rx.rejected += 1;
            return;
        }
        let now = self.physics.time();
        let state = self.physics.state();
        match &f.message {
            MavMessage::COMMAND_LONG(c) => {
                if c.target_system != 0 && u32::from(c.target_system) != ours {
                    self.rx.rejected += 1;
                    return;
                }
                got.commands += 1;
                let params = [
                    c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
                ];
                let result = if params.iter().any(|p| !p.is_finite()) {
                    self.rx.rejected += 1;
                    MavResult::MAV_RESULT_DENIED
                } else {
                    self.fc.command(
                        c.command,
                        params,
                        now,
                        &state,
                        self.physics.on_ground(),
                        self.physics.crash().is_some(),
                    )
                };
                let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                    command: c.command,
                    result,
                    progress: 0,
                    result_param2: 0,
                    target_system: f.header.system_id as u8,
                    target_component: f.header.component_id,
                });
                self.push(&ack, out);
                self.push_heartbeat(out);
            }
            // Deprecated in common.xml but still what pymavlink's set_mode() sends.
            #[allow(deprecated)]
            MavMessage::SET_MODE(m) => {
                if u32::from(m.target_system) != ours {
                    self.rx.rejected += 1;
                    return;
                }
                let (main, sub) = messages::px4::decode(m.custom_mode);
                self.fc.set_mode(main, sub, now, &state);
            }
            MavMessage::TIMESYNC(t) => {
                if t.tc1 == 0 {
                    let reply = MavMessage::TIMESYNC(TIMESYNC_DATA {
                        tc1: (now * 1e9) as i64,
                        ts1: t.ts1,
                        target_system: f.header.system_id as u8,
                        target_component: f.header.component_id,
                    });
                    self.push(&reply, out);
                }
            }
            msg => match messages::parse_setpoint(msg) {
                Ok(Some(sp)) => {
                    if let Some(target) = msg.target_system_id()
                        && target != 0
                        && u32::from(target) != ours
                    {
                        self.rx.rejected += 1;
                        return;
                    }
                    got.setpoints += 1;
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
            },
        }
    }

    fn push_heartbeat(&mut self, out: &mut Vec<Vec<u8>>) {
        let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED;
        if self.fc.armed() {
            base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        if self.fc.mode() == Mode::Offboard {
            base |= MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED;
        }
        let status = if self.physics.crash().is_some() {
            MavState::MAV_STATE_CRITICAL
        } else if self.fc.armed() {
            MavState::MAV_STATE_ACTIVE
        } else {
            MavState::MAV_STATE_STANDBY
        };
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: self.fc.mode().px4_custom_mode(),
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: base,
            system_status: status,
            mavlink_version: 3,
        });
        self.push(&hb, out);
    }

    fn push_state(&mut self, out: &mut Vec<Vec<u8>>) {
        let r = self.reported;
        self.push(&messages::odometry(&r), out);
        let imu = messages::highres_imu(r.time, &self.physics.specific_force(), &r.w);
        self.push(&imu, out);
    }

    /// Messages due at the current simulated time; `force_state` sends the state now (lockstep).
    pub fn telemetry(&mut self, out: &mut Vec<Vec<u8>>, force_state: bool) {
        let now = self.physics.time();
        if now >= self.next_heartbeat {
            self.next_heartbeat = now + 1.0;
            self.push_heartbeat(out);
        }
        if force_state || now >= self.next_state {
            self.next_state = now + 1.0 / self.settings.state_hz;
            self.push_state(out);
        }
        if now >= self.next_status {
            self.next_status = now + 0.5;
            let sensors = MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_GYRO
                | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_ACCEL
                | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION;
            let status = MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                onboard_control_sensors_present: sensors,
                onboard_control_sensors_enabled: sensors,
                onboard_control_sensors_health: sensors,
                load: 0,
                voltage_battery: 16_800,
                current_battery: -1,
                drop_rate_comm: 0,
                errors_comm: self.rx.errors().min(u64::from(u16::MAX)) as u16,
                battery_remaining: -1,
                ..Default::default()
            });
            self.push(&status, out);
        }
        if !self.statustext.is_empty() {
            // Mode and arming changes show at once, not at the next 1 Hz heartbeat.
            self.push_heartbeat(out);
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
            self.push(&msg, out);
        }
    }

    /// Heartbeat and state right now (lockstep clients connecting while time stands still).
    pub fn announce(&mut self, out: &mut Vec<Vec<u8>>) {
        self.push_heartbeat(out);
        self.push_state(out);
    }
}
