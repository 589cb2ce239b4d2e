//! The HAL against scripted links: what it takes in, what it refuses, what it sends.

use super::*;
use crate::messages::odometry;
use nalgebra::{Vector3, Vector4};
use proptest::prelude::*;
use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

/// Datagrams handed in by the test; everything sent is recorded.
#[derive(Clone, Default)]
struct Memory {
    inbox: Arc<Mutex<VecDeque<Vec<u8>>>>,
    sent: Arc<Mutex<Vec<Vec<u8>>>>,
}

impl Transport for Memory {
    fn send(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        self.sent.lock().unwrap().push(bytes.to_vec());
        Ok(())
    }
    fn recv(&mut self, buf: &mut [u8], _timeout: Duration) -> std::io::Result<usize> {
        match self.inbox.lock().unwrap().pop_front() {
            Some(d) => {
                let n = d.len().min(buf.len());
                buf[..n].copy_from_slice(&d[..n]);
                Ok(n)
            }
            None => Ok(0),
        }
    }
    fn is_stream(&self) -> bool {
        false
    }
    fn describe(&self) -> String {
        "memory".into()
    }
}

fn vehicle() -> Vehicle {
    model::config::load_vehicle(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml"),
    )
    .unwrap()
}

fn datagram(sys: u8, msg: &MavMessage) -> Vec<u8> {
    let mut out = Vec::new();
    wire::encode(
        MavHeader {
            system_id: sys.into(),
            component_id: 1,
            sequence: 0,
        },
        msg,
        &mut out,
    );
    out
}

fn state_msg(x: f64) -> MavMessage {
    odometry(&ReportedState {
        time: 1.0,
        p: Vector3::new(x, 0.0, 1.0),
        q: Vector4::new(1.0, 0.0, 0.0, 0.0),
        v: Vector3::zeros(),
        w: Vector3::zeros(),
    })
}

#[test]
fn state_from_the_wrong_system_is_ignored() {
    let mem = Memory::default();
    let mut hal =
        MavlinkHal::with_transport(Box::new(mem.clone()), HalSettings::default(), &vehicle());
    mem.inbox
        .lock()
        .unwrap()
        .push_back(datagram(9, &state_msg(5.0)));
    assert!(hal.state().is_none());
    assert_eq!(hal.link().rx.foreign, 1);
    assert_eq!(hal.link().rx.errors(), 0, "not an error: just not ours");
    mem.inbox
        .lock()
        .unwrap()
        .push_back(datagram(1, &state_msg(2.0)));
    assert_eq!(hal.state().unwrap().p.x, 2.0);
}

#[test]
fn non_finite_commands_are_not_sent() {
    let mem = Memory::default();
    let mut hal =
        MavlinkHal::with_transport(Box::new(mem.clone()), HalSettings::default(), &vehicle());
    let bad = Command::RatesThrust {
        rates: Vector3::new(0.0, f64::INFINITY, 0.0),
        collective: 3.0,
    };
    assert!(matches!(hal.send(&bad), Err(HalError::NonFinite(_))));
    assert!(mem.sent.lock().unwrap().is_empty());
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 500, .. ProptestConfig::default() })]
    /// Arbitrary datagrams never panic the receive path and never replace a good state.
    #[test]
    fn receive_path_survives_arbitrary_datagrams(datagrams in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..300), 0..8)) {
        let mem = Memory::default();
        let mut hal = MavlinkHal::with_transport(Box::new(mem.clone()), HalSettings::default(), &vehicle());
        mem.inbox.lock().unwrap().push_back(datagram(1, &state_msg(3.0)));
        prop_assert_eq!(hal.state().map(|s| s.p.x), Some(3.0));
        mem.inbox.lock().unwrap().extend(datagrams);
        let s = hal.state();
        prop_assert_eq!(s.map(|s| s.p.x), Some(3.0));
    }
}

fn frame_from(sys: u8, comp: u8, msg: &MavMessage) -> Vec<u8> {
    let mut out = Vec::new();
    wire::encode(
        MavHeader {
            system_id: sys.into(),
            component_id: comp,
            sequence: 0,
        },
        msg,
        &mut out,
    );
    out
}

