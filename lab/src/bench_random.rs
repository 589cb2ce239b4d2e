//! `flightd bench plan --random N --style S`: the planner on seeded random tracks it was not
//! tuned on. Per generator and mode: how many tracks each stage planned (stage 1 alone, stage
//! 2 and which recoveries it needed, stage 3 converged and verified), every failure and
//! fallback with its reason, the computation's median and maximum, and stage 3's lap
//! against its stage-2 warm start.

use model::track::Mode;
use model::track_gen::TrackStyle;
use planner_worker::full::{FullSettings, plan_full};
use planner_worker::poly::planner::{PolySettings, plan};
use serde::Serialize;
use std::time::Instant;

/// One generator and mode over `tracks` seeds (the JSON field names are a contract).
#[derive(Serialize, Debug)]
pub struct RandomRow {
    pub style: String,
    pub mode: String,
    pub vehicle: String,
    pub tracks: usize,
    /// Stage 1 alone (one piece per segment, no escalation) within the limits at 1 ms.
    pub stage1_feasible: usize,
    /// Stage 2 planned (the plan `flightd plan` returns), of which `stage2_recovered` after
    /// the first attempt failed; `recoveries` names what worked, per track.
    pub stage2_planned: usize,
    pub stage2_recovered: usize,
    pub recoveries: Vec<String>,
    /// Tracks stage 2 failed on, with the error; those on which stage 1 or the fast profile
    /// alone found a plan are also in `stage2_missed` (the target: none).
    pub stage2_failures: Vec<String>,
    pub stage2_missed: usize,
    /// Stage 3 (with `--stage full`): converged, verified and taken.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stage3_converged: Option<usize>,
    /// Why stage 2's plan was returned instead, per track.
    pub stage3_fallbacks: Vec<String>,
    /// Stage 3's lap over its warm start's, where stage 3 was taken: median and largest;
    /// and how many flown plans were longer than stage 2's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stage3_lap_ratio_median: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stage3_lap_ratio_max: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stage3_longer_than_stage2: Option<usize>,
    /// Stage 3 alone [s].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stage3_compute_median_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stage3_compute_max_s: Option<f64>,
    /// The whole plan (stages 1-2, or 1-3 with `--stage full`) [s].
    pub compute_min_s: f64,
    pub compute_median_s: f64,
    pub compute_p90_s: f64,
    pub compute_max_s: f64,
    /// Stage 1 alone, measured on every track in the same run: the baseline [s].
    pub stage1_compute_median_s: f64,
    /// Earlier names of `stage2_planned` (or `stage3_converged` with `--stage full`) and of
    /// the failures, kept for scripts.
    pub converged: usize,
    pub failures: Vec<String>,
}

