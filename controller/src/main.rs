//! `controller`: the 100 Hz flight process. It reads `flightd.toml`, opens the MAVLink link
//! to the flight controller (or `sim`), takes off, flies a race trajectory with the MPCTC,
//! hovers, and hands over to the flight controller's landing. The law and the loop are the
//! library's; this file only wires them: configuration, link, real-time setup, reporting.

use anyhow::{Context, Result, bail};
use clap::Parser;
use controller::alloc_count::{Counting, thread_allocations};
use controller::mission::{MissionSettings, mission};
use controller::mpctc::{Mpctc, MpctcSettings};
use controller::realtime::{MonotonicClock, enable};
use controller::runner::{Clock, CommandKind, ControlLoop, LoopSettings, MockClock};
use hal::messages::px4;
use hal::{Command, Hal, HalError, HalSettings, MavlinkHal};
use model::config;
use model::trajectory::Trajectory;
use nalgebra::{Vector3, Vector4};
use serde::Serialize;
use std::path::PathBuf;
use std::time::{Duration, Instant};

mod outbox;
mod plans;
mod start;

#[global_allocator]
static ALLOCATOR: Counting = Counting;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "MPCTC flight process: take off, race a trajectory, land"
)]
struct Cli {
    /// The daemon configuration (vehicle, link, controller settings).
    #[arg(long, default_value = "configs/flightd.toml")]
    config: PathBuf,
    /// The race trajectory (CSV from `flightd plan --out`), starting and ending at rest.
    #[arg(
        long,
        required_unless_present = "ipc_instance",
        conflicts_with = "ipc_instance"
    )]
    trajectory: Option<PathBuf>,
    /// Take the race trajectory from the planner worker of this flight-stack instance
    /// (iceoryx2 plan-result service) instead of a file.
    #[arg(long)]
    ipc_instance: Option<String>,
    /// How long to wait for the planner worker's trajectory [s] (a perception plan, stage 3,
    /// may take the worker two minutes).
    #[arg(long, default_value_t = 180.0)]
    plan_timeout: f64,
    /// MAVLink address of the flight controller (overrides `flightd.link.address`).
    #[arg(long)]
    mavlink: Option<String>,
    /// The simulator advances only on setpoints: pace by its clock, not the wall clock.
    #[arg(long)]
    lockstep: bool,
    /// First-order motor time constant [s] the commands compensate (0: none).
    #[arg(long, default_value_t = 0.0)]
    motor_time_constant: f64,
    /// Print one JSON object with the flight's figures at the end.
    #[arg(long)]
    json: bool,
    /// Arm, then wait on the ground for the ground station's race start (flightd's START
    /// command; DISARM or LAND disarm instead) before taking off.
    #[arg(long, requires = "ipc_instance")]
    wait_for_start: bool,
    /// How long to wait armed on the ground for the race start before disarming [s].
    #[arg(long, default_value_t = 60.0)]
    start_timeout: f64,
    /// Die with the parent process (for supervisors and tests).
    #[arg(long, hide = true)]
    exit_with_parent: bool,
}

