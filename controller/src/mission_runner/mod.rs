//! The mission runner: the flight around the law, as one state machine that every flight
//! flies, the `controller` process and the lab tools alike (PX4's `mc_rate_control` is to
//! `lib/rate_control` what the `controller` binary is to this: wiring).
//!
//! ```text
//!  (armed, waiting: start.rs) ──START──▶ take-off ─▶ hover ─▶ race ─▶ hover ─▶ land ─▶ done
//!                                          │  replan offered: switch at its time          ▲
//!                                          │  lockstep and a replan asked: hold the world │
//!                                          ├─ land command ───────────────────────────────┤
//!                                          └─ flight controller left offboard: taken over, no more setpoints
//! ```
//!
//! Take-off, the hovers and the race are one reference trajectory ([`crate::mission`]), so
//! one law flies them; the runner decides what happens around it: replans, the lockstep hold,
//! land commands, the hand-over to the flight controller's landing, a pilot's take-over, and
//! the end. It talks to the vehicle through [`FlightController`], keeps time by a [`Clock`],
//! flies on the state a [`StateSource`] gives, and reports to (and takes commands from) a
//! [`Supervisor`]: the flight stack over iceoryx2 in the process, a recorder in the lab.

mod land;
mod start;
mod summary;
#[cfg(test)]
mod tests;

pub use start::{Start, wait_for_start};
pub use summary::{EstimateSummary, FlightSummary};

use crate::alloc_count::thread_allocations;
use crate::control_loop::{Clock, ControlLoop, StateSource, Tick, TrajectorySource};
use crate::mission::Mission;
use crate::mpctc::Command as LawCommand;
use crate::vision::{EstimateHealth, EstimateStatus, LostReason};
use hal::messages::ReportedState;
use hal::{FcMode, FlightController, HalError};
use ipc::{GroundCommand, Phase};
use model::trajectory::Trajectory;
use std::time::{Duration, Instant};

/// How the runner flies around the law, with defaults.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RunnerSettings {
    /// The vehicle advances only on setpoints (a lockstep simulator): wait for the state
    /// each setpoint produced before the next, and hold the world while a replan is asked
    /// for and unanswered. Default false (real time).
    pub lockstep: bool,
    /// Longest a lockstep hold waits for a replan (default 30 s; a stage-2 replan takes
    /// 0.1–1.5 s here).
    pub replan_wait: Duration,
    /// A link silent this long in flight ends the flight with an error (default 3 s; the
    /// commands go on, held, until then).
    pub link_loss: Duration,
    /// Longest the flight controller's landing may take before the runner stops waiting
    /// for the disarm (default 30 s; 120 s in lockstep, where a slow host stretches it).
    pub land_timeout: Duration,
    /// A status report every this many ticks (default 10: 10 Hz at 100 Hz).
    pub status_every: u64,
    /// A link worse than this ends the race and lands through the flight controller,
    /// rather than racing on: more lost than this fraction in each of two whole seconds, of
    /// the flight controller's frames or of the states (default 0.15;
    /// `LinkStatus::{loss, state_loss}`)...
    pub link_degraded_loss: f64,
    /// ... or a one-way latency above this (default 60 ms: predicting further than that
    /// at race speed is guessing) for `link_degraded_for` (default 0.5 s).
    pub link_degraded_latency: Duration,
    pub link_degraded_for: Duration,
}

impl Default for RunnerSettings {
    fn default() -> Self {
        RunnerSettings {
            lockstep: false,
            replan_wait: Duration::from_secs(30),
            link_loss: Duration::from_secs(3),
            land_timeout: Duration::from_secs(30),
            status_every: 10,
            link_degraded_loss: 0.15,
            link_degraded_latency: Duration::from_millis(60),
            link_degraded_for: Duration::from_millis(500),
        }
    }
}

impl RunnerSettings {
    /// The defaults for a lockstep simulator.
    pub fn lockstep() -> RunnerSettings {
        RunnerSettings {
            lockstep: true,
            land_timeout: Duration::from_secs(120),
            ..RunnerSettings::default()
        }
    }
}

