//! The MAVLink microservices of the simulated flight controller, answered as PX4 1.14's
//! `mavlink_receiver.cpp`, `mavlink_parameters.cpp` and `mavlink_mission.cpp` answer them:
//!
//! - Commands (COMMAND_LONG and COMMAND_INT alike): every command addressed to us gets a
//!   COMMAND_ACK on the link it came from, UNSUPPORTED for one we do not know (also for ids
//!   the dialect lacks). NaN in a parameter means "unset", as PX4 reads it. A command for
//!   every system (target 0) is refused with FAILED, as PX4 does, except the two capability
//!   requests.
//! - SET_MODE (the message) is acknowledged as DO_SET_MODE.
//! - REQUEST_MESSAGE, the capability and version requests, GET_HOME_POSITION,
//!   SET_MESSAGE_INTERVAL and GET_MESSAGE_INTERVAL, per link.
//! - Parameters: list, read by name or index, set (see [`crate::params`]).
//! - Missions: none is stored. A request for the list is answered with a count of 0, an
//!   empty upload or a clear is accepted, and any other upload is refused as unsupported.

use crate::link::{IntervalError, REQUESTABLE, id};
use crate::sim::{Outgoing, Received, Sim};
use hal::messages;
use hal::wire::{Frame, UnknownCommand};
use mavlink::dialects::common::*;

/// A command as both COMMAND_LONG and COMMAND_INT carry it.
struct CommandIn {
    command: MavCmd,
    params: [f32; 7],
    target_system: u8,
    /// COMMAND_INT's frame (COMMAND_LONG's positions are global, altitude AMSL).
    frame: MavFrame,
}

/// COMMAND_INT's x, y as params 5 and 6 (degrees × 1e7, INT32_MAX for "unset").
fn int_param(v: i32) -> f32 {
    if v == i32::MAX {
        f32::NAN
    } else {
        v as f32 * 1e-7
    }
}