/// The figures printed at the end (JSON field names are a contract).
#[derive(Serialize, Debug, Default)]
struct FlightSummary {
    ticks: u64,
    deadline_misses: u64,
    /// Ticks whose computation exceeded the control period.
    compute_overruns: u64,
    held_commands: u64,
    /// Replans that took over, and replans refused for arriving after their switch time.
    replans_flown: u64,
    refused_replans: u64,
    qp_not_converged: u64,
    tick_compute_median_ms: f64,
    tick_compute_p99_ms: f64,
    tick_compute_max_ms: f64,
    max_lateness_ms: f64,
    /// Real time: how long the mission clock waited for the vehicle's (a stalled simulator).
    vehicle_clock_waits_s: f64,
    mean_contour_err_m: f64,
    max_contour_err_m: f64,
    race_time_s: f64,
    flight_time_s: f64,
    landed: bool,
    /// The race was ended early by a land command (from the ground station via flightd).
    landed_on_command: bool,
    /// Heap allocations per tick on the control loop's thread (law, MAVLink link, status
    /// hand-over; the status is published from a thread of its own): 0 once running.
    loop_allocations_per_tick: f64,
    /// Allocations of taking over replans (their trajectories), not in the ticks above.
    replan_allocations: u64,
    realtime: String,
    /// With `--wait-for-start`: disarmed on the ground instead of racing, and why.
    disarmed_before_start: Option<String>,
    /// The flight controller left offboard mode in flight (a pilot's take-over or a
    /// failsafe) and the mode it went to: the controller stopped commanding there.
    taken_over: Option<String>,
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    if let Err(e) = run(Cli::parse()) {
        eprintln!("controller: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    if cli.exit_with_parent {
        // SAFETY: prctl with PR_SET_PDEATHSIG takes a signal number and has no memory effects.
        unsafe {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
        }
    }
    if !(cli.motor_time_constant.is_finite() && cli.motor_time_constant >= 0.0) {
        bail!("--motor-time-constant must be a non-negative number of seconds");
    }
    if !(cli.start_timeout.is_finite() && cli.start_timeout > 0.0) {
        bail!("--start-timeout must be a positive number of seconds");
    }
    let cfg = config::load_daemon(&cli.config)?;
    // With a flight-stack instance, the status goes to the daemon (and its ground station),
    // and commands come from it: subscribed before the (long) wait for the plan.
    let status_node = match &cli.ipc_instance {
        Some(instance) => {
            let outbox = outbox::StatusOutbox::start(instance)?;
            let node = ipc::node("controller-commands")?;
            let commands = ipc::command_subscriber(&node, instance)?;
            Some((node, outbox, commands))
        }
        None => None,
    };
    let status = status_node.as_ref().map(|(_, o, c)| Link {
        status: o,
        commands: c,
    });
    let mut plan_source: Option<plans::IpcPlans> = None;
    let race = match (&cli.trajectory, &cli.ipc_instance) {
        (Some(path), _) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read {}", path.display()))?;
            Trajectory::from_csv(&text)
                .map_err(anyhow::Error::msg)
                .with_context(|| format!("{}", path.display()))?
        }
        (None, Some(instance)) => {
            let (mut source, race) = plans::IpcPlans::first(instance, cli.plan_timeout)?;
            if cli.lockstep {
                let worker_timeout = cfg.supervisor.heartbeat_timeout_s;
                source.watch_requests(instance, Duration::from_secs_f64(worker_timeout))?;
            }
            plan_source = Some(source);
            race
        }
        (None, None) => bail!("give --trajectory FILE or --ipc-instance NAME"),
    };
    let vehicle = cfg.vehicle.clone();
    let kind = match cfg.controller.command.as_str() {
        "rotor_thrusts" => CommandKind::RotorThrusts,
        _ => CommandKind::Rates,
    };
    let neutral = match kind {
        CommandKind::Rates => Command::RatesThrust {
            rates: Vector3::zeros(),
            collective: 0.0,
        },
        CommandKind::RotorThrusts => Command::RotorThrusts(Vector4::zeros()),
    };
    let address = cli.mavlink.clone().unwrap_or(cfg.link.address.clone());
    let mut hal = MavlinkHal::open(
        &address,
        HalSettings {
            system_id: cfg.link.system_id,
            component_id: cfg.link.component_id,
            target_system: cfg.link.target_system_id,
            timeout: Duration::from_secs_f64(cfg.link.timeout_s),
            // A state per tick at least; in lockstep the state comes once per setpoint.
            min_state_rate_hz: if cli.lockstep {
                0.0
            } else {
                cfg.controller.rate_hz
            },
            ..HalSettings::default()
        },
        &vehicle,
    )?;
    let realtime = if cfg.controller.realtime && !cli.lockstep {
        let r = enable(i32::from(cfg.controller.priority));
        let mut notes = Vec::new();
        match &r.fifo {
            Ok(p) => notes.push(format!("SCHED_FIFO {p}")),
            Err(e) => {
                tracing::warn!("{e}");
                notes.push("no SCHED_FIFO".into());
            }
        }
        match &r.memory_locked {
            Ok(()) => notes.push("memory locked".into()),
            Err(e) => {
                tracing::warn!("{e}");
                notes.push("memory not locked".into());
            }
        }
        notes.join(", ")
    } else {
        "not requested".into()
    };
    hal.handshake(&neutral, Duration::from_secs(20))
        .context("handshake with the flight controller")?;
    if cli.wait_for_start
        && let Some(link) = status.as_ref()
    {
        let plan_id = plan_source.as_ref().map_or(0, |p| p.current);
        let timeout = Duration::from_secs_f64(cli.start_timeout);
        if let start::Start::Disarmed(why) =
            start::wait_for_start(&mut hal, &neutral, link, cli.lockstep, plan_id, timeout)?
        {
            tracing::warn!("disarmed on the ground: {why}");
            let summary = FlightSummary {
                landed: true,
                realtime,
                disarmed_before_start: Some(why.clone()),
                ..FlightSummary::default()
            };
            if cli.json {
                println!("{}", serde_json::to_string(&summary)?);
            } else {
                println!("disarmed on the ground without racing: {why}");
            }
            return Ok(());
        }
        tracing::info!("race start from the ground station");
    }
    let ground = hal
        .wait_state(-1.0, Duration::from_secs(5))
        .context("no state from the flight controller after arming")?;
    let ground_yaw = controller::mission::yaw_of(&ground.q);
    let m = mission(
        &vehicle,
        ground.p,
        ground_yaw,
        &race,
        &MissionSettings::default(),
    )?;
    tracing::info!(
        race_start = m.race_start,
        race_end = m.race_end,
        "taking off; the race starts {:.1} s from now",
        m.race_start
    );
    let law = Mpctc::new(
        &vehicle,
        MpctcSettings {
            period: 1.0 / cfg.controller.rate_hz,
            weights: cfg.controller.weights.clone(),
            motor_time_constant: cli.motor_time_constant,
            ..MpctcSettings::default()
        },
    );
    let settings = LoopSettings {
        period: 1.0 / cfg.controller.rate_hz,
        command: kind,
        // In lockstep the loop's clock is the simulator's already.
        follow_vehicle_clock: (!cli.lockstep).then_some(0.005),
        ..LoopSettings::default()
    };
    let summary = if cli.lockstep {
        fly(
            &mut hal,
            ControlLoop::new(
                settings,
                MockClock::default(),
                law,
                m.trajectory.clone(),
                neutral,
            ),
            &m,
            true,
            status.as_ref(),
            plan_source.as_mut(),
        )?
    } else {
        fly(
            &mut hal,
            ControlLoop::new(
                settings,
                MonotonicClock::new(),
                law,
                m.trajectory.clone(),
                neutral,
            ),
            &m,
            false,
            status.as_ref(),
            plan_source.as_mut(),
        )?
    };
    let summary = FlightSummary {
        realtime,
        ..summary
    };
    if cli.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        println!(
            "flight: {:.1} s ({:.2} s race), landed: {}; contouring error mean {:.3} m, max {:.3} m",
            summary.flight_time_s,
            summary.race_time_s,
            summary.landed,
            summary.mean_contour_err_m,
            summary.max_contour_err_m
        );
        println!(
            "{} ticks: compute median {:.3} ms, p99 {:.3} ms, max {:.3} ms; {} deadline misses (latest {:.1} ms), {} held; replans: {} flown, {} refused as late; real time: {}",
            summary.ticks,
            summary.tick_compute_median_ms,
            summary.tick_compute_p99_ms,
            summary.tick_compute_max_ms,
            summary.deadline_misses,
            summary.max_lateness_ms,
            summary.held_commands,
            summary.replans_flown,
            summary.refused_replans,
            summary.realtime
        );
    }
    Ok(())
}

