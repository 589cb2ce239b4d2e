//! `flightd bench plan`: the planner's figures on the reference tracks, medians over runs,
//! against stage 1 alone measured in the same run.

use crate::plan::{ModeArg, plan_and_report};
use anyhow::Result;
use model::config;
use planner_worker::poly::planner::PolySettings;
use serde::Serialize;
use std::path::Path;

#[derive(clap::Args, Debug)]
pub struct BenchPlanArgs {
    /// Runs per case (the median is reported).
    #[arg(long, default_value_t = 5)]
    pub runs: usize,
    /// Print one JSON array instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Instead of the reference tracks, plan this many seeded random tracks (5–20 gates of
    /// random shape, size and orientation) with the RPG vehicle in TOGT mode.
    #[arg(long)]
    pub random: Option<usize>,
}

fn random_tracks(n: usize, json: bool) -> Result<()> {
    let v = config::load_vehicle(Path::new("configs/vehicles/rpg.toml"))?;
    let settings = PolySettings::default();
    let (mut ok, mut times, mut failures) = (0usize, Vec::new(), Vec::new());
    for seed in 0..n as u64 {
        let gates = 5 + (seed as usize % 16);
        let track = model::track_gen::random_track(seed, gates);
        let t0 = std::time::Instant::now();
        match planner_worker::poly::planner::plan(&v, &track, model::track::Mode::Togt, &settings) {
            Ok(_) => ok += 1,
            Err(e) => failures.push(format!("seed {seed} ({gates} gates): {e}")),
        }
        times.push(t0.elapsed().as_secs_f64());
    }
    times.sort_by(|a, b| a.total_cmp(b));
    let pick = |q: f64| times[((times.len() - 1) as f64 * q).round() as usize];
    if json {
        println!(
            "{}",
            serde_json::json!({ "tracks": n, "converged": ok, "compute_min_s": pick(0.0), "compute_median_s": pick(0.5), "compute_max_s": pick(1.0), "failures": failures })
        );
    } else {
        println!("random tracks (RPG, TOGT, 5-20 gates): {ok} of {n} planned within the limits");
        println!(
            "computation: min {:.3} s, median {:.3} s, p90 {:.3} s, max {:.3} s",
            pick(0.0),
            pick(0.5),
            pick(0.9),
            pick(1.0)
        );
        for f in &failures {
            println!("  {f}");
        }
    }
    Ok(())
}

#[derive(Serialize)]
struct Row {
    track: String,
    vehicle: String,
    mode: String,
    total_time_s: f64,
    compute_time_median_s: f64,
    stage1_compute_median_s: f64,
    ratio_to_stage1: f64,
    peak_thrust_frac: f64,
    peak_rate_frac: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

pub fn run(args: &BenchPlanArgs) -> Result<()> {
    anyhow::ensure!(args.runs >= 1, "--runs must be at least 1");
    if let Some(n) = args.random {
        anyhow::ensure!(n >= 1, "--random must be at least 1");
        return random_tracks(n, args.json);
    }
    let root = Path::new("configs");
    let cases = [
        ("multishape_7g", "cpc", ModeArg::Togt),
        ("cpc_19wp", "cpc", ModeArg::Towp),
        ("uzh_19g", "cpc", ModeArg::Togt),
        ("split_s", "rpg", ModeArg::Towp),
        ("split_s", "rpg", ModeArg::Togt),
    ];
    let mut rows = Vec::new();
    for (track, vehicle, mode) in cases {
        let v = config::load_vehicle(&root.join(format!("vehicles/{vehicle}.toml")))?;
        let t = config::load_track(&root.join(format!("tracks/{track}.toml")))?;
        let full = PolySettings::default();
        let stage1 = PolySettings {
            pieces_stage2: 1,
            escalations: 0,
            check_tolerance: f64::INFINITY,
            ..PolySettings::default()
        };
        let (mut times, mut base) = (Vec::new(), Vec::new());
        let mut last = None;
        for _ in 0..args.runs {
            base.push(plan_and_report(&v, &t, mode, &stage1)?.0.compute_time_s);
            let (r, _) = plan_and_report(&v, &t, mode, &full)?;
            times.push(r.compute_time_s);
            last = Some(r);
        }
        let Some(r) = last else { continue };
        let (m, b) = (median(times), median(base));
        rows.push(Row {
            track: track.into(),
            vehicle: vehicle.into(),
            mode: format!("{mode:?}").to_lowercase(),
            total_time_s: r.total_time_s,
            compute_time_median_s: m,
            stage1_compute_median_s: b,
            ratio_to_stage1: m / b,
            peak_thrust_frac: r.peak_thrust_frac,
            peak_rate_frac: r.peak_rate_frac,
        });
    }
    if args.json {
        println!("{}", serde_json::to_string(&rows)?);
    } else {
        println!(
            "stages 1-2, median of {} runs (baseline: stage 1 alone, same run)",
            args.runs
        );
        println!(
            "{:<14} {:<4} {:<5} {:>9} {:>11} {:>13} {:>7} {:>7} {:>7}",
            "track",
            "veh",
            "mode",
            "time [s]",
            "compute [s]",
            "stage 1 [s]",
            "ratio",
            "thrust",
            "rate"
        );
        for r in &rows {
            println!(
                "{:<14} {:<4} {:<5} {:>9.3} {:>11.3} {:>13.3} {:>7.2} {:>6.1}% {:>6.1}%",
                r.track,
                r.vehicle,
                r.mode,
                r.total_time_s,
                r.compute_time_median_s,
                r.stage1_compute_median_s,
                r.ratio_to_stage1,
                100.0 * r.peak_thrust_frac,
                100.0 * r.peak_rate_frac
            );
        }
    }
    Ok(())
}
