//! `flightd bench plan`: the planner's figures on the reference tracks, medians over runs,
//! against stage 1 alone measured in the same run.

use crate::plan::plan_and_report;
use anyhow::Result;
use model::config;
use model::spec::Mode;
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
    /// `poly` (stages 1-2, baseline stage 1 alone) or `full` (stages 1-3, baseline stages
    /// 1-2 of the same run).
    #[arg(long, default_value = "poly")]
    pub stage: model::spec::Stage,
    /// Stage 3's growth with the problem: split_s (RPG, TOGT) flown 1, 2, 4 and 8 laps;
    /// computation, nodes and iterations per lap count (medians of `--runs`).
    #[arg(long)]
    pub scaling: bool,
}

/// Stage 3 from a fresh stage-2 plan with the default settings; `None` when stages 1-2
/// already fail.
fn stage3(
    v: &model::Vehicle,
    track: &model::Track,
    mode: model::track::Mode,
) -> Result<
    Option<(
        planner_worker::poly::planner::PolyPlan,
        planner_worker::full::FullPlan,
    )>,
> {
    let Ok(poly) = planner_worker::poly::planner::plan(v, track, mode, &PolySettings::default())
    else {
        return Ok(None);
    };
    let full =
        planner_worker::full::plan_full(v, track, mode, &poly, &Default::default(), Vec::new())
            .map_err(|e| anyhow::anyhow!("stage 3 of {}: {e}", track.name))?;
    Ok(Some((poly, full)))
}

fn scaling(runs: usize, json: bool) -> Result<()> {
    let v = config::load_vehicle(Path::new("configs/vehicles/rpg.toml"))?;
    let base = config::load_track(Path::new("configs/tracks/split_s.toml"))?;
    let mut rows = Vec::new();
    for laps in [1usize, 2, 4, 8] {
        let track = model::Track {
            laps,
            ..base.clone()
        };
        let (mut times, mut last) = (Vec::new(), None);
        for _ in 0..runs {
            if let Some((_, full)) = stage3(&v, &track, model::track::Mode::Togt)? {
                times.push(full.compute_time);
                last = Some(full);
            }
        }
        let Some(full) = last else {
            anyhow::bail!("stages 1-2 fail on {laps} laps of split_s");
        };
        let t = median(times);
        rows.push(serde_json::json!({
            "laps": laps,
            "nodes": full.nodes,
            "iterations": full.iterations,
            "stage3_compute_median_s": t,
            "ms_per_node": 1e3 * t / full.nodes as f64,
            "ms_per_node_iteration": 1e3 * t / (full.nodes * full.iterations.max(1)) as f64,
            "total_time_s": full.total_time,
            "status": full.status.as_str(),
            "fallback": full.fallback.as_ref().map(ToString::to_string),
        }));
    }
    if json {
        println!("{}", serde_json::Value::Array(rows));
    } else {
        println!("stage 3 on split_s (RPG, TOGT), median of {runs} runs");
        println!(
            "laps  nodes  iterations  compute [s]  ms/node  us/(node*iteration)  lap time [s]"
        );
        for r in &rows {
            println!(
                "{:>4} {:>6} {:>11} {:>12.2} {:>8.2} {:>20.1} {:>13.3}",
                r["laps"],
                r["nodes"],
                r["iterations"],
                r["stage3_compute_median_s"].as_f64().unwrap_or(f64::NAN),
                r["ms_per_node"].as_f64().unwrap_or(f64::NAN),
                1e3 * r["ms_per_node_iteration"].as_f64().unwrap_or(f64::NAN),
                r["total_time_s"].as_f64().unwrap_or(f64::NAN),
            );
        }
    }
    Ok(())
}