/// What one status report says beyond the loop's own books.
pub(crate) struct StatusReport {
    t: f64,
    law: Option<controller::mpctc::Command>,
    solve_ms: f64,
    phase: u32,
    /// The plan being flown and the loop time of its t = 0.
    flown: (u64, f64),
    /// The law's online mass estimate [kg] (NaN when no law flies yet).
    estimated_mass_kg: f64,
}

/// 10 Hz status for the daemon, handed to the status thread (which logs a failure to
/// publish; nothing here can stop the flight).
fn publish_status<C: Clock>(
    outbox: &outbox::StatusOutbox,
    hal: &mut MavlinkHal,
    control: &ControlLoop<C>,
    r: StatusReport,
) {
    let Some(s) = hal.state() else { return };
    let books = [
        control.stats.ticks,
        control.stats.deadline_misses,
        control.stats.held_commands,
        control.late_switches,
    ];
    outbox.send(status_message(&s, &r, books));
}

/// The status message from the vehicle's reported state, the report, and the loop's books
/// (ticks, deadline misses, held commands, refused replans).
pub(crate) fn status_message(
    s: &hal::ReportedState,
    r: &StatusReport,
    [ticks, deadline_misses, held_commands, refused_replans]: [u64; 4],
) -> ipc::ControllerStatus {
    ipc::ControllerStatus {
        time_s: r.t,
        position: [s.p.x, s.p.y, s.p.z],
        attitude: [s.q[0], s.q[1], s.q[2], s.q[3]],
        velocity: [s.v.x, s.v.y, s.v.z],
        contour_error_m: r.law.map_or(f64::NAN, |c| c.contour_error),
        lag_error_m: r.law.map_or(f64::NAN, |c| c.lag_error),
        solve_ms: r.solve_ms,
        ticks,
        deadline_misses,
        held_commands,
        plan_id: r.flown.0,
        plan_time_s: r.t - r.flown.1,
        estimated_mass_kg: r.estimated_mass_kg,
        version: ipc::PROTOCOL_VERSION,
        phase: r.phase,
        pid: std::process::id(),
        refused_replans: u32::try_from(refused_replans).unwrap_or(u32::MAX),
    }
}

