//! `flightd sim --planner-load`: a second planner worker (the same binary and configuration,
//! so the same niceness and CPUs as the flight's own) planning cold stage-3 races of the
//! configured track back to back for the whole flight. Stage 3 runs on both cores, so the
//! flight shows what a worker planning in earnest does to the controller's tick.

use super::Guard;
use anyhow::{Context, Result};
use flightd::children::sibling;
use ipc::{PlanRequest, Profile, UpdateConnections};
use model::config::DaemonConfig;
use model::spec::{Objectives, Stage};
use serde::Serialize;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// What the loading worker did.
#[derive(Clone, Copy, Debug, Default, Serialize, PartialEq)]
pub struct LoadReport {
    /// Plans it finished (answered) while the flight flew.
    pub plans: u64,
    /// Seconds from the first request to the end: it is asked again the moment it answers,
    /// so this is the time it planned (or started up to plan).
    pub busy_s: f64,
    /// Its niceness, read from /proc while it ran (the configuration's `[flightd.planner]
    /// nice`, if the worker could set it).
    pub nice: Option<i32>,
}

/// The loading worker, planning until [`PlannerLoad::stop`].
pub struct PlannerLoad {
    stop: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<Result<LoadReport>>,
}

impl PlannerLoad {
    /// Start the worker on instance `load-<pid>` (its log: `log`) and keep it planning the
    /// flight's race (`margin`, `clearance` as `flightd sim --margin --gate-clearance`).
    pub fn start(
        config: &Path,
        cfg: &DaemonConfig,
        (margin, clearance): (f64, f64),
        log: &Path,
    ) -> Result<PlannerLoad> {
        let instance = format!("load-{}", std::process::id());
        let child = Command::new(sibling("planner-worker")?)
            .arg("--config")
            .arg(config)
            .args(["--instance", &instance, "--exit-with-parent"])
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(log)?)
            .spawn()
            .context("cannot start the loading planner worker")?;
        let worker = Guard(Some(child));
        let (mode, planner) = (cfg.mode, cfg.planner.clone());
        let request = move |id| {
            PlanRequest::new(id, mode, Profile::Quality, margin, clearance)
                .planning(Stage::Full, Objectives::default())
                .with_time_limits(
                    planner.stage3_time_limit_s,
                    planner.perception_time_limit_s,
                    planner.replan_time_limit_s,
                )
        };
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let thread = std::thread::Builder::new()
            .name("planner-load".into())
            .spawn(move || keep_planning(worker, &instance, request, &flag))
            .context("cannot start the planner load")?;
        Ok(PlannerLoad { stop, thread })
    }

    /// Stop (the worker is stopped cleanly, so its shared memory goes with it).
    pub fn stop(self) -> Result<LoadReport> {
        self.stop.store(true, Ordering::Relaxed);
        self.thread
            .join()
            .map_err(|_| anyhow::anyhow!("the planner load's thread panicked"))?
    }
}

fn keep_planning(
    worker: Guard,
    instance: &str,
    request: impl Fn(u64) -> PlanRequest,
    stop: &AtomicBool,
) -> Result<LoadReport> {
    let node = ipc::node("flightd-planner-load")?;
    let requests = ipc::request_publisher(&node, instance)?;
    let results = ipc::result_subscriber(&node, instance)?;
    let pid = worker.0.as_ref().map(|c| c.id());
    let mut report = LoadReport::default();
    let mut id = 1;
    let mut asked = Instant::now();
    ipc::send_request(&requests, request(id))?;
    while !stop.load(Ordering::Relaxed) {
        // The request is kept for the worker until it subscribes; this delivers it then.
        requests.update_connections()?;
        while let Some(sample) = results.receive()? {
            if sample.id == id {
                report.plans += 1;
                report.busy_s += asked.elapsed().as_secs_f64();
                id += 1;
                asked = Instant::now();
                ipc::send_request(&requests, request(id))?;
            }
        }
        if report.nice.is_none() {
            report.nice = pid.and_then(nice_of);
        }
        if node.wait(Duration::from_millis(20)).is_err() {
            break;
        }
    }
    report.busy_s += asked.elapsed().as_secs_f64();
    drop(worker);
    Ok(report)
}

/// A process's niceness: field 19 of /proc/PID/stat (after the command's parenthesis).
fn nice_of(pid: u32) -> Option<i32> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after = &stat[stat.rfind(')')? + 2..];
    // Fields from the third on: state is index 0, so nice (field 19) is index 16.
    after.split_whitespace().nth(16)?.parse().ok()
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_niceness_of_this_process_is_read_from_proc() {
        assert_eq!(
            super::nice_of(std::process::id()),
            Some(ipc::process::nice())
        );
    }
}
