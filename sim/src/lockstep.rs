//! [`LockstepHal`]: the `hal::Hal` interface served by the simulator in-process. Each
//! command advances the simulation by one control period, so a flight is deterministic and
//! runs as fast as the machine allows. Commands go through the same setpoint conversion and
//! the same autopilot code as over MAVLink.

use crate::Sim;
use hal::messages::{ImuSample, ReportedState, Setpoint, px4};
use hal::{Command, FcMode, FlightController, Hal, HalError, LinkStatus};
use ipc::detections::GateDetections;
use mavlink::dialects::common::{MavCmd, MavResult};
use std::cell::Cell;
use std::time::Duration;

pub struct LockstepHal {
    pub sim: Sim,
    period: f64,
    thrust_max: f64,
    tx_frames: u64,
    /// In offboard flight by our handshake: leaving it other than by our own mode change
    /// is a take-over (as `MavlinkHal` sees it in the heartbeat).
    offboard_engaged: bool,
    /// The mode the flight controller went to when it left offboard flight.
    taken_over: Cell<Option<FcMode>>,
    /// The IMU reading of the last period, not yet taken.
    imu: Option<ImuSample>,
    /// Camera frames released and not yet taken.
    frames: Vec<GateDetections>,
}

impl LockstepHal {
    /// `period`: simulated time per command [s] (0.01 for a 100 Hz controller).
    pub fn new(sim: Sim, period: f64, thrust_max: f64) -> LockstepHal {
        LockstepHal {
            sim,
            period,
            thrust_max,
            tx_frames: 0,
            offboard_engaged: false,
            taken_over: Cell::new(None),
            imu: None,
            frames: Vec::with_capacity(16),
        }
    }

    /// The camera frames released since the last call (a mounted camera's), oldest first,
    /// as a detector node would have published them by now.
    pub fn take_detections(&mut self, take: &mut dyn FnMut(&GateDetections)) {
        for f in self.frames.drain(..) {
            take(&f);
        }
    }

    fn result(what: &str, r: MavResult) -> Result<(), HalError> {
        if r == MavResult::MAV_RESULT_ACCEPTED {
            Ok(())
        } else {
            Err(HalError::Refused {
                what: what.into(),
                result: format!("{r:?}"),
            })
        }
    }

    fn command(&mut self, command: MavCmd, params: [f32; 7], what: &str) -> Result<(), HalError> {
        let (now, s, ground) = (
            self.sim.time(),
            self.sim.physics.state(),
            self.sim.physics.on_ground(),
        );
        let crashed = self.sim.physics.crash().is_some();
        let r = self
            .sim
            .fc
            .command(command, params, now, &s, ground, crashed);
        Self::result(what, r)
    }

    fn set_mode(&mut self, main: u8, sub: u8, what: &str) -> Result<(), HalError> {
        if let Some(mode) = self.taken_over.get() {
            return Err(HalError::TakenOver(mode));
        }
        self.offboard_engaged = false;
        let (now, s) = (self.sim.time(), self.sim.physics.state());
        Self::result(what, self.sim.fc.set_mode(main, sub, now, &s))
    }
}

/// The simulator's clock is the flight's: every state is new once a setpoint has stepped
/// it, and nothing arrives without one.
impl FlightController for LockstepHal {
    /// As `MavlinkHal::handshake`: stream `neutral` briefly, switch to offboard, arm.
    fn handshake(&mut self, neutral: &Command, _timeout: Duration) -> Result<(), HalError> {
        for _ in 0..10 {
            self.send(neutral)?;
        }
        self.set_mode(px4::MAIN_OFFBOARD, 0, "the switch to offboard mode")?;
        self.offboard_engaged = true;
        self.command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            "arming",
        )
    }

    fn wait_state(&mut self, after: f64, _timeout: Duration) -> Option<ReportedState> {
        Some(self.sim.reported_state()).filter(|s| s.time > after)
    }

    /// Nothing arrives without a setpoint: the wait is the wall clock's (a wait on the
    /// ground paces itself by it).
    fn idle(&mut self, timeout: Duration) -> Result<(), HalError> {
        std::thread::sleep(timeout);
        Ok(())
    }

    fn land(&mut self) -> Result<(), HalError> {
        self.set_mode(px4::MAIN_AUTO, px4::SUB_AUTO_LAND, "the switch to landing")
    }

    fn disarm(&mut self) -> Result<(), HalError> {
        self.command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [0.0; 7], "disarming")
    }
}

impl Hal for LockstepHal {
    fn state(&mut self) -> Option<ReportedState> {
        Some(self.sim.reported_state())
    }

    fn send(&mut self, command: &Command) -> Result<(), HalError> {
        if !command.is_finite() {
            return Err(HalError::NonFinite(*command));
        }
        if let Some(mode) = self.link().taken_over {
            return Err(HalError::TakenOver(mode));
        }
        let sp = Setpoint::from_command(command, self.thrust_max);
        self.sim.fc.on_setpoint(sp, self.sim.time());
        self.tx_frames += 1;
        self.sim.advance(self.period);
        self.imu = Some(ImuSample {
            time: self.sim.time(),
            specific_force: self.sim.imu_reading(),
            rates: self.sim.reported_state().w,
        });
        self.sim.take_detections(&mut self.frames);
        Ok(())
    }

    fn imu_samples(&mut self, take: &mut dyn FnMut(ImuSample)) {
        if let Some(s) = self.imu.take() {
            take(s);
        }
    }

    fn link(&self) -> LinkStatus {
        let mode = FcMode::from_px4(self.sim.fc.mode().px4_custom_mode());
        if self.offboard_engaged && mode != FcMode::Offboard && self.taken_over.get().is_none() {
            self.taken_over.set(Some(mode));
        }
        LinkStatus {
            connected: true,
            armed: self.sim.fc.armed(),
            mode,
            state_age: Some(std::time::Duration::ZERO),
            taken_over: self.taken_over.get(),
            rx: self.sim.rx,
            tx_frames: self.tx_frames,
            tx_errors: 0,
            ..LinkStatus::default()
        }
    }
}
