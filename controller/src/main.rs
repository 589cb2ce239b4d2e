//! `controller`: the 100 Hz flight process. It reads `flightd.toml`, opens the MAVLink link
//! to the flight controller (or `sim`), takes off, flies a race trajectory with the MPCTC,
//! hovers, and hands over to the flight controller's landing. The law and the loop are the
//! library's; this file only wires them: configuration, link, real-time setup, reporting.

use anyhow::{Context, Result, bail};
use clap::Parser;
use controller::alloc_count::Counting;
use controller::control_loop::{
    Clock, ControlLoop, LoopSettings, Measured, MockClock, StateSource, neutral_command,
};
use controller::mission::{MissionSettings, mission};
use controller::mission_runner::EstimateSummary;
use controller::mission_runner::{
    FlightSummary, MissionRunner, RunnerSettings, Start, StatusReport, Supervisor, wait_for_start,
};
use controller::mpctc::{Mpctc, MpctcSettings};
use controller::realtime::{MonotonicClock, enable};
use controller::vision::{HealthSettings, IpcDetections, VioSettings, VisionSource};
use hal::{Hal, HalSettings, MavlinkHal};
use model::config;
use model::spec::StateSourceKind;
use model::trajectory::Trajectory;
use std::path::PathBuf;
use std::time::Duration;

