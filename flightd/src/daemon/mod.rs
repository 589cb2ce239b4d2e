//! `flightd run`: the daemon. It supervises the planner worker (restart with backoff when it
//! exits or its heartbeats stop), tells systemd when it is ready and pets the watchdog while
//! the worker is healthy, and with `--fly` requests the plan and starts the controller,
//! which takes the trajectory from the worker and flies it over the configured link.
//! SIGTERM / Ctrl-C stop the children cleanly.

pub mod backoff;
pub mod commands;
pub mod estimate_health;
pub mod ground;
pub mod link_health;
pub mod notify;
pub mod router;
pub mod signing_state;
mod supervision;

use crate::children::{STOP_GRACE, request_stop, sibling};
use anyhow::{Context, Result};
use ipc::{PlanRequest, Profile};
use model::config::{self, DaemonConfig};
use std::path::PathBuf;
use std::time::Duration;
use supervision::Supervision;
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
    /// from the track's start (a replan in flight of a time-only stage-3 plan is warm stage
    /// 3 with stage 2 beside it; of any other plan, stage 2).
    #[arg(long)]
    pub stage: Option<model::spec::Stage>,
    /// Keep each flight's figures (the controller's summary: ticks, compute time, errors)
    /// as `flight-N.json` in this folder, N counting the daemon's flights from 1.
    #[arg(long)]
    pub flight_summaries: Option<PathBuf>,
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
/// The shared-memory listener thread: events until the receiver is dropped, when it ends
/// and drops its node (joined at shutdown: a node not dropped leaves its files behind).
fn listen(
    instance: String,
) -> Result<(
    tokio::sync::mpsc::Receiver<Event>,
    std::thread::JoinHandle<()>,
)> {
    let (tx, rx) = tokio::sync::mpsc::channel(256);
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let thread = std::thread::Builder::new()
        .name("heartbeats".into())
        .spawn(move || {
            let setup = ipc::node_without_signal_handling("flightd-listener").and_then(|n| {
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
            // The daemon's signals are tokio's: the node registers no handler of its own.
            // With iceoryx2's (its default), whichever of the two was installed last took
            // SIGTERM; when it was iceoryx2's, SIGTERM ended this listener instead of the
            // daemon, which then heard no heartbeat, restarted its worker every 5 s and never
            // stopped (`flightd bench planner-load`, docs/results.md). A signal that only
            // cuts the wait short is an early wake-up.
            while !tx.is_closed()
                && matches!(
                    node.wait(Duration::from_millis(5)),
                    Ok(()) | Err(ipc::NodeWaitFailure::Interrupt)
                )
            {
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
    Ok((rx, thread))
}

pub fn run(args: &RunArgs) -> Result<()> {
    let mut cfg = config::load_daemon(&args.config)?;
    // Before any shared-memory service: a second daemon on this instance would join them.
    let _instance = ipc::InstanceLock::acquire(&args.instance)?;
    if let Some(objectives) = args.perception {
        cfg.perception = objectives;
    }
    if let Some(stage) = args.stage {
        cfg.stage = stage;
    }
    if let Some(dir) = &args.flight_summaries {
        std::fs::create_dir_all(dir).with_context(|| {
            format!(
                "--flight-summaries: cannot create the folder {}",
                dir.display()
            )
        })?;
    }
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?
        .block_on(supervise(args, &cfg))
}

/// The event loop: each event goes to its handler on the daemon's state.
async fn supervise(args: &RunArgs, cfg: &DaemonConfig) -> Result<()> {
    let (events, thread) = listen(args.instance.clone())?;
    // Dropped on every way out (an error too): the listener then ends and drops its node.
    let mut listener = Listener {
        events,
        thread: Some(thread),
    };
    let events = &mut listener.events;
    let mut sigterm = signal(SignalKind::terminate()).context("SIGTERM handler")?;
    let mut sigint = signal(SignalKind::interrupt()).context("SIGINT handler")?;
    let telemetry_period = Duration::from_secs_f64(1.0 / cfg.ground_station.telemetry_hz);
    let mut telemetry = tokio::time::interval(telemetry_period);
    let mut once_a_second = tokio::time::interval(Duration::from_secs(1));
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    let mut daemon = Supervision::start(args, cfg)?;
    loop {
        tokio::select! {
            _ = sigterm.recv() => break,
            _ = sigint.recv() => break,
            status = daemon.worker.wait() => daemon.on_worker_exit(status).await?,
            _ = telemetry.tick() => daemon.on_telemetry(),
            _ = once_a_second.tick() => daemon.on_second(),
            Some(event) = events.recv() => match event {
                Event::Plan { id, outcome } => daemon.on_plan(id, outcome),
                Event::Status(s) => daemon.on_status(s)?,
                Event::Beat(beat) => daemon.on_beat(beat)?,
            },
            _ = tick.tick() => {
                daemon.on_ground_commands()?;
                daemon.watch_worker();
                daemon.watch_controller();
            }
        }
    }
    daemon.shutdown().await;
    Ok(())
}

/// The shared-memory listener: its events, and its thread, joined once the events are
/// closed (within one 5 ms wait) so that it drops its node and leaves no files behind.
struct Listener {
    events: tokio::sync::mpsc::Receiver<Event>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Listener {
    fn drop(&mut self) {
        self.events.close();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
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
    .with_time_limits(
        cfg.planner.stage3_time_limit_s,
        cfg.planner.perception_time_limit_s,
        cfg.planner.replan_time_limit_s,
    )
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

/// The controller for this instance, on the router's loopback port `link`;
/// `wait_for_start`: it arms and waits on the ground for the START command (the ground
/// station's ARM), else it takes off as soon as it is armed.
/// The controller for the daemon's `flight`-th flight (from 1).
fn spawn_controller(
    args: &RunArgs,
    link: &str,
    wait_for_start: bool,
    flight: u64,
) -> Result<Child> {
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
    if let Some(dir) = &args.flight_summaries {
        c.arg("--summary-out")
            .arg(dir.join(format!("flight-{flight}.json")));
    }
    c.kill_on_drop(true)
        .spawn()
        .context("cannot start the controller")
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    /// The handler SIGTERM would run now.
    fn sigterm_handler() -> libc::sighandler_t {
        // SAFETY: sigaction with a null new action only reads the current one into ours.
        unsafe {
            let mut old: libc::sigaction = std::mem::zeroed();
            libc::sigaction(libc::SIGTERM, std::ptr::null(), &mut old);
            old.sa_sigaction
        }
    }

    /// The daemon stops on SIGTERM through tokio's handler; the shared-memory listener,
    /// waiting on its node over and over, must not put iceoryx2's in its place.
    #[test]
    fn the_listener_leaves_sigterm_to_the_daemon() {
        let before = sigterm_handler();
        let instance = format!("test-signals-{}", std::process::id());
        let (events, thread) = super::listen(instance).unwrap();
        std::thread::sleep(Duration::from_millis(100));
        assert_eq!(sigterm_handler(), before, "the listener took SIGTERM");
        drop(super::Listener {
            events,
            thread: Some(thread),
        });
    }
}
