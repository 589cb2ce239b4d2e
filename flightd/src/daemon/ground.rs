//! The ground-station link (QGroundControl, MAVProxy): MAVLink 2 over the configured
//! transport, as the companion computer's component (MAV_COMP_ID_ONBOARD_COMPUTER by
//! default). HEARTBEAT and SYS_STATUS at 1 Hz, ATTITUDE, LOCAL_POSITION_NED and
//! NAMED_VALUE_FLOAT (`contour_m`, `solve_ms`, and `pos_unc_m`, the position uncertainty
//! of eq. 48 where the vehicle is; with the vision estimate also `est_sig_m`, `est_blind`
//! and `est_health`) at the telemetry rate from the controller's status,
//! STATUSTEXT for events. Frames and quaternions leave our z-up world through
//! `hal::frames`, the one place that knows NED.

use hal::frames::flip_quaternion;
use hal::signing::{Signer, SigningKey, Verifier};
use hal::transport::Transport;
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
    /// COMMAND_LONG's param1 (ARM_DISARM: 1 arms, 0 disarms; USER_1: the margin).
    pub param1: f32,
    /// param2 (USER_1: the gate clearance).
    pub param2: f32,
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
    /// The `id` of the last chunked STATUSTEXT.
    text_id: u16,
}

impl GroundStation {
    /// Over `link` (flightd's endpoint of its router); with `signing`, what it sends is
    /// signed with that key and commands are obeyed only signed with it (and not replayed).
    pub fn with_transport(
        link: Box<dyn Transport>,
        system_id: u8,
        component_id: u8,
        signing: Option<(SigningKey, Verifier)>,
    ) -> anyhow::Result<Self> {
        let signing = signing.map(|(key, verifier)| {
            let floor = verifier.local_timestamp();
            (Signer::new(key, 0).with_floor(floor), verifier)
        });
        Ok(GroundStation {
            signing,
            unsigned_refused: 0,
            link,
            rx: wire::RxStats::default(),
            system_id,
            component_id,
            sequence: 0,
            buffer: Vec::with_capacity(300),
            send_errors: 0,
            text_id: 0,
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
        self.send(&hal::messages::local_position_ned(
            boot_ms,
            &Vector3::from(s.position),
            &Vector3::from(s.velocity),
        ));
        let estimate = super::estimate_health::values(s);
        let with_estimate = if s.estimate_health == super::estimate_health::NONE {
            0
        } else {
            estimate.len()
        };
        for (name, value) in [
            ("contour_m", s.contour_error_m),
            ("solve_ms", s.solve_ms),
            ("pos_unc_m", position_uncertainty_m),
        ]
        .into_iter()
        .chain(estimate.into_iter().take(with_estimate))
        .chain(super::link_health::values(s))
        {
            self.send(&MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
                time_boot_ms: boot_ms,
                value: value as f32,
                name: name.into(),
            }));
        }
    }

