//! `flightd run`: the daemon. It supervises the planner worker (restart with backoff when it
//! exits or its heartbeats stop), tells systemd when it is ready and pets the watchdog while
//! the worker is healthy, and with `--fly` requests the plan and starts the controller,
//! which takes the trajectory from the worker and flies it over the configured link.
//! SIGTERM / Ctrl-C stop the children cleanly.

pub mod backoff;
pub mod commands;
pub mod ground;
pub mod notify;
pub mod router;

use crate::children::{STOP_GRACE, request_stop, sibling};
use crate::mass_check::{MassReplans, MassRule};
use anyhow::{Context, Result};
use backoff::Backoff;
use commands::{Action, Context as CommandContext, Flight, decide};
use ground::GroundStation;
use ipc::{PlanRequest, Profile, UpdateConnections};
use mavlink::dialects::common::MavSeverity;
use model::config::{self, DaemonConfig};
use model::perception::uncertainty::{Scene, UncertaintySettings, pum_of_vehicle, uncertainty_m};
use model::solid_gate::GateSequence;
use nalgebra::{Vector3, Vector4};
use notify::Notifier;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tokio::process::{Child, Command};
use tokio::signal::unix::{SignalKind, signal};

#[derive(clap::Args, Debug)]
pub struct RunArgs {
    #[arg(long, default_value = "configs/flightd.toml")]
    pub config: PathBuf,
    /// Instance name of the shared-memory services (one per flight stack on a machine).
    #[arg(long, default_value = "main")]
    pub instance: String,
    /// Once the worker is up, plan the configured track and start the controller to fly it.
    #[arg(long)]
    pub fly: bool,
    /// MAVLink address of the flight controller (overrides `flightd.link.address`); flightd
    /// routes it to the controller and the ground station.
    #[arg(long)]
    pub mavlink: Option<String>,
    /// The controller paces by a lockstep simulator (SITL tests).
    #[arg(long)]
    pub lockstep: bool,
    /// Ground-station address (overrides `flightd.ground_station.address`).
    #[arg(long)]
    pub ground_station: Option<String>,
    /// Perception objectives to plan for (overrides `flightd.perception`): none, la, fov,
    /// pum, fov-pum, la-fov, la-pum, la-fov-pum.
    #[arg(long)]
    pub perception: Option<model::spec::Objectives>,
    /// `full` or `poly` (overrides `flightd.stage`): how far the planner goes for a race
    /// from the track's start (replans in flight are always stage 2).
    #[arg(long)]
    pub stage: Option<model::spec::Stage>,
}

/// What the shared-memory listener thread forwards.
enum Event {
    Beat(ipc::Heartbeat),
    Status(ipc::ControllerStatus),
    /// A plan result: its request id and the planned lap (total) time, or why it failed.
    Plan {
        id: u64,
        /// The planned total time and the stage that planned it, or why there is no plan.
        outcome: Result<(f64, u32), String>,
    },
}

fn spawn_worker(args: &RunArgs) -> Result<Child> {
    Command::new(sibling("planner-worker")?)
        .arg("--config")
        .arg(&args.config)
        .args(["--instance", &args.instance, "--exit-with-parent"])
        .kill_on_drop(true)
        .spawn()
        .context("cannot start planner-worker")
}

/// SIGTERM, a second to finish, then SIGKILL.
async fn stop(child: &mut Child) {
    if let Some(pid) = child.id() {
        request_stop(pid);
        if tokio::time::timeout(STOP_GRACE, child.wait()).await.is_ok() {
            return;
        }
    }
    let _ = child.kill().await;
}

