//! The simulator's MAVLink microservices as a PX4 client uses them: commands with NaN in
//! unused parameters, COMMAND_INT, acks for every command (unknown ones too), targeting,
//! requests, per-link intervals, parameters, missions and forwarding between links.

use crate::link::{LinkMode, id};
use crate::{Outgoing, Sim, SimSettings};
use hal::messages::px4;
use hal::wire;
use mavlink::dialects::common::*;
use mavlink::{MavHeader, Message};
use std::path::Path;

fn sim() -> Sim {
    let v = model::config::load_vehicle(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml"),
    )
    .unwrap();
    Sim::new(&v, None, SimSettings::default())
}

/// A frame from MAVSDK as a ground station (system 245, component 190).
fn from_client(msg: &MavMessage) -> Vec<u8> {
    let mut out = Vec::new();
    wire::encode(
        MavHeader {
            system_id: 245,
            component_id: 190,
            sequence: 0,
        },
        msg,
        &mut out,
    );
    out
}

fn decode(out: &[Outgoing], link: usize) -> Vec<(MavHeader, MavMessage)> {
    let mut frames = Vec::new();
    let mut stats = wire::RxStats::default();
    for o in out.iter().filter(|o| o.link == link) {
        wire::decode(&o.bytes, false, &mut stats, &mut frames);
    }
    frames.into_iter().map(|f| (f.header, f.message)).collect()
}

fn acks(out: &[Outgoing]) -> Vec<(MavCmd, MavResult)> {
    decode(out, 0)
        .into_iter()
        .filter_map(|(_, m)| match m {
            MavMessage::COMMAND_ACK(a) => Some((a.command, a.result)),
            _ => None,
        })
        .collect()
}

/// A COMMAND_LONG as MAVSDK sends it: unused parameters NaN.
fn long(command: MavCmd, used: &[f32]) -> MavMessage {
    let mut p = [f32::NAN; 7];
    p[..used.len()].copy_from_slice(used);
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: p[0],
        param2: p[1],
        param3: p[2],
        param4: p[3],
        param5: p[4],
        param6: p[5],
        param7: p[6],
        command,
        target_system: 1,
        target_component: 1,
        confirmation: 0,
    })
}

#[test]
fn mavsdk_style_arm_takeoff_and_land_with_nan_parameters_are_accepted() {
    let mut s = sim();
    let mut out = Vec::new();
    s.receive(
        &from_client(&long(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, &[1.0])),
        &mut out,
    );
    s.receive(
        &from_client(&long(MavCmd::MAV_CMD_NAV_TAKEOFF, &[])),
        &mut out,
    );
    assert_eq!(
        acks(&out),
        [
            (
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                MavResult::MAV_RESULT_ACCEPTED
            ),
            (MavCmd::MAV_CMD_NAV_TAKEOFF, MavResult::MAV_RESULT_ACCEPTED)
        ]
    );
    // The ack is addressed to the client that asked.
    let (header, ack) = decode(&out, 0)
        .into_iter()
        .find(|(_, m)| matches!(m, MavMessage::COMMAND_ACK(_)))
        .unwrap();
    assert_eq!((header.system_id, header.component_id), (1, 1));
    assert!(
        matches!(ack, MavMessage::COMMAND_ACK(a) if a.target_system == 245 && a.target_component == 190)
    );
    // NAV_TAKEOFF with a NaN altitude climbs MIS_TAKEOFF_ALT (2.5 m) and then holds.
    s.advance(8.0);
    let z = s.physics.state().p.z;
    assert!((z - 2.5).abs() < 0.15, "took off to {z}");
    assert_eq!(s.fc.mode(), crate::fc::Mode::Hold);
    out.clear();
    s.receive(&from_client(&long(MavCmd::MAV_CMD_NAV_LAND, &[])), &mut out);
    assert_eq!(
        acks(&out),
        [(MavCmd::MAV_CMD_NAV_LAND, MavResult::MAV_RESULT_ACCEPTED)]
    );
    s.advance(10.0);
    assert!(
        s.physics.on_ground() && !s.fc.armed(),
        "landed and disarmed"
    );
}