    /// Commands that arrived (COMMAND_LONG or COMMAND_INT for our component), non-blocking.
    /// Commands from system ids not in `allowed` are answered MAV_RESULT_DENIED here and not
    /// returned (the router passes only a few a second of them). Bad frames are counted by the decoder and
    /// dropped.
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
                // COMMAND_INT carries the same commands (its x, y, z are not used by ours).
                let c = match &f.message {
                    MavMessage::COMMAND_LONG(c) => (
                        c.target_system,
                        c.target_component,
                        c.command,
                        c.param1,
                        c.param2,
                    ),
                    MavMessage::COMMAND_INT(c) => (
                        c.target_system,
                        c.target_component,
                        c.command,
                        c.param1,
                        c.param2,
                    ),
                    _ => continue,
                };
                let (target_system, target_component, command, param1, param2) = c;
                if let Some((_, verifier)) = &mut self.signing
                    && let Err(e) = verifier.verify(&f, &buf[..n])
                {
                    self.unsigned_refused += 1;
                    tracing::warn!(system_id = f.header.system_id, "command refused: {e}");
                    continue;
                }
                // Ours: our system (or all), our component (or all). A command for the
                // flight controller (component 1) is the router's to deliver, not ours.
                if (target_system != 0 && target_system != self.system_id)
                    || (target_component != 0 && target_component != self.component_id)
                {
                    continue;
                }
                let from = (f.header.system_id as u8, f.header.component_id);
                if !allowed.contains(&from.0) {
                    tracing::warn!(system_id = from.0, command = ?command, "command from an unlisted system id refused");
                    self.ack(from, command, MavResult::MAV_RESULT_DENIED);
                    continue;
                }
                out.push(GroundCommand {
                    from,
                    command,
                    param1,
                    param2,
                });
            }
        }
        out
    }

    pub fn ack(&mut self, to: (u8, u8), command: MavCmd, result: MavResult) {
        self.send(&hal::messages::command_ack(command, result, to));
    }

    /// STATUSTEXT; a text longer than the field's 50 bytes goes out in MAVLink 2 chunks of
    /// exactly 50 bytes (one non-zero `id`, `chunk_seq` from 0, the last chunk
    /// NUL-terminated), which QGroundControl and MAVProxy put back together byte-wise.
    pub fn text(&mut self, severity: MavSeverity, text: &str) {
        let chunks = text_chunks(text);
        let id = if chunks.len() > 1 {
            self.text_id = self.text_id.wrapping_add(1).max(1);
            self.text_id
        } else {
            0
        };
        for (seq, chunk) in chunks.iter().enumerate() {
            self.send(&MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                severity,
                text: (*chunk).into(),
                id,
                chunk_seq: seq as u8,
            }));
        }
    }
}

/// STATUSTEXT's text field.
const TEXT_BYTES: usize = 50;

/// `text` cut into 50-byte pieces, NUL-padded (a multi-byte character may straddle two:
/// receivers join the bytes before decoding); a text that fills its last piece exactly gets
/// an empty one after it (the NUL that ends a chunked text).
fn text_chunks(text: &str) -> Vec<[u8; TEXT_BYTES]> {
    let bytes = text.as_bytes();
    let mut chunks: Vec<[u8; TEXT_BYTES]> = bytes
        .chunks(TEXT_BYTES)
        .map(|c| {
            let mut chunk = [0u8; TEXT_BYTES];
            chunk[..c.len()].copy_from_slice(c);
            chunk
        })
        .collect();
    if chunks.is_empty() || (chunks.len() > 1 && bytes.len().is_multiple_of(TEXT_BYTES)) {
        chunks.push([0u8; TEXT_BYTES]);
    }
    chunks
}

#[cfg(test)]
mod tests {
    use super::text_chunks;

    #[test]
    fn long_texts_are_cut_into_50_byte_chunks_that_join_back_into_the_text() {
        let joined = |chunks: &[[u8; 50]]| {
            let bytes: Vec<u8> = chunks.concat().into_iter().filter(|b| *b != 0).collect();
            String::from_utf8(bytes).unwrap()
        };
        assert_eq!(joined(&text_chunks("plan ready")), "plan ready");
        assert_eq!(text_chunks("plan ready").len(), 1);
        let exact = "x".repeat(50);
        assert_eq!(
            text_chunks(&exact).len(),
            1,
            "one full chunk needs no NUL after it"
        );
        let long = format!("{}{}", "é".repeat(30), "tail");
        let chunks = text_chunks(&long);
        assert_eq!(chunks.len(), 2);
        assert_eq!(joined(&chunks), long, "a character split over two chunks");
        let chunks = text_chunks(&"y".repeat(100));
        assert_eq!(
            chunks.len(),
            3,
            "a full last chunk is followed by an empty one"
        );
        assert_eq!(chunks[2], [0u8; 50]);
    }
}
