//! `flightd bench soak --flights N`: one shipped daemon (`flightd run --lockstep`) flies
//! split_s N times in a row, each flight with a fault drawn by a seeded generator (none, the
//! planner worker killed or stopped, the controller killed, the ground station gone for a
//! while, a delaying and duplicating flight-controller link, a flood on the ground-station
//! port), and checks every flight: every gate or a safe landing, no crash, the logs
//! complete, no orphaned process; and over the run flightd's resident memory and open
//! descriptors (first against last 20 flights) and the iceoryx2 files left after it stops.

use crate::bench::median;
use crate::daemon_session::{
    FlightOutcome, Session, SessionOptions, children_of, footprint, ipc_files,
};
use crate::flood::Flood;
use crate::link_impairment::Impairment;
use anyhow::{Context, Result, bail};
use model::rng::Rng;
use serde::Serialize;
use std::time::{Duration, Instant};

#[derive(clap::Args, Debug)]
pub struct BenchSoakArgs {
    /// Flights in a row.
    #[arg(long, default_value_t = 200)]
    pub flights: usize,
    /// The faults' generator seed (a soak is repeated by its seed).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Print one JSON object instead of a line per flight.
    #[arg(long)]
    pub json: bool,
    /// Take the faults in turn (none, worker kill, worker stop, controller kill, ground
    /// station drop, link impairment, flood) instead of drawing them; their times are still
    /// drawn.
    #[arg(long)]
    pub cycle: bool,
    /// Only these faults, comma-separated (default: all of them).
    #[arg(long, value_delimiter = ',')]
    pub faults: Vec<Fault>,
}

/// What is done to one flight.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Fault {
    None,
    /// SIGKILL to the planner worker in the race.
    WorkerKill,
    /// SIGSTOP to it, SIGCONT 2 s later (the daemon has restarted it by then).
    WorkerStop,
    /// SIGKILL to the controller as the vehicle arms for the take-off, or after the race
    /// (hovering, handing over to the landing): the flight controller's failsafe lands.
    ControllerKill,
    /// SIGKILL to the controller in the race, after 1 to 13 gates: the failsafe brakes from
    /// racing speed among the gates and near the ground. Not in the default set: no flight
    /// controller can always save it (docs/results.md measures how often it does).
    ControllerKillRacing,
    /// The ground station's socket closed for 2 s, then open again on its port.
    GroundDrop,
    /// The flight controller's link delayed 5 ± 3 ms and 1% of it duplicated.
    LinkImpairment,
    /// 10,000 datagrams a second on flightd's ground-station port for the flight.
    Flood,
}

const FAULTS: [Fault; 7] = [
    Fault::None,
    Fault::WorkerKill,
    Fault::WorkerStop,
    Fault::ControllerKill,
    Fault::GroundDrop,
    Fault::LinkImpairment,
    Fault::Flood,
];

/// One flight's record.
#[derive(Clone, Debug, Serialize)]
struct SoakFlight {
    flight: usize,
    fault: Fault,
    /// The fault's time after MISSION_START was accepted [s] (a controller kill's: after
    /// `after_gates` gates).
    at_s: f64,
    after_gates: usize,
    /// The flight was over before the fault's moment.
    fault_missed: bool,
    outcome: FlightOutcome,
    /// Every gate and landed, or (for a fault that ends the race) a landing without crash.
    ok: bool,
    /// What went wrong, if anything.
    problems: Vec<String>,
    rss_kb: u64,
    fds: u64,
    seconds: f64,
}

/// The figures `flightd bench soak` prints (JSON field names are a contract).
#[derive(Serialize, Debug)]
struct SoakReport {
    flights: usize,
    seed: u64,
    /// Flights that passed every gate and landed, and that ended in a safe landing
    /// otherwise; `ok` is both, `failed` the rest.
    passed: usize,
    safe_landings: usize,
    ok: usize,
    failed: usize,
    crashes: usize,
    orphaned_processes: usize,
    /// iceoryx2's shared-memory files (`/dev/shm`) left after flightd stopped ...
    leftover_ipc_files: Vec<String>,
    /// ... and its node-monitor files (`/tmp/iceoryx2/nodes`): a process SIGKILLed while
    /// creating its node leaves a partial one that iceoryx2's dead-node cleanup does not
    /// see (3 in the 200-flight soak, docs/results.md); reported, not a failure.
    leftover_node_files: Vec<String>,
    /// flightd's resident memory [kB] and open descriptors: medians of the first and the
    /// last 20 flights (or of the halves of a shorter soak), and last over first.
    rss_first_kb: f64,
    rss_last_kb: f64,
    rss_ratio: f64,
    fds_first: f64,
    fds_last: f64,
    fds_ratio: f64,
    daemon_exit: String,
    seconds: f64,
    per_fault: Vec<(Fault, usize, usize)>,
    failures: Vec<SoakFlight>,
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) with a pid we read from /proc as flightd's child; a stale pid at worst
    // fails with ESRCH.
    unsafe {
        libc::kill(pid as i32, sig);
    }
}

