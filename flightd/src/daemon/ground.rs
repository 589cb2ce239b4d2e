//! The ground-station link (QGroundControl, MAVProxy): MAVLink 2 over the configured
//! transport, as the companion computer's component (MAV_COMP_ID_ONBOARD_COMPUTER by
//! default). HEARTBEAT and SYS_STATUS at 1 Hz, ATTITUDE, LOCAL_POSITION_NED and
//! NAMED_VALUE_FLOAT (`contour_m`, `solve_ms`, and `pos_unc_m`, the position uncertainty
//! of eq. 48 where the vehicle is) at the telemetry rate from the controller's status,
//! STATUSTEXT for events. Frames and quaternions leave our z-up world through
//! `hal::frames`, the one place that knows NED.

use hal::frames::{flip, flip_quaternion};
use hal::signing::{Signer, SigningKey, Verifier};
use hal::transport::{self, Transport};
use hal::wire;
use mavlink::MavHeader;
use mavlink::dialects::common::*;
use model::math::{rotation, rpy_from_rotation};
use nalgebra::{Vector3, Vector4};

/// A command from an allowed ground station.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroundCommand {
    pub from: (u8, u8),
    pub command: MavCmd,
    /// COMMAND_LONG's param1 (ARM_DISARM: 1 arms, 0 disarms).
    pub param1: f32,
}

pub struct GroundStation {
    link: Box<dyn Transport>,
    /// Bad frames from the ground station, counted (never acted on).
    pub rx: wire::RxStats,
    system_id: u8,
    component_id: u8,
    sequence: u8,
    buffer: Vec<u8>,
    send_errors: u64,
    /// MAVLink 2 signing, when a key is configured: everything sent is signed, and commands
    /// are accepted only signed with that key (and not replayed).
    signing: Option<(Signer, Verifier)>,
    /// Commands refused for a missing or bad signature.
    pub unsigned_refused: u64,
}

impl GroundStation {
    /// `signing_key_hex`: 64 hex characters, or empty for no signing.
    pub fn open(
        address: &str,
        system_id: u8,
        component_id: u8,
        signing_key_hex: &str,
    ) -> anyhow::Result<Self> {
        let signing = if signing_key_hex.trim().is_empty() {
            None
        } else {
            let key = SigningKey::from_hex(signing_key_hex)?;
            Some((Signer::new(key.clone(), 0), Verifier::new(key)))
        };
        Ok(GroundStation {
            signing,
            unsigned_refused: 0,
            link: transport::open(address)?,
            rx: wire::RxStats::default(),
            system_id,
            component_id,
            sequence: 0,
            buffer: Vec::with_capacity(300),
            send_errors: 0,
        })
    }

    fn send(&mut self, message: &MavMessage) {
        self.sequence = self.sequence.wrapping_add(1);
        let header = MavHeader {
            system_id: self.system_id.into(),
            component_id: self.component_id,
            sequence: self.sequence,
        };
        self.buffer.clear();
        wire::encode(header, message, &mut self.buffer);
        if let Some((signer, _)) = &mut self.signing {
            signer.sign(&mut self.buffer);
        }
        // A ground station that is not listening is not a fault of ours: count, warn once.
        if let Err(e) = self.link.send(&self.buffer) {
            if self.send_errors == 0 {
                tracing::warn!("ground station link: {e}");
            }
            self.send_errors += 1;
        }
    }

    pub fn heartbeat(&mut self, active: bool) {
        self.send(&MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: if active {
                MavState::MAV_STATE_ACTIVE
            } else {
                MavState::MAV_STATE_STANDBY
            },
            mavlink_version: 3,
        }));
    }

    /// Health: the planner worker as a sensor-like subsystem, load from the controller's
    /// tick time against its period.
    pub fn sys_status(&mut self, worker_healthy: bool, load_permille: u16) {
        let present = MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL;
        let health = if worker_healthy {
            present
        } else {
            MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
        };
        self.send(&MavMessage::SYS_STATUS(SYS_STATUS_DATA {
            onboard_control_sensors_present: present,
            onboard_control_sensors_enabled: present,
            onboard_control_sensors_health: health,
            load: load_permille,
            voltage_battery: u16::MAX,
            current_battery: -1,
            battery_remaining: -1,
            ..Default::default()
        }));
    }

    /// The controller's view of the vehicle.
    pub fn state(&mut self, s: &ipc::ControllerStatus, boot_ms: u32, position_uncertainty_m: f64) {
        let p = flip(&Vector3::from(s.position));
        let v = flip(&Vector3::from(s.velocity));
        let q = flip_quaternion(&Vector4::from(s.attitude));
        let rpy = rpy_from_rotation(&rotation(&q));
        let (roll, pitch, yaw) = (rpy.x, rpy.y, rpy.z);
        self.send(&MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: boot_ms,
            roll: roll as f32,
            pitch: pitch as f32,
            yaw: yaw as f32,
            ..Default::default()
        }));
        self.send(&MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms: boot_ms,
            x: p.x as f32,
            y: p.y as f32,
            z: p.z as f32,
            vx: v.x as f32,
            vy: v.y as f32,
            vz: v.z as f32,
        }));
        for (name, value) in [
            ("contour_m", s.contour_error_m),
            ("solve_ms", s.solve_ms),
            ("pos_unc_m", position_uncertainty_m),
        ] {
            self.send(&MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
                time_boot_ms: boot_ms,
                value: value as f32,
                name: name.into(),
            }));
        }
    }

    /// Commands that arrived (COMMAND_LONG for us), non-blocking. Commands from system ids
    /// not in `allowed` are answered MAV_RESULT_DENIED here and not returned; bad frames are
    /// counted by the decoder and dropped.
    pub fn poll_commands(&mut self, allowed: &[u8]) -> Vec<GroundCommand> {
        let mut buf = [0u8; 2048];
        let mut out = Vec::new();
        while let Ok(n) = self.link.recv(&mut buf, std::time::Duration::ZERO) {
            if n == 0 {
                break;
            }
            let mut frames = Vec::new();
            wire::decode(&buf[..n], false, &mut self.rx, &mut frames);
            for f in frames {
                let MavMessage::COMMAND_LONG(c) = &f.message else {
                    continue;
                };
                if let Some((_, verifier)) = &mut self.signing
                    && let Err(e) = verifier.verify(&f, &buf[..n])
                {
                    self.unsigned_refused += 1;
                    tracing::warn!(system_id = f.header.system_id, "command refused: {e}");
                    continue;
                }
                if c.target_system != 0 && c.target_system != self.system_id {
                    continue;
                }
                let from = (f.header.system_id as u8, f.header.component_id);
                if !allowed.contains(&from.0) {
                    tracing::warn!(system_id = from.0, command = ?c.command, "command from an unlisted system id refused");
                    self.ack(from, c.command, MavResult::MAV_RESULT_DENIED);
                    continue;
                }
                out.push(GroundCommand {
                    from,
                    command: c.command,
                    param1: c.param1,
                });
            }
        }
        out
    }

    pub fn ack(&mut self, to: (u8, u8), command: MavCmd, result: MavResult) {
        self.send(&MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command,
            result,
            progress: 0,
            result_param2: 0,
            target_system: to.0,
            target_component: to.1,
        }));
    }

    pub fn text(&mut self, severity: MavSeverity, text: &str) {
        self.send(&MavMessage::STATUSTEXT(STATUSTEXT_DATA {
            severity,
            text: text.into(),
            id: 0,
            chunk_seq: 0,
        }));
    }
}