#[test]
fn every_command_for_us_is_answered_and_others_are_not() {
    let mut s = sim();
    let mut out = Vec::new();
    // COMMAND_INT works as COMMAND_LONG does.
    let int = MavMessage::COMMAND_INT(COMMAND_INT_DATA {
        param1: 1.0,
        command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        target_system: 1,
        target_component: 1,
        x: i32::MAX,
        y: i32::MAX,
        z: f32::NAN,
        ..Default::default()
    });
    s.receive(&from_client(&int), &mut out);
    assert!(s.fc.armed());
    // A command we do not implement: UNSUPPORTED, not silence.
    s.receive(
        &from_client(&long(MavCmd::MAV_CMD_DO_SET_SERVO, &[1.0, 1500.0])),
        &mut out,
    );
    // For another component of ours (a camera): not ours to answer.
    let mut camera = long(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, &[0.0]);
    if let MavMessage::COMMAND_LONG(c) = &mut camera {
        c.target_component = 100;
    }
    s.receive(&from_client(&camera), &mut out);
    assert!(s.fc.armed(), "the camera's command did not disarm us");
    // For every system: refused as PX4 refuses it.
    let mut broadcast = long(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, &[0.0]);
    if let MavMessage::COMMAND_LONG(c) = &mut broadcast {
        c.target_system = 0;
    }
    s.receive(&from_client(&broadcast), &mut out);
    assert_eq!(
        acks(&out),
        [
            (
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                MavResult::MAV_RESULT_ACCEPTED
            ),
            (
                MavCmd::MAV_CMD_DO_SET_SERVO,
                MavResult::MAV_RESULT_UNSUPPORTED
            ),
            (
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                MavResult::MAV_RESULT_FAILED
            ),
        ]
    );
    // ARM with a NaN param1 is not "unset": it is refused.
    out.clear();
    s.receive(
        &from_client(&long(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, &[f32::NAN])),
        &mut out,
    );
    assert_eq!(
        acks(&out),
        [(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            MavResult::MAV_RESULT_DENIED
        )]
    );
}

#[test]
fn a_command_id_the_dialect_lacks_gets_an_unsupported_ack_with_its_id() {
    let mut s = sim();
    let mut bytes = from_client(&long(MavCmd::MAV_CMD_NAV_WAYPOINT, &[]));
    // Patch the command id (bytes 28–29 of the payload) to 65000 and fix the CRC.
    let len = usize::from(bytes[1]);
    let mut payload = bytes[10..10 + len].to_vec();
    payload.resize(33, 0);
    payload[28..30].copy_from_slice(&65000u16.to_le_bytes());
    bytes.truncate(10);
    bytes[1] = 33;
    bytes.extend(&payload);
    let crc = mavlink::calculate_crc(&bytes[1..], MavMessage::extra_crc(76));
    bytes.extend(crc.to_le_bytes());
    let mut out = Vec::new();
    s.receive(&bytes, &mut out);
    assert_eq!(out.len(), 1);
    let ack = &out[0].bytes;
    assert_eq!(u16::from_le_bytes([ack[10], ack[11]]), 65000);
    assert_eq!(ack[12], MavResult::MAV_RESULT_UNSUPPORTED as u8);
    // Its CRC is right: pymavlink or MAVSDK would take it.
    let (mut stats, mut frames) = (wire::RxStats::default(), Vec::new());
    wire::decode(ack, false, &mut stats, &mut frames);
    assert_eq!(stats.bad_crc, 0);
}

#[test]
fn set_mode_message_is_acknowledged_as_do_set_mode() {
    let mut s = sim();
    let mut out = Vec::new();
    #[allow(deprecated)]
    let set_mode = MavMessage::SET_MODE(SET_MODE_DATA {
        custom_mode: px4::custom_mode(px4::MAIN_AUTO, px4::SUB_AUTO_LAND),
        target_system: 1,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    });
    s.receive(&from_client(&set_mode), &mut out);
    assert_eq!(
        acks(&out),
        [(MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED)]
    );
    assert_eq!(s.fc.mode(), crate::fc::Mode::Land);
}

#[test]
fn requests_and_message_intervals_are_per_link() {
    let mut s = sim();
    let gcs = s.add_link(LinkMode::GroundStation);
    let mut out = Vec::new();
    s.receive(
        &from_client(&long(
            MavCmd::MAV_CMD_REQUEST_MESSAGE,
            &[id::AUTOPILOT_VERSION as f32],
        )),
        &mut out,
    );
    s.receive(
        &from_client(&long(MavCmd::MAV_CMD_REQUEST_MESSAGE, &[9999.0])),
        &mut out,
    );
    let got = decode(&out, 0);
    assert!(
        got.iter()
            .any(|(_, m)| matches!(m, MavMessage::AUTOPILOT_VERSION(v)
        if v.capabilities.contains(MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MAVLINK2)))
    );
    assert_eq!(
        acks(&out),
        [
            (
                MavCmd::MAV_CMD_REQUEST_MESSAGE,
                MavResult::MAV_RESULT_ACCEPTED
            ),
            (
                MavCmd::MAV_CMD_REQUEST_MESSAGE,
                MavResult::MAV_RESULT_DENIED
            )
        ]
    );
    // ODOMETRY at 250 Hz on link 0 only; the ground-station link keeps its rates.
    out.clear();
    s.receive(
        &from_client(&long(
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            &[id::ODOMETRY as f32, 4000.0],
        )),
        &mut out,
    );
    assert_eq!(
        acks(&out),
        [(
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            MavResult::MAV_RESULT_ACCEPTED
        )]
    );
    out.clear();
    for _ in 0..1000 {
        s.step();
        s.sample_report();
        s.telemetry(&mut out, false);
    }
    let count = |link, want: u32| {
        decode(&out, link)
            .iter()
            .filter(|(_, m)| m.message_id() == want)
            .count()
    };
    assert!(
        (249..=251).contains(&count(0, id::ODOMETRY)),
        "{}",
        count(0, id::ODOMETRY)
    );
    assert_eq!(count(gcs, id::ODOMETRY), 0);
    assert!((49..=51).contains(&count(gcs, id::LOCAL_POSITION_NED)));
    // 1 Hz over the first second: at its start and at its end.
    assert!((1..=2).contains(&count(0, id::HEARTBEAT)));
    assert!((1..=2).contains(&count(gcs, id::HEARTBEAT)));
}