fn child_named(session: &Session, name: &str) -> Option<u32> {
    session
        .children()
        .into_iter()
        .find(|(_, n)| n == name)
        .map(|(pid, _)| pid)
}

/// The fault's actions, called through the flight; `done` once it has acted.
struct Injector {
    fault: Fault,
    at: f64,
    /// A controller kill's moment: once this many gates are passed (in the take-off at 0).
    after_gates: usize,
    acted: bool,
    resumed: bool,
    stopped_worker: Option<u32>,
    flood: Option<Flood>,
    note: Option<String>,
    /// The flight was over before the fault's moment (not a failure: nothing was done).
    missed: bool,
}

impl Injector {
    fn step(&mut self, s: &mut Session, t: f64) {
        if self.fault == Fault::Flood && self.flood.is_none() && !self.acted {
            self.acted = true;
            match s.flightd.map(|to| Flood::start(to, 10_000.0, 7)) {
                Some(Ok(f)) => self.flood = Some(f),
                Some(Err(e)) => self.note = Some(format!("no flood: {e:#}")),
                None => self.note = Some("no flood: flightd's port unknown".into()),
            }
        }
        let due = match self.fault {
            Fault::ControllerKill if self.after_gates == 0 => t.is_infinite() || s.vehicle_armed(),
            Fault::ControllerKill | Fault::ControllerKillRacing => {
                t.is_infinite() || s.gates_announced() >= self.after_gates
            }
            _ => t >= self.at,
        };
        if !self.acted && due {
            self.acted = true;
            match self.fault {
                Fault::WorkerKill => match child_named(s, "planner-worker") {
                    Some(pid) => signal(pid, libc::SIGKILL),
                    None => self.note = Some("no worker to kill".into()),
                },
                Fault::WorkerStop => match child_named(s, "planner-worker") {
                    Some(pid) => {
                        signal(pid, libc::SIGSTOP);
                        self.stopped_worker = Some(pid);
                    }
                    None => self.note = Some("no worker to stop".into()),
                },
                Fault::ControllerKill | Fault::ControllerKillRacing => {
                    match child_named(s, "controller") {
                        Some(pid) => signal(pid, libc::SIGKILL),
                        None => self.missed = true,
                    }
                }
                Fault::GroundDrop => {
                    if let Err(e) = s.close_ground() {
                        self.note = Some(format!("{e:#}"));
                    }
                }
                Fault::LinkImpairment | Fault::Flood | Fault::None => {}
            }
        }
        if self.acted && !self.resumed && t >= self.at + 2.0 {
            self.resumed = true;
            if let Some(pid) = self.stopped_worker.take() {
                signal(pid, libc::SIGCONT);
            }
            if self.fault == Fault::GroundDrop
                && let Err(e) = s.reopen_ground()
            {
                self.note = Some(format!("{e:#}"));
            }
        }
    }
}