fn heartbeat(custom_mode: u32, armed: bool) -> MavMessage {
    let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
    if armed {
        base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: base,
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

#[test]
fn a_foreign_component_s_heartbeat_or_odometry_changes_nothing() {
    let mem = Memory::default();
    let mut hal =
        MavlinkHal::with_transport(Box::new(mem.clone()), HalSettings::default(), &vehicle());
    let offboard = px4::custom_mode(px4::MAIN_OFFBOARD, 0);
    mem.inbox.lock().unwrap().extend([
        frame_from(1, 1, &heartbeat(offboard, true)),
        datagram(1, &state_msg(2.0)),
    ]);
    assert_eq!(hal.state().unwrap().p.x, 2.0);
    // A camera (component 100) of the same vehicle: disarmed, in manual, somewhere else.
    let manual = px4::custom_mode(px4::MAIN_MANUAL, 0);
    mem.inbox.lock().unwrap().extend([
        frame_from(1, 100, &heartbeat(manual, false)),
        frame_from(1, 197, &state_msg(9.0)),
    ]);
    assert_eq!(hal.state().unwrap().p.x, 2.0);
    let link = hal.link();
    assert!(link.armed && link.mode == FcMode::Offboard, "{link:?}");
    assert_eq!(link.rx.foreign, 2);
}

/// A flight controller that acknowledges every command, switches to offboard when asked,
/// and streams ODOMETRY at `state_hz` of wall-clock time.
#[derive(Clone)]
struct ScriptedPx4 {
    inbox: Arc<Mutex<VecDeque<Vec<u8>>>>,
    sent: Arc<Mutex<Vec<MavMessage>>>,
    state_hz: f64,
    started: std::time::Instant,
    states_sent: Arc<Mutex<u64>>,
    mode: Arc<Mutex<u32>>,
    /// Heartbeats that still show the old mode after an accepted mode change (PX4 acks
    /// before its next heartbeat shows the new mode), and the mode to come.
    mode_lag: Arc<Mutex<(u32, u32)>>,
    /// Arming commands still to be lost (a lossy link: no answer, so they are sent again).
    arms_lost: Arc<Mutex<u32>>,
    /// When each setpoint arrived.
    setpoint_times: Arc<Mutex<Vec<std::time::Instant>>>,
}

impl ScriptedPx4 {
    fn new(state_hz: f64) -> ScriptedPx4 {
        ScriptedPx4 {
            inbox: Default::default(),
            sent: Default::default(),
            state_hz,
            started: std::time::Instant::now(),
            states_sent: Default::default(),
            mode: Arc::new(Mutex::new(px4::custom_mode(
                px4::MAIN_AUTO,
                px4::SUB_AUTO_LOITER,
            ))),
            mode_lag: Default::default(),
            arms_lost: Default::default(),
            setpoint_times: Default::default(),
        }
    }

    fn commands(&self) -> Vec<MavCmd> {
        self.sent
            .lock()
            .unwrap()
            .iter()
            .filter_map(|m| match m {
                MavMessage::COMMAND_LONG(c) => Some(c.command),
                _ => None,
            })
            .collect()
    }
}

impl Transport for ScriptedPx4 {
    fn send(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        let (mut stats, mut frames) = (wire::RxStats::default(), Vec::new());
        wire::decode(bytes, false, &mut stats, &mut frames);
        for f in frames {
            if matches!(f.message, MavMessage::SET_ATTITUDE_TARGET(_)) {
                self.setpoint_times
                    .lock()
                    .unwrap()
                    .push(std::time::Instant::now());
            }
            if let MavMessage::COMMAND_LONG(c) = &f.message {
                let mut lost = self.arms_lost.lock().unwrap();
                if c.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM && *lost > 0 {
                    *lost -= 1;
                    continue;
                }
                drop(lost);
                if c.command == MavCmd::MAV_CMD_DO_SET_MODE {
                    let next = px4::custom_mode(c.param2 as u8, c.param3 as u8);
                    let mut lag = self.mode_lag.lock().unwrap();
                    if lag.0 > 0 {
                        lag.1 = next;
                    } else {
                        *self.mode.lock().unwrap() = next;
                    }
                }
                let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                    command: c.command,
                    result: MavResult::MAV_RESULT_ACCEPTED,
                    target_system: 1,
                    target_component: 191,
                    ..Default::default()
                });
                self.inbox.lock().unwrap().push_back(frame_from(1, 1, &ack));
            }
            self.sent.lock().unwrap().push(f.message);
        }
        Ok(())
    }
    fn recv(&mut self, buf: &mut [u8], timeout: Duration) -> std::io::Result<usize> {
        let due = (self.started.elapsed().as_secs_f64() * self.state_hz) as u64;
        let mut sent = self.states_sent.lock().unwrap();
        if *sent < due {
            *sent = due;
            let mut lag = self.mode_lag.lock().unwrap();
            if lag.1 != 0 {
                if lag.0 == 0 {
                    *self.mode.lock().unwrap() = lag.1;
                    lag.1 = 0;
                } else {
                    lag.0 -= 1;
                }
            }
            drop(lag);
            let hb = heartbeat(*self.mode.lock().unwrap(), true);
            let mut q = self.inbox.lock().unwrap();
            q.push_back(frame_from(1, 1, &hb));
            q.push_back(stamped(due as f64 / self.state_hz, 0.0, due as u8));
        }
        drop(sent);
        match self.inbox.lock().unwrap().pop_front() {
            Some(d) => {
                buf[..d.len()].copy_from_slice(&d);
                Ok(d.len())
            }
            None => {
                std::thread::sleep(timeout.min(Duration::from_millis(1)));
                Ok(0)
            }
        }
    }
    fn is_stream(&self) -> bool {
        false
    }
    fn describe(&self) -> String {
        "scripted PX4".into()
    }
}

