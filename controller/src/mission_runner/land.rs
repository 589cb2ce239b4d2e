//! The hand-over to the flight controller's landing: switch it to AUTO.LAND and keep the
//! setpoint stream (a lockstep simulator's clock) and the status going until it disarms.

use super::{MissionRunner, RunnerError, Supervisor};
use crate::control_loop::{Clock, CommandKind, neutral_command};
use hal::FlightController;
use ipc::Phase;

use std::time::{Duration, Instant};

impl<C: Clock> MissionRunner<C> {
    /// Land; true once the flight controller has disarmed (within `land_timeout`).
    pub(super) fn land<H, G>(
        &mut self,
        hal: &mut H,
        supervisor: &mut G,
    ) -> Result<bool, RunnerError>
    where
        H: FlightController,
        G: Supervisor<H>,
    {
        hal.land()?;
        // Ignored outside offboard mode (the flight controller flies its own landing).
        let hold = neutral_command(CommandKind::Rates);
        let deadline = Instant::now() + self.settings.land_timeout;
        let mut last_status = Instant::now();
        let mut unanswered_since = Instant::now();
        let mut sent = 0u64;
        let mut reported_at = None;
        while Instant::now() < deadline {
            // The daemon takes a silent controller for a hung one: keep reporting, at the
            // status rate of the setpoints (a lockstep world's time) or the wall clock's.
            let due =
                sent.is_multiple_of(self.settings.status_every.max(1)) && reported_at != Some(sent);
            if due {
                reported_at = Some(sent);
            }
            self.report_without_law(hal, supervisor, &mut last_status, Phase::Landing, due);
            if !hal.link().armed {
                return Ok(true);
            }
            if self.settings.lockstep {
                // The state our last setpoint produced, waited for in short slices: the
                // simulator stops for good once the vehicle disarms (the heartbeat saying so
                // may arrive after that last state), and the status above must keep going.
                match hal.wait_state(self.vehicle_time, Duration::from_millis(50)) {
                    Some(s) => {
                        self.vehicle_time = s.time;
                        unanswered_since = Instant::now();
                    }
                    // Another setpoint now would step the simulator twice; after 2 s the
                    // last one is taken for lost and sent again.
                    None if unanswered_since.elapsed() < Duration::from_secs(2) => continue,
                    None => unanswered_since = Instant::now(),
                }
            } else {
                hal.idle(Duration::from_millis(10))?;
            }
            hal.send(&hold)?;
            sent += 1;
        }
        Ok(!hal.link().armed)
    }
}