/// The plan being flown and the loop time of its t = 0 (replans move both).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlownPlan {
    pub id: u64,
    pub start: f64,
}

/// What a status report says, at 10 Hz.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StatusReport {
    /// Loop (mission) time [s].
    pub t: f64,
    /// The law's latest command (None while no law ticks: landing, a lockstep hold).
    pub law: Option<LawCommand>,
    pub solve_ms: f64,
    pub phase: Phase,
    pub flown: FlownPlan,
    /// The law's online mass estimate [kg] (NaN when no law flies yet).
    pub estimated_mass_kg: f64,
    pub ticks: u64,
    pub deadline_misses: u64,
    pub held_commands: u64,
    pub refused_replans: u64,
    /// The onboard estimate's health and books, when the runner flies on one.
    pub estimate: Option<EstimateStatus>,
    /// The flight controller's link: loss fraction and latency [ms] (NaN until measured),
    /// and whether it ended the race.
    pub link: LinkFigures,
}

/// The link to the flight controller as the runner last measured it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LinkFigures {
    pub loss: f64,
    pub latency_ms: f64,
    pub out_of_order: u64,
    pub degraded: bool,
}

impl Default for LinkFigures {
    fn default() -> Self {
        LinkFigures {
            loss: f64::NAN,
            latency_ms: f64::NAN,
            out_of_order: 0,
            degraded: false,
        }
    }
}

impl StatusReport {
    /// The report as the flight stack's message, with the vehicle's reported state.
    pub fn to_message(&self, s: &ReportedState) -> ipc::ControllerStatus {
        ipc::ControllerStatus {
            time_s: self.t,
            position: [s.p.x, s.p.y, s.p.z],
            attitude: [s.q[0], s.q[1], s.q[2], s.q[3]],
            velocity: [s.v.x, s.v.y, s.v.z],
            contour_error_m: self.law.map_or(f64::NAN, |c| c.contour_error),
            lag_error_m: self.law.map_or(f64::NAN, |c| c.lag_error),
            solve_ms: self.solve_ms,
            ticks: self.ticks,
            deadline_misses: self.deadline_misses,
            held_commands: self.held_commands,
            plan_id: self.flown.id,
            plan_time_s: self.t - self.flown.start,
            estimated_mass_kg: self.estimated_mass_kg,
            version: ipc::PROTOCOL_VERSION,
            phase: self.phase.into(),
            pid: std::process::id(),
            refused_replans: u32::try_from(self.refused_replans).unwrap_or(u32::MAX),
            estimate_health: self
                .estimate
                .map_or(ipc::estimate_health::NONE, |e| e.health.code()),
            estimate_sigma_m: self.estimate.map_or(f64::NAN, |e| e.position_sigma_m),
            estimate_blind_s: self.estimate.map_or(f64::NAN, |e| e.blind_s),
            fixes_taken: self
                .estimate
                .map_or(0, |e| u32::try_from(e.fixes_taken).unwrap_or(u32::MAX)),
            fixes_rejected: self
                .estimate
                .map_or(0, |e| u32::try_from(e.fixes_rejected).unwrap_or(u32::MAX)),
            corners_refused: self
                .estimate
                .map_or(0, |e| u32::try_from(e.corners_refused).unwrap_or(u32::MAX)),
            link_loss: self.link.loss,
            link_latency_ms: self.link.latency_ms,
            link_out_of_order: u32::try_from(self.link.out_of_order).unwrap_or(u32::MAX),
            link_degraded: u32::from(self.link.degraded),
        }
    }
}

/// Whether the flight goes on after a tick.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Flow {
    Continue,
    /// End the flight here, without landing (a lab tool saw the vehicle crash).
    Stop,
}

/// The flight stack around the runner: commands from the ground station in, status out;
/// in the lab, an observer of every tick. Every method has a do-nothing default.
pub trait Supervisor<H> {
    /// The newest command waiting, if any (polled at the status rate).
    fn command(&mut self) -> Option<GroundCommand> {
        None
    }
    /// A status report; nothing here may stop the flight.
    fn status(&mut self, _hal: &mut H, _report: &StatusReport) {}
    /// After every tick of the law, with the reference it flew.
    fn after_tick(&mut self, _hal: &mut H, _tick: &Tick, _reference: &Trajectory) -> Flow {
        Flow::Continue
    }
}

