//! The control loop around the law, without I/O of its own: it reads the state from a
//! [`Hal`], asks the MPCTC for a command, sends it, and keeps the timing books. The clock is
//! a trait so that a mock clock makes a run reproducible (the determinism test) and a real
//! one paces the process at 100 Hz with absolute deadlines ([`crate::realtime`]).
//!
//! What a late or bad tick does: the reference is always indexed by the clock's *actual*
//! time (never by the tick count), so a late tick is a larger step, not a skipped one; a
//! missing, stale or non-finite state holds the last command (and sends it: the flight
//! controller's offboard failsafe must not see the stream stop); a missed deadline is
//! counted and the schedule restarts from now instead of bursting to catch up.

use crate::mpctc::{Command as LawCommand, Mpctc};
use crate::qp::QpStatus;
use hal::messages::ReportedState;
use hal::{Command, Hal, HalError};
use model::state::State;
use model::trajectory::Trajectory;
use nalgebra::Vector4;

/// Time source of the loop.
pub trait Clock {
    /// Seconds since an arbitrary origin, monotonic.
    fn now(&mut self) -> f64;
    /// Block until `deadline` (same time base). Returns immediately if it has passed.
    fn sleep_until(&mut self, deadline: f64);
}

/// A clock that advances by exactly the period on every sleep and never blocks: runs against
/// a lockstep simulator are then a pure function of their inputs.
#[derive(Clone, Copy, Debug, Default)]
pub struct MockClock {
    pub time: f64,
}

impl Clock for MockClock {
    fn now(&mut self) -> f64 {
        self.time
    }
    fn sleep_until(&mut self, deadline: f64) {
        self.time = self.time.max(deadline);
    }
}

/// A new trajectory and the loop's reference time at which it takes over (its t = 0).
#[derive(Clone, Debug, PartialEq)]
pub struct TrajectorySwitch {
    pub trajectory: Trajectory,
    pub at: f64,
}

/// Where new trajectories come from (a replanning worker over IPC, a test script). Polled
/// once per tick; receiving may allocate, the loop itself does not.
pub trait TrajectorySource {
    fn poll(&mut self) -> Option<TrajectorySwitch>;
    /// The loop refused the switch `poll` just returned (it came after its time): the
    /// source goes on from the plan still flown (default: nothing to undo).
    fn refused(&mut self) {}
    /// The id of the plan flown now (0: not known to the source).
    fn current_plan(&self) -> u64 {
        0
    }
    /// The flown plan's t = 0 is at this loop time (the race's start in the mission).
    fn starts_at(&mut self, _t: f64) {}
    /// A replan of the flown plan has been asked for and is not answered yet: a lockstep
    /// world holds for it (default: never).
    fn awaiting(&self) -> bool {
        false
    }
    /// Stop waiting for the replan asked for.
    fn give_up(&mut self) {}
    /// The replanner has been silent this long beyond its timeout (crashed: the answer
    /// will not come). Default: never.
    fn gone(&mut self) -> Option<std::time::Duration> {
        None
    }
}

/// Where the loop's state comes from each tick: the flight controller's estimate
/// ([`Measured`]) or an onboard estimator that replaces part of it (vision).
pub trait StateSource<H: Hal> {
    /// The state this tick flies on (None: hold the last command).
    fn read(&mut self, hal: &mut H) -> Option<ReportedState>;
    /// `command` just went out: an estimator propagates over the tick that follows.
    fn sent(&mut self, _hal: &mut H, _command: &Command) {}
    /// An onboard estimate's health and books (None: the flight controller's own).
    fn estimate(&self) -> Option<crate::vision::EstimateStatus> {
        None
    }
}

/// The flight controller's own estimate, as it reports it.
pub struct Measured;

impl<H: Hal> StateSource<H> for Measured {
    fn read(&mut self, hal: &mut H) -> Option<ReportedState> {
        hal.state()
    }
}

/// No replanning: the loop flies the trajectory it was given.
pub struct FixedTrajectory;

impl TrajectorySource for FixedTrajectory {
    fn poll(&mut self) -> Option<TrajectorySwitch> {
        None
    }
}

/// What the flight controller is sent (the configuration's `[flightd.controller] command`).
pub use model::spec::CommandKind;

/// The setpoint that holds the vehicle without thrust, in `kind`'s form: what goes out
/// before the first good command, on the ground, and while the flight controller lands.
pub fn neutral_command(kind: CommandKind) -> Command {
    match kind {
        CommandKind::Rates => Command::RatesThrust {
            rates: nalgebra::Vector3::zeros(),
            collective: 0.0,
        },
        CommandKind::RotorThrusts => Command::RotorThrusts(Vector4::zeros()),
    }
}