mod cancel;
mod outbox;
mod plans;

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
    /// With `--ipc-instance` too, the status and commands go through the flight stack and
    /// the planner worker's plans are not waited for.
    #[arg(long, required_unless_present = "ipc_instance")]
    trajectory: Option<PathBuf>,
    /// Take the race trajectory from the planner worker of this flight-stack instance
    /// (iceoryx2 plan-result service) unless `--trajectory` is given; report status to it
    /// and take its ground commands.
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
    /// Also write that JSON object to this file (for a supervisor's flight log; a flight
    /// that ended in an error writes none).
    #[arg(long)]
    summary_out: Option<PathBuf>,
    /// Arm, then wait on the ground for the ground station's race start (flightd's START
    /// command; DISARM or LAND disarm instead) before taking off.
    #[arg(long, requires = "ipc_instance")]
    wait_for_start: bool,
    /// How long to wait armed on the ground for the race start before disarming [s].
    #[arg(long, default_value_t = 60.0)]
    start_timeout: f64,
    /// What to fly on: `odometry` (the flight controller's estimate) or `vision` (the onboard
    /// visual-inertial estimate from HIGHRES_IMU and the gate detector's frames on the
    /// `gate_detections` service). Default: the configuration's
    /// `controller.state_source`.
    #[arg(long)]
    state_source: Option<StateSourceKind>,
    /// The flight-stack instance whose gate detections the vision estimate takes (default:
    /// `--ipc-instance`, else `flightd`).
    #[arg(long)]
    detections_instance: Option<String>,
    /// Vision: write the estimate (time, position, σ; 10 Hz) as CSV here at the end, and its
    /// books (the summary's `estimate`) as JSON beside it (`.json`), for a failed flight too.
    #[arg(long)]
    estimate_log: Option<PathBuf>,
    /// Die with the parent process (for supervisors and tests).
    #[arg(long, hide = true)]
    exit_with_parent: bool,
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
        // The daemon tells the ground station why from the code.
        let code = if e
            .chain()
            .any(|c| matches!(c.downcast_ref(), Some(hal::HalError::NoHeartbeat(_))))
        {
            ipc::EXIT_NO_FLIGHT_CONTROLLER
        } else if e
            .chain()
            .any(|c| c.downcast_ref::<plans::NoPlan>().is_some())
        {
            ipc::EXIT_NO_PLAN
        } else {
            1
        };
        std::process::exit(code);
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
    let mut stack = FlightStack {
        link: status_node.as_ref().map(|(_, o, c)| (o, c)),
    };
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
            source.hover_thrusts = cfg.vehicle.hover_thrusts();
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
    let kind = cfg.controller.command;
    let source_kind = cli.state_source.unwrap_or(cfg.controller.state_source);
    // Subscribed before the handshake: in lockstep the simulator's camera takes its first
    // frames with the first setpoints.
    let mut vision = match source_kind {
        StateSourceKind::Odometry => None,
        StateSourceKind::Vision => {
            let instance = cli
                .detections_instance
                .clone()
                .or_else(|| cli.ipc_instance.clone())
                .unwrap_or_else(|| "flightd".into());
            let node = ipc::node("controller-vision")?;
            let subscriber = ipc::detections::detection_subscriber(&node, &instance)?;
            let v = &cfg.controller.vision;
            let source = VisionSource::new(
                IpcDetections {
                    subscriber,
                    malformed: 0,
                    errors: 0,
                },
                cfg.camera.clone(),
                &cfg.track,
                VioSettings::default(),
                HealthSettings {
                    degraded_sigma_m: v.degraded_sigma_m,
                    degraded_blind_s: v.degraded_blind_s,
                    lost_sigma_m: v.lost_sigma_m,
                    ..HealthSettings::default()
                },
                vehicle.gravity,
            );
            tracing::info!(instance, "flying on the vision estimate");
            Some((node, source))
        }
    };
    let neutral = neutral_command(kind);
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
            // The estimate integrates every reading: one per state.
            imu_rate_hz: if vision.is_some() {
                cfg.controller.rate_hz
            } else {
                0.0
            },
            // In lockstep the simulator's clock runs only as setpoints come.
            timesync: !cli.lockstep,
            lockstep: cli.lockstep,
            ..HalSettings::default()
        },
        &vehicle,
    )?;
    // The loop's thread on its CPUs (a core of its own on a companion computer); a CPU list
    // the machine cannot honour is the configuration's error, named before take-off.
    ipc::process::pin_to_cpus(&cfg.controller.cpus).context("[flightd.controller] cpus")?;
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
    // Until the flight controller answers, a SIGTERM (flightd cancelling an ARM) may end us
    // at once: nothing is armed. From the handshake on it is taken as "disarm and stop":
    // dying there would leave the flight controller armed with no setpoints.
    hal.wait_heartbeat(Duration::from_secs(20))
        .context("handshake with the flight controller")?;
    let sigterm = cancel::catch_sigterm();
    hal.handshake(&neutral, Duration::from_secs(20))
        .context("handshake with the flight controller")?;
    if sigterm.seen() {
        return cancel::disarm_and_stop(&mut hal);
    }
    if cli.wait_for_start && stack.link.is_some() {
        let plan_id = plan_source.as_ref().map_or(0, |p| p.current);
        let timeout = Duration::from_secs_f64(cli.start_timeout);
        if let Start::Disarmed(why) = wait_for_start(
            &mut hal,
            &neutral,
            &mut stack,
            cli.lockstep,
            plan_id,
            timeout,
        )? {
            tracing::warn!("disarmed on the ground: {why}");
            let summary = FlightSummary {
                landed: true,
                realtime,
                disarmed_before_start: Some(why.clone()),
                ..FlightSummary::default()
            };
            write_summary(&cli, &summary)?;
            if cli.json {
                println!("{}", serde_json::to_string(&summary)?);
            } else {
                println!("disarmed on the ground without racing: {why}");
            }
            return Ok(());
        }
        tracing::info!("race start from the ground station");
    }
    // In the air a SIGTERM ends us at once again (the flight controller's offboard-loss
    // failsafe has the vehicle, as with any controller that stops); one that came while
    // armed on the ground disarms first.
    if sigterm.release() {
        return cancel::disarm_and_stop(&mut hal);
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
            // Known motors set the body-rate lead; unknown ones (0) keep the default.
            rate_lead: if cli.motor_time_constant > 0.0 {
                MpctcSettings::rate_lead_for(cli.motor_time_constant)
            } else {
                MpctcSettings::default().rate_lead
            },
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
    let runner = if cli.lockstep {
        RunnerSettings::lockstep()
    } else {
        RunnerSettings::default()
    };
    let flown = if cli.lockstep {
        let control = ControlLoop::new(
            settings,
            MockClock::default(),
            law,
            m.trajectory.clone(),
            neutral,
        );
        fly(
            &mut hal,
            MissionRunner::new(control, m, runner),
            &mut stack,
            plan_source.as_mut(),
            vision.as_mut().map(|(_, s)| s),
        )
    } else {
        let control = ControlLoop::new(
            settings,
            MonotonicClock::new(),
            law,
            m.trajectory.clone(),
            neutral,
        );
        fly(
            &mut hal,
            MissionRunner::new(control, m, runner),
            &mut stack,
            plan_source.as_mut(),
            vision.as_mut().map(|(_, s)| s),
        )
    };
    // The estimate's log is kept for a failed flight too: that is when it is read.
    if let (Some(path), Some((_, source))) = (&cli.estimate_log, &vision) {
        let mut csv = String::from("t,x,y,z,sigma\n");
        for (t, p, sigma) in source.trace() {
            csv.push_str(&format!(
                "{t:.4},{:.4},{:.4},{:.4},{sigma:.4}\n",
                p.x, p.y, p.z
            ));
        }
        std::fs::write(path, csv)
            .with_context(|| format!("cannot write the estimate log {}", path.display()))?;
        // The estimate's books beside it: a failed flight prints no summary.
        let books = serde_json::to_string(&EstimateSummary::of(&source.status()))?;
        let books_path = path.with_extension("json");
        std::fs::write(&books_path, books)
            .with_context(|| format!("cannot write {}", books_path.display()))?;
    }
    let summary = flown?;
    let summary = FlightSummary {
        realtime,
        state_source: source_kind.name().into(),
        estimate: vision
            .as_ref()
            .map(|(_, s)| EstimateSummary::of(&s.status())),
        ..summary
    };
    write_summary(&cli, &summary)?;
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

/// `--summary-out`: the flight's figures as one JSON object.
fn write_summary(cli: &Cli, summary: &FlightSummary) -> Result<()> {
    if let Some(path) = &cli.summary_out {
        std::fs::write(path, serde_json::to_string(summary)? + "\n")
            .with_context(|| format!("cannot write the flight summary {}", path.display()))?;
    }
    Ok(())
}

/// The flight stack's side of the shared memory: status out (through the status thread,
/// which logs a failure to publish; nothing here can stop the flight), commands in.
struct FlightStack<'a> {
    link: Option<(&'a outbox::StatusOutbox, &'a ipc::CommandSubscriber)>,
}

