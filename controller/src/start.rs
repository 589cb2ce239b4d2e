//! Armed on the ground until the ground station's race start (`--wait-for-start`): the
//! ground station's ARM starts the controller this way, its MISSION_START (flightd's START
//! command) lets the race's take-off begin, and DISARM, LAND or the start timeout disarm the
//! vehicle instead. PX4 itself disarms a vehicle left armed on the ground after
//! COM_DISARM_PRFLT (10 s by default): against a real PX4 set it above `--start-timeout`, or
//! the wait ends with "the flight controller disarmed before the start".

use crate::{Link, status_message};
use anyhow::Result;
use hal::{Command, Hal, MavlinkHal};
use std::time::{Duration, Instant};

/// How the wait on the ground ended.
pub enum Start {
    /// Take off and race.
    Race,
    /// The vehicle is disarmed on the ground; why.
    Disarmed(String),
}

/// Hold the armed vehicle on the ground with `neutral` setpoints at 100 Hz (they keep the
/// flight controller in offboard mode and a lockstep simulator's clock going), reporting
/// `PHASE_ARMED` at 10 Hz, until a command or `timeout`.
pub fn wait_for_start(
    hal: &mut MavlinkHal,
    neutral: &Command,
    link: &Link<'_>,
    lockstep: bool,
    plan_id: u64,
    timeout: Duration,
) -> Result<Start> {
    const PERIOD: Duration = Duration::from_millis(10);
    let since = Instant::now();
    let mut next = since;
    let mut last_time = hal.state().map_or(-1.0, |s| s.time);
    let (mut answered, mut unanswered_since) = (true, Instant::now());
    let mut silent_since: Option<Instant> = None;
    tracing::info!(
        "armed on the ground: waiting up to {:.0} s for the race start",
        timeout.as_secs_f64()
    );
    let mut cycle = 0u64;
    loop {
        cycle += 1;
        if lockstep {
            // One setpoint, one simulator step: a setpoint is sent again only once the last
            // one was answered (or after 2 s, taken for lost), never twice for one step.
            if answered || unanswered_since.elapsed() > Duration::from_secs(2) {
                hal.send(neutral)?;
                answered = false;
                unanswered_since = Instant::now();
            }
            if let Some(s) = hal.wait_state(last_time, Duration::from_millis(50)) {
                last_time = s.time;
                answered = true;
            }
        } else {
            hal.send(neutral)?;
        }
        // Behind after a stall: the next cycle starts now, not in a burst of catch-ups.
        next = (next + PERIOD).max(Instant::now());
        loop {
            let left = next.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            hal.poll(left)?;
        }
        if !cycle.is_multiple_of(10) {
            continue;
        }
        let waited = since.elapsed();
        if hal.link().connected {
            silent_since = None;
        } else if silent_since.get_or_insert_with(Instant::now).elapsed() > Duration::from_secs(3) {
            anyhow::bail!("lost the flight controller for 3 s while armed on the ground");
        }
        if let Some(s) = hal.state() {
            let report = crate::StatusReport {
                t: waited.as_secs_f64(),
                law: None,
                solve_ms: 0.0,
                phase: ipc::PHASE_ARMED,
                flown: (plan_id, waited.as_secs_f64()),
                estimated_mass_kg: f64::NAN,
            };
            link.status.send(status_message(&s, &report, [0, 0, 0, 0]));
        }
        // The heartbeat that says "armed" may trail the arming acknowledgement.
        if waited > Duration::from_secs(1) && !hal.link().armed {
            return Ok(Start::Disarmed(
                "the flight controller disarmed before the start".into(),
            ));
        }
        let why = match ipc::latest_command(link.commands) {
            Some(ipc::COMMAND_START) => return Ok(Start::Race),
            Some(ipc::COMMAND_DISARM) => "disarm command".to_string(),
            Some(_) => "land command before the start".to_string(),
            None if waited > timeout => {
                format!("no race start within {:.0} s", timeout.as_secs_f64())
            }
            None => continue,
        };
        hal.arm(false)?;
        return Ok(Start::Disarmed(why));
    }
}