/// Stage 1 alone, checked at 1 ms like stage 2, without escalations or recoveries.
fn stage1_only() -> PolySettings {
    PolySettings {
        pieces_stage2: 1,
        escalations: 0,
        recover: false,
        ..PolySettings::default()
    }
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn sorted(mut v: Vec<f64>) -> Vec<f64> {
    v.sort_by(|a, b| a.total_cmp(b));
    v
}

/// Plan the tracks of these seeds of one style in one mode.
pub fn run_case(
    vehicle: &model::Vehicle,
    vehicle_name: &str,
    style: TrackStyle,
    mode: Mode,
    seeds: std::ops::Range<u64>,
    stage3_settings: Option<&FullSettings>,
) -> RandomRow {
    let three = stage3_settings.is_some();
    let n = seeds.clone().count();
    let mut row = RandomRow {
        style: style.as_str().into(),
        mode: format!("{mode:?}").to_lowercase(),
        vehicle: vehicle_name.into(),
        tracks: n,
        stage1_feasible: 0,
        stage2_planned: 0,
        stage2_recovered: 0,
        recoveries: Vec::new(),
        stage2_failures: Vec::new(),
        stage2_missed: 0,
        stage3_converged: three.then_some(0),
        stage3_fallbacks: Vec::new(),
        stage3_lap_ratio_median: None,
        stage3_lap_ratio_max: None,
        stage3_longer_than_stage2: three.then_some(0),
        stage3_compute_median_s: None,
        stage3_compute_max_s: None,
        compute_min_s: 0.0,
        compute_median_s: 0.0,
        compute_p90_s: 0.0,
        compute_max_s: 0.0,
        stage1_compute_median_s: 0.0,
        converged: 0,
        failures: Vec::new(),
    };
    let (mut times, mut stage1_times, mut stage3_times, mut ratios) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for seed in seeds {
        let track = style.track(seed);
        let name = format!(
            "seed {seed} ({} gates{})",
            track.gates.len(),
            if track.laps > 1 { ", 2 laps" } else { "" }
        );
        let t1 = Instant::now();
        let stage1 = plan(vehicle, &track, mode, &stage1_only());
        stage1_times.push(t1.elapsed().as_secs_f64());
        row.stage1_feasible += usize::from(stage1.is_ok());
        let t0 = Instant::now();
        let poly = match plan(vehicle, &track, mode, &PolySettings::default()) {
            Ok(p) => p,
            Err(e) => {
                times.push(t0.elapsed().as_secs_f64());
                let fast = plan(
                    vehicle,
                    &track,
                    mode,
                    &PolySettings {
                        recover: false,
                        ..PolySettings::fast()
                    },
                );
                let missed = stage1.is_ok() || fast.is_ok();
                row.stage2_missed += usize::from(missed);
                row.stage2_failures.push(format!(
                    "{name}: {e}{}",
                    if missed {
                        " (MISSED: stage 1 or the fast profile alone plans it)"
                    } else {
                        ""
                    }
                ));
                continue;
            }
        };
        row.stage2_planned += 1;
        if let Some(r) = &poly.recovery {
            row.stage2_recovered += 1;
            row.recoveries.push(format!("{name}: {r}"));
        }
        if let Some(settings) = stage3_settings {
            let t = Instant::now();
            let full = plan_full(vehicle, &track, mode, &poly, settings, Vec::new());
            stage3_times.push(t.elapsed().as_secs_f64());
            stage3(full, &name, &mut row, &mut ratios);
        }
        times.push(t0.elapsed().as_secs_f64());
    }
    let times = sorted(times);
    row.compute_min_s = quantile(&times, 0.0);
    row.compute_median_s = quantile(&times, 0.5);
    row.compute_p90_s = quantile(&times, 0.9);
    row.compute_max_s = quantile(&times, 1.0);
    row.stage1_compute_median_s = quantile(&sorted(stage1_times), 0.5);
    if three {
        let s3 = sorted(stage3_times);
        row.stage3_compute_median_s = Some(quantile(&s3, 0.5));
        row.stage3_compute_max_s = Some(quantile(&s3, 1.0));
        let ratios = sorted(ratios);
        row.stage3_lap_ratio_median = Some(quantile(&ratios, 0.5));
        row.stage3_lap_ratio_max = Some(quantile(&ratios, 1.0));
    }
    row.converged = row.stage3_converged.unwrap_or(row.stage2_planned);
    row.failures = row
        .stage2_failures
        .iter()
        .chain(&row.stage3_fallbacks)
        .cloned()
        .collect();
    row
}

/// Count stage 3's outcome on one track.
fn stage3(
    full: Result<planner_worker::full::FullPlan, String>,
    name: &str,
    row: &mut RandomRow,
    ratios: &mut Vec<f64>,
) {
    match full {
        Err(e) => row.stage3_fallbacks.push(format!("{name}: {e}")),
        Ok(full) => {
            if full.fallback.is_none() {
                ratios.push(full.total_time / full.stage2_time);
            }
            if full.total_time > full.stage2_time + 1e-9
                && let Some(n) = &mut row.stage3_longer_than_stage2
            {
                *n += 1;
            }
            match &full.fallback {
                None => {
                    if let Some(n) = &mut row.stage3_converged {
                        *n += 1;
                    }
                }
                Some(why) => row.stage3_fallbacks.push(format!(
                    "{name}: {why} ({} iterations, {:.1} s)",
                    full.iterations, full.compute_time
                )),
            }
        }
    }
}

/// Print one row as text.
pub fn print_row(row: &RandomRow, style: TrackStyle) {
    println!(
        "{} tracks ({}), {} vehicle, {}: {} tracks",
        row.style,
        style.describe(),
        row.vehicle,
        row.mode.to_uppercase(),
        row.tracks
    );
    println!(
        "  stage 1 alone within the limits: {} of {}",
        row.stage1_feasible, row.tracks
    );
    println!(
        "  stage 2 planned: {} of {} ({} after a recovery); missed where stage 1 or the fast profile plans: {}",
        row.stage2_planned, row.tracks, row.stage2_recovered, row.stage2_missed
    );
    for r in &row.recoveries {
        println!("    recovered {r}");
    }
    for f in &row.stage2_failures {
        println!("    failed {f}");
    }
    if let Some(c) = row.stage3_converged {
        println!(
            "  stage 3 converged and verified: {c} of {}; longer than stage 2: {}; lap / stage 2's lap: median {:.4}, largest {:.4}",
            row.tracks,
            row.stage3_longer_than_stage2.unwrap_or(0),
            row.stage3_lap_ratio_median.unwrap_or(f64::NAN),
            row.stage3_lap_ratio_max.unwrap_or(f64::NAN)
        );
        println!(
            "  stage 3 alone: median {:.2} s, max {:.2} s",
            row.stage3_compute_median_s.unwrap_or(f64::NAN),
            row.stage3_compute_max_s.unwrap_or(f64::NAN)
        );
        for f in &row.stage3_fallbacks {
            println!("    stage 2 flown on {f}");
        }
    }
    println!(
        "  computation, whole plan: min {:.3} s, median {:.3} s, p90 {:.3} s, max {:.3} s (stage 1 alone, same run: median {:.3} s)",
        row.compute_min_s,
        row.compute_median_s,
        row.compute_p90_s,
        row.compute_max_s,
        row.stage1_compute_median_s
    );
}