/// The flight stack's side of the shared memory: status out, commands in.
pub(crate) struct Link<'a> {
    pub status: &'a outbox::StatusOutbox,
    pub commands: &'a ipc::CommandSubscriber,
}

/// The 10 Hz status while no law ticks (landing, a lockstep hold): `last` is when the last
/// one went out.
fn report_without_law<C: Clock>(
    status: Option<&outbox::StatusOutbox>,
    hal: &mut MavlinkHal,
    control: &mut ControlLoop<C>,
    last: &mut Instant,
    phase: u32,
    flown: (u64, f64),
) {
    let Some(publisher) = status else { return };
    if last.elapsed() < Duration::from_millis(100) {
        return;
    }
    *last = Instant::now();
    let report = StatusReport {
        t: control.reference_time(),
        law: None,
        solve_ms: 0.0,
        phase,
        flown,
        estimated_mass_kg: control.law.estimated_parameters().0,
    };
    publish_status(publisher, hal, control, report);
}

/// The mission's phase at loop time `t` while the law flies: the take-off (and hover) until
/// the race starts, unless a replan took over (its clock starts at zero), then the race.
fn phase_at(t: f64, m: &controller::mission::Mission, flown: (u64, f64)) -> u32 {
    if t < m.race_start && flown.1 > 0.0 {
        ipc::PHASE_TAKEOFF
    } else {
        ipc::PHASE_RACE
    }
}

/// Longest the lockstep world waits for a replan (a stage-2 replan takes 0.1–1.5 s here).
const LOCKSTEP_REPLAN_WAIT: Duration = Duration::from_secs(30);

/// Lockstep: hold the simulated world while a replan of the flown plan is unanswered (no
/// setpoint, no step), as it waits for every tick, so that the replan meets its switch time.
/// The status goes on at 10 Hz meanwhile (the daemon takes a silent controller for hung),
/// and a land command ends the hold, as does a planner worker without heartbeats (crashed:
/// its answer will not come). Returns the plan offered, if one came, and whether a
/// land command came.
fn hold_for_replan<C: Clock>(
    plans: &mut plans::IpcPlans,
    control: &mut ControlLoop<C>,
    hal: &mut MavlinkHal,
    link: Option<&Link<'_>>,
    flown: (u64, f64),
    phase: u32,
) -> (Option<(u64, f64)>, bool) {
    let since = Instant::now();
    let mut last_status = since;
    let mut offered = None;
    let status = link.map(|l| l.status);
    while plans.awaiting_replan() && since.elapsed() < LOCKSTEP_REPLAN_WAIT {
        if link.is_some_and(|l| ipc::land_requested(l.commands)) {
            plans.stop_awaiting();
            return (offered, true);
        }
        std::thread::sleep(Duration::from_millis(2));
        if control.take_offer(hal, plans) {
            offered = Some((plans.current, 0.0));
        }
        report_without_law(status, hal, control, &mut last_status, phase, flown);
        if let Some(silence) = plans.worker_gone() {
            tracing::warn!(
                "the planner worker has sent no heartbeat for {silence:.1?}: flying on without the replan"
            );
            plans.stop_awaiting();
        }
    }
    if plans.awaiting_replan() {
        tracing::warn!("no answer to the replan within {LOCKSTEP_REPLAN_WAIT:?}; flying on");
        plans.stop_awaiting();
    }
    (offered, false)
}

