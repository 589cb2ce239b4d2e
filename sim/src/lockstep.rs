//! [`LockstepHal`]: the `hal::Hal` interface served by the simulator in-process. Each
//! command advances the simulation by one control period, so a flight is deterministic and
//! runs as fast as the machine allows. Commands go through the same setpoint conversion and
//! the same autopilot code as over MAVLink.

use crate::Sim;
use hal::messages::{ReportedState, Setpoint, px4};
use hal::{Command, FcMode, Hal, HalError, LinkStatus};
use mavlink::dialects::common::{MavCmd, MavResult};

pub struct LockstepHal {
    pub sim: Sim,
    period: f64,
    thrust_max: f64,
    tx_frames: u64,
}

impl LockstepHal {
    /// `period`: simulated time per command [s] (0.01 for a 100 Hz controller).
    pub fn new(sim: Sim, period: f64, thrust_max: f64) -> LockstepHal {
        LockstepHal {
            sim,
            period,
            thrust_max,
            tx_frames: 0,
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

    /// As `MavlinkHal::handshake`: stream `neutral` briefly, switch to offboard, arm.
    pub fn handshake(&mut self, neutral: &Command) -> Result<(), HalError> {
        for _ in 0..10 {
            self.send(neutral)?;
        }
        let (now, s, ground) = (
            self.sim.time(),
            self.sim.physics.state(),
            self.sim.physics.on_ground(),
        );
        Self::result(
            "the switch to offboard mode",
            self.sim.fc.set_mode(px4::MAIN_OFFBOARD, 0, now, &s),
        )?;
        let r = self.sim.fc.command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            now,
            &s,
            ground,
            self.sim.physics.crash().is_some(),
        );
        Self::result("arming", r)
    }

    /// Let simulated time pass without a command (the flight controller's failsafe runs).
    pub fn idle(&mut self, seconds: f64) {
        self.sim.advance(seconds);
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
        let sp = Setpoint::from_command(command, self.thrust_max);
        self.sim.fc.on_setpoint(sp, self.sim.time());
        self.tx_frames += 1;
        self.sim.advance(self.period);
        Ok(())
    }

    fn link(&self) -> LinkStatus {
        LinkStatus {
            connected: true,
            armed: self.sim.fc.armed(),
            mode: FcMode::from_px4(self.sim.fc.mode().px4_custom_mode()),
            state_age: Some(std::time::Duration::ZERO),
            taken_over: None,
            rx: self.sim.rx,
            tx_frames: self.tx_frames,
            tx_errors: 0,
        }
    }
}
