//! `planner-worker`: the planning process. It waits on the plan-request service, plans the
//! configured track (the newest request wins: older ones still queued are dropped), and
//! publishes the trajectory, or the planner's error naming the gate, on the plan-result
//! service. It stops cleanly on SIGINT / SIGTERM (iceoryx2's `node.wait` returns an error).

use anyhow::{Context, Result};
use clap::Parser;
use ipc::{Profile, UpdateConnections};
use model::config;
use planner_worker::flight::{
    FlightPlan, FlightPlanSettings, PlanSpec, plan_flight, replan, vehicle_of_mass,
};
use planner_worker::perception::PerceptionWeights;

/// Plans kept for replanning.
const KEPT_PLANS: usize = 4;
use planner_worker::poly::planner::PolySettings;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Planner worker: plan requests in, trajectories out (iceoryx2)"
)]
struct Cli {
    /// The daemon configuration (vehicle and track).
    #[arg(long, default_value = "configs/flightd.toml")]
    config: PathBuf,
    /// Instance name of the flight stack's services.
    #[arg(long, default_value = "main")]
    instance: String,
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
        eprintln!("planner-worker: {e:#}");
        std::process::exit(1);
    }
}

/// Beat at 10 Hz on the instance's heartbeat service until the process ends.
fn spawn_heartbeat(instance: String, busy: Arc<AtomicBool>) -> Result<()> {
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    std::thread::Builder::new()
        .name("heartbeat".into())
        .spawn(move || {
            let setup = ipc::node("planner-worker-heartbeat")
                .and_then(|n| ipc::heartbeat_publisher(&n, &instance).map(|p| (n, p)));
            let (node, publisher) = match setup {
                Ok(v) => {
                    let _ = ready_tx.send(Ok(()));
                    v
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            let started = Instant::now();
            let mut counter = 0u64;
            while node.wait(Duration::from_millis(100)).is_ok() {
                counter += 1;
                let beat = ipc::Heartbeat::new(
                    ipc::PROCESS_PLANNER_WORKER,
                    counter,
                    started.elapsed().as_secs_f64(),
                    busy.load(Ordering::Relaxed),
                );
                if let Err(e) = ipc::send_heartbeat(&publisher, beat) {
                    tracing::warn!("heartbeat: {e}");
                }
            }
        })
        .context("cannot start the heartbeat thread")?;
    ready_rx
        .recv()
        .context("the heartbeat thread died")?
        .context("heartbeat service")
}

type Outcome = std::result::Result<(FlightPlan, Option<(u64, f64)>), String>;

/// A plan in progress on its thread.
struct Running {
    id: u64,
    /// A plan from the track's start (not a replan of a flown one).
    fresh: bool,
    cancel: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<Outcome>,
}

/// Start planning `request` (a replan starts from a copy of the plan it continues).
fn start(
    cfg: &model::config::DaemonConfig,
    request: ipc::PlanRequest,
    plans: &[(u64, FlightPlan)],
) -> Result<Running> {
    // Checked on receipt (`PlanRequest::check`): these are the request's, typed.
    let mode = request.mode()?;
    let objectives = request.objectives()?;
    let stage = request.stage()?;
    let cancel = Arc::new(AtomicBool::new(false));
    let mut poly = if request.profile()? == Profile::Fast {
        PolySettings::fast()
    } else {
        PolySettings::default()
    };
    poly.lbfgs.cancel = Some(cancel.clone());
    let settings = FlightPlanSettings {
        margin: request.margin,
        gate_clearance: request.gate_clearance,
        dt: request.dt,
        stage3_time_limit_s: request.stage3_time_limit_s,
        perception_time_limit_s: request.perception_time_limit_s,
        replan_time_limit_s: request.replan_time_limit_s,
        poly,
    };
    let previous = match request.replan_of {
        0 => None,
        of => Some(
            plans
                .iter()
                .find(|(id, _)| *id == of)
                .map(|(_, p)| p.clone())
                .ok_or(of),
        ),
    };
    // A mass out of range is this request's failure (answered), not the worker's.
    let vehicle = vehicle_of_mass(&cfg.vehicle, request.mass_kg);
    let (track, camera) = (cfg.track.clone(), cfg.camera.clone());
    tracing::info!(
        id = request.id,
        ?mode,
        replan_of = request.replan_of,
        perception = %objectives,
        "planning"
    );
    let thread = std::thread::Builder::new()
        .name(format!("plan-{}", request.id))
        .spawn(move || -> Outcome {
            let vehicle = vehicle?;
            match previous {
                None => {
                    let spec = PlanSpec {
                        mode,
                        stage,
                        objectives,
                        settings: settings.clone(),
                    };
                    let weights = PerceptionWeights::default();
                    plan_flight(&vehicle, &track, Some(&camera), &spec, &weights)
                        .map(|(p, fallback)| {
                            match fallback {
                                Some(why) => tracing::warn!(
                                    id = request.id,
                                    %objectives,
                                    "stage 3 fell back to stage 2: {why}"
                                ),
                                None if p.stage3 => {
                                    tracing::info!(id = request.id, %objectives, "stage-3 plan")
                                }
                                None => {}
                            }
                            (p, None)
                        })
                        .map_err(|e| e.to_string())
                }
                Some(Ok(previous)) => replan(
                    &vehicle,
                    &track,
                    mode,
                    &settings,
                    &previous,
                    request.from_time_s,
                )
                .map(|(p, at)| (p, Some((request.replan_of, at))))
                .map_err(|e| e.to_string()),
                Some(Err(of)) => Err(format!(
                    "no plan {of} to replan (this worker keeps its last {KEPT_PLANS})"
                )),
            }
        })
        .context("cannot start a planning thread")?;
    Ok(Running {
        id: request.id,
        fresh: request.replan_of == 0,
        cancel,
        thread,
    })
}

fn run(cli: Cli) -> Result<()> {
    if cli.exit_with_parent {
        // SAFETY: prctl with PR_SET_PDEATHSIG takes a signal number and has no memory effects.
        unsafe {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
        }
    }
    let cfg = config::load_daemon(&cli.config)?;
    // Below the daemon and the simulator, on its CPUs: set before any thread starts, so the
    // heartbeat and every planning thread inherit both.
    ipc::process::pin_to_cpus(&cfg.planner.cpus).context("[flightd.planner] cpus")?;
    if let Err(e) = ipc::process::set_nice(cfg.planner.nice) {
        tracing::warn!("[flightd.planner] nice = {}: {e}", cfg.planner.nice);
    }
    let node = ipc::node("planner-worker")?;
    let requests = ipc::request_subscriber(&node, &cli.instance)?;
    let results = ipc::result_publisher(&node, &cli.instance)?;
    // Heartbeats come from a thread of their own: a plan takes seconds, and the supervisor
    // must not take a busy worker for a hung one (the planner's iterations are capped).
    let busy = Arc::new(AtomicBool::new(false));
    spawn_heartbeat(cli.instance.clone(), busy.clone())?;
    tracing::info!(
        instance = cli.instance,
        track = cfg.track.name,
        nice = ipc::process::nice(),
        cpus = ?ipc::process::cpus(),
        "ready"
    );
    // The recent plans, for replans of them (a replan names the plan it continues).
    let mut plans: Vec<(u64, planner_worker::flight::FlightPlan)> = Vec::new();
    // The newest plan from the track's start that succeeded: a fresh request that fails (a
    // margin no plan can keep) leaves it the plan to fly, published again after the failure
    // (the result service keeps one sample, which the failure would otherwise replace).
    let mut last_fresh: Option<u64> = None;
    // Planning runs on a thread of its own so this loop keeps reading requests: a newer one
    // cancels the plan in progress (checked every optimiser iteration) and runs next.
    let mut running: Option<Running> = None;
    let mut queued: Option<ipc::PlanRequest> = None;
    while node.wait(Duration::from_millis(10)).is_ok() {
        // Hands the kept result to subscribers that arrived since.
        results
            .update_connections()
            .context("updating the result service's connections")?;
        while let Some(sample) = requests.receive().context("receiving plan requests")? {
            let request = *sample;
            if let Err(e) = request.check() {
                tracing::warn!(id = request.id, "refused plan request: {e}");
                ipc::send_result(&results, request.id, None, 0, Err(&e.to_string()))?;
                continue;
            }
            if let Some(r) = &running {
                tracing::info!(id = r.id, by = request.id, "superseded: cancelling");
                r.cancel.store(true, Ordering::Relaxed);
            }
            // A queued request that never ran is answered too: its asker (a lockstep
            // controller holding the world for it, the daemon) must not wait for it.
            if let Some(old) = queued.replace(request) {
                tracing::info!(id = old.id, by = request.id, "superseded before it ran");
                let why = format!("superseded by plan request {}", request.id);
                ipc::send_result(&results, old.id, None, 0, Err(&why))?;
            }
        }
        if running.as_ref().is_some_and(|r| r.thread.is_finished())
            && let Some(r) = running.take()
        {
            let (id, fresh) = (r.id, r.fresh);
            let outcome = r
                .thread
                .join()
                .unwrap_or_else(|_| Err("the planner panicked".to_string()));
            busy.store(false, Ordering::Relaxed);
            match outcome {
                Ok((plan, continues)) => {
                    tracing::info!(
                        id,
                        total_time = plan.total_time,
                        compute_time = plan.compute_time,
                        switch_at = continues.map(|c| c.1),
                        // The process's high-water mark so far: what a companion computer
                        // must keep free for the worker (it is locked in memory there).
                        peak_resident_mb =
                            ipc::process::peak_resident_kb()
                                .map(|kb| (kb as f64 / 1024.0 * 10.0).round() / 10.0),
                        "plan ready"
                    );
                    ipc::send_result(
                        &results,
                        id,
                        continues,
                        if plan.stage3 { 3 } else { 2 },
                        Ok((&plan.trajectory, plan.total_time, plan.compute_time)),
                    )?;
                    if fresh {
                        last_fresh = Some(id);
                    }
                    plans.push((id, plan));
                    if plans.len() > KEPT_PLANS {
                        plans.remove(0);
                    }
                }
                Err(e) => {
                    tracing::warn!(id, "planning failed: {e}");
                    ipc::send_result(&results, id, None, 0, Err(&e))?;
                    let kept = last_fresh.and_then(|k| plans.iter().find(|(i, _)| *i == k));
                    if fresh && let Some((kept_id, plan)) = kept {
                        tracing::info!(
                            id,
                            kept = kept_id,
                            "the last good plan stays the one to fly"
                        );
                        ipc::send_result(
                            &results,
                            *kept_id,
                            None,
                            if plan.stage3 { 3 } else { 2 },
                            Ok((&plan.trajectory, plan.total_time, plan.compute_time)),
                        )?;
                    }
                }
            }
        }
        if running.is_none()
            && let Some(request) = queued.take()
        {
            busy.store(true, Ordering::Relaxed);
            running = Some(start(&cfg, request, &plans)?);
        }
    }
    if let Some(r) = running {
        r.cancel.store(true, Ordering::Relaxed);
        let _ = r.thread.join();
    }
    tracing::info!("stopping");
    Ok(())
}