/// Heartbeats, controller status and plan results from shared memory, forwarded to the
/// async supervisor (iceoryx2 ports stay on this thread).
fn listen(instance: String) -> Result<tokio::sync::mpsc::Receiver<Event>> {
    let (tx, rx) = tokio::sync::mpsc::channel(256);
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    std::thread::Builder::new()
        .name("heartbeats".into())
        .spawn(move || {
            let setup = ipc::node("flightd-listener").and_then(|n| {
                let beats = ipc::heartbeat_subscriber(&n, &instance)?;
                let status = ipc::status_subscriber(&n, &instance)?;
                let results = ipc::result_subscriber(&n, &instance)?;
                Ok((n, (beats, status, results)))
            });
            let (node, (subscriber, status, results)) = match setup {
                Ok(v) => {
                    let _ = ready_tx.send(Ok(()));
                    v
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            // 5 ms: in lockstep the simulated world runs about 30 times faster than real
            // time, and a replan asked for from a status read late may miss its switch.
            while node.wait(Duration::from_millis(5)).is_ok() {
                // Only the few bytes that matter leave the (megabyte) sample.
                while let Ok(Some(r)) = results.receive() {
                    let outcome = if r.status == ipc::PLAN_OK {
                        Ok((r.total_time_s, r.stage))
                    } else {
                        Err(ipc::read_text(&r.error))
                    };
                    if tx.blocking_send(Event::Plan { id: r.id, outcome }).is_err() {
                        return;
                    }
                }
                while let Ok(Some(s)) = status.receive() {
                    if tx.blocking_send(Event::Status(*s)).is_err() {
                        return;
                    }
                }
                loop {
                    match subscriber.receive() {
                        Ok(Some(beat)) => {
                            if tx.blocking_send(Event::Beat(*beat)).is_err() {
                                return;
                            }
                        }
                        Ok(None) => break,
                        Err(e) => {
                            tracing::warn!("heartbeats: {e:?}");
                            break;
                        }
                    }
                }
            }
        })
        .context("cannot start the heartbeat listener")?;
    ready_rx
        .recv()
        .context("the heartbeat listener died")?
        .context("heartbeat service")?;
    Ok(rx)
}

pub fn run(args: &RunArgs) -> Result<()> {
    let mut cfg = config::load_daemon(&args.config)?;
    if let Some(objectives) = args.perception {
        cfg.perception = objectives;
    }
    if let Some(stage) = args.stage {
        cfg.stage = stage.into();
    }
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?
        .block_on(supervise(args, &cfg))
}

async fn supervise(args: &RunArgs, cfg: &DaemonConfig) -> Result<()> {
    let notifier = Notifier::from_env().context("NOTIFY_SOCKET")?;
    let sup = &cfg.supervisor;
    let heartbeat_timeout = Duration::from_secs_f64(sup.heartbeat_timeout_s);
    // A starting worker gets longer for its first beat (loading, shared-memory set-up).
    let first_beat_timeout = heartbeat_timeout * 5;
    let mut backoff = Backoff::new(
        Duration::from_secs_f64(sup.restart_backoff_initial_s),
        Duration::from_secs_f64(sup.restart_backoff_max_s),
    );
    let mut events = listen(args.instance.clone())?;
    let gs = &cfg.ground_station;
    let gs_address = args.ground_station.clone().unwrap_or(gs.address.clone());
    let fc_address = args.mavlink.clone().unwrap_or(cfg.link.address.clone());
    // flightd routes: the flight controller's link, the controller behind it on the
    // loopback, the ground station in front (docs/ARCHITECTURE.md, "One link").
    let signing = if gs.signing_key_hex.trim().is_empty() {
        None
    } else {
        Some(hal::signing::SigningKey::from_hex(&gs.signing_key_hex)?)
    };
    let router = router::start(
        &fc_address,
        &gs_address,
        cfg.link.target_system_id,
        gs.telemetry_hz,
        signing,
    )?;
    let controller_link = router.controller_address.clone();
    let mut ground = GroundStation::with_transport(
        router.local,
        cfg.link.system_id,
        gs.component_id,
        &gs.signing_key_hex,
    )
    .with_context(|| format!("ground station link `{gs_address}`"))?;
    let boot = Instant::now();
    let landmarks = cfg.track.landmarks();
    let scene = Scene {
        camera: &cfg.camera,
        landmarks: &landmarks,
        settings: UncertaintySettings::default(),
    };
    let mut telemetry = tokio::time::interval(Duration::from_secs_f64(1.0 / gs.telemetry_hz));
    let mut once_a_second = tokio::time::interval(Duration::from_secs(1));
    let mut last_status: Option<ipc::ControllerStatus> = None;
    let node = ipc::node("flightd")?;
    let requests = ipc::request_publisher(&node, &args.instance)?;
    let commands = ipc::command_publisher(&node, &args.instance)?;
    let mut command_id = 0u64;
    let mut sigterm = signal(SignalKind::terminate()).context("SIGTERM handler")?;
    let mut sigint = signal(SignalKind::interrupt()).context("SIGINT handler")?;
    let mut tick = tokio::time::interval(Duration::from_millis(100));

    let mut worker = spawn_worker(args)?;
    let mut started = Instant::now();
    let mut last_beat: Option<Instant> = None;
    let mut ready = false;
    let mut last_watchdog = Instant::now();
    let mut controller: Option<Child> = None;
    // What the daemon knows of the controller's flight, and whether the newest plan failed.
    let mut flight = Flight::IDLE;
    let mut failed_plan: Option<u64> = None;
    let mut plan_id = 0u64;
    let mut replan_sent: Option<Instant> = None;
    let mut last_status_at: Option<Instant> = None;
    let mut error_since: Option<Instant> = None;
    // This flight's replanning for the mass the controller measures.
    let mut mass_replans = MassReplans::default();
    let mass_rule = MassRule {
        planned_kg: cfg.vehicle.mass,
        bound: sup.replan_mass_error,
        persist_s: sup.replan_mass_duration_s,
    };
    // The gates, passed by the positions the controller reports (the simulator's test).
    let mut gates = GateSequence::new(&cfg.track);
    let mut last_position: Option<Vector3<f64>> = None;
    tracing::info!(instance = args.instance, "supervising the planner worker");
    loop {
        tokio::select! {
            _ = sigterm.recv() => break,
            _ = sigint.recv() => break,
            status = worker.wait() => {
                let ran = started.elapsed();
                let delay = backoff.on_failure(ran);
                ground.text(MavSeverity::MAV_SEVERITY_WARNING, "planner worker exited: restarting");
                tracing::warn!(
                    "the planner worker exited ({}) after {:.1} s; restart {} in {:.1} s",
                    status.map(|s| s.to_string()).unwrap_or_else(|e| e.to_string()),
                    ran.as_secs_f64(),
                    backoff.failures,
                    delay.as_secs_f64()
                );
                tokio::time::sleep(delay).await;
                worker = spawn_worker(args)?;
                started = Instant::now();
                last_beat = None;
            }
            _ = telemetry.tick() => {
                if let Some(s) = &last_status {
                    // The camera's view of the gates from where the vehicle is (eq. 48).
                    let uncertainty = uncertainty_m(pum_of_vehicle(
                        &scene,
                        &Vector3::from(s.position),
                        &Vector4::from(s.attitude),
                    ));
                    ground.state(s, boot.elapsed().as_millis() as u32, uncertainty);
                }
            }
            _ = once_a_second.tick() => {
                let healthy = last_beat.is_some_and(|t| t.elapsed() <= heartbeat_timeout);
                ground.heartbeat(controller.is_some());
                let load = last_status.map_or(0.0, |s| s.solve_ms / 10.0 * 1000.0);
                ground.sys_status(healthy, load.clamp(0.0, 1000.0) as u16);
            }
            Some(event) = events.recv() => match event {
                Event::Plan { id, outcome } => match outcome {
                    Ok((total, stage)) => {
                        failed_plan = None;
                        ground.text(
                            MavSeverity::MAV_SEVERITY_INFO,
                            &format!("plan {id} ready: {total:.2} s (stage {stage})"),
                        );
                    }
                    Err(why) => {
                        tracing::warn!(id, "plan failed: {why}");
                        mass_replans.on_failed(id);
                        // A failed replan in the air leaves the flown plan; on the ground
                        // (a `--fly` controller still waiting for its first plan too)
                        // there is nothing to start with until a plan succeeds.
                        let flying = if flight.left_ground {
                            "; flying on"
                        } else {
                            failed_plan = Some(id);
                            ""
                        };
                        ground.text(
                            MavSeverity::MAV_SEVERITY_ERROR,
                            &format!("plan {id} failed{flying}: {why}"),
                        );
                    }
                },
                Event::Status(s) => {
                    last_status_at = Some(Instant::now());
                    if controller.as_ref().and_then(Child::id) == Some(s.pid) {
                        flight.on_status(s.phase());
                    }
                    let p = Vector3::from(s.position);
                    let total = gates.total();
                    if s.phase() != Some(ipc::Phase::Armed)
                        && let Some(from) = last_position
                        && let Some((name, n)) = gates.advance(&from, &p)
                    {
                        ground.text(
                            MavSeverity::MAV_SEVERITY_INFO,
                            &format!("gate {name} passed ({n}/{total})"),
                        );
                    }
                    last_position = Some(p);
                    if last_status.is_some_and(|l| l.refused_replans < s.refused_replans) {
                        // The replan came after its switch time: the controller flies on with
                        // the plan it has, and a new replan may be asked for at once.
                        ground.text(
                            MavSeverity::MAV_SEVERITY_WARNING,
                            // One STATUSTEXT holds 50 characters.
                            &format!("replan refused, late; flying plan {} on", s.plan_id),
                        );
                        replan_sent = None;
                        mass_replans.on_refused();
                    }
                    if last_status.is_some_and(|l| l.plan_id != s.plan_id) && s.plan_id > 0 {
                        ground.text(
                            MavSeverity::MAV_SEVERITY_INFO,
                            &format!("flying plan {}", s.plan_id),
                        );
                        replan_sent = None;
                        mass_replans.on_flying(s.plan_id);
                    }
                    // Automatic replan when the tracking error stays above the bound.
                    let above = s.phase() == Some(ipc::Phase::Race)
                        && s.contour_error_m > sup.replan_error_bound_m;
                    if !above {
                        error_since = None;
                    } else if error_since
                        .get_or_insert_with(Instant::now)
                        .elapsed()
                        .as_secs_f64()
                        >= sup.replan_error_duration_s
                        && replan_sent.is_none_or(|t| t.elapsed() > Duration::from_secs(3))
                    {
                        plan_id += 1;
                        ipc::send_request(&requests, replan_request(cfg, plan_id, &s, mass_replans.mass()))?;
                        replan_sent = Some(Instant::now());
                        error_since = None;
                        ground.text(
                            MavSeverity::MAV_SEVERITY_WARNING,
                            &format!("tracking error {:.2} m: replanning", s.contour_error_m),
                        );
                    }
                    // A vehicle heavier than planned: the rest of the race for its mass.
                    if matches!(s.phase(), Some(ipc::Phase::Takeoff | ipc::Phase::Race))
                        && s.plan_id > 0
                        && let Some(mass) =
                            mass_replans.on_race_status(&mass_rule, s.estimated_mass_kg, s.time_s)
                    {
                        plan_id += 1;
                        mass_replans.requested(plan_id, mass);
                        ipc::send_request(&requests, replan_request(cfg, plan_id, &s, Some(mass)))?;
                        replan_sent = Some(Instant::now());
                        ground.text(
                            MavSeverity::MAV_SEVERITY_WARNING,
                            &crate::mass_check::replan_text(cfg.vehicle.mass, mass),
                        );
                    }
                    last_status = Some(s);
                }
                Event::Beat(beat) => {
                    if beat.process == ipc::PROCESS_PLANNER_WORKER && Some(beat.pid) == worker.id() {
                        last_beat = Some(Instant::now());
                        if !ready {
                            ready = true;
                            notifier.notify("READY=1");
                            ground.text(MavSeverity::MAV_SEVERITY_INFO, "flightd ready: planner worker up");
                            tracing::info!(pid = beat.pid, "planner worker up; ready");
                            // The plan is made as soon as the worker is up; the controller
                            // takes the kept result whenever the race starts.
                            plan_id += 1;
                            ipc::send_request(&requests, plan_request(cfg, plan_id))?;
                            if args.fly {
                                controller = Some(start_flight(args, &controller_link, false, &mut gates, &mut last_position, &mut mass_replans)?);
                                flight = Flight::started(false);
                            }
                        }
                    }
                }
            },
            _ = tick.tick() => {
                requests.update_connections()?;
                for cmd in ground.poll_commands(&gs.allowed_system_ids) {
                    let context = CommandContext { ready, failed_plan };
                    let decision = decide(cmd.command, cmd.param1, cmd.param2, &flight, &context);
                    if let Some(action) = &decision.action {
                        match action {
                            Action::StartController { wait_for_start } => {
                                controller = Some(start_flight(args, &controller_link, *wait_for_start, &mut gates, &mut last_position, &mut mass_replans)?);
                            }
                            Action::Send(kind) => {
                                command_id += 1;
                                ipc::send_command(&commands, ipc::ControllerCommand::new(command_id, *kind))?;
                            }
                            // In the air: the rest of the flown plan from the state predicted
                            // `replan_switch_ahead_s` ahead; on the ground, a fresh plan.
                            Action::Plan { in_air, overrides } => {
                                plan_id += 1;
                                let mut request = match &last_status {
                                    Some(s) if *in_air && s.plan_id > 0 => {
                                        replan_sent = Some(Instant::now());
                                        replan_request(cfg, plan_id, s, mass_replans.mass())
                                    }
                                    _ => plan_request(cfg, plan_id),
                                };
                                overrides.apply(&mut request);
                                ipc::send_request(&requests, request)?;
                            }
                        }
                        flight = commands::after(&flight, action);
                    }
                    if let Some((severity, text)) = &decision.text {
                        ground.text(*severity, text);
                    }
                    let result = decision.result;
                    tracing::info!(command = ?cmd.command, from = cmd.from.0, ?result, "ground station command");
                    ground.ack(cmd.from, cmd.command, result);
                }
                let silent = match last_beat {
                    Some(t) => t.elapsed() > heartbeat_timeout,
                    None => started.elapsed() > first_beat_timeout,
                };
                if silent {
                    tracing::warn!("no heartbeat from the planner worker: restarting it");
                    let _ = worker.start_kill();
                }
                if let Some(interval) = notifier.watchdog_interval
                    && !silent
                    && last_watchdog.elapsed() >= interval
                {
                    notifier.notify("WATCHDOG=1");
                    last_watchdog = Instant::now();
                }
                // A controller whose status stops while it runs is hung: its setpoints have
                // stopped too and the flight controller's failsafe has the vehicle. Stop it
                // (it is not restarted) and say so.
                if let (Some(c), Some(at)) = (&mut controller, last_status_at)
                    && at.elapsed() > heartbeat_timeout
                    && matches!(c.try_wait(), Ok(None))
                {
                    tracing::error!("the controller is silent: stopping it");
                    ground.text(
                        MavSeverity::MAV_SEVERITY_CRITICAL,
                        "controller silent: stopped; flight controller failsafe",
                    );
                    let _ = c.start_kill();
                    last_status_at = None;
                }
                if let Some(c) = &mut controller
                    && let Ok(Some(status)) = c.try_wait()
                {
                    // Not restarted: a controller that stopped mid-flight must not take off
                    // again on its own; the flight controller's failsafe has the vehicle.
                    tracing::info!("the controller finished ({status})");
                    let (severity, text) = match (status.success(), flight.left_ground) {
                        (true, false) => (MavSeverity::MAV_SEVERITY_INFO, "disarmed on the ground"),
                        (true, true) => (MavSeverity::MAV_SEVERITY_INFO, "flight finished: landed"),
                        (false, false) => (
                            MavSeverity::MAV_SEVERITY_ERROR,
                            "controller stopped on the ground: see its log",
                        ),
                        (false, true) => (
                            MavSeverity::MAV_SEVERITY_CRITICAL,
                            "controller stopped: flight controller failsafe",
                        ),
                    };
                    ground.text(severity, text);
                    controller = None;
                    flight = Flight::IDLE;
                    last_status_at = None;
                }
            }
        }
    }
    tracing::info!("stopping");
    notifier.notify("STOPPING=1");
    if let Some(c) = &mut controller {
        stop(c).await;
    }
    stop(&mut worker).await;
    Ok(())
}

fn plan_request(cfg: &DaemonConfig, id: u64) -> PlanRequest {
    PlanRequest::new(
        id,
        cfg.mode,
        Profile::Quality,
        model::spec::DEFAULT_MARGIN,
        model::spec::DEFAULT_GATE_CLEARANCE,
    )
    .planning(cfg.stage, cfg.perception)
}

/// Replan the rest of the flown plan from its state `replan_switch_ahead_s` from now.
/// `measured_mass`: the mass the controller measured, once a replan was asked for it
/// (`crate::mass_check`); every later replan is for it too.
fn replan_request(
    cfg: &DaemonConfig,
    id: u64,
    s: &ipc::ControllerStatus,
    measured_mass: Option<f64>,
) -> PlanRequest {
    crate::mass_check::replan_request(
        id,
        s,
        &plan_request(cfg, id),
        cfg.supervisor.replan_switch_ahead_s,
        cfg.vehicle.mass,
        measured_mass,
    )
}

/// A new flight: its controller, the gates counted from the first again, and the vehicle's
/// mass not yet measured.
fn start_flight(
    args: &RunArgs,
    link: &str,
    wait_for_start: bool,
    gates: &mut GateSequence,
    last_position: &mut Option<Vector3<f64>>,
    mass_replans: &mut MassReplans,
) -> Result<Child> {
    gates.reset();
    *last_position = None;
    *mass_replans = MassReplans::default();
    spawn_controller(args, link, wait_for_start)
}

/// The controller for this instance, on the router's loopback port `link`;
/// `wait_for_start`: it arms and waits on the ground for the START command (the ground
/// station's ARM), else it takes off as soon as it is armed.
fn spawn_controller(args: &RunArgs, link: &str, wait_for_start: bool) -> Result<Child> {
    let mut c = Command::new(sibling("controller")?);
    c.arg("--config").arg(&args.config).args([
        "--ipc-instance",
        &args.instance,
        "--exit-with-parent",
    ]);
    if wait_for_start {
        c.arg("--wait-for-start");
    }
    c.args(["--mavlink", link]);
    if args.lockstep {
        c.arg("--lockstep");
    }
    c.kill_on_drop(true)
        .spawn()
        .context("cannot start the controller")
}