fn neutral() -> Command {
    Command::RatesThrust {
        rates: Vector3::zeros(),
        collective: 0.0,
    }
}

#[test]
fn a_state_stream_below_the_needed_rate_is_refused_with_its_rate() {
    let fc = ScriptedPx4::new(30.0);
    let settings = HalSettings {
        min_state_rate_hz: 100.0,
        ..HalSettings::default()
    };
    let mut hal = MavlinkHal::with_transport(Box::new(fc.clone()), settings, &vehicle());
    let e = hal
        .handshake(&neutral(), Duration::from_secs(2))
        .unwrap_err();
    let text = e.to_string();
    assert!(matches!(e, HalError::StateRate { .. }), "{text}");
    assert!(
        text.contains("needs at least 100 Hz") && text.contains("ODOMETRY at"),
        "{text}"
    );
    // It asked for the rate first, and never switched to offboard or armed.
    let asked = fc.sent.lock().unwrap().iter().any(|m| {
        matches!(m, MavMessage::COMMAND_LONG(c)
            if c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL && c.param1 == 331.0 && c.param2 == 4000.0)
    });
    assert!(asked);
    assert!(!fc.commands().contains(&MavCmd::MAV_CMD_DO_SET_MODE));
}

#[test]
fn leaving_offboard_mid_race_stops_the_race_and_no_mode_command_follows() {
    let fc = ScriptedPx4::new(200.0);
    let settings = HalSettings {
        min_state_rate_hz: 100.0,
        ..HalSettings::default()
    };
    let mut hal = MavlinkHal::with_transport(Box::new(fc.clone()), settings, &vehicle());
    hal.handshake(&neutral(), Duration::from_secs(2)).unwrap();
    hal.poll(Duration::from_millis(30)).unwrap();
    assert_eq!(hal.link().mode, FcMode::Offboard);
    assert!(hal.send(&neutral()).is_ok());
    // The pilot switches to position mode.
    *fc.mode.lock().unwrap() = px4::custom_mode(px4::MAIN_POSCTL, 0);
    hal.poll(Duration::from_millis(30)).unwrap();
    assert_eq!(hal.link().taken_over, Some(FcMode::Position));
    let commands_before = fc.commands().len();
    assert!(matches!(
        hal.send(&neutral()),
        Err(HalError::TakenOver(FcMode::Position))
    ));
    assert!(matches!(
        hal.set_mode(px4::MAIN_AUTO, px4::SUB_AUTO_LAND, "landing"),
        Err(HalError::TakenOver(_))
    ));
    assert_eq!(
        fc.commands().len(),
        commands_before,
        "no command over the pilot"
    );
    // Our own switch to landing is not a take-over.
    let fc = ScriptedPx4::new(200.0);
    let settings = HalSettings::default();
    let mut hal = MavlinkHal::with_transport(Box::new(fc.clone()), settings, &vehicle());
    hal.handshake(&neutral(), Duration::from_secs(2)).unwrap();
    hal.set_mode(px4::MAIN_AUTO, px4::SUB_AUTO_LAND, "landing")
        .unwrap();
    hal.poll(Duration::from_millis(30)).unwrap();
    assert_eq!(hal.link().taken_over, None);
}