/// No flight stack: nobody reports, nobody commands.
pub struct Unsupervised;

impl<H> Supervisor<H> for Unsupervised {}

/// How the flight ended (every ending that is not an error).
#[derive(Clone, Debug, PartialEq)]
pub enum Ending {
    /// The mission's trajectory ran out; the flight controller landed.
    Finished,
    /// A land command ended the race early; the flight controller landed.
    LandCommand,
    /// The flight controller left offboard mode in flight (a pilot's take-over or a
    /// failsafe) for this mode: no more setpoints and no mode change from us.
    TakenOver(FcMode),
    /// The supervisor stopped the flight (a lab tool's crash).
    Stopped,
    /// The onboard estimate was lost: the race ended there and the flight controller
    /// landed on its own estimate.
    EstimateLost(LostReason),
    /// The link stayed worse than its bounds (`RunnerSettings::link_degraded_*`): the race
    /// ended there and the flight controller landed. Loss fraction and latency [s].
    LinkDegraded { loss: f64, latency_s: f64 },
}

/// The flight's outcome, beyond the loop's own books.
#[derive(Clone, Debug, PartialEq)]
pub struct Outcome {
    pub ending: Ending,
    /// The flight controller disarmed (landed) by the end.
    pub landed: bool,
    /// Ticks of the law in flight (before the landing).
    pub ticks_in_flight: u64,
    /// Heap allocations on the loop's thread in those ticks after the first, replans' apart
    /// (0 with the counting allocator once running; always 0 without it).
    pub loop_allocations: u64,
    /// Allocations of taking over replans (their trajectories).
    pub replan_allocations: u64,
    /// The flight's duration [s]: by the vehicle's clock in lockstep, the wall's otherwise.
    pub flight_time_s: f64,
    /// The link's state at the end.
    pub link: hal::LinkStatus,
}

/// What ends a flight as a fault (a refused or broken link is the HAL's).
#[derive(Debug, thiserror::Error)]
pub enum RunnerError {
    #[error(transparent)]
    Hal(#[from] HalError),
    #[error("the simulator stopped answering at t = {t:.2} s")]
    SimulatorSilent { t: f64 },
    #[error("lost the flight controller for {silent:?} at t = {t:.2} s")]
    LinkLost { silent: Duration, t: f64 },
    #[error("the flight controller disarmed in flight (mode {mode:?}) at t = {t:.2} s")]
    DisarmedInFlight { mode: FcMode, t: f64 },
}

/// One mission, flown: the control loop, the mission's timing and the runner's books.
pub struct MissionRunner<C: Clock> {
    pub control: ControlLoop<C>,
    pub mission: Mission,
    pub settings: RunnerSettings,
    flown: FlownPlan,
    /// The plan of the latest accepted offer; becomes `flown` when the loop switches.
    offered: FlownPlan,
    /// The vehicle's time of the latest state waited for (lockstep).
    vehicle_time: f64,
    /// The state source's estimate after the latest tick (None: the flight controller's).
    estimate: Option<EstimateStatus>,
    /// The flight controller's link, as the latest tick measured it.
    link: LinkFigures,
}

impl<C: Clock> MissionRunner<C> {
    /// Fly `mission` with `control`, which must fly `mission.trajectory`.
    pub fn new(
        control: ControlLoop<C>,
        mission: Mission,
        settings: RunnerSettings,
    ) -> MissionRunner<C> {
        let flown = FlownPlan {
            id: 0,
            start: mission.race_start,
        };
        MissionRunner {
            control,
            mission,
            settings,
            flown,
            offered: flown,
            vehicle_time: -1.0,
            estimate: None,
            link: LinkFigures::default(),
        }
    }

    /// The plan flown now.
    pub fn flown(&self) -> FlownPlan {
        self.flown
    }