/// Fly the mission, then switch the flight controller to landing and keep the setpoint
/// stream (a lockstep simulator's clock) going until it disarms.
fn fly<C: Clock>(
    hal: &mut MavlinkHal,
    mut control: ControlLoop<C>,
    m: &controller::mission::Mission,
    lockstep: bool,
    link: Option<&Link<'_>>,
    mut plans: Option<&mut plans::IpcPlans>,
) -> Result<FlightSummary> {
    let status = link.map(|l| l.status);
    let mut landed_on_command = false;
    let started = Instant::now();
    if let Some(p) = plans.as_deref_mut() {
        p.race_starts_at(m.race_start);
    }
    // The plan being flown and the loop time of its t = 0 (replans move both).
    let mut flown = (plans.as_ref().map_or(0, |p| p.current), m.race_start);
    let mut offered = flown;
    let mut switches = 0;
    let mut last_time = -1.0;
    let mut race_reported = false;
    let alloc_before = thread_allocations();
    // Taking over a replan allocates its trajectory: counted apart from the ticks.
    let mut replan_allocations = 0u64;
    let mut ticks_in_flight = 0u64;
    let mut silent_since: Option<Instant> = None;
    let mut taken_over = None;
    // The end moves with replans: fly until the current trajectory (with its hover) ends.
    while control.reference_time() < control.trajectory.duration() {
        // The pilot (or a failsafe) has the vehicle: not one more setpoint or mode change.
        if let Some(mode) = hal.link().taken_over {
            taken_over = Some(mode);
            break;
        }
        let replan_alloc_before = thread_allocations();
        if let Some(p) = plans.as_deref_mut()
            && control.take_offer(hal, p)
        {
            offered = (p.current, 0.0);
        }
        let mut land_in_hold = false;
        if lockstep && let Some(p) = plans.as_deref_mut() {
            let phase = phase_at(control.reference_time(), m, flown);
            let (taken, land) = hold_for_replan(p, &mut control, hal, link, flown, phase);
            if let Some(taken) = taken {
                offered = taken;
            }
            land_in_hold = land;
        }
        replan_allocations += thread_allocations() - replan_alloc_before;
        if land_in_hold {
            tracing::warn!("land command while waiting for a replan: ending the race here");
            landed_on_command = true;
            break;
        }
        if lockstep {
            // One setpoint advances the simulator one period: wait for the state it produced.
            match hal.wait_state(last_time, Duration::from_secs(2)) {
                Some(s) => last_time = s.time,
                None => bail!("the simulator stopped answering at t = {last_time:.2} s"),
            }
        }
        let tick = match control.wait_and_tick(hal) {
            Ok(tick) => tick,
            Err(HalError::TakenOver(mode)) => {
                taken_over = Some(mode);
                break;
            }
            Err(e) => return Err(e.into()),
        };
        // Without a link the commands still go out every tick (held); after a few seconds of
        // silence there is nobody left to fly.
        if hal.link().connected {
            silent_since = None;
        } else if silent_since.get_or_insert_with(Instant::now).elapsed() > Duration::from_secs(3) {
            bail!("lost the flight controller for 3 s at t = {:.2} s", tick.t);
        }
        ticks_in_flight += 1;
        if control.switches != switches {
            switches = control.switches;
            flown = offered;
            tracing::info!(plan = flown.0, "switched to the replanned trajectory");
        }
        // A land command ends the race here; the flight controller lands (below).
        if let Some(l) = link
            && ticks_in_flight.is_multiple_of(10)
            && ipc::land_requested(l.commands)
        {
            tracing::warn!(t = tick.t, "land command: ending the race here");
            landed_on_command = true;
            break;
        }
        if let Some(publisher) = status
            && ticks_in_flight.is_multiple_of(10)
        {
            let phase = phase_at(tick.t, m, flown);
            let report = StatusReport {
                t: tick.t,
                law: tick.law,
                solve_ms: control.stats.last_compute_s * 1e3,
                phase,
                flown,
                estimated_mass_kg: control.law.estimated_parameters().0,
            };
            publish_status(publisher, hal, &control, report);
        }
        if !race_reported && tick.t >= m.race_start {
            race_reported = true;
            tracing::info!("race started");
        }
        let link = hal.link();
        if link.connected && !link.armed && tick.t > 1.0 {
            bail!(
                "the flight controller disarmed in flight (mode {:?}) at t = {:.2} s",
                link.mode,
                tick.t
            );
        }
    }
    let loop_allocations = thread_allocations() - alloc_before - replan_allocations;
    let landed = match taken_over {
        Some(mode) => {
            tracing::warn!(
                t = control.reference_time(),
                "the flight controller left offboard mode for {mode:?} (a pilot's take-over or a failsafe): the race ends here, and the controller sends no more setpoints and no mode change"
            );
            !hal.link().armed
        }
        None => land(
            hal,
            &mut control,
            lockstep,
            status,
            flown,
            landed_on_command,
            &mut last_time,
        )?,
    };
    let s = &control.stats;
    Ok(FlightSummary {
        ticks: s.ticks,
        deadline_misses: s.deadline_misses,
        compute_overruns: s.compute_overruns,
        held_commands: s.held_commands,
        replans_flown: control.switches,
        refused_replans: control.late_switches,
        qp_not_converged: s.qp_not_converged,
        tick_compute_median_ms: s.compute_quantile(0.5) * 1e3,
        tick_compute_p99_ms: s.compute_quantile(0.99) * 1e3,
        tick_compute_max_ms: s.max_compute_s * 1e3,
        max_lateness_ms: s.max_lateness_s * 1e3,
        vehicle_clock_waits_s: control.vehicle_clock_waits_s,
        mean_contour_err_m: control.mean_contour_error(),
        max_contour_err_m: s.contour_max,
        race_time_s: m.race_end - m.race_start,
        flight_time_s: if lockstep {
            last_time
        } else {
            started.elapsed().as_secs_f64()
        },
        landed,
        landed_on_command,
        loop_allocations_per_tick: loop_allocations as f64 / ticks_in_flight.max(1) as f64,
        replan_allocations,
        realtime: String::new(),
        disarmed_before_start: None,
        taken_over: taken_over.map(|m| format!("{m:?}")),
    })
}