#[test]
fn parameters_list_read_and_set_as_px4_serves_them() {
    let mut s = sim();
    let mut out = Vec::new();
    s.receive(
        &from_client(&MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
            target_system: 1,
            target_component: 1,
        })),
        &mut out,
    );
    let values: Vec<_> = decode(&out, 0)
        .into_iter()
        .filter_map(|(_, m)| match m {
            MavMessage::PARAM_VALUE(v) => Some(v),
            _ => None,
        })
        .collect();
    assert_eq!(values.len(), s.fc.params.len());
    assert!(
        values
            .iter()
            .all(|v| usize::from(v.param_count) == values.len())
    );
    let mut name = [0u8; 16];
    name[..13].copy_from_slice(b"COM_OF_LOSS_T");
    out.clear();
    s.receive(
        &from_client(&MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: 0.3,
            target_system: 1,
            target_component: 1,
            param_id: name.into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        })),
        &mut out,
    );
    let echoed = decode(&out, 0).into_iter().find_map(|(_, m)| match m {
        MavMessage::PARAM_VALUE(v) => Some(v.param_value),
        _ => None,
    });
    assert_eq!(echoed, Some(0.3));
    assert_eq!(s.fc.params.get("COM_OF_LOSS_T"), Some(0.3f32 as f64));
    // Missions: none stored, an empty list.
    out.clear();
    s.receive(
        &from_client(&MavMessage::MISSION_REQUEST_LIST(
            MISSION_REQUEST_LIST_DATA {
                target_system: 1,
                target_component: 1,
                mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            },
        )),
        &mut out,
    );
    assert!(
        decode(&out, 0)
            .iter()
            .any(|(_, m)| matches!(m, MavMessage::MISSION_COUNT(c) if c.count == 0))
    );
}

#[test]
fn what_is_not_for_the_autopilot_alone_is_forwarded_to_the_other_links() {
    let mut s = sim();
    let gcs = s.add_link(LinkMode::GroundStation);
    let mut out = Vec::new();
    // A companion computer's STATUSTEXT (no target) on the offboard link reaches the GCS.
    let text = MavMessage::STATUSTEXT(STATUSTEXT_DATA {
        severity: MavSeverity::MAV_SEVERITY_INFO,
        text: "plan 1 ready".into(),
        id: 0,
        chunk_seq: 0,
    });
    s.receive_on(0, &from_client(&text), &mut out);
    assert!(
        decode(&out, gcs)
            .iter()
            .any(|(h, m)| h.system_id == 245 && matches!(m, MavMessage::STATUSTEXT(_)))
    );
    // A command the GCS sends to the companion (component 191) goes over to it unanswered.
    out.clear();
    let mut to_companion = long(MavCmd::MAV_CMD_USER_1, &[]);
    if let MavMessage::COMMAND_LONG(c) = &mut to_companion {
        c.target_component = 191;
    }
    s.receive_on(gcs, &from_client(&to_companion), &mut out);
    assert!(
        decode(&out, 0)
            .iter()
            .any(|(_, m)| matches!(m, MavMessage::COMMAND_LONG(_)))
    );
    assert!(acks(&out).is_empty());
    // A setpoint for the autopilot is not forwarded.
    out.clear();
    let sp = hal::messages::rates_setpoint(0.0, (1, 1), &nalgebra::Vector3::zeros(), 0.1);
    s.receive_on(0, &from_client(&sp), &mut out);
    assert!(out.is_empty());
}

#[test]
fn nav_takeoff_altitude_is_amsl_in_command_long_and_above_home_in_a_relative_frame() {
    let mut amsl = [f32::NAN; 7];
    // QGroundControl's: home AMSL (the origin's 488 m) plus 4 m.
    amsl[6] = 492.0;
    let relative = MavMessage::COMMAND_INT(COMMAND_INT_DATA {
        command: MavCmd::MAV_CMD_NAV_TAKEOFF,
        target_system: 1,
        target_component: 1,
        frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
        x: i32::MAX,
        y: i32::MAX,
        z: 3.0,
        ..Default::default()
    });
    for (msg, want) in [
        (long(MavCmd::MAV_CMD_NAV_TAKEOFF, &amsl), 4.0),
        (relative, 3.0),
    ] {
        let mut s = sim();
        let mut out = Vec::new();
        let arm = long(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, &[1.0]);
        s.receive(&from_client(&arm), &mut out);
        s.receive(&from_client(&msg), &mut out);
        s.advance(10.0);
        let z = s.physics.state().p.z;
        assert!((z - want).abs() < 0.15, "took off to {z}, not {want}");
    }
}