    /// The phase at loop time `t` while the law flies: the take-off (and hover) until the
    /// race starts, unless a replan took over (its clock starts at zero), then the race.
    pub fn phase_at(&self, t: f64) -> Phase {
        if t < self.mission.race_start && self.flown.start > 0.0 {
            Phase::Takeoff
        } else {
            Phase::Race
        }
    }

    /// The status now; `ticking`: the law ticks (its latest computation is the tick's,
    /// held or not), else 0 ms.
    fn report(
        &mut self,
        phase: Phase,
        law: Option<LawCommand>,
        t: f64,
        ticking: bool,
    ) -> StatusReport {
        let s = &self.control.stats;
        StatusReport {
            t,
            law,
            solve_ms: if ticking { s.last_compute_s * 1e3 } else { 0.0 },
            phase,
            flown: self.flown,
            estimated_mass_kg: self.control.law.estimated_parameters().0,
            ticks: s.ticks,
            deadline_misses: s.deadline_misses,
            held_commands: s.held_commands,
            refused_replans: self.control.late_switches,
            estimate: self.estimate,
            link: self.link,
        }
    }

    /// Fly the mission from its first tick to the end, and land. `plans` offers replans,
    /// `state` gives the state flown on, `supervisor` reports and commands.
    pub fn fly<H, S, P, G>(
        &mut self,
        hal: &mut H,
        state: &mut S,
        plans: &mut P,
        supervisor: &mut G,
    ) -> Result<Outcome, RunnerError>
    where
        H: FlightController,
        S: StateSource<H>,
        P: TrajectorySource,
        G: Supervisor<H>,
    {
        let started = Instant::now();
        plans.starts_at(self.mission.race_start);
        self.flown = FlownPlan {
            id: plans.current_plan(),
            start: self.mission.race_start,
        };
        self.offered = self.flown;
        let mut switches = self.control.switches;
        let mut race_reported = false;
        // Counted from the end of the first tick (the law's first step sets up what it
        // keeps): "once running".
        let mut alloc_before = thread_allocations();
        let mut replan_allocations = 0u64;
        // Replans' allocations before that point are not the loop's either.
        let mut replan_before_first = 0u64;
        let mut ticks_in_flight = 0u64;
        let mut silent_since: Option<Instant> = None;
        let mut degraded_since: Option<Instant> = None;
        let every = self.settings.status_every.max(1);
        // The end moves with replans: fly until the current trajectory (with its hover) ends.
        let mut ending = Ending::Finished;
        while self.control.reference_time() < self.control.trajectory.duration() {
            // The pilot (or a failsafe) has the vehicle: not one more setpoint or mode change.
            if let Some(mode) = hal.link().taken_over {
                ending = Ending::TakenOver(mode);
                break;
            }
            // 1. Replans: take what is offered; in lockstep, hold the world for one asked.
            let replan_alloc_before = thread_allocations();
            if self.control.take_offer(hal, plans) {
                self.offered = FlownPlan {
                    id: plans.current_plan(),
                    start: 0.0,
                };
            }
            let land_in_hold =
                self.settings.lockstep && self.hold_for_replan(hal, plans, supervisor);
            replan_allocations += thread_allocations() - replan_alloc_before;
            if land_in_hold {
                tracing::warn!("land command while waiting for a replan: ending the race here");
                ending = Ending::LandCommand;
                break;
            }
            // 2. Lockstep: one setpoint advanced the world one period; wait for its state.
            if self.settings.lockstep {
                match hal.wait_state(self.vehicle_time, Duration::from_secs(2)) {
                    Some(s) => self.vehicle_time = s.time,
                    None => {
                        return Err(RunnerError::SimulatorSilent {
                            t: self.vehicle_time,
                        });
                    }
                }
            }
            // 3. The law's tick (it always sends: held when the state is missing or bad).
            let tick = match self.control.wait_and_tick_on(hal, state) {
                Ok(tick) => tick,
                Err(HalError::TakenOver(mode)) => {
                    ending = Ending::TakenOver(mode);
                    break;
                }
                Err(e) => return Err(e.into()),
            };
            ticks_in_flight += 1;
            if ticks_in_flight == 1 {
                alloc_before = thread_allocations();
                replan_before_first = replan_allocations;
            }
            // 4. The link: held commands go out while it is silent, for a while; a link that
            // stays worse than its bounds ends the race (the flight controller lands).
            let link = hal.link();
            // The sequence numbers see a link bad from the start; the states missing against
            // the handshake's rate, a link that became bad.
            let (loss, latency) = (
                link.state_loss.unwrap_or(0.0).max(link.loss.unwrap_or(0.0)),
                link.latency.unwrap_or(Duration::ZERO),
            );
            self.link.loss = if link.loss.is_some() || link.state_loss.is_some() {
                loss
            } else {
                f64::NAN
            };
            self.link.out_of_order = link.out_of_order_states;
            self.link.latency_ms = link.latency.map_or(f64::NAN, |l| l.as_secs_f64() * 1e3);
            let lossy = loss > self.settings.link_degraded_loss;
            if !self.settings.lockstep && (lossy || latency > self.settings.link_degraded_latency) {
                let since = *degraded_since.get_or_insert_with(Instant::now);
                // The loss is already over two seconds; the latency must last.
                if lossy || since.elapsed() > self.settings.link_degraded_for {
                    tracing::warn!(
                        t = tick.t,
                        loss,
                        latency_ms = latency.as_secs_f64() * 1e3,
                        "the link to the flight controller is degraded: ending the race, the flight controller lands"
                    );
                    self.link.degraded = true;
                    ending = Ending::LinkDegraded {
                        loss,
                        latency_s: latency.as_secs_f64(),
                    };
                    break;
                }
            } else {
                degraded_since = None;
            }
            if link.connected {
                silent_since = None;
            } else {
                let silent = silent_since.get_or_insert_with(Instant::now).elapsed();
                if silent > self.settings.link_loss {
                    return Err(RunnerError::LinkLost { silent, t: tick.t });
                }
            }
            if self.control.switches != switches {
                switches = self.control.switches;
                self.flown = self.offered;
                tracing::info!(plan = self.flown.id, "switched to the replanned trajectory");
            }
            if supervisor.after_tick(hal, &tick, &self.control.trajectory) == Flow::Stop {
                ending = Ending::Stopped;
                break;
            }
            // A lost estimate is not flown on, not for one more tick towards a gate.
            self.estimate = state.estimate();
            if let Some(EstimateStatus {
                health: EstimateHealth::Lost(reason),
                position_sigma_m,
                ..
            }) = self.estimate
            {
                tracing::warn!(
                    t = tick.t,
                    sigma_m = position_sigma_m,
                    "the vision estimate is lost ({}): ending the race, the flight controller lands",
                    reason.describe()
                );
                let report = self.report(self.phase_at(tick.t), tick.law, tick.t, true);
                supervisor.status(hal, &report);
                ending = Ending::EstimateLost(reason);
                break;
            }
            // 5. At the status rate: the ground station's land command, then the report.
            if ticks_in_flight.is_multiple_of(every) {
                if supervisor.command() == Some(GroundCommand::Land) {
                    tracing::warn!(t = tick.t, "land command: ending the race here");
                    ending = Ending::LandCommand;
                    break;
                }
                let report = self.report(self.phase_at(tick.t), tick.law, tick.t, true);
                supervisor.status(hal, &report);
            }
            if !race_reported && tick.t >= self.mission.race_start {
                race_reported = true;
                let link = hal.link();
                tracing::info!(
                    latency_ms = link.latency.map(|l| l.as_secs_f64() * 1e3),
                    state_age_ms = link.state_age.map(|a| a.as_secs_f64() * 1e3),
                    loss = link.loss,
                    "race started"
                );
            }
            let link = hal.link();
            if link.connected && !link.armed && tick.t > 1.0 {
                return Err(RunnerError::DisarmedInFlight {
                    mode: link.mode,
                    t: tick.t,
                });
            }
        }
        let loop_allocations =
            thread_allocations() - alloc_before - (replan_allocations - replan_before_first);
        let books = (ticks_in_flight, loop_allocations, replan_allocations);
        if matches!(
            ending,
            Ending::Finished
                | Ending::LandCommand
                | Ending::EstimateLost(_)
                | Ending::LinkDegraded { .. }
        ) {
            if ending == Ending::Finished {
                tracing::info!("race finished; landing");
            }
            match self.land(hal, supervisor) {
                Ok(landed) => return Ok(self.outcome(hal, ending, landed, books, started)),
                // The pilot took over as the race ended: theirs, as at any other moment.
                Err(RunnerError::Hal(HalError::TakenOver(mode))) => {
                    ending = Ending::TakenOver(mode)
                }
                Err(e) => return Err(e),
            }
        }
        if let Ending::TakenOver(mode) = &ending {
            tracing::warn!(
                t = self.control.reference_time(),
                "the flight controller left offboard mode for {mode:?} (a pilot's take-over or a failsafe): the race ends here, and the controller sends no more setpoints and no mode change"
            );
        }
        let landed = !hal.link().armed;
        Ok(self.outcome(hal, ending, landed, books, started))
    }

