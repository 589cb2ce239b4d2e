//! `flightd bench perception`: the seed's Table III on split_s (or `--track`) with the RPG
//! vehicle and camera: time-only and each of the seven perception combinations, in TOWP and
//! TOGT, with the perception figures added: lap time, computation and their ratios to the
//! time-only plan of the same mode in the same run are medians over the runs; the rest
//! (length, uncertainties, gates, iterations, status) is deterministic and taken from the
//! last run.

use crate::bench::median;
use crate::plan::{PerceptionRequest, full_and_report, plan_and_report};
use anyhow::Result;
use model::config;
use model::spec::Mode;
use planner_worker::full::FullSettings;
use planner_worker::perception::{Objectives, PerceptionWeights, stage3_settings};
use serde::Serialize;
use std::path::Path;

#[derive(clap::Args, Debug)]
pub struct BenchPerceptionArgs {
    /// Runs per row (the median is reported).
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    /// Print one JSON array instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Only these modes (default both).
    #[arg(long)]
    pub mode: Option<Mode>,
    /// The track (RPG vehicle and camera): the flights' split_s, or the seed's own
    /// `configs/tracks/split_s_seed.toml`, whose figures compare with the seed's directly.
    #[arg(long, default_value = "configs/tracks/split_s.toml")]
    pub track: std::path::PathBuf,
}

#[derive(Serialize, Debug, Clone)]
struct Row {
    mode: String,
    perception: String,
    total_time_s: f64,
    compute_time_s: f64,
    length_m: f64,
    mean_uncertainty_m: f64,
    mean_pnp_uncertainty_m: f64,
    median_visible_gates: f64,
    iterations: usize,
    status: String,
    fallback: Option<String>,
    /// Against the time-only plan of the same mode and run (medians of the ratios).
    time_ratio: f64,
    compute_ratio: f64,
}

pub fn run(args: &BenchPerceptionArgs) -> Result<()> {
    anyhow::ensure!(args.runs >= 1, "--runs must be at least 1");
    let vehicle = config::load_vehicle(Path::new("configs/vehicles/rpg.toml"))?;
    let track = config::load_track(&args.track)?;
    let camera = config::load_camera(Path::new("configs/cameras/rpg.toml"))?;
    let modes = match args.mode {
        Some(m) => vec![m],
        None => vec![Mode::Towp, Mode::Togt],
    };
    let mut rows = Vec::new();
    for m in modes {
        // runs × objectives: (report, ratio of time, ratio of computation)
        let mut per: Vec<Vec<(crate::plan::PlanReport, f64, f64)>> = vec![Vec::new(); 8];
        for run in 0..args.runs {
            let (base_report, poly) = plan_and_report(&vehicle, &track, m, &Default::default())?;
            let mut baseline = (f64::NAN, f64::NAN);
            for (i, objectives) in Objectives::all().into_iter().enumerate() {
                let request = PerceptionRequest {
                    camera: &camera,
                    objectives,
                    weights: PerceptionWeights::default(),
                };
                let (mut report, full) = full_and_report(
                    &vehicle,
                    &track,
                    m,
                    &poly,
                    base_report.clone(),
                    &stage3_settings(objectives, &request.weights, FullSettings::default()),
                    Some(&request),
                )?;
                let e = crate::evaluate::evaluate_trajectory(&full.trajectory, &track, &camera);
                report.vision = Some(crate::evaluate::PerceptionReport::of(&e));
                if i == 0 {
                    baseline = (report.total_time_s, report.compute_time_s);
                }
                eprintln!(
                    "run {}/{} {:?} {objectives}: {:.3} s in {:.1} s",
                    run + 1,
                    args.runs,
                    m,
                    report.total_time_s,
                    report.compute_time_s
                );
                let ratios = (
                    report.total_time_s / baseline.0,
                    report.compute_time_s / baseline.1,
                );
                per[i].push((report, ratios.0, ratios.1));
            }
        }
        for (i, runs) in per.into_iter().enumerate() {
            let last = runs.last().map(|r| r.0.clone()).expect("at least one run");
            let v = last.vision.clone().expect("evaluated");
            rows.push(Row {
                mode: format!("{m:?}").to_lowercase(),
                perception: Objectives::all()[i].to_string(),
                total_time_s: median(runs.iter().map(|r| r.0.total_time_s).collect()),
                compute_time_s: median(runs.iter().map(|r| r.0.compute_time_s).collect()),
                length_m: last.length_m,
                mean_uncertainty_m: v.mean_uncertainty_m,
                mean_pnp_uncertainty_m: v.mean_pnp_uncertainty_m,
                median_visible_gates: v.median_visible_gates,
                iterations: last.iterations,
                status: last.status.clone(),
                fallback: last.fallback.clone(),
                time_ratio: median(runs.iter().map(|r| r.1).collect()),
                compute_ratio: median(runs.iter().map(|r| r.2).collect()),
            });
        }
    }
    if args.json {
        println!("{}", serde_json::to_string(&rows)?);
        return Ok(());
    }
    println!(
        "{}, RPG vehicle and camera: medians of {} runs; ratios against time-only in the same run",
        track.name, args.runs
    );
    println!(
        "{:<5} {:<11} {:>9} {:>8} {:>9} {:>9} {:>8} {:>7} {:>6} {:>7} {:>5}  status",
        "mode",
        "perception",
        "time [s]",
        "comp [s]",
        "length[m]",
        "unc. [m]",
        "PnP [m]",
        "gates",
        "time×",
        "comp×",
        "iter"
    );
    for r in &rows {
        println!(
            "{:<5} {:<11} {:>9.3} {:>8.1} {:>9.1} {:>9.3} {:>8.3} {:>7} {:>6.3} {:>7.2} {:>5}  {}{}",
            r.mode,
            r.perception,
            r.total_time_s,
            r.compute_time_s,
            r.length_m,
            r.mean_uncertainty_m,
            r.mean_pnp_uncertainty_m,
            r.median_visible_gates,
            r.time_ratio,
            r.compute_ratio,
            r.iterations,
            r.status,
            r.fallback
                .as_ref()
                .map_or(String::new(), |f| format!(" (fell back: {f})"))
        );
    }
    Ok(())
}