/// PX4 leaves offboard mode after COM_OF_LOSS_T (1 s) without setpoints: an arming that
/// takes a few tries on a lossy link must not stop the stream (at 20% loss it did, and
/// PX4 armed in Hold).
#[test]
fn the_setpoints_go_on_while_a_lossy_link_loses_the_arming_commands() {
    let fc = ScriptedPx4::new(200.0);
    *fc.arms_lost.lock().unwrap() = 4;
    let mut hal =
        MavlinkHal::with_transport(Box::new(fc.clone()), HalSettings::default(), &vehicle());
    hal.handshake(&neutral(), Duration::from_secs(2)).unwrap();
    let arms = fc
        .commands()
        .iter()
        .filter(|c| **c == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM)
        .count();
    // Four were lost on the way (not recorded), the fifth arrived and was answered.
    assert_eq!((arms, *fc.arms_lost.lock().unwrap()), (1, 0));
    let times = fc.setpoint_times.lock().unwrap();
    let longest = times.windows(2).map(|w| w[1] - w[0]).max().unwrap();
    // Over a second of retries (4 × 0.25 s): never a gap near COM_OF_LOSS_T.
    assert!(longest < Duration::from_millis(100), "a {longest:?} gap");
    assert!(times.last().unwrap().duration_since(times[0]) > Duration::from_secs(2));
}

/// A lockstep simulator steps its world once per setpoint: however long the arming takes,
/// only the handshake's fixed 50 setpoints go out, so the flight does not depend on timing
/// (a stream during the arming made two lockstep runs differ on a loaded CI machine).
#[test]
fn a_lockstep_handshake_sends_a_fixed_number_of_setpoints_however_long_the_arming_takes() {
    let fc = ScriptedPx4::new(200.0);
    *fc.arms_lost.lock().unwrap() = 2;
    let settings = HalSettings {
        lockstep: true,
        timesync: false,
        ..HalSettings::default()
    };
    let mut hal = MavlinkHal::with_transport(Box::new(fc.clone()), settings, &vehicle());
    hal.handshake(&neutral(), Duration::from_secs(2)).unwrap();
    assert_eq!(*fc.arms_lost.lock().unwrap(), 0, "the arming was retried");
    assert_eq!(fc.setpoint_times.lock().unwrap().len(), 50);
}

#[test]
fn acks_are_matched_by_command_and_by_who_answers() {
    let mem = Memory::default();
    let mut hal =
        MavlinkHal::with_transport(Box::new(mem.clone()), HalSettings::default(), &vehicle());
    let ack = |target_component: u8| {
        MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            result: MavResult::MAV_RESULT_ACCEPTED,
            target_system: 1,
            target_component,
            ..Default::default()
        })
    };
    // From a camera, and for another client (component 190): neither answers our arming.
    mem.inbox
        .lock()
        .unwrap()
        .extend([frame_from(1, 100, &ack(191)), frame_from(1, 1, &ack(190))]);
    let e = hal.arm(true).unwrap_err();
    assert!(matches!(e, HalError::Timeout(_)), "{e}");
    mem.inbox
        .lock()
        .unwrap()
        .push_back(frame_from(1, 1, &ack(191)));
    hal.arm(true).unwrap();
}

#[test]
fn a_heartbeat_still_showing_the_old_mode_after_the_switch_is_not_a_take_over() {
    let fc = ScriptedPx4::new(200.0);
    *fc.mode_lag.lock().unwrap() = (3, 0);
    let mut hal =
        MavlinkHal::with_transport(Box::new(fc.clone()), HalSettings::default(), &vehicle());
    hal.handshake(&neutral(), Duration::from_secs(2)).unwrap();
    hal.poll(Duration::from_millis(30)).unwrap();
    let link = hal.link();
    assert_eq!(
        (link.mode, link.taken_over),
        (FcMode::Offboard, None),
        "{link:?}"
    );
    assert!(hal.send(&neutral()).is_ok());
}

