//! `flightd bench controller`: the shipped flight loop's tick, timed. Each run flies the
//! mission runner (take-off, hover, the split_s TOGT race, hover, landing) in the lockstep
//! simulator with the configuration's command mode, weights and rate, as `flightd fly`
//! does, flight after flight until it has timed `--ticks` ticks of the law; right after,
//! its own baseline: RK4 steps of the model. The counting allocator counts what the loop
//! allocates once flying (the law, the simulator's link, the books).

use crate::bench::median;
use crate::fly::plan_race;
use crate::lab_flight::{FlyOptions, fly_plan};
use anyhow::Result;
use model::config;
use model::dynamics::{Dynamics, Input};
use model::spec::{Mode, Objectives, Stage};
use planner_worker::flight::{FlightPlanSettings, PlanSpec};
use serde::Serialize;
use sim::SimSettings;
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug)]
pub struct BenchControllerArgs {
    /// Ticks to time per run (default 10 000: about ten flights).
    #[arg(long, default_value_t = 10_000)]
    pub ticks: usize,
    /// Runs (default 5): the figures are medians over the runs, each run timing `--ticks`
    /// ticks and, right after, its own RK4 baseline.
    #[arg(long, default_value_t = 5)]
    pub runs: usize,
    /// The configuration whose controller is timed.
    #[arg(long, default_value = "configs/flightd.toml")]
    pub config: PathBuf,
    #[arg(long)]
    pub json: bool,
}

/// The figures (JSON field names are a contract).
#[derive(Serialize)]
struct ControllerBench {
    tick_median_ms: f64,
    tick_p99_ms: f64,
    tick_max_ms: f64,
    allocations_after_init: u64,
    qp_iterations_median: f64,
    qp_iterations_p99: f64,
    ticks: usize,
    baseline_rk4_step_us: f64,
    runs: usize,
    /// Each run's tick median [ms], in run order.
    tick_median_ms_per_run: Vec<f64>,
    /// Median over the runs of tick median / RK4 step, both from the same run.
    tick_per_rk4_step: f64,
    /// `rates` or `rotor_thrusts`: the configuration's.
    command: String,
    /// Flights per run (each from the ground to the landing).
    flights_per_run: usize,
}

/// One run's figures.
struct ControllerRun {
    median_ms: f64,
    p99_ms: f64,
    max_ms: f64,
    allocations: u64,
    iterations_median: f64,
    iterations_p99: f64,
    rk4_us: f64,
    flights: usize,
}

fn quantile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Fly until `ticks` ticks of the law are timed, then 10 000 RK4 steps as the baseline.
fn controller_run(
    v: &model::Vehicle,
    track: &model::Track,
    race: &model::trajectory::Trajectory,
    options: &FlyOptions<'_>,
    ticks: usize,
    first_seed: u64,
) -> Result<ControllerRun> {
    let (mut times, mut iterations) = (Vec::new(), Vec::new());
    let (mut allocations, mut flights) = (0u64, 0usize);
    while times.len() < ticks {
        let sim = SimSettings {
            seed: first_seed + flights as u64,
            ..options.sim.clone()
        };
        let flight = fly_plan(v, track, race, &FlyOptions { sim, ..*options })?;
        anyhow::ensure!(
            !flight.report.crashed && flight.report.flight.landed,
            "flight {flights} of the benchmark did not land: {:?}",
            flight.report.crash
        );
        let f = &flight.report.flight;
        allocations += (f.loop_allocations_per_tick * f.ticks as f64).round() as u64;
        for &(compute, its) in &flight.ticks {
            times.push(compute);
            iterations.push(its as f64);
        }
        flights += 1;
    }
    let dynamics = Dynamics::new(v.clone());
    let mut rk = Vec::with_capacity(10_000);
    let mut y = race.samples[0].state.to_vector();
    for _ in 0..10_000 {
        let t = std::time::Instant::now();
        y = dynamics.rk4(&y, &Input::zeros(), 1e-4);
        rk.push(t.elapsed().as_secs_f64());
    }
    std::hint::black_box(y);
    Ok(ControllerRun {
        median_ms: quantile(&mut times, 0.5) * 1e3,
        p99_ms: quantile(&mut times, 0.99) * 1e3,
        max_ms: quantile(&mut times, 1.0) * 1e3,
        allocations,
        iterations_median: quantile(&mut iterations, 0.5),
        iterations_p99: quantile(&mut iterations, 0.99),
        rk4_us: quantile(&mut rk, 0.5) * 1e6,
        flights,
    })
}

