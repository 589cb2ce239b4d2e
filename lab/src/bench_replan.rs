//! `flightd bench replan`: full-model replans in flight. The shipped flight plan of a track
//! (stage 3, time only, the daemon's settings) is replanned from switch points spread over
//! its first lap, as the worker replans it (`planner_worker::flight::replan`: warm stage 3
//! with the stage-2 replan beside it), `--runs` times each; the baseline, in the same run,
//! is a cold stage-3 solve of the same rest from the same state, seeded by the stage-2
//! replan from there. Targets (issue 24): median ≤ 0.3 s, max ≤ 0.6 s, the rest of the race
//! within 0.5% of the cold solve's.

use crate::bench::finite_median as median;
use anyhow::{Context, Result, bail};
use model::config;
use model::spec::{Mode, Objectives, Stage};
use planner_worker::flight::{FlightPlanSettings, PlanSpec, plan_flight, replan, replan_stage3};
use planner_worker::perception::PerceptionWeights;
use serde::Serialize;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct BenchReplanArgs {
    /// Warm replans per switch point (the median is reported).
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    /// Switch points, spread evenly over the first lap.
    #[arg(long, default_value_t = 6)]
    pub switches: usize,
    #[arg(long, default_value = "configs/tracks/split_s.toml")]
    pub track: PathBuf,
    #[arg(long, default_value = "configs/vehicles/rpg.toml")]
    pub vehicle: PathBuf,
    /// The daemon configuration: its mode and planner budgets.
    #[arg(long, default_value = "configs/flightd.toml")]
    pub config: PathBuf,
    #[arg(long)]
    pub json: bool,
}

/// One switch point's figures.
#[derive(Serialize, Debug)]
struct SwitchRow {
    asked_s: f64,
    switch_s: f64,
    /// The worker's replan: median and largest of `runs` [s], and whether every one was
    /// the full-model plan (not the stage-2 fallback).
    warm_median_s: f64,
    warm_max_s: f64,
    warm_full_model: bool,
    warm_iterations: usize,
    /// The rest of the race [s]: the warm replan's, the cold solve's, and the flown plan's
    /// own remainder.
    warm_rest_s: f64,
    cold_rest_s: f64,
    flown_rest_s: f64,
    cold_s: f64,
    cold_iterations: usize,
}

/// The figures `flightd bench replan --json` prints (field names are a contract).
#[derive(Serialize, Debug)]
struct ReplanBench {
    track: String,
    runs: usize,
    plan_total_s: f64,
    /// Over the switch points: the median of their medians, and the largest single replan.
    warm_median_s: f64,
    warm_max_s: f64,
    /// Median cold solve (baseline) and its ratio to the warm median.
    cold_median_s: f64,
    speedup: f64,
    /// Largest excess of a warm rest over the cold one from the same state [%].
    rest_excess_max_pct: f64,
    /// Switch points whose every replan was the full-model plan.
    full_model: usize,
    switches: Vec<SwitchRow>,
}

pub fn run(args: &BenchReplanArgs) -> Result<()> {
    anyhow::ensure!(args.runs >= 1, "--runs must be at least 1");
    anyhow::ensure!(args.switches >= 1, "--switches must be at least 1");
    let vehicle = config::load_vehicle(&args.vehicle)?;
    let track = config::load_track(&args.track)?;
    let daemon = config::load_daemon(&args.config)?;
    let mode: Mode = daemon.mode;
    let settings = FlightPlanSettings {
        stage3_time_limit_s: daemon.planner.stage3_time_limit_s,
        perception_time_limit_s: daemon.planner.perception_time_limit_s,
        replan_time_limit_s: daemon.planner.replan_time_limit_s,
        ..FlightPlanSettings::default()
    };
    let spec = PlanSpec {
        mode,
        stage: Stage::Full,
        objectives: Objectives::default(),
        settings: settings.clone(),
    };
    let (plan, fallback) =
        plan_flight(&vehicle, &track, None, &spec, &PerceptionWeights::default())
            .with_context(|| format!("planning {}", track.name))?;
    if let Some(why) = fallback {
        bail!(
            "{}: the flight plan is stage 2's ({why}): nothing to replan warm",
            track.name
        );
    }
    let lap = plan.total_time / track.laps.max(1) as f64;
    let mut rows = Vec::new();
    for i in 0..args.switches {
        let at = (i as f64 + 0.5) * lap / args.switches as f64;
        let mut times = Vec::new();
        let mut full_model = true;
        let mut warm = None;
        for _ in 0..args.runs {
            let (p, used) = replan(&vehicle, &track, mode, &settings, &plan, at)
                .with_context(|| format!("replanning from {at:.2} s"))?;
            times.push(p.compute_time);
            full_model &= p.solution.is_some();
            warm = Some((p, used));
        }
        let Some((warm_plan, switch_s)) = warm else {
            continue;
        };
        // Iterations of the full-model replan alone (the worker's log has them too).
        let alone = replan_stage3(&vehicle, &track, mode, &settings, &plan, at, false).ok();
        let cold = replan_stage3(&vehicle, &track, mode, &settings, &plan, at, true)
            .with_context(|| format!("the cold stage-3 solve from {at:.2} s"))?;
        let row = SwitchRow {
            asked_s: at,
            switch_s,
            warm_median_s: median(times.clone()),
            warm_max_s: times.iter().copied().fold(0.0, f64::max),
            warm_full_model: full_model,
            warm_iterations: alone.map_or(0, |r| r.iterations),
            warm_rest_s: warm_plan.total_time,
            cold_rest_s: cold.plan.total_time,
            flown_rest_s: plan.total_time - switch_s,
            cold_s: cold.plan.compute_time,
            cold_iterations: cold.iterations,
        };
        if !args.json {
            eprintln!(
                "from {:.2} s: warm {:.3} s (max {:.3}, {} it.), rest {:.4} s; cold {:.3} s ({} it.), rest {:.4} s",
                row.switch_s,
                row.warm_median_s,
                row.warm_max_s,
                row.warm_iterations,
                row.warm_rest_s,
                row.cold_s,
                row.cold_iterations,
                row.cold_rest_s
            );
        }
        rows.push(row);
    }
    let warm_median_s = median(rows.iter().map(|r| r.warm_median_s).collect());
    let cold_median_s = median(rows.iter().map(|r| r.cold_s).collect());
    let bench = ReplanBench {
        track: track.name.clone(),
        runs: args.runs,
        plan_total_s: plan.total_time,
        warm_median_s,
        warm_max_s: rows.iter().map(|r| r.warm_max_s).fold(0.0, f64::max),
        cold_median_s,
        speedup: cold_median_s / warm_median_s,
        rest_excess_max_pct: rows
            .iter()
            .map(|r| 100.0 * (r.warm_rest_s / r.cold_rest_s - 1.0))
            .fold(f64::NEG_INFINITY, f64::max),
        full_model: rows.iter().filter(|r| r.warm_full_model).count(),
        switches: rows,
    };
    if args.json {
        println!("{}", serde_json::to_string(&bench)?);
    } else {
        println!(
            "{}: {} switch points over the first lap, {} runs each: full-model replan median {:.3} s, max {:.3} s ({} of {} full-model); cold stage 3 from the same states {:.3} s ({:.1}x); rest of the race at most {:+.3}% of the cold solve's",
            bench.track,
            bench.switches.len(),
            bench.runs,
            bench.warm_median_s,
            bench.warm_max_s,
            bench.full_model,
            bench.switches.len(),
            bench.cold_median_s,
            bench.speedup,
            bench.rest_excess_max_pct
        );
    }
    Ok(())
}