pub fn run(args: &BenchSoakArgs) -> Result<()> {
    if args.flights == 0 {
        bail!("--flights must be at least 1");
    }
    let started = Instant::now();
    let ipc_before = ipc_files();
    let mut session = Session::start(&SessionOptions {
        name: "soak".into(),
        lockstep: true,
        perception: "none".into(),
        proxy: true,
        config: "configs/flightd.toml".into(),
        // A racing vehicle's offboard-loss timeout (docs/px4.md): a controller killed at
        // racing speed leaves PX4 holding its last body-rate command until the failsafe; a
        // second of that tumbles the vehicle into the ground.
        vehicle_params: vec![("COM_OF_LOSS_T".into(), 0.2)],
    })?;
    session.wait_ready(Duration::from_secs(180))?;
    let daemon = session.daemon_pid().context("flightd's pid")?;
    let mut rng = Rng::new(args.seed);
    let mut kinds: Vec<Fault> = if args.faults.is_empty() {
        FAULTS.to_vec()
    } else {
        args.faults.clone()
    };
    kinds.dedup();
    let mut records = Vec::new();
    let mut orphan_pids = std::collections::BTreeSet::new();
    for i in 1..=args.flights {
        let drawn = (rng.next_u64() % kinds.len() as u64) as usize;
        let fault = kinds[if args.cycle {
            (i - 1) % kinds.len()
        } else {
            drawn
        }];
        // Lockstep: the controller arms about 1 s after MISSION_START and the race lasts
        // about a second of wall time, so most faults are timed by the clock; a controller
        // is killed after a drawn number of gates (0: in the take-off, 14: after the race).
        let at = 0.5 + 1.5 * rng.uniform();
        let after_gates = match fault {
            // In the take-off (0: as soon as the vehicle is armed) or after the 14th gate.
            Fault::ControllerKill => 14 * (rng.next_u64() % 2) as usize,
            _ => 1 + (rng.next_u64() % 13) as usize,
        };
        let flight_started = Instant::now();
        if fault == Fault::LinkImpairment
            && let Some(p) = &session.proxy
        {
            p.set(Impairment {
                delay_ms: 5.0,
                jitter_ms: 3.0,
                duplicate: 0.01,
                seed: i as u64,
                ..Impairment::default()
            })?;
        }
        let mut injector = Injector {
            fault,
            at,
            after_gates,
            acted: false,
            resumed: false,
            stopped_worker: None,
            flood: None,
            note: None,
            missed: false,
        };
        let outcome = session.fly(&mut |s, t| injector.step(s, t));
        // Whatever the flight did, the fault ends with it (acted on, then undone).
        injector.step(&mut session, f64::INFINITY);
        drop(injector.flood.take());
        if let Some(p) = &session.proxy {
            p.set(Impairment::default())?;
        }
        let mut problems: Vec<String> = injector.note.iter().cloned().collect();
        let outcome = match outcome {
            Ok(o) => o,
            Err(e) => {
                problems.push(format!("{e:#}"));
                FlightOutcome::default()
            }
        };
        // The controller is gone after its flight; one worker runs (restarted if killed).
        let until = Instant::now() + Duration::from_secs(5);
        let mut kids = session.children();
        while Instant::now() < until
            && (kids.iter().any(|(_, n)| n == "controller")
                || kids.iter().filter(|(_, n)| n == "planner-worker").count() != 1)
        {
            std::thread::sleep(Duration::from_millis(50));
            kids = session.children();
        }
        let controllers = kids.iter().filter(|(_, n)| n == "controller").count();
        let workers = kids.iter().filter(|(_, n)| n == "planner-worker").count();
        if controllers > 0 {
            problems.push(format!(
                "{controllers} controller(s) still running after the flight"
            ));
        }
        if workers != 1 {
            problems.push(format!("{workers} planner workers after the flight"));
        }
        // Orphans: our processes re-parented away from flightd (each counted once).
        let orphans: Vec<u32> = children_of(1)
            .into_iter()
            .filter(|(pid, name)| {
                (name == "controller" || name == "planner-worker")
                    && std::fs::read_to_string(format!("/proc/{pid}/cmdline"))
                        .is_ok_and(|c| c.contains(&session.instance))
            })
            .map(|(pid, _)| pid)
            .collect();
        if !orphans.is_empty() {
            problems.push(format!("orphaned processes: {orphans:?}"));
        }
        orphan_pids.extend(orphans);
        let ends_race = matches!(fault, Fault::ControllerKill | Fault::ControllerKillRacing);
        let ok = if outcome.crashed {
            problems.push(format!(
                "crashed: {}",
                outcome.crash.clone().unwrap_or_default()
            ));
            false
        } else if !outcome.landed {
            problems.push("not landed".into());
            false
        } else if !outcome.passed() && !ends_race {
            problems.push(format!(
                "{}/{} gates, ended: {}",
                outcome.gates_passed,
                outcome.gates_total,
                outcome.ended.clone().unwrap_or_default()
            ));
            false
        } else {
            true
        };
        if !ends_race && outcome.summary.is_none() && ok {
            problems.push("the controller wrote no flight summary".into());
        }
        let (rss_kb, fds) = footprint(daemon).unwrap_or((0, 0));
        let record = SoakFlight {
            flight: i,
            fault,
            at_s: at,
            after_gates,
            fault_missed: injector.missed,
            ok: ok && problems.is_empty(),
            outcome,
            problems,
            rss_kb,
            fds,
            seconds: flight_started.elapsed().as_secs_f64(),
        };
        if !args.json {
            eprintln!(
                "flight {i:>3}: {:<16} {} ({}/{} gates{}), flightd {} kB, {} fds, {:.1} s{}",
                match record.fault {
                    f @ (Fault::ControllerKill | Fault::ControllerKillRacing)
                        if !record.fault_missed =>
                    {
                        format!("{f:?}@{}", record.after_gates)
                    }
                    f => format!("{f:?}"),
                },
                if record.ok { "ok  " } else { "FAIL" },
                record.outcome.gates_passed,
                record.outcome.gates_total,
                if record.outcome.crashed {
                    ", crashed"
                } else {
                    ""
                },
                rss_kb,
                fds,
                record.seconds,
                if record.problems.is_empty() {
                    String::new()
                } else {
                    format!(": {}", record.problems.join("; "))
                }
            );
        }
        records.push(record);
    }
    let dir = session.dir.clone();
    let daemon_exit = match session.stop() {
        Ok(status) => status.to_string(),
        Err(e) => format!("{e:#}"),
    };
    // iceoryx2 removes a node's files as it goes; give the last ones a moment.
    std::thread::sleep(Duration::from_millis(500));
    let (leftover, leftover_nodes): (Vec<String>, Vec<String>) = ipc_files()
        .difference(&ipc_before)
        .cloned()
        .partition(|p| p.starts_with("/dev/shm"));
    let window = 20.min(records.len().div_ceil(2)).max(1);
    let first = &records[..window.min(records.len())];
    let last = &records[records.len().saturating_sub(window)..];
    let of = |r: &[SoakFlight], f: fn(&SoakFlight) -> u64| {
        median(r.iter().map(|x| f(x) as f64).collect())
    };
    let (rss_first, rss_last) = (of(first, |r| r.rss_kb), of(last, |r| r.rss_kb));
    let (fds_first, fds_last) = (of(first, |r| r.fds), of(last, |r| r.fds));
    let report = SoakReport {
        flights: records.len(),
        seed: args.seed,
        passed: records
            .iter()
            .filter(|r| r.ok && r.outcome.passed())
            .count(),
        safe_landings: records
            .iter()
            .filter(|r| r.ok && !r.outcome.passed())
            .count(),
        ok: records.iter().filter(|r| r.ok).count(),
        failed: records.iter().filter(|r| !r.ok).count(),
        crashes: records.iter().filter(|r| r.outcome.crashed).count(),
        orphaned_processes: orphan_pids.len(),
        leftover_ipc_files: leftover,
        leftover_node_files: leftover_nodes,
        rss_first_kb: rss_first,
        rss_last_kb: rss_last,
        rss_ratio: rss_last / rss_first,
        fds_first,
        fds_last,
        fds_ratio: fds_last / fds_first,
        daemon_exit,
        seconds: started.elapsed().as_secs_f64(),
        per_fault: kinds
            .iter()
            .map(|f| {
                let of_kind = records.iter().filter(|r| r.fault == *f);
                (
                    *f,
                    of_kind.clone().count(),
                    of_kind.filter(|r| r.ok).count(),
                )
            })
            .collect(),
        failures: records.iter().filter(|r| !r.ok).cloned().collect(),
    };
    if report.failed == 0 && report.leftover_ipc_files.is_empty() {
        let _ = std::fs::remove_dir_all(&dir);
    }
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "{} flights (seed {}) in {:.0} s: {} ok ({} every gate, {} safe landings), {} failed, {} crashes, {} orphaned processes, {} leftover shared-memory files ({} node-monitor files)",
            report.flights,
            report.seed,
            report.seconds,
            report.ok,
            report.passed,
            report.safe_landings,
            report.failed,
            report.crashes,
            report.orphaned_processes,
            report.leftover_ipc_files.len(),
            report.leftover_node_files.len()
        );
        println!(
            "flightd: resident {:.0} kB first, {:.0} kB last ({:.3}); descriptors {:.0} first, {:.0} last ({:.3}); exit {}",
            report.rss_first_kb,
            report.rss_last_kb,
            report.rss_ratio,
            report.fds_first,
            report.fds_last,
            report.fds_ratio,
            report.daemon_exit
        );
        for (fault, n, ok) in &report.per_fault {
            println!("  {fault:?}: {ok}/{n} ok");
        }
        if report.failed > 0 {
            println!("logs in {}", dir.display());
        }
    }
    Ok(())
}