/// Loop timing, with defaults.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopSettings {
    /// Control period [s] (default 0.01: 100 Hz).
    pub period: f64,
    /// A state older than this (by the flight controller's clock, against the loop's) is
    /// treated as missing [s] (default 0.1).
    pub state_timeout: f64,
    pub command: CommandKind,
    /// Real time: when the flight controller's clock (the time stamps of its states) stands
    /// still against ours by more than this [s], the mission's clock waits with it (None:
    /// never; the default). A real flight controller's clock runs with ours; a simulator on
    /// a stalled host pauses its world, and a reference that ran on would leave the vehicle
    /// behind its own plan (and a replan's switch time ahead of the vehicle).
    pub follow_vehicle_clock: Option<f64>,
    /// A replan offered more than this after its switch time is refused [s] (default 0.05).
    /// It starts where the old plan was at the switch; the vehicle has flown on since, and
    /// a reference that slower replan puts behind it by then is a jump: in real time a
    /// stage-2 replan of a stage-3 plan that came 0.3 s late left the vehicle 3–4 m off.
    pub max_switch_delay: f64,
    /// The longest a state is predicted ahead over the link's latency [s] (default 0.15):
    /// with TIMESYNC's measure, the law runs on the state the command will meet when it
    /// arrives (the state's age by its time stamp plus the one-way latency), and at the
    /// reference time of then.
    pub max_prediction: f64,
}

impl Default for LoopSettings {
    fn default() -> Self {
        LoopSettings {
            period: 0.01,
            state_timeout: 0.1,
            command: CommandKind::Rates,
            follow_vehicle_clock: None,
            max_switch_delay: 0.05,
            max_prediction: 0.15,
        }
    }
}

/// Fixed-size timing statistics (no allocation in the loop): counts, a histogram of the
/// computation time in 10 µs bins up to 10 ms, and the extremes.
#[derive(Clone, Debug, PartialEq)]
pub struct LoopStats {
    pub ticks: u64,
    pub deadline_misses: u64,
    /// Ticks whose computation took longer than the period (what counts in lockstep, where
    /// the loop waits for the simulator and is never late by its clock).
    pub compute_overruns: u64,
    pub held_commands: u64,
    pub max_lateness_s: f64,
    pub max_compute_s: f64,
    /// Computation of the latest tick [s].
    pub last_compute_s: f64,
    compute_histogram: [u32; 1000],
    pub contour_sum: f64,
    pub contour_max: f64,
    pub qp_not_converged: u64,
}

impl Default for LoopStats {
    fn default() -> Self {
        LoopStats {
            ticks: 0,
            deadline_misses: 0,
            compute_overruns: 0,
            held_commands: 0,
            max_lateness_s: 0.0,
            max_compute_s: 0.0,
            last_compute_s: 0.0,
            compute_histogram: [0; 1000],
            contour_sum: 0.0,
            contour_max: 0.0,
            qp_not_converged: 0,
        }
    }
}

impl LoopStats {
    /// Quantile of the computation time [s] (bin upper edge; 10 µs resolution).
    pub fn compute_quantile(&self, q: f64) -> f64 {
        let total: u64 = self.compute_histogram.iter().map(|&c| u64::from(c)).sum();
        if total == 0 {
            return 0.0;
        }
        let target = (q.clamp(0.0, 1.0) * total as f64).ceil().max(1.0) as u64;
        let mut seen = 0u64;
        for (i, &c) in self.compute_histogram.iter().enumerate() {
            seen += u64::from(c);
            if seen >= target {
                return (i + 1) as f64 * 1e-5;
            }
        }
        self.max_compute_s
    }

    fn record_compute(&mut self, seconds: f64) {
        let bin = ((seconds / 1e-5) as usize).min(self.compute_histogram.len() - 1);
        self.compute_histogram[bin] += 1;
        self.max_compute_s = self.max_compute_s.max(seconds);
        self.last_compute_s = seconds;
    }
}

/// One tick's outcome.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tick {
    /// Reference time used [s].
    pub t: f64,
    pub command: Command,
    pub law: Option<LawCommand>,
    pub held: bool,
    /// The tick's computation on the wall clock (state to command, before the send) [s].
    pub compute_s: f64,
}