fn stamped(time: f64, x: f64, sequence: u8) -> Vec<u8> {
    let mut out = Vec::new();
    let msg = odometry(&ReportedState {
        time,
        p: Vector3::new(x, 0.0, 1.0),
        q: Vector4::new(1.0, 0.0, 0.0, 0.0),
        v: Vector3::zeros(),
        w: Vector3::zeros(),
    });
    wire::encode(
        MavHeader {
            system_id: 1,
            component_id: 1,
            sequence,
        },
        &msg,
        &mut out,
    );
    out
}

/// A reordering link: an older state after a newer one is not taken, and counted; and
/// once TIMESYNC has answered, a state's age comes from its time stamp, so a state that
/// arrives late is old on arrival.
#[test]
fn an_older_state_after_a_newer_one_is_dropped_and_a_late_one_is_aged_by_its_stamp() {
    let mem = Memory::default();
    let mut hal =
        MavlinkHal::with_transport(Box::new(mem.clone()), HalSettings::default(), &vehicle());
    mem.inbox
        .lock()
        .unwrap()
        .extend([stamped(2.0, 2.0, 0), stamped(1.5, 1.5, 1)]);
    assert_eq!(hal.state().unwrap().p.x, 2.0);
    assert_eq!(hal.link().out_of_order_states, 1);
    // Far older: the flight controller's clock restarted (a reboot); taken.
    mem.inbox.lock().unwrap().push_back(stamped(0.25, 0.25, 2));
    assert_eq!(hal.state().unwrap().p.x, 0.25);
    // A TIMESYNC request goes out with the next setpoint; answer it as the autopilot
    // would, its clock 100 s ahead of ours.
    hal.send(&neutral()).unwrap();
    let sent = mem.sent.lock().unwrap().clone();
    let mut frames = Vec::new();
    for d in &sent {
        wire::decode(d, false, &mut RxStats::default(), &mut frames);
    }
    let ts1 = frames
        .iter()
        .find_map(|f| match &f.message {
            MavMessage::TIMESYNC(t) if t.tc1 == 0 => Some(t.ts1),
            _ => None,
        })
        .expect("a TIMESYNC request");
    let theirs_now = hal.uptime() + 100.0;
    let answer = MavMessage::TIMESYNC(TIMESYNC_DATA {
        tc1: (theirs_now * 1e9) as i64,
        ts1,
        target_system: 1,
        target_component: 191,
    });
    // A state stamped 0.3 s ago on their clock, arriving now.
    mem.inbox
        .lock()
        .unwrap()
        .extend([datagram(1, &answer), stamped(theirs_now - 0.3, 3.0, 3)]);
    assert_eq!(hal.state().unwrap().p.x, 3.0);
    let link = hal.link();
    let age = link.state_age.unwrap().as_secs_f64();
    assert!((0.29..0.45).contains(&age), "{age}");
    assert!(link.latency.is_some());
}

/// Lost frames are counted from the gaps in the flight controller's sequence numbers over
/// a second; reordered and repeated ones are not losses.
#[test]
fn lost_frames_are_measured_from_sequence_gaps() {
    let mut loss = super::SequenceLoss::default();
    // Every fifth frame lost, some of the rest repeated, pairs swapped.
    let kept: Vec<u8> = (0u16..600)
        .filter(|s| s % 5 != 0)
        .map(|s| s as u8)
        .collect();
    for pair in kept.chunks(2) {
        for (i, &s) in pair.iter().rev().enumerate() {
            loss.frame(s);
            // A repeat straight after (a duplicating link) is not one more received.
            if i == 0 && s % 7 == 0 {
                loss.frame(s);
            }
        }
    }
    std::thread::sleep(Duration::from_millis(1010));
    loss.frame(100);
    let f = loss.fraction.expect("a second's figure");
    assert!((0.15..0.22).contains(&f), "{f}");
}
