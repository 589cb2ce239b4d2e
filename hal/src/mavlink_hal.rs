//! [`Hal`] over MAVLink 2: handshake (heartbeat, state rate, setpoint stream, offboard, arm),
//! streaming setpoints, state reception, link-loss and take-over detection.
//!
//! Safe against a real PX4 (its `mavlink_receiver.cpp` and the MAVLink command protocol are
//! the reference): heartbeats, state and acks are taken only from the autopilot's own
//! (system, component), so a camera, a gimbal or a VIO of the same system cannot change what
//! we believe; acks are matched by command and by who answers; the state rate is asked for
//! with SET_MESSAGE_INTERVAL and what arrives is measured; once the flight controller leaves
//! the offboard mode we switched it to (the pilot took over, or a failsafe), we stop.

use crate::messages::{self, ImuSample, ReportedState, px4};
use crate::timesync::TimeSync;
use crate::transport::{self, Transport};
use crate::wire::{self, Frame, RxStats};
use crate::{Command, FcMode, FlightController, Hal, HalError, LinkStatus};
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
    /// ODOMETRY rate asked for in the handshake [Hz] (PX4 streams 30 Hz on an onboard link
    /// unless asked; default 250).
    pub state_rate_hz: f64,
    /// The handshake refuses to go on when ODOMETRY arrives slower than this [Hz] (0: no
    /// check, as in lockstep, where the state comes once per setpoint).
    pub min_state_rate_hz: f64,
    /// HIGHRES_IMU rate asked for in the handshake [Hz] (0: not asked; a visual-inertial
    /// estimate asks for the state rate).
    pub imu_rate_hz: f64,
    /// Measure the flight controller's clock by TIMESYNC (5 Hz) and age states by their time
    /// stamps. Off in lockstep, where the simulator's clock runs only as setpoints arrive.
    pub timesync: bool,
    /// The flight controller is a lockstep simulator, whose world steps once per setpoint:
    /// no setpoint goes out but the caller's (none streamed while a command waits for its
    /// answer), so a flight does not depend on how the host's threads were timed.
    pub lockstep: bool,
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
            state_rate_hz: 250.0,
            min_state_rate_hz: 0.0,
            imu_rate_hz: 0.0,
            timesync: true,
            lockstep: false,
        }
    }
}

/// HIGHRES_IMU readings kept between two reads (a tenth of a second at 100 Hz).
const IMU_QUEUE: usize = 16;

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
    /// We asked for offboard and it was accepted; a heartbeat has not shown it yet (PX4 may
    /// ack before its next heartbeat says so: that one is not a take-over).
    offboard_requested: bool,
    /// A heartbeat showed the offboard mode we switched to, and none has shown another since.
    offboard_engaged: bool,
    taken_over: Option<FcMode>,
    /// ODOMETRY messages taken in (for the measured state rate).
    states_received: u64,
    /// HIGHRES_IMU readings not yet taken, oldest first (a bounded queue: the oldest go).
    imu: std::collections::VecDeque<ImuSample>,
    acks: Vec<COMMAND_ACK_DATA>,
    rx: RxStats,
    tx_frames: u64,
    tx_errors: u64,
    timesync: TimeSync,
    last_timesync_sent: Option<Instant>,
    out_of_order_states: u64,
    loss: SequenceLoss,
    /// The ODOMETRY rate measured in the handshake [Hz].
    expected_state_hz: Option<f64>,
    /// The last setpoint sent, and the one kept streaming while a command waits for its
    /// answer (the switch to landing).
    last_setpoint: Option<Command>,
    streaming: Option<Command>,
    last_streamed: Option<Instant>,
    /// States counted in the current second (since its start), and the last two seconds'
    /// fractions missing.
    state_window: (Option<Instant>, u32),
    state_losses: [Option<f64>; 2],
}

/// Frames lost on the way from the flight controller, by its sequence numbers, counted per
/// second: how far the newest sequence number moved on against how many frames came (a
/// reordered frame still counts as come, a repeat of the last one does not).
#[derive(Clone, Copy, Debug, Default)]
struct SequenceLoss {
    last: Option<u8>,
    received: u32,
    advanced: u32,
    window_start: Option<Instant>,
    /// The last whole second's fraction lost, and the one before.
    fraction: Option<f64>,
    previous: Option<f64>,
}

