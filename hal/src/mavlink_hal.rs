//! [`Hal`] over MAVLink 2: handshake (heartbeat, setpoint stream, offboard, arm), streaming
//! setpoints, state reception and link-loss detection.

use crate::messages::{self, ReportedState, px4};
use crate::transport::{self, Transport};
use crate::wire::{self, Frame, RxStats};
use crate::{Command, FcMode, Hal, HalError, LinkStatus};
use mavlink::MavHeader;
use mavlink::dialects::common::*;
use model::Vehicle;
use std::time::{Duration, Instant};

/// Identity and timing of the link.
#[derive(Clone, Debug)]
pub struct HalSettings {
    pub system_id: u8,
    pub component_id: u8,
    pub target_system: u8,
    pub target_component: u8,
    /// No message for this long: the link counts as lost.
    pub timeout: Duration,
    /// Accept MAVLink 1 frames from the flight controller.
    pub accept_v1: bool,
}

impl Default for HalSettings {
    fn default() -> Self {
        HalSettings {
            system_id: 1,
            component_id: 191,
            target_system: 1,
            target_component: 1,
            timeout: Duration::from_millis(500),
            accept_v1: false,
        }
    }
}

pub struct MavlinkHal {
    link: Box<dyn Transport>,
    settings: HalSettings,
    thrust_max: f64,
    sequence: u8,
    started: Instant,
    buf: Vec<u8>,
    pending: Vec<u8>,
    frames: Vec<Frame>,
    tx: Vec<u8>,
    latest: Option<(ReportedState, Instant)>,
    last_rx: Option<Instant>,
    last_heartbeat_sent: Option<Instant>,
    last_heartbeat: Option<Instant>,
    armed: bool,
    mode: FcMode,
    acks: Vec<COMMAND_ACK_DATA>,
    rx: RxStats,
    tx_frames: u64,
    tx_errors: u64,
}

impl MavlinkHal {
    /// Open the link; nothing is sent until [`Self::handshake`] or [`Hal::send`].
    pub fn open(
        address: &str,
        settings: HalSettings,
        vehicle: &Vehicle,
    ) -> Result<MavlinkHal, HalError> {
        let link = transport::open(address).map_err(|source| HalError::Open {
            address: address.into(),
            source,
        })?;
        Ok(Self::with_transport(link, settings, vehicle))
    }

    pub fn with_transport(
        link: Box<dyn Transport>,
        settings: HalSettings,
        vehicle: &Vehicle,
    ) -> MavlinkHal {
        MavlinkHal {
            link,
            settings,
            thrust_max: vehicle.thrust_max,
            sequence: 0,
            started: Instant::now(),
            buf: vec![0; 4096],
            pending: Vec::new(),
            frames: Vec::new(),
            tx: Vec::with_capacity(512),
            latest: None,
            last_rx: None,
            last_heartbeat_sent: None,
            last_heartbeat: None,
            armed: false,
            mode: FcMode::Unknown,
            acks: Vec::new(),
            rx: RxStats::default(),
            tx_frames: 0,
            tx_errors: 0,
        }
    }

    fn header(&mut self) -> MavHeader {
        self.sequence = self.sequence.wrapping_add(1);
        MavHeader {
            system_id: self.settings.system_id.into(),
            component_id: self.settings.component_id,
            sequence: self.sequence,
        }
    }

    fn transmit(&mut self, msg: &MavMessage) -> Result<(), HalError> {
        let header = self.header();
        self.tx.clear();
        wire::encode(header, msg, &mut self.tx);
        match self.link.send(&self.tx) {
            Ok(()) => {
                self.tx_frames += 1;
                Ok(())
            }
            Err(e) => {
                self.tx_errors += 1;
                Err(HalError::Io(e))
            }
        }
    }