/// Handle a frame for one of our microservices; false if it is none of theirs (a setpoint
/// or something we ignore).
pub fn handle(
    sim: &mut Sim,
    link: usize,
    f: &Frame,
    out: &mut Vec<Outgoing>,
    got: &mut Received,
) -> bool {
    let ours = sim.settings.system_id;
    let to = |sender: &Frame| (sender.header.system_id as u8, sender.header.component_id);
    match &f.message {
        MavMessage::COMMAND_LONG(c) => {
            got.commands += 1;
            let cmd = CommandIn {
                command: c.command,
                params: [
                    c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
                ],
                target_system: c.target_system,
                frame: MavFrame::MAV_FRAME_GLOBAL,
            };
            command(sim, link, &cmd, to(f), out);
        }
        MavMessage::COMMAND_INT(c) => {
            got.commands += 1;
            let cmd = CommandIn {
                command: c.command,
                params: [
                    c.param1,
                    c.param2,
                    c.param3,
                    c.param4,
                    int_param(c.x),
                    int_param(c.y),
                    c.z,
                ],
                target_system: c.target_system,
                frame: c.frame,
            };
            command(sim, link, &cmd, to(f), out);
        }
        // Deprecated in common.xml but still what pymavlink's set_mode() sends.
        #[allow(deprecated)]
        MavMessage::SET_MODE(m) => {
            if m.target_system != ours {
                sim.rx.rejected += 1;
                return true;
            }
            got.commands += 1;
            let (main, sub) = messages::px4::decode(m.custom_mode);
            let (now, state) = (sim.time(), sim.physics.state());
            let result = sim.fc.set_mode(main, sub, now, &state);
            ack(sim, link, MavCmd::MAV_CMD_DO_SET_MODE, result, to(f), out);
            sim.push_heartbeat(link, out);
        }
        MavMessage::TIMESYNC(t) => {
            if t.tc1 == 0 {
                let reply = MavMessage::TIMESYNC(TIMESYNC_DATA {
                    tc1: (sim.time() * 1e9) as i64,
                    ts1: t.ts1,
                    target_system: f.header.system_id as u8,
                    target_component: f.header.component_id,
                });
                sim.push(link, &reply, out);
            }
        }
        MavMessage::PARAM_REQUEST_LIST(r) => {
            if r.target_system == ours {
                for i in 0..sim.fc.params.len() {
                    if let Some(v) = sim.fc.params.value_message(i) {
                        sim.push(link, &MavMessage::PARAM_VALUE(v), out);
                    }
                }
            }
        }
        MavMessage::PARAM_REQUEST_READ(r) => {
            if r.target_system == ours {
                let index = if r.param_index < 0 {
                    sim.fc.params.index_of(r.param_id.as_slice())
                } else {
                    Some(r.param_index as usize)
                };
                // PX4 1.14 does not answer for a parameter it does not have.
                if let Some(v) = index.and_then(|i| sim.fc.params.value_message(i)) {
                    sim.push(link, &MavMessage::PARAM_VALUE(v), out);
                }
            }
        }
        MavMessage::PARAM_SET(p) => {
            if p.target_system == ours {
                let id = p.param_id.as_slice();
                // Answered with the value now held: the new one, or the old one when the
                // value was refused (wrong type, NaN), so the client sees it did not take.
                let index = match sim.fc.params.set(id, p.param_value, p.param_type) {
                    Ok(i) => Some(i),
                    Err(e) => {
                        sim.rx.rejected += 1;
                        tracing::debug!("PARAM_SET refused: {e:?}");
                        sim.fc.params.index_of(id)
                    }
                };
                if let Some(v) = index.and_then(|i| sim.fc.params.value_message(i)) {
                    sim.push(link, &MavMessage::PARAM_VALUE(v), out);
                }
            }
        }
        MavMessage::MISSION_REQUEST_LIST(r) => {
            if r.target_system == ours {
                let count = MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
                    count: 0,
                    target_system: f.header.system_id as u8,
                    target_component: f.header.component_id,
                    mission_type: r.mission_type,
                    opaque_id: 0,
                });
                sim.push(link, &count, out);
            }
        }
        MavMessage::MISSION_COUNT(c) => {
            if c.target_system == ours {
                let result = if c.count == 0 {
                    MavMissionResult::MAV_MISSION_ACCEPTED
                } else {
                    MavMissionResult::MAV_MISSION_UNSUPPORTED
                };
                mission_ack(sim, link, f, c.mission_type, result, out);
            }
        }
        MavMessage::MISSION_CLEAR_ALL(c) => {
            if c.target_system == ours {
                let result = MavMissionResult::MAV_MISSION_ACCEPTED;
                mission_ack(sim, link, f, c.mission_type, result, out);
            }
        }
        _ => return false,
    }
    true
}

fn mission_ack(
    sim: &mut Sim,
    link: usize,
    f: &Frame,
    mission_type: MavMissionType,
    result: MavMissionResult,
    out: &mut Vec<Outgoing>,
) {
    let msg = MavMessage::MISSION_ACK(MISSION_ACK_DATA {
        target_system: f.header.system_id as u8,
        target_component: f.header.component_id,
        mavtype: result,
        mission_type,
        opaque_id: 0,
    });
    sim.push(link, &msg, out);
}

fn ack(
    sim: &mut Sim,
    link: usize,
    command: MavCmd,
    result: MavResult,
    to: (u8, u8),
    out: &mut Vec<Outgoing>,
) {
    sim.push(link, &messages::command_ack(command, result, to), out);
}

/// A command the dialect does not define: UNSUPPORTED, if it was addressed to us. Its id
/// cannot be put in a COMMAND_ACK of this dialect's types, so the ack is encoded by hand.
pub fn unknown_command(sim: &mut Sim, link: usize, u: &UnknownCommand, out: &mut Vec<Outgoing>) {
    let ours = sim.settings.system_id;
    if u.target_system != ours || (u.target_component != 0 && u.target_component != 1) {
        return;
    }
    // COMMAND_ACK's payload: command (u16), result (u8), progress, result_param2 (i32),
    // target system, target component; encoded as a known command and patched.
    let placeholder = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
        command: MavCmd::MAV_CMD_NAV_WAYPOINT,
        result: MavResult::MAV_RESULT_UNSUPPORTED,
        progress: 0,
        result_param2: 0,
        target_system: u.header.system_id as u8,
        target_component: u.header.component_id,
    });
    let before = out.len();
    sim.push(link, &placeholder, out);
    if let Some(o) = out.get_mut(before) {
        hal::wire::patch_ack_command(&mut o.bytes, u.command);
    }
}