impl SequenceLoss {
    fn frame(&mut self, sequence: u8) {
        let now = Instant::now();
        let start = *self.window_start.get_or_insert(now);
        if now.duration_since(start) >= Duration::from_secs(1) {
            self.previous = self.fraction;
            self.fraction = (self.advanced > 0).then(|| {
                f64::from(self.advanced.saturating_sub(self.received)) / f64::from(self.advanced)
            });
            (self.received, self.advanced, self.window_start) = (0, 0, Some(now));
        }
        match self.last {
            // The same frame again (a duplicating link): not one more received.
            Some(last) if sequence == last => return,
            // A small step back (reordered): received, but it does not move the sequence on.
            // (A large one is taken for a long gap forward, as QGroundControl does.)
            Some(last) if last.wrapping_sub(sequence) <= REORDER_WINDOW => {
                self.received += 1;
                return;
            }
            _ => self.received += 1,
        }
        match self.last {
            Some(last) => {
                self.advanced += u32::from(sequence.wrapping_sub(last));
                self.last = Some(sequence);
            }
            None => {
                self.advanced += 1;
                self.last = Some(sequence);
            }
        }
    }
}

/// How far back a frame may come and still count as reordered, not as a long gap.
const REORDER_WINDOW: u8 = 16;

/// TIMESYNC requests while the link runs.
const TIMESYNC_PERIOD: Duration = Duration::from_millis(200);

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
            offboard_requested: false,
            offboard_engaged: false,
            taken_over: None,
            states_received: 0,
            imu: std::collections::VecDeque::with_capacity(IMU_QUEUE),
            acks: Vec::new(),
            rx: RxStats::default(),
            tx_frames: 0,
            tx_errors: 0,
            timesync: TimeSync::default(),
            last_timesync_sent: None,
            out_of_order_states: 0,
            loss: SequenceLoss::default(),
            expected_state_hz: None,
            last_setpoint: None,
            streaming: None,
            last_streamed: None,
            state_window: (None, 0),
            state_losses: [None; 2],
        }
    }

    /// One more state in the current second; a second's fraction missing when it ends.
    fn count_state(&mut self) {
        let now = Instant::now();
        let start = *self.state_window.0.get_or_insert(now);
        let elapsed = now.duration_since(start).as_secs_f64();
        if elapsed >= 1.0 {
            if let Some(hz) = self.expected_state_hz {
                let got = f64::from(self.state_window.1) / elapsed;
                self.state_losses = [self.state_losses[1], Some((1.0 - got / hz).max(0.0))];
            }
            self.state_window = (Some(now), 0);
        }
        self.state_window.1 += 1;
    }

    /// One setpoint to the flight controller, as PX4's offboard mode takes it.
    fn transmit_setpoint(&mut self, command: &Command) -> Result<(), HalError> {
        let target = (self.settings.target_system, self.settings.target_component);
        let msg = messages::Setpoint::from_command(command, self.thrust_max)
            .to_message(self.uptime(), target);
        self.transmit(&msg)
    }

    /// A TIMESYNC request, every [`TIMESYNC_PERIOD`].
    fn timesync_if_due(&mut self) {
        if !self.settings.timesync
            || self
                .last_timesync_sent
                .is_some_and(|t| t.elapsed() < TIMESYNC_PERIOD)
        {
            return;
        }
        self.last_timesync_sent = Some(Instant::now());
        let ts1 = self.timesync.request(self.uptime());
        let _ = self.transmit(&MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1,
            target_system: self.settings.target_system,
            target_component: self.settings.target_component,
        }));
    }

    /// The newest state's age: by its time stamp once the flight controller's clock is
    /// known, else since it arrived.
    fn state_age(&self) -> Option<Duration> {
        let (s, arrived) = self.latest?;
        let by_stamp = self
            .timesync
            .to_local(s.time)
            .map(|t| Duration::from_secs_f64((self.uptime() - t).max(0.0)));
        Some(by_stamp.unwrap_or_else(|| arrived.elapsed()))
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
        // A companion's 1 Hz heartbeat whenever it is alive, with or without setpoints (a
        // lockstep simulator takes a client silent for seconds for gone).
        self.heartbeat_if_due();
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
            let consumed = wire::decode(
                &self.pending,
                self.settings.accept_v1,
                &mut stats,
                &mut self.frames,
            );
            // A frame cut by the end of the read is completed by the next one.
            stats.truncated = 0;
            add_stats(&mut self.rx, &stats);
            self.pending.drain(..consumed);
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
        // Only the autopilot itself: other systems (a ground station the autopilot forwards)
        // and other components of the vehicle (camera, gimbal, VIO) are not the vehicle.
        if f.header.system_id != u32::from(self.settings.target_system)
            || f.header.component_id != self.settings.target_component
        {
            self.rx.foreign += 1;
            return;
        }
        self.last_rx = Some(Instant::now());
        self.loss.frame(f.header.sequence);
        match &f.message {
            MavMessage::HEARTBEAT(hb) => {
                self.last_heartbeat = Some(Instant::now());
                self.armed = hb
                    .base_mode
                    .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                self.mode = FcMode::from_px4(hb.custom_mode);
                if self.offboard_requested && self.mode == FcMode::Offboard {
                    self.offboard_requested = false;
                    self.offboard_engaged = true;
                }
                if self.offboard_engaged && self.mode != FcMode::Offboard {
                    self.offboard_engaged = false;
                    self.taken_over = Some(self.mode);
                    tracing::warn!(
                        mode = ?self.mode,
                        "the flight controller left offboard mode (pilot take-over or failsafe): we stop commanding"
                    );
                }
            }
            MavMessage::ODOMETRY(o) => match messages::parse_odometry(o) {
                // A reordering link delivers an older state after a newer one: not taken.
                // (Far older: the flight controller's clock restarted; it is taken, and its
                // clock measured again.)
                Some(s)
                    if self
                        .latest
                        .is_some_and(|(l, _)| s.time <= l.time && s.time > l.time - 1.0) =>
                {
                    // It came (a reordering link is not a lossy one), but too late to use.
                    self.out_of_order_states += 1;
                    self.count_state();
                }
                Some(s) => {
                    if self.latest.is_some_and(|(l, _)| s.time <= l.time) {
                        self.timesync = TimeSync::default();
                    }
                    self.latest = Some((s, Instant::now()));
                    self.states_received += 1;
                    self.count_state();
                }
                None => self.rx.rejected += 1,
            },
            MavMessage::TIMESYNC(t) if t.tc1 != 0 => {
                let now = self.uptime();
                self.timesync.answer(t.tc1, t.ts1, now);
            }
            MavMessage::HIGHRES_IMU(m) => match messages::parse_highres_imu(m) {
                Some(sample) => {
                    if self.imu.len() == IMU_QUEUE {
                        self.imu.pop_front();
                    }
                    self.imu.push_back(sample);
                }
                None => self.rx.rejected += 1,
            },
            MavMessage::COMMAND_ACK(a) => {
                let (ours, comp) = (self.settings.system_id, self.settings.component_id);
                // An ack for somebody else (the autopilot answers every client on the link).
                if (a.target_system == 0 || a.target_system == ours)
                    && (a.target_component == 0 || a.target_component == comp)
                {
                    self.acks.push(a.clone());
                }
            }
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
        Err(HalError::NoHeartbeat(format!(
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
        let mut deadline = Instant::now() + timeout;
        let mut in_progress = false;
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
            // Once the flight controller said IN_PROGRESS, the command is not sent again
            // (the command protocol): we wait for its final answer.
            if !in_progress {
                self.transmit(&msg)?;
            }
            let resend = Instant::now() + Duration::from_millis(250);
            while Instant::now() < resend.min(deadline) {
                self.poll(Duration::from_millis(10))?;
                self.stream_if_due()?;
                while let Some(i) = self.acks.iter().position(|a| a.command == command) {
                    let result = self.acks.remove(i).result;
                    if result == MavResult::MAV_RESULT_IN_PROGRESS {
                        if !in_progress {
                            in_progress = true;
                            deadline += timeout;
                        }
                        continue;
                    }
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

    /// The kept setpoint again, if one is kept and a period has passed since the last.
    fn stream_if_due(&mut self) -> Result<(), HalError> {
        if let Some(setpoint) = self.streaming
            && self
                .last_streamed
                .is_none_or(|t| t.elapsed() >= Duration::from_millis(10))
        {
            self.last_streamed = Some(Instant::now());
            self.transmit_setpoint(&setpoint)?;
        }
        Ok(())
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

    /// DO_SET_MODE by PX4 main / sub mode. Never after a take-over: the pilot (or the
    /// failsafe) has the vehicle, and we do not switch the mode over them.
    pub fn set_mode(&mut self, main: u8, sub: u8, what: &str) -> Result<(), HalError> {
        if let Some(mode) = self.taken_over {
            return Err(HalError::TakenOver(mode));
        }
        let flag = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as f32;
        // Our own switch away from offboard is not a take-over.
        self.offboard_engaged = false;
        self.offboard_requested = false;
        self.command(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [flag, f32::from(main), f32::from(sub), 0.0, 0.0, 0.0, 0.0],
            what,
            Duration::from_secs(3),
        )?;
        self.offboard_requested = main == px4::MAIN_OFFBOARD;
        Ok(())
    }

    /// Ask for message `id` at `hz` (SET_MESSAGE_INTERVAL). A flight controller that
    /// refuses is logged, not fatal: what arrives decides (the measured state rate, the
    /// estimate's health).
    fn request_interval(&mut self, id: u32, hz: f64, what: &str) {
        let interval_us = (1e6 / hz) as f32;
        if let Err(e) = self.command(
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            [id as f32, interval_us, 0.0, 0.0, 0.0, 0.0, 0.0],
            what,
            Duration::from_secs(2),
        ) {
            tracing::warn!("{e}");
        }
    }

    /// Ask for HIGHRES_IMU at `imu_rate_hz`, when asked to.
    fn request_imu_rate(&mut self) {
        const HIGHRES_IMU_ID: u32 = 105;
        if self.settings.imu_rate_hz > 0.0 {
            let hz = self.settings.imu_rate_hz;
            self.request_interval(HIGHRES_IMU_ID, hz, "the HIGHRES_IMU rate");
        }
    }

    /// Ask for ODOMETRY at `state_rate_hz`, at least a fifth above what the controller needs.
    fn request_state_rate(&mut self) -> f64 {
        const ODOMETRY_ID: u32 = 331;
        let asked_hz = self
            .settings
            .state_rate_hz
            .max(1.2 * self.settings.min_state_rate_hz);
        self.request_interval(ODOMETRY_ID, asked_hz, "the ODOMETRY rate");
        asked_hz
    }

    /// Heartbeat, the state rate asked for, then `neutral` streamed for a second (PX4
    /// refuses offboard without a setpoint stream; its docs ask for more than a second) while
    /// the state rate is measured, the switch to offboard and arming.
    pub fn handshake(
        &mut self,
        neutral: &Command,
        heartbeat_timeout: Duration,
    ) -> Result<(), HalError> {
        self.wait_heartbeat(heartbeat_timeout)?;
        let asked_hz = self.request_state_rate();
        self.request_imu_rate();
        let (states_before, started) = (self.states_received, Instant::now());
        let check_rate = self.settings.min_state_rate_hz > 0.0;
        // 50 setpoints 20 ms apart. In lockstep a fixed count keeps the simulator
        // deterministic; in real time also a whole second, since a poll returns at the first
        // datagram of a busy link.
        let mut sent = 0;
        while sent < 50 || (check_rate && started.elapsed() < Duration::from_secs(1)) {
            self.send(neutral)?;
            sent += 1;
            let next = Instant::now() + Duration::from_millis(20);
            while Instant::now() < next {
                self.poll(next.saturating_duration_since(Instant::now()))?;
            }
        }
        let measured_hz =
            (self.states_received - states_before) as f64 / started.elapsed().as_secs_f64();
        if check_rate && measured_hz > 0.0 {
            self.expected_state_hz = Some(measured_hz);
        }
        // A tenth below what is needed passes: a rate is never met to the message.
        if check_rate && measured_hz < 0.9 * self.settings.min_state_rate_hz {
            return Err(HalError::StateRate {
                measured_hz,
                needed_hz: self.settings.min_state_rate_hz,
                asked_hz,
            });
        }
        // In real time the setpoints go on while the switch and the arming wait for their
        // answers: on a lossy link a command can take a few tries, and PX4 leaves offboard
        // mode after COM_OF_LOSS_T (1 s) without setpoints (20% loss lost it before the
        // arming). Not in lockstep, where each setpoint steps the world.
        self.streaming = Some(*neutral).filter(|_| !self.settings.lockstep);
        let engaged = self.engage_offboard(neutral);
        self.streaming = None;
        engaged
    }

    /// The switch to offboard, then arming once a heartbeat shows offboard.
    fn engage_offboard(&mut self, neutral: &Command) -> Result<(), HalError> {
        self.set_mode(px4::MAIN_OFFBOARD, 0, "the switch to offboard mode")?;
        // Arm only once a heartbeat shows offboard (PX4 may ack first); the setpoints go on.
        let deadline = Instant::now() + Duration::from_secs(2);
        // First without a setpoint: the heartbeat usually follows the ack at once, and a
        // lockstep simulator steps on every setpoint (its flight must not depend on when
        // the heartbeat's datagram is read). Well within COM_OF_LOSS_T.
        let quiet = Instant::now() + Duration::from_millis(200);
        while self.mode != FcMode::Offboard && Instant::now() < quiet {
            self.poll(Duration::from_millis(10))?;
            self.stream_if_due()?;
        }
        while self.mode != FcMode::Offboard {
            if Instant::now() > deadline {
                return Err(HalError::Timeout(format!(
                    "the flight controller accepted offboard mode but its heartbeat still says {:?} after 2 s",
                    self.mode
                )));
            }
            self.send(neutral)?;
            self.poll(Duration::from_millis(20))?;
        }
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
    total.unknown_flags += s.unknown_flags;
    total.bad_payload += s.bad_payload;
    total.v1_rejected += s.v1_rejected;
    total.rejected += s.rejected;
    total.foreign += s.foreign;
}

impl FlightController for MavlinkHal {
    fn handshake(&mut self, neutral: &Command, timeout: Duration) -> Result<(), HalError> {
        MavlinkHal::handshake(self, neutral, timeout)
    }
    fn wait_state(&mut self, after: f64, timeout: Duration) -> Option<ReportedState> {
        MavlinkHal::wait_state(self, after, timeout)
    }
    fn idle(&mut self, timeout: Duration) -> Result<(), HalError> {
        self.poll(timeout).map(|_| ())
    }
    fn land(&mut self) -> Result<(), HalError> {
        // Until the flight controller takes the landing over, it flies the last setpoint:
        // keep sending it while the switch is asked for (on a lossy link that may take a few
        // tries, and a stream that stops holds a setpoint meant for one period). Not in
        // lockstep, where each setpoint steps the simulated world.
        self.streaming = self.last_setpoint.filter(|_| !self.settings.lockstep);
        let switched = self.set_mode(px4::MAIN_AUTO, px4::SUB_AUTO_LAND, "the switch to landing");
        self.streaming = None;
        switched
    }
    fn disarm(&mut self) -> Result<(), HalError> {
        self.arm(false)
    }
}

impl Hal for MavlinkHal {
    fn imu_samples(&mut self, take: &mut dyn FnMut(ImuSample)) {
        // What the last state read took in: the readings up to that state.
        while let Some(s) = self.imu.pop_front() {
            take(s);
        }
    }

    fn state(&mut self) -> Option<ReportedState> {
        let _ = self.poll(Duration::ZERO);
        self.latest.map(|(s, _)| s)
    }

    fn send(&mut self, command: &Command) -> Result<(), HalError> {
        if !command.is_finite() {
            return Err(HalError::NonFinite(*command));
        }
        if let Some(mode) = self.taken_over {
            return Err(HalError::TakenOver(mode));
        }
        self.heartbeat_if_due();
        self.timesync_if_due();
        self.last_setpoint = Some(*command);
        self.transmit_setpoint(command)
    }

    fn link(&self) -> LinkStatus {
        LinkStatus {
            connected: self
                .last_rx
                .is_some_and(|t| t.elapsed() < self.settings.timeout),
            armed: self.armed,
            mode: self.mode,
            state_age: self.state_age(),
            latency: self.timesync.latency().map(Duration::from_secs_f64),
            out_of_order_states: self.out_of_order_states,
            loss: self
                .loss
                .fraction
                .zip(self.loss.previous)
                .map(|(a, b)| a.min(b)),
            state_loss: match self.state_losses {
                [Some(a), Some(b)] => Some(a.min(b)),
                _ => None,
            },
            taken_over: self.taken_over,
            rx: self.rx,
            tx_frames: self.tx_frames,
            tx_errors: self.tx_errors,
        }
    }
}

#[cfg(test)]
mod tests;