pub struct ControlLoop<C: Clock> {
    pub settings: LoopSettings,
    pub clock: C,
    pub law: Mpctc,
    pub trajectory: Trajectory,
    pub stats: LoopStats,
    /// Clock time at which the trajectory's t = 0 is (or was) due.
    start: f64,
    next_deadline: f64,
    /// The thrusts the motors deliver (the law's expectation; rotor thrusts are not measured).
    thrusts: Vector4<f64>,
    last_command: Command,
    pending: Option<TrajectorySwitch>,
    pub switches: u64,
    /// Replans refused for coming too late (see [`LoopSettings::max_switch_delay`]).
    pub late_switches: u64,
    /// Our clock minus the vehicle's, when the mission clock last moved with it.
    vehicle_skew: Option<f64>,
    /// Time the mission clock waited for the vehicle's [s].
    pub vehicle_clock_waits_s: f64,
}

impl<C: Clock> ControlLoop<C> {
    /// Fly `trajectory` starting now; `neutral` is sent until the first good command.
    pub fn new(
        settings: LoopSettings,
        mut clock: C,
        law: Mpctc,
        trajectory: Trajectory,
        neutral: Command,
    ) -> ControlLoop<C> {
        let now = clock.now();
        let thrusts = trajectory
            .samples
            .first()
            .map_or(Vector4::zeros(), |s| s.state.f);
        ControlLoop {
            settings,
            clock,
            law,
            trajectory,
            stats: LoopStats::default(),
            start: now,
            next_deadline: now,
            thrusts,
            last_command: neutral,
            pending: None,
            switches: 0,
            late_switches: 0,
            vehicle_skew: None,
            vehicle_clock_waits_s: 0.0,
        }
    }

    /// Reference time now [s].
    pub fn reference_time(&mut self) -> f64 {
        self.clock.now() - self.start
    }

    /// Sleep to the next deadline, then tick. A deadline already past by more than a period
    /// counts as a miss and the schedule restarts from now.
    pub fn wait_and_tick<H: Hal>(&mut self, hal: &mut H) -> Result<Tick, HalError> {
        self.wait_and_tick_on(hal, &mut Measured)
    }

    /// [`Self::wait_and_tick`] on the state `source` gives.
    pub fn wait_and_tick_on<H: Hal, S: StateSource<H>>(
        &mut self,
        hal: &mut H,
        source: &mut S,
    ) -> Result<Tick, HalError> {
        self.next_deadline += self.settings.period;
        self.clock.sleep_until(self.next_deadline);
        let now = self.clock.now();
        let late = now - self.next_deadline;
        self.stats.max_lateness_s = self.stats.max_lateness_s.max(late);
        if late > self.settings.period {
            self.stats.deadline_misses += 1;
            self.next_deadline = now;
        }
        self.tick_on(hal, source)
    }

    /// Take a trajectory that replaces the current one at its switch time (a later offer
    /// supersedes an earlier one that has not taken over yet); refused, counted and `false`
    /// when that time is more than `max_switch_delay` past (or not a number).
    pub fn offer(&mut self, switch: TrajectorySwitch) -> bool {
        let late = self.reference_time() - switch.at;
        if late.is_nan() || late > self.settings.max_switch_delay {
            self.late_switches += 1;
            tracing::warn!(
                late_s = late,
                "replan refused: it came after its switch time; flying on with the current plan"
            );
            return false;
        }
        self.pending = Some(switch);
        true
    }

    /// [`Self::wait_and_tick`] after polling `source` for a new trajectory.
    pub fn wait_and_tick_with<H: Hal, S: TrajectorySource>(
        &mut self,
        hal: &mut H,
        source: &mut S,
    ) -> Result<Tick, HalError> {
        self.take_offer(hal, source);
        self.wait_and_tick(hal)
    }

    /// Poll `source` and offer what it has; a refused (late) trajectory is handed back
    /// (`TrajectorySource::refused`). True when a trajectory was taken to switch to.
    pub fn take_offer<H: Hal, S: TrajectorySource>(&mut self, hal: &mut H, source: &mut S) -> bool {
        let Some(switch) = source.poll() else {
            return false;
        };
        // Lateness on the mission clock as this tick will use it (after a host stall the
        // clock waits for the vehicle's first).
        self.follow_vehicle_clock(hal);
        if self.offer(switch) {
            true
        } else {
            source.refused();
            false
        }
    }

    /// Swap in a pending trajectory whose time has come: the reference clock moves so that
    /// the new trajectory's t = 0 is its switch time; the law searches it from its start, warm.
    fn switch_if_due(&mut self, t: f64) -> f64 {
        let Some(mut p) = self
            .pending
            .take_if(|p| p.at <= t && !p.trajectory.samples.is_empty())
        else {
            return t;
        };
        std::mem::swap(&mut self.trajectory, &mut p.trajectory);
        self.start += p.at;
        self.law.retarget();
        self.switches += 1;
        t - p.at
    }

