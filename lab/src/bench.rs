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
    /// Instead of the reference tracks, plan this many seeded random tracks (seeds 0 to
    /// N-1) of each `--style`, in each `--mode`, with `--vehicle`.
    #[arg(long)]
    pub random: Option<usize>,
    /// With --random: the track generators, comma-separated: `classic` (5-20 polygon gates,
    /// gentle turns; the tracks stage 3 was tuned on) and `mixed` (polygons, tunnels and
    /// balls, 6-15 gates, turns up to 180°, 3-20 m apart, heights 0.5-6 m, some 2 laps).
    #[arg(long, value_delimiter = ',', default_value = "classic")]
    pub style: Vec<model::track_gen::TrackStyle>,
    /// With --random: the first seed (the tracks are seeds S to S+N-1), to plan one track
    /// of a run again (`RUST_LOG=planner_worker=debug` narrates each attempt).
    #[arg(long, default_value_t = 0)]
    pub first_seed: u64,
    /// With --random and --stage full: stage 3's wall-clock budget per plan [s] (default 8,
    /// the planner's own; a flight's is 30, `[flightd.planner] stage3_time_limit_s`).
    #[arg(long)]
    pub time_limit: Option<f64>,
    /// With --random: the modes, comma-separated (`togt`, `towp`).
    #[arg(long, value_delimiter = ',', default_value = "togt")]
    pub mode: Vec<Mode>,
    /// With --random: the vehicle file.
    #[arg(long, default_value = "configs/vehicles/cpc.toml")]
    pub vehicle: std::path::PathBuf,
    /// `poly` (stages 1-2, baseline stage 1 alone) or `full` (stages 1-3, baseline stages
    /// 1-2 of the same run).
    #[arg(long, default_value = "poly")]
    pub stage: model::spec::Stage,
    /// Stage 3's growth with the problem: split_s (RPG, TOGT) flown 1, 2, 4 and 8 laps;
    /// computation, nodes and iterations per lap count (medians of `--runs`).
    #[arg(long)]
    pub scaling: bool,
    /// With `--stage full`: also solve each case's stage-3 problem (the same nodes, rows and
    /// warm start) with a peer solver, `--runs` times: `ipopt` (CasADi + IPOPT with MUMPS,
    /// `lab/peer/ipopt_stage3.py`; needs PyPI `casadi`).
    #[arg(long)]
    pub peer: Option<crate::bench_peer::Peer>,
    /// Only these reference tracks, comma-separated (e.g. `cpc_19wp,multishape_7g`).
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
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

