//! Armed on the ground until the ground station's race start (`controller
//! --wait-for-start`): the ground station's ARM starts the controller this way, its
//! MISSION_START (flightd's START command) lets the take-off begin, and DISARM, LAND or the
//! start timeout disarm the vehicle instead. Meanwhile the neutral setpoint stream goes on
//! (it keeps the flight controller in offboard mode and a lockstep simulator's clock going)
//! and the status reports `Phase::Armed` at 10 Hz. PX4 itself disarms a vehicle left armed
//! on the ground after COM_DISARM_PRFLT (10 s by default): against a real PX4 set it above
//! the start timeout, or the wait ends with "the flight controller disarmed before the start".

use super::{FlownPlan, RunnerError, StatusReport, Supervisor};
use hal::{Command, FlightController};
use ipc::{GroundCommand, Phase};
use std::time::{Duration, Instant};

/// How the wait on the ground ended.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Start {
    /// START came: take off.
    Race,
    /// Disarmed on the ground instead, and why.
    Disarmed(String),
}

/// Wait armed on the ground for the race start (`plan_id` is reported as the plan flown).
pub fn wait_for_start<H, G>(
    hal: &mut H,
    neutral: &Command,
    supervisor: &mut G,
    lockstep: bool,
    plan_id: u64,
    timeout: Duration,
) -> Result<Start, RunnerError>
where
    H: FlightController,
    G: Supervisor<H>,
{
    const PERIOD: Duration = Duration::from_millis(10);
    const LINK_LOSS: Duration = Duration::from_secs(3);
    let since = Instant::now();
    let mut next = since;
    let mut last_time = hal.state().map_or(-1.0, |s| s.time);
    // Lockstep: one setpoint per state the simulator answers with (re-sent after 2 s).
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
        next = (next + PERIOD).max(Instant::now());
        loop {
            let left = next.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            hal.idle(left)?;
        }
        if !cycle.is_multiple_of(10) {
            continue;
        }
        let waited = since.elapsed();
        if hal.link().connected {
            silent_since = None;
        } else {
            let silent = silent_since.get_or_insert_with(Instant::now).elapsed();
            if silent > LINK_LOSS {
                return Err(RunnerError::LinkLost {
                    silent,
                    t: waited.as_secs_f64(),
                });
            }
        }
        let report = StatusReport {
            t: waited.as_secs_f64(),
            law: None,
            solve_ms: 0.0,
            phase: Phase::Armed,
            flown: FlownPlan {
                id: plan_id,
                start: waited.as_secs_f64(),
            },
            estimated_mass_kg: f64::NAN,
            ticks: 0,
            deadline_misses: 0,
            held_commands: 0,
            refused_replans: 0,
            estimate: None,
            link: super::LinkFigures::default(),
        };
        supervisor.status(hal, &report);
        if waited > Duration::from_secs(1) && !hal.link().armed {
            return Ok(Start::Disarmed(
                "the flight controller disarmed before the start".into(),
            ));
        }
        let why = match supervisor.command() {
            Some(GroundCommand::Start) => return Ok(Start::Race),
            Some(GroundCommand::Disarm) => "disarm command".to_string(),
            Some(GroundCommand::Land) => "land command before the start".to_string(),
            None if waited > timeout => {
                format!("no race start within {:.0} s", timeout.as_secs_f64())
            }
            None => continue,
        };
        hal.disarm()?;
        return Ok(Start::Disarmed(why));
    }
}