    fn outcome<H: hal::Hal>(
        &self,
        hal: &H,
        ending: Ending,
        landed: bool,
        (ticks_in_flight, loop_allocations, replan_allocations): (u64, u64, u64),
        started: Instant,
    ) -> Outcome {
        Outcome {
            link: hal.link(),
            ending,
            landed,
            ticks_in_flight,
            loop_allocations,
            replan_allocations,
            flight_time_s: if self.settings.lockstep {
                self.vehicle_time
            } else {
                started.elapsed().as_secs_f64()
            },
        }
    }

    /// Lockstep: hold the simulated world while a replan of the flown plan is unanswered
    /// (no setpoint, no step), so that the replan meets its switch time. The status goes on
    /// at 10 Hz meanwhile (the daemon takes a silent controller for hung); a land command
    /// ends the hold (true), as does a replanner gone silent (crashed: its answer will not
    /// come) or `replan_wait`.
    fn hold_for_replan<H, P, G>(&mut self, hal: &mut H, plans: &mut P, supervisor: &mut G) -> bool
    where
        H: FlightController,
        P: TrajectorySource,
        G: Supervisor<H>,
    {
        if !plans.awaiting() {
            return false;
        }
        let since = Instant::now();
        let mut last_status = since;
        let now = self.control.reference_time();
        let phase = self.phase_at(now);
        while plans.awaiting() && since.elapsed() < self.settings.replan_wait {
            if supervisor.command() == Some(GroundCommand::Land) {
                plans.give_up();
                return true;
            }
            std::thread::sleep(Duration::from_millis(2));
            if self.control.take_offer(hal, plans) {
                self.offered = FlownPlan {
                    id: plans.current_plan(),
                    start: 0.0,
                };
            }
            self.report_without_law(hal, supervisor, &mut last_status, phase, false);
            if let Some(silence) = plans.gone() {
                tracing::warn!(
                    "the planner worker has sent no heartbeat for {silence:.1?}: flying on without the replan"
                );
                plans.give_up();
            }
        }
        if plans.awaiting() {
            tracing::warn!(
                "no answer to the replan within {:?}; flying on",
                self.settings.replan_wait
            );
            plans.give_up();
        }
        false
    }

    /// The 10 Hz status while no law ticks (landing, a lockstep hold), by the wall clock
    /// unless `due` already: `last` is when the last one went out.
    fn report_without_law<H, G: Supervisor<H>>(
        &mut self,
        hal: &mut H,
        supervisor: &mut G,
        last: &mut Instant,
        phase: Phase,
        due: bool,
    ) {
        if !due && last.elapsed() < Duration::from_millis(100) {
            return;
        }
        *last = Instant::now();
        let t = self.control.reference_time();
        let report = self.report(phase, None, t, false);
        supervisor.status(hal, &report);
    }
}