/// Switch the flight controller to landing and keep the setpoint stream (a lockstep
/// simulator's clock) going until it disarms; true once it has.
fn land<C: Clock>(
    hal: &mut MavlinkHal,
    control: &mut ControlLoop<C>,
    lockstep: bool,
    status: Option<&outbox::StatusOutbox>,
    flown: (u64, f64),
    landed_on_command: bool,
    last_time: &mut f64,
) -> Result<bool> {
    if !landed_on_command {
        tracing::info!("race finished; landing");
    }
    hal.set_mode(px4::MAIN_AUTO, px4::SUB_AUTO_LAND, "the switch to landing")?;
    let hold = Command::RatesThrust {
        rates: Vector3::zeros(),
        collective: 0.0,
    };
    let land_deadline = Instant::now() + Duration::from_secs(if lockstep { 120 } else { 30 });
    let mut landed = false;
    let mut last_status = Instant::now();
    let mut unanswered_since = Instant::now();
    while Instant::now() < land_deadline {
        // The daemon takes a silent controller for a hung one: keep reporting.
        report_without_law(
            status,
            hal,
            control,
            &mut last_status,
            ipc::PHASE_LANDING,
            flown,
        );
        if !hal.link().armed {
            landed = true;
            break;
        }
        if lockstep {
            // The state our last setpoint produced, waited for in short slices: the
            // simulator stops for good once the vehicle disarms (the heartbeat saying so
            // may arrive after that last state), and the status above must keep going.
            match hal.wait_state(*last_time, Duration::from_millis(50)) {
                Some(s) => {
                    *last_time = s.time;
                    unanswered_since = Instant::now();
                }
                // Another setpoint now would step the simulator twice; after 2 s the last
                // one is taken for lost and sent again.
                None if unanswered_since.elapsed() < Duration::from_secs(2) => continue,
                None => unanswered_since = Instant::now(),
            }
        } else {
            hal.poll(Duration::from_millis(10))?;
        }
        // Ignored outside offboard mode; keeps a lockstep simulator's clock running.
        hal.send(&hold)?;
    }
    Ok(landed || !hal.link().armed)
}