fn random_tracks(n: usize, json: bool, three: bool) -> Result<()> {
    let v = config::load_vehicle(Path::new("configs/vehicles/rpg.toml"))?;
    let settings = PolySettings::default();
    let (mut ok, mut times, mut failures) = (0usize, Vec::new(), Vec::new());
    let (mut slower, mut retried) = (0usize, 0usize);
    let first_margin = planner_worker::full::race::RaceSettings::default().rate_margin;
    for seed in 0..n as u64 {
        let gates = 5 + (seed as usize % 16);
        let track = model::track_gen::random_track(seed, gates);
        let t0 = std::time::Instant::now();
        if three {
            // Stage 3 converged (and was verified and taken), and never longer than stage 2.
            match stage3(&v, &track, model::track::Mode::Togt)? {
                None => failures.push(format!("seed {seed} ({gates} gates): stages 1-2 failed")),
                Some((_, full)) => {
                    if full.total_time > full.stage2_time + 1e-9 {
                        slower += 1;
                    }
                    // The checked solve kept a wider rate margin: the rate retry ran.
                    if full.rate_margin > first_margin + 1e-12 {
                        retried += 1;
                    }
                    match full.fallback {
                        None => ok += 1,
                        Some(why) => failures.push(format!("seed {seed} ({gates} gates): {why}")),
                    }
                }
            }
        } else {
            match planner_worker::poly::planner::plan(
                &v,
                &track,
                model::track::Mode::Togt,
                &settings,
            ) {
                Ok(_) => ok += 1,
                Err(e) => failures.push(format!("seed {seed} ({gates} gates): {e}")),
            }
        }
        times.push(t0.elapsed().as_secs_f64());
    }
    if three && !json {
        println!("stage 3: {slower} of {n} results longer than their stage-2 warm start");
        println!(
            "stage 3: {retried} of {n} solved again with a wider rate margin (the rate retry)"
        );
    }
    times.sort_by(|a, b| a.total_cmp(b));
    let pick = |q: f64| times[((times.len() - 1) as f64 * q).round() as usize];
    if json {
        println!(
            "{}",
            serde_json::json!({ "tracks": n, "converged": ok, "compute_min_s": pick(0.0), "compute_median_s": pick(0.5), "compute_max_s": pick(1.0), "failures": failures, "stage3_longer_than_stage2": three.then_some(slower), "rate_retries": three.then_some(retried) })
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
    profile: String,
    total_time_s: f64,
    compute_time_median_s: f64,
    stage1_compute_median_s: f64,
    ratio_to_stage1: f64,
    peak_thrust_frac: f64,
    peak_rate_frac: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    stage3: Option<Stage3Row>,
}

/// What stage 3 did in the last run of a case.
#[derive(Serialize)]
struct Stage3Row {
    status: String,
    iterations: usize,
    nodes: usize,
    max_defect_m: f64,
    stage2_time_s: f64,
    fallback: Option<String>,
}

pub(crate) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

pub fn run(args: &BenchPlanArgs) -> Result<()> {
    anyhow::ensure!(args.runs >= 1, "--runs must be at least 1");
    if let Some(n) = args.random {
        anyhow::ensure!(n >= 1, "--random must be at least 1");
        return random_tracks(n, args.json, args.stage == model::spec::Stage::Full);
    }
    if args.scaling {
        return scaling(args.runs, args.json);
    }
    let root = Path::new("configs");
    use crate::plan::ProfileArg::{Fast, Quality};
    let cases = [
        ("multishape_7g", "cpc", Mode::Togt, Quality),
        ("cpc_19wp", "cpc", Mode::Towp, Quality),
        ("uzh_19g", "cpc", Mode::Togt, Quality),
        ("split_s", "rpg", Mode::Towp, Quality),
        ("split_s", "rpg", Mode::Togt, Quality),
        ("split_s_seed", "rpg", Mode::Towp, Quality),
        ("split_s_seed", "rpg", Mode::Togt, Quality),
        ("multishape_7g", "cpc", Mode::Togt, Fast),
    ];
    let mut rows = Vec::new();
    for (track, vehicle, mode, profile) in cases {
        let v = config::load_vehicle(&root.join(format!("vehicles/{vehicle}.toml")))?;
        let t = config::load_track(&root.join(format!("tracks/{track}.toml")))?;
        let full = profile.settings();
        let stage1 = PolySettings {
            pieces_stage2: 1,
            escalations: 0,
            check_tolerance: f64::INFINITY,
            ..PolySettings::default()
        };
        let (mut times, mut base) = (Vec::new(), Vec::new());
        let mut last = None;
        let three = args.stage == model::spec::Stage::Full;
        if three && profile == Fast {
            continue;
        }
        for _ in 0..args.runs {
            if three {
                // Baseline: stages 1-2 of this very run; then stage 3 from them.
                let (r2, poly) = plan_and_report(&v, &t, mode, &full)?;
                base.push(r2.compute_time_s);
                let (r, _) = crate::plan::full_and_report(
                    &v,
                    &t,
                    mode,
                    &poly,
                    r2,
                    &Default::default(),
                    None,
                )?;
                times.push(r.compute_time_s);
                last = Some(r);
            } else {
                base.push(plan_and_report(&v, &t, mode, &stage1)?.0.compute_time_s);
                let (r, _) = plan_and_report(&v, &t, mode, &full)?;
                times.push(r.compute_time_s);
                last = Some(r);
            }
        }
        let Some(r) = last else { continue };
        let (m, b) = (median(times), median(base));
        rows.push(Row {
            track: track.into(),
            vehicle: vehicle.into(),
            mode: format!("{mode:?}").to_lowercase(),
            profile: format!("{profile:?}").to_lowercase(),
            total_time_s: r.total_time_s,
            compute_time_median_s: m,
            stage1_compute_median_s: b,
            ratio_to_stage1: m / b,
            peak_thrust_frac: r.peak_thrust_frac,
            peak_rate_frac: r.peak_rate_frac,
            stage3: three.then(|| Stage3Row {
                status: r.status.clone(),
                iterations: r.iterations,
                nodes: r.nodes.unwrap_or(0),
                max_defect_m: r.max_defect_m.unwrap_or(f64::NAN),
                stage2_time_s: r.stage2_time_s.unwrap_or(f64::NAN),
                fallback: r.fallback.clone(),
            }),
        });
    }
    if args.json {
        println!("{}", serde_json::to_string(&rows)?);
    } else {
        let (what, baseline) = if args.stage == model::spec::Stage::Full {
            ("stages 1-3", "stages 1-2")
        } else {
            ("stages 1-2", "stage 1")
        };
        println!(
            "{what}, median of {} runs (baseline: {baseline} alone, same runs)",
            args.runs
        );
        println!(
            "{:<14} {:<4} {:<5} {:<8} {:>9} {:>11} {:>14} {:>7} {:>7} {:>7}{}",
            "track",
            "veh",
            "mode",
            "profile",
            "time [s]",
            "compute [s]",
            format!("{baseline} [s]"),
            "ratio",
            "thrust",
            "rate",
            if args.stage == model::spec::Stage::Full {
                "  stage 2 [s]  status       iter  nodes"
            } else {
                ""
            }
        );
        for r in &rows {
            let stage3 = r.stage3.as_ref().map_or(String::new(), |s| {
                format!(
                    "  {:>11.3}  {:<11} {:>5} {:>6}",
                    s.stage2_time_s, s.status, s.iterations, s.nodes
                )
            });
            println!(
                "{:<14} {:<4} {:<5} {:<8} {:>9.3} {:>11.3} {:>14.3} {:>7.2} {:>6.1}% {:>6.1}%{stage3}",
                r.track,
                r.vehicle,
                r.mode,
                r.profile,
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