impl Supervisor<MavlinkHal> for FlightStack<'_> {
    fn command(&mut self) -> Option<ipc::GroundCommand> {
        self.link
            .and_then(|(_, commands)| ipc::latest_command(commands))
    }

    fn status(&mut self, hal: &mut MavlinkHal, report: &StatusReport) {
        if let (Some((outbox, _)), Some(s)) = (self.link, hal.state()) {
            outbox.send(report.to_message(&s));
        }
    }
}

/// Fly the mission with the replans of the planner worker, if there is one, on the vision
/// estimate, if there is one.
fn fly<C: Clock>(
    hal: &mut MavlinkHal,
    runner: MissionRunner<C>,
    stack: &mut FlightStack<'_>,
    plans: Option<&mut plans::IpcPlans>,
    vision: Option<&mut VisionSource<IpcDetections>>,
) -> Result<FlightSummary> {
    match vision {
        Some(source) => fly_on(hal, runner, stack, plans, source),
        None => fly_on(hal, runner, stack, plans, &mut Measured),
    }
}

fn fly_on<C: Clock, S: StateSource<MavlinkHal>>(
    hal: &mut MavlinkHal,
    mut runner: MissionRunner<C>,
    stack: &mut FlightStack<'_>,
    plans: Option<&mut plans::IpcPlans>,
    state: &mut S,
) -> Result<FlightSummary> {
    let outcome = match plans {
        Some(plans) => runner.fly(hal, state, plans, stack)?,
        None => runner.fly(
            hal,
            state,
            &mut controller::control_loop::FixedTrajectory,
            stack,
        )?,
    };
    Ok(FlightSummary::of(&runner, &outcome))
}