    /// Our own heartbeat (an onboard computer), at most once a second.
    fn heartbeat_if_due(&mut self) {
        let due = self
            .last_heartbeat_sent
            .is_none_or(|t| t.elapsed() >= Duration::from_secs(1));
        if due {
            self.last_heartbeat_sent = Some(Instant::now());
            let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
                autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                base_mode: MavModeFlag::empty(),
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            });
            let _ = self.transmit(&hb);
        }
    }

    /// Take in everything that arrives within `timeout` (0: what is already there).
    pub fn poll(&mut self, timeout: Duration) -> Result<usize, HalError> {
        let deadline = Instant::now() + timeout;
        let mut received = 0;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let n = self.link.recv(
                &mut self.buf,
                if received == 0 { left } else { Duration::ZERO },
            )?;
            if n == 0 {
                if received > 0 || left.is_zero() {
                    break;
                }
                continue;
            }
            received += n;
            self.ingest(n);
        }
        Ok(received)
    }

    fn ingest(&mut self, n: usize) {
        self.frames.clear();
        if self.link.is_stream() {
            // Keep a partial frame for the next read.
            self.pending.extend_from_slice(&self.buf[..n]);
            let mut stats = RxStats::default();
            wire::decode(
                &self.pending,
                self.settings.accept_v1,
                &mut stats,
                &mut self.frames,
            );
            let truncated = stats.truncated > 0;
            stats.truncated = 0;
            add_stats(&mut self.rx, &stats);
            if truncated {
                if let Some(last) = self.pending.iter().rposition(|b| *b == 0xFD || *b == 0xFE) {
                    self.pending.drain(..last);
                }
            } else {
                self.pending.clear();
            }
            if self.pending.len() > 4096 {
                self.pending.clear();
            }
        } else {
            wire::decode(
                &self.buf[..n],
                self.settings.accept_v1,
                &mut self.rx,
                &mut self.frames,
            );
        }
        let frames = std::mem::take(&mut self.frames);
        for f in &frames {
            self.handle(f);
        }
        self.frames = frames;
    }

    fn handle(&mut self, f: &Frame) {
        if f.header.system_id != u32::from(self.settings.target_system) {
            self.rx.rejected += 1;
            return;
        }
        self.last_rx = Some(Instant::now());
        match &f.message {
            MavMessage::HEARTBEAT(hb) => {
                self.last_heartbeat = Some(Instant::now());
                self.armed = hb
                    .base_mode
                    .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                self.mode = FcMode::from_px4(hb.custom_mode);
            }
            MavMessage::ODOMETRY(o) => match messages::parse_odometry(o) {
                Some(s) => self.latest = Some((s, Instant::now())),
                None => self.rx.rejected += 1,
            },
            MavMessage::COMMAND_ACK(a) => self.acks.push(a.clone()),
            _ => {}
        }
    }

    /// Wait for the flight controller's heartbeat, sending ours so that a `udpin` peer learns
    /// our address.
    pub fn wait_heartbeat(&mut self, timeout: Duration) -> Result<(), HalError> {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            self.last_heartbeat_sent = None;
            self.heartbeat_if_due();
            self.poll(Duration::from_millis(100))?;
            if self.last_heartbeat.is_some() {
                return Ok(());
            }
        }
        Err(HalError::Timeout(format!(
            "no HEARTBEAT from system {} on {} within {:.1} s: is the flight controller (or `sim`) running and is the address right?",
            self.settings.target_system,
            self.link.describe(),
            timeout.as_secs_f64()
        )))
    }

    /// Send a COMMAND_LONG and wait for its COMMAND_ACK (resending every 0.25 s).
    pub fn command(
        &mut self,
        command: MavCmd,
        params: [f32; 7],
        what: &str,
        timeout: Duration,
    ) -> Result<(), HalError> {
        let deadline = Instant::now() + timeout;
        self.acks.retain(|a| a.command != command);
        let msg = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: params[0],
            param2: params[1],
            param3: params[2],
            param4: params[3],
            param5: params[4],
            param6: params[5],
            param7: params[6],
            command,
            target_system: self.settings.target_system,
            target_component: self.settings.target_component,
            confirmation: 0,
        });
        while Instant::now() < deadline {
            self.transmit(&msg)?;
            let resend = Instant::now() + Duration::from_millis(250);
            while Instant::now() < resend.min(deadline) {
                self.poll(Duration::from_millis(20))?;
                if let Some(ack) = self.acks.iter().find(|a| a.command == command) {
                    let result = ack.result;
                    self.acks.retain(|a| a.command != command);
                    return if result == MavResult::MAV_RESULT_ACCEPTED {
                        Ok(())
                    } else {
                        Err(HalError::Refused {
                            what: what.into(),
                            result: format!("{result:?}"),
                        })
                    };
                }
            }
        }
        Err(HalError::Timeout(format!(
            "no COMMAND_ACK for {what} within {:.1} s",
            timeout.as_secs_f64()
        )))
    }

    pub fn arm(&mut self, arm: bool) -> Result<(), HalError> {
        let what = if arm { "arming" } else { "disarming" };
        self.command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [if arm { 1.0 } else { 0.0 }, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            what,
            Duration::from_secs(3),
        )
    }

    pub fn set_mode(&mut self, main: u8, sub: u8, what: &str) -> Result<(), HalError> {
        let flag = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as f32;
        self.command(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [flag, f32::from(main), f32::from(sub), 0.0, 0.0, 0.0, 0.0],
            what,
            Duration::from_secs(3),
        )
    }

    /// Heartbeat, then stream `neutral` for half a second (PX4 refuses offboard without a
    /// setpoint stream), switch to offboard and arm.
    pub fn handshake(
        &mut self,
        neutral: &Command,
        heartbeat_timeout: Duration,
    ) -> Result<(), HalError> {
        self.wait_heartbeat(heartbeat_timeout)?;
        // A fixed count (not a duration) keeps a lockstep simulator deterministic.
        for _ in 0..25 {
            self.send(neutral)?;
            self.poll(Duration::from_millis(20))?;
        }
        self.set_mode(px4::MAIN_OFFBOARD, 0, "the switch to offboard mode")?;
        self.arm(true)
    }

    /// Wait until a state newer than `after` (flight-controller time) arrives.
    pub fn wait_state(&mut self, after: f64, timeout: Duration) -> Option<ReportedState> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some((s, _)) = self.latest
                && s.time > after
            {
                return Some(s);
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || self.poll(left.min(Duration::from_millis(50))).is_err() {
                return None;
            }
        }
    }

    /// Seconds since this HAL was opened (our clock for setpoint time stamps).
    pub fn uptime(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }
}

