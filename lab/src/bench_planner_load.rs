//! `flightd bench planner-load`: the controller's tick while a planner worker plans on both
//! cores. Each run is one `flightd run` (the shipped daemon, real time) flying split_s twice:
//! first beside its idle worker (the baseline), then with a second worker of the same binary
//! and configuration (so the same niceness and CPUs) planning cold stage-3 races back to
//! back for the whole flight. The target (issue 24): the loaded tick p99 at most 10% above
//! the baseline's, same run.

use crate::bench::finite_median as median;
use crate::daemon_session::{FlightOutcome, Session, SessionOptions};
use crate::sitl::LoadReport;
use anyhow::{Context, Result, bail};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Duration;

#[derive(clap::Args, Debug)]
pub struct BenchPlannerLoadArgs {
    /// Runs (pairs of flights; medians are reported).
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    /// The daemon configuration (its `[flightd.planner] nice` and `cpus` are the loading
    /// worker's too).
    #[arg(long, default_value = "configs/flightd.toml")]
    pub config: PathBuf,
    #[arg(long)]
    pub json: bool,
}

/// One flight's figures.
#[derive(Serialize, Debug, Clone)]
struct FlightFigures {
    passed: bool,
    gates_passed: u64,
    tick_p99_ms: f64,
    tick_median_ms: f64,
    tick_max_ms: f64,
    deadline_misses: f64,
}

/// The figures `flightd bench planner-load` prints (JSON field names are a contract).
#[derive(Serialize, Debug)]
struct PlannerLoadBench {
    runs: usize,
    /// Median over runs of the tick p99 beside the idle worker (baseline) and beside the
    /// planning one [ms] ...
    baseline_tick_p99_ms: f64,
    loaded_tick_p99_ms: f64,
    /// ... and of each run's loaded / baseline ratio (target ≤ 1.10).
    tick_p99_ratio: f64,
    /// Flights that passed every gate and landed, of `runs` each.
    baseline_passed: usize,
    loaded_passed: usize,
    /// Stage-3 plans the loading worker finished during the loaded flights, its seconds of
    /// planning, and its niceness.
    load_plans: u64,
    load_busy_s: f64,
    load_nice: Option<i32>,
    flights: Vec<(FlightFigures, FlightFigures)>,
}

fn figures(o: &FlightOutcome) -> FlightFigures {
    let tick = |key: &str| o.summary_figure(key);
    FlightFigures {
        passed: o.passed() && o.summary.is_some(),
        gates_passed: o.gates_passed,
        tick_p99_ms: tick("tick_compute_p99_ms"),
        tick_median_ms: tick("tick_compute_median_ms"),
        tick_max_ms: tick("tick_compute_max_ms"),
        deadline_misses: tick("deadline_misses"),
    }
}

pub fn run(args: &BenchPlannerLoadArgs) -> Result<()> {
    if args.runs == 0 {
        bail!("--runs must be at least 1");
    }
    let cfg = model::config::load_daemon(&args.config)?;
    let mut flights = Vec::new();
    let mut loads: Vec<LoadReport> = Vec::new();
    for run in 0..args.runs {
        let mut session = Session::start(&SessionOptions {
            name: format!("planner-load-{run}"),
            lockstep: false,
            perception: "none".into(),
            proxy: false,
            config: args.config.clone(),
            vehicle_params: Vec::new(),
        })?;
        session.wait_ready(Duration::from_secs(180))?;
        let calm = session.fly(&mut |_, _| {})?;
        let log = session.dir.join("planner-load.log");
        let margins = (
            planner_worker::flight::DEFAULT_MARGIN,
            planner_worker::flight::DEFAULT_GATE_CLEARANCE,
        );
        let load = crate::sitl::PlannerLoad::start(&args.config, &cfg, margins, &log)
            .context("the loading worker")?;
        let loaded = session.fly(&mut |_, _| {})?;
        let report = load.stop()?;
        loads.push(report);
        let pair = (figures(&calm), figures(&loaded));
        if !args.json {
            eprintln!(
                "run {}: tick p99 {:.3} ms beside the idle worker, {:.3} ms beside one planning ({} stage-3 plans in {:.0} s, nice {:?}); gates {} and {}",
                run + 1,
                pair.0.tick_p99_ms,
                pair.1.tick_p99_ms,
                report.plans,
                report.busy_s,
                report.nice,
                pair.0.gates_passed,
                pair.1.gates_passed
            );
        }
        let clean = pair.0.passed && pair.1.passed;
        flights.push(pair);
        session.finish_run(run, clean)?;
    }
    let bench = PlannerLoadBench {
        runs: args.runs,
        baseline_tick_p99_ms: median(flights.iter().map(|f| f.0.tick_p99_ms).collect()),
        loaded_tick_p99_ms: median(flights.iter().map(|f| f.1.tick_p99_ms).collect()),
        tick_p99_ratio: median(
            flights
                .iter()
                .map(|f| f.1.tick_p99_ms / f.0.tick_p99_ms)
                .collect(),
        ),
        baseline_passed: flights.iter().filter(|f| f.0.passed).count(),
        loaded_passed: flights.iter().filter(|f| f.1.passed).count(),
        load_plans: loads.iter().map(|l| l.plans).sum(),
        load_busy_s: loads.iter().map(|l| l.busy_s).sum(),
        load_nice: loads.iter().find_map(|l| l.nice),
        flights,
    };
    if args.json {
        println!("{}", serde_json::to_string(&bench)?);
    } else {
        println!(
            "{} runs: tick p99 median {:.3} ms beside the idle worker (baseline), {:.3} ms beside a worker planning stage 3 on both cores: ratio {:.3}",
            bench.runs, bench.baseline_tick_p99_ms, bench.loaded_tick_p99_ms, bench.tick_p99_ratio
        );
        println!(
            "  every gate and landed: {}/{} baseline, {}/{} loaded; the load: {} plans in {:.0} s at nice {:?}",
            bench.baseline_passed,
            bench.runs,
            bench.loaded_passed,
            bench.runs,
            bench.load_plans,
            bench.load_busy_s,
            bench.load_nice
        );
    }
    Ok(())
}