/// `--random N`: one row per generator and mode; JSON: one object per row and line.
fn random_tracks(args: &BenchPlanArgs, n: usize) -> Result<()> {
    let v = config::load_vehicle(&args.vehicle)?;
    let vehicle_name = args
        .vehicle
        .file_stem()
        .map_or_else(|| "vehicle".into(), |s| s.to_string_lossy().into_owned());
    let three = args.stage == model::spec::Stage::Full;
    let mut full = planner_worker::full::FullSettings::default();
    if let Some(t) = args.time_limit {
        anyhow::ensure!(
            t.is_finite() && t > 0.0,
            "--time-limit must be a positive number of seconds, got {t}"
        );
        full.solver.time_limit = Some(t);
    }
    for &style in &args.style {
        for &mode in &args.mode {
            let row = crate::bench_random::run_case(
                &v,
                &vehicle_name,
                style,
                mode,
                args.first_seed..args.first_seed + n as u64,
                three.then_some(&full),
            );
            if args.json {
                println!("{}", serde_json::to_string(&row)?);
            } else {
                crate::bench_random::print_row(&row, style);
            }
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
    #[serde(skip_serializing_if = "Option::is_none")]
    peer: Option<crate::bench_peer::PeerRow>,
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

/// The median of the finite values (NaN when there are none): a failed flight has none.
pub(crate) fn finite_median(v: Vec<f64>) -> f64 {
    median(v.into_iter().filter(|x| x.is_finite()).collect())
}

/// The median (the upper one of an even count); NaN of nothing.
pub(crate) fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

pub fn run(args: &BenchPlanArgs) -> Result<()> {
    anyhow::ensure!(args.runs >= 1, "--runs must be at least 1");
    if let Some(n) = args.random {
        anyhow::ensure!(n >= 1, "--random must be at least 1");
        return random_tracks(args, n);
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
    anyhow::ensure!(
        args.peer.is_none() || args.stage == model::spec::Stage::Full,
        "--peer compares stage 3: it needs --stage full"
    );
    for name in &args.only {
        anyhow::ensure!(
            cases.iter().any(|c| c.0 == name),
            "--only: `{name}` is not a reference track of the bench"
        );
    }
    let mut rows = Vec::new();
    for (track, vehicle, mode, profile) in cases {
        if !args.only.is_empty() && !args.only.iter().any(|o| o == track) {
            continue;
        }
        let v = config::load_vehicle(&root.join(format!("vehicles/{vehicle}.toml")))?;
        let t = config::load_track(&root.join(format!("tracks/{track}.toml")))?;
        let full = profile.settings();
        let stage1 = PolySettings {
            pieces_stage2: 1,
            escalations: 0,
            check_tolerance: f64::INFINITY,
            ..PolySettings::default()
        };
        let (mut times, mut base, mut third) = (Vec::new(), Vec::new(), Vec::new());
        let (mut last, mut last_poly) = (None, None);
        let three = args.stage == model::spec::Stage::Full;
        if three && profile == Fast {
            continue;
        }
        for _ in 0..args.runs {
            if three {
                // Baseline: stages 1-2 of this very run; then stage 3 from them.
                let (r2, poly) = plan_and_report(&v, &t, mode, &full)?;
                base.push(r2.compute_time_s);
                let (r, plan) = crate::plan::full_and_report(
                    &v,
                    &t,
                    mode,
                    &poly,
                    r2,
                    &Default::default(),
                    None,
                )?;
                times.push(r.compute_time_s);
                third.push(plan.compute_time);
                last = Some(r);
                last_poly = Some(poly);
            } else {
                base.push(plan_and_report(&v, &t, mode, &stage1)?.0.compute_time_s);
                let (r, _) = plan_and_report(&v, &t, mode, &full)?;
                times.push(r.compute_time_s);
                last = Some(r);
            }
        }
        let Some(r) = last else { continue };
        let (m, b) = (median(times), median(base));
        // The peer solves the stage-3 problem of the last run (its stage-2 plan).
        let peer = match (args.peer, &last_poly) {
            (Some(crate::bench_peer::Peer::Ipopt), Some(poly)) => {
                let problem =
                    planner_worker::full::peer_problem(&v, &t, mode, poly, &Default::default())
                        .map_err(|e| anyhow::anyhow!("the peer problem of {track}: {e}"))?;
                Some(crate::bench_peer::solve(
                    &problem,
                    args.runs,
                    (median(third), m),
                )?)
            }
            _ => None,
        };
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
            peer,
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
            let peer = r.peer.as_ref().map_or(String::new(), |p| {
                format!(
                    "  peer {}: lap {:.3} s in {:.2} s ({} it, {}), {:.1}x our stage 3, {:.1}x our stages 1-3",
                    p.solver,
                    p.lap_s,
                    p.solve_median_s,
                    p.iterations.map_or("?".into(), |i| i.to_string()),
                    p.status.as_deref().unwrap_or("?"),
                    p.ratio_to_stage3,
                    p.ratio_to_stages_1_3
                )
            });
            println!(
                "{:<14} {:<4} {:<5} {:<8} {:>9.3} {:>11.3} {:>14.3} {:>7.2} {:>6.1}% {:>6.1}%{stage3}{peer}",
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