pub fn run(args: &BenchControllerArgs) -> Result<()> {
    anyhow::ensure!(args.ticks >= 100, "--ticks must be at least 100");
    anyhow::ensure!(args.runs >= 1, "--runs must be at least 1");
    let controller = config::load_daemon(&args.config)?.controller;
    let v = config::load_vehicle(Path::new("configs/vehicles/rpg.toml"))?;
    let track = config::load_track(Path::new("configs/tracks/split_s.toml"))?;
    let spec = PlanSpec {
        mode: Mode::Togt,
        stage: Stage::Poly,
        objectives: Objectives::NONE,
        settings: FlightPlanSettings::default(),
    };
    let race = plan_race(&v, &track, &spec, None)?.trajectory;
    // The nominal vehicle: the loop is timed, not its robustness.
    let sim = SimSettings {
        motor_time_constant: 0.0,
        ..SimSettings::default()
    };
    let options = FlyOptions::configured(&controller, sim, spec.settings.margin);
    let runs = (0..args.runs)
        .map(|r| controller_run(&v, &track, &race, &options, args.ticks, 1 + 100 * r as u64))
        .collect::<Result<Vec<_>>>()?;
    let median_of = |f: &dyn Fn(&ControllerRun) -> f64| median(runs.iter().map(f).collect());
    let r = ControllerBench {
        tick_median_ms: median_of(&|r| r.median_ms),
        tick_p99_ms: median_of(&|r| r.p99_ms),
        tick_max_ms: runs.iter().map(|r| r.max_ms).fold(0.0, f64::max),
        allocations_after_init: runs.iter().map(|r| r.allocations).sum(),
        qp_iterations_median: median_of(&|r| r.iterations_median),
        qp_iterations_p99: median_of(&|r| r.iterations_p99),
        ticks: args.ticks,
        baseline_rk4_step_us: median_of(&|r| r.rk4_us),
        runs: args.runs,
        tick_median_ms_per_run: runs.iter().map(|r| r.median_ms).collect(),
        tick_per_rk4_step: median_of(&|r| r.median_ms * 1e3 / r.rk4_us),
        command: controller.command.name().into(),
        flights_per_run: runs.first().map_or(0, |r| r.flights),
    };
    if args.json {
        println!("{}", serde_json::to_string(&r)?);
        return Ok(());
    }
    println!(
        "MPCTC tick (N = 20, {} commands) in the mission runner over split_s, {} ticks per run ({} flights), median of {} runs: median {:.3} ms, p99 {:.3} ms, max {:.3} ms (all runs); {} allocations in flight",
        r.command,
        r.ticks,
        r.flights_per_run,
        r.runs,
        r.tick_median_ms,
        r.tick_p99_ms,
        r.tick_max_ms,
        r.allocations_after_init
    );
    let per_run: Vec<String> = r
        .tick_median_ms_per_run
        .iter()
        .map(|m| format!("{m:.3}"))
        .collect();
    println!("each run's median [ms]: {}", per_run.join(", "));
    println!(
        "baseline: one RK4 step of the model {:.2} µs (tick / step = {:.0}, median of the runs' own ratios)",
        r.baseline_rk4_step_us, r.tick_per_rk4_step
    );
    Ok(())
}