    /// Move the mission's t = 0 by however long the vehicle's clock stood still against ours
    /// since the last look (beyond the tolerance: receipt jitter never accumulates).
    fn follow_vehicle_clock<H: Hal>(&mut self, hal: &mut H) {
        let Some(tolerance) = self.settings.follow_vehicle_clock else {
            return;
        };
        let (Some(s), Some(age)) = (hal.state(), hal.link().state_age) else {
            return;
        };
        // The vehicle's clock now, assuming it ran at most one period past its latest state:
        // while its states stop coming (a paused simulator), the mission waits at once
        // instead of running ahead and jumping back when they resume.
        let vehicle_now = s.time + age.as_secs_f64().min(self.settings.period);
        let skew = self.clock.now() - vehicle_now;
        if !skew.is_finite() {
            return;
        }
        match self.vehicle_skew {
            Some(before) if skew - before > tolerance => {
                let wait = skew - before;
                self.start += wait;
                self.vehicle_clock_waits_s += wait;
                self.vehicle_skew = Some(skew);
            }
            Some(_) => {}
            None => self.vehicle_skew = Some(skew),
        }
    }

    /// Read, compute, send. Always sends something.
    pub fn tick<H: Hal>(&mut self, hal: &mut H) -> Result<Tick, HalError> {
        self.tick_on(hal, &mut Measured)
    }

    /// [`Self::tick`] on the state `source` gives.
    pub fn tick_on<H: Hal, S: StateSource<H>>(
        &mut self,
        hal: &mut H,
        source: &mut S,
    ) -> Result<Tick, HalError> {
        // Computation is timed on the wall clock whatever the loop's clock is (a mock clock
        // makes the commands reproducible, not the time they take).
        let wall = std::time::Instant::now();
        self.follow_vehicle_clock(hal);
        let t = self.clock.now() - self.start;
        let t = self.switch_if_due(t);
        let state = source.read(hal).filter(|s| {
            s.p.iter()
                .chain(s.q.iter())
                .chain(s.v.iter())
                .chain(s.w.iter())
                .all(|v| v.is_finite())
        });
        // The link's books once per tick: freshness and the prediction read the same.
        let link = hal.link();
        let fresh = state.is_some_and(|_| {
            link.state_age
                .is_none_or(|age| age.as_secs_f64() <= self.settings.state_timeout)
        });
        let mut law = None;
        let command = match state {
            Some(s) if fresh => {
                let x = State {
                    p: s.p,
                    q: s.q,
                    v: s.v,
                    w: s.w,
                    f: self.thrusts,
                }
                .to_vector();
                // Over a measured latency: the state and the reference of when the command
                // arrives (unmeasured, as in lockstep: the state as it is).
                let (x, t_law) = match (link.latency, link.state_age) {
                    (Some(latency), Some(age)) => {
                        let age = age.as_secs_f64();
                        let horizon =
                            (age + latency.as_secs_f64()).min(self.settings.max_prediction);
                        // The reference of the instant predicted to (the state's own
                        // instant is `age` before now).
                        (self.law.predict(&x, horizon), t + (horizon - age))
                    }
                    _ => (x, t),
                };
                let c = self.law.step(&x, &self.trajectory, t_law);
                law = Some(c);
                if c.fresh {
                    self.thrusts = c.expected_thrusts;
                    self.stats.contour_sum += c.contour_error;
                    self.stats.contour_max = self.stats.contour_max.max(c.contour_error);
                    if c.status != QpStatus::Converged {
                        self.stats.qp_not_converged += 1;
                    }
                    Some(match self.settings.command {
                        CommandKind::Rates => Command::RatesThrust {
                            rates: c.body_rates,
                            collective: c.collective,
                        },
                        CommandKind::RotorThrusts => Command::RotorThrusts(c.rotor_thrusts),
                    })
                } else {
                    None
                }
            }
            _ => None,
        };
        let held = command.is_none();
        let command = command.unwrap_or(self.last_command);
        if held {
            self.stats.held_commands += 1;
        }
        self.last_command = command;
        self.stats.ticks += 1;
        let compute = wall.elapsed().as_secs_f64();
        self.stats.record_compute(compute);
        if compute > self.settings.period {
            self.stats.compute_overruns += 1;
        }
        hal.send(&command)?;
        source.sent(hal, &command);
        Ok(Tick {
            t,
            command,
            law,
            held,
            compute_s: compute,
        })
    }

    /// Mean contouring error over the ticks so far [m].
    pub fn mean_contour_error(&self) -> f64 {
        let n = self
            .stats
            .ticks
            .saturating_sub(self.stats.held_commands)
            .max(1);
        self.stats.contour_sum / n as f64
    }
}

#[cfg(test)]
mod tests;