fn add_stats(total: &mut RxStats, s: &RxStats) {
    total.frames_ok += s.frames_ok;
    total.garbage_bytes += s.garbage_bytes;
    total.truncated += s.truncated;
    total.bad_crc += s.bad_crc;
    total.unknown_id += s.unknown_id;
    total.bad_payload += s.bad_payload;
    total.v1_rejected += s.v1_rejected;
    total.rejected += s.rejected;
}

impl Hal for MavlinkHal {
    fn state(&mut self) -> Option<ReportedState> {
        let _ = self.poll(Duration::ZERO);
        self.latest.map(|(s, _)| s)
    }

    fn send(&mut self, command: &Command) -> Result<(), HalError> {
        if !command.is_finite() {
            return Err(HalError::NonFinite(*command));
        }
        self.heartbeat_if_due();
        let target = (self.settings.target_system, self.settings.target_component);
        let msg = messages::Setpoint::from_command(command, self.thrust_max)
            .to_message(self.uptime(), target);
        self.transmit(&msg)
    }

    fn link(&self) -> LinkStatus {
        LinkStatus {
            connected: self
                .last_rx
                .is_some_and(|t| t.elapsed() < self.settings.timeout),
            armed: self.armed,
            mode: self.mode,
            state_age: self.latest.map(|(_, t)| t.elapsed()),
            rx: self.rx,
            tx_frames: self.tx_frames,
            tx_errors: self.tx_errors,
        }
    }
}

#[cfg(test)]
mod tests {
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
        assert_eq!(hal.link().rx.rejected, 1);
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
}