/// NAV_TAKEOFF's altitude in the world's z: param7 is AMSL (COMMAND_LONG, a global frame)
/// or above home (a relative-altitude frame of COMMAND_INT); NaN stays "unset".
fn takeoff_altitude(sim: &Sim, altitude: f32, frame: MavFrame) -> f32 {
    #[allow(deprecated)]
    let relative = matches!(
        frame,
        MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT | MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    );
    if relative {
        (f64::from(altitude) + sim.fc.home().z) as f32
    } else {
        (f64::from(altitude) - sim.settings.origin[2]) as f32
    }
}

/// One command addressed to us. The superseded request commands (capabilities, protocol
/// version, home position, message interval) are deprecated in the dialect but still sent
/// by clients and answered by PX4 1.14, so they are answered here too.
#[allow(deprecated)]
fn command(sim: &mut Sim, link: usize, c: &CommandIn, to: (u8, u8), out: &mut Vec<Outgoing>) {
    let capability_request = matches!(
        c.command,
        MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES | MavCmd::MAV_CMD_REQUEST_PROTOCOL_VERSION
    );
    if c.target_system == 0 && !capability_request {
        ack(sim, link, c.command, MavResult::MAV_RESULT_FAILED, to, out);
        return;
    }
    let p = c.params;
    let requested = |v: f32| (v.is_finite() && v >= 0.0).then(|| v.round() as u32);
    let result = match c.command {
        MavCmd::MAV_CMD_REQUEST_MESSAGE => match requested(p[0]) {
            Some(m) if crate::link::Link::is_streamable(m) || REQUESTABLE.contains(&m) => {
                ack(
                    sim,
                    link,
                    c.command,
                    MavResult::MAV_RESULT_ACCEPTED,
                    to,
                    out,
                );
                sim.send_message(link, m, out);
                return;
            }
            _ => MavResult::MAV_RESULT_DENIED,
        },
        MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES => {
            sim.send_message(link, id::AUTOPILOT_VERSION, out);
            MavResult::MAV_RESULT_ACCEPTED
        }
        MavCmd::MAV_CMD_REQUEST_PROTOCOL_VERSION => {
            sim.send_message(link, id::PROTOCOL_VERSION, out);
            MavResult::MAV_RESULT_ACCEPTED
        }
        MavCmd::MAV_CMD_GET_HOME_POSITION => {
            sim.send_message(link, id::HOME_POSITION, out);
            MavResult::MAV_RESULT_ACCEPTED
        }
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => match requested(p[0]) {
            Some(m) => {
                let now = sim.time();
                match sim.link_mut(link).set_interval(m, p[1], now) {
                    Ok(()) => MavResult::MAV_RESULT_ACCEPTED,
                    Err(IntervalError::NotStreamable) => MavResult::MAV_RESULT_FAILED,
                    Err(IntervalError::BadInterval) => MavResult::MAV_RESULT_DENIED,
                }
            }
            None => MavResult::MAV_RESULT_DENIED,
        },
        MavCmd::MAV_CMD_GET_MESSAGE_INTERVAL => match requested(p[0]) {
            Some(m) => {
                let interval_us = sim.link_mut(link).interval_us(m);
                let reply = MavMessage::MESSAGE_INTERVAL(MESSAGE_INTERVAL_DATA {
                    interval_us,
                    message_id: m as u16,
                });
                sim.push(link, &reply, out);
                MavResult::MAV_RESULT_ACCEPTED
            }
            None => MavResult::MAV_RESULT_DENIED,
        },
        other => {
            let mut p = p;
            if other == MavCmd::MAV_CMD_NAV_TAKEOFF {
                p[6] = takeoff_altitude(sim, p[6], c.frame);
            }
            let (now, state) = (sim.time(), sim.physics.state());
            let (on_ground, crashed) = (sim.physics.on_ground(), sim.physics.crash().is_some());
            let r = sim.fc.command(other, p, now, &state, on_ground, crashed);
            ack(sim, link, other, r, to, out);
            // Arming and mode changes show in the heartbeat at once.
            sim.push_heartbeat(link, out);
            return;
        }
    };
    ack(sim, link, c.command, result, to, out);
}
