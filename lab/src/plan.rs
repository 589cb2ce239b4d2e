//! `flightd plan`: plan a track and print the figures (or one JSON object).

use crate::evaluate::{PerceptionReport, evaluate_trajectory};
use anyhow::{Context, Result};
use model::config;
use model::perception::{Scene, UncertaintySettings};
use model::spec::{Mode, Stage};
use planner_worker::full::race::StageCost;
use planner_worker::full::{FullPlan, FullSettings, plan_full};
use planner_worker::perception::{Objectives, PerceptionWeights, race_costs, stage3_settings};
use planner_worker::poly::planner::{PolyPlan, PolySettings, plan};
use serde::Serialize;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct PlanArgs {
    #[arg(long)]
    pub track: PathBuf,
    #[arg(long)]
    pub vehicle: PathBuf,
    /// `towp` (waypoint passing) or `togt` (gate traversing).
    #[arg(long, default_value = "togt")]
    pub mode: Mode,
    /// `poly` (stages 1–2, the polynomial planner) or `full` (then stage 3, multiple
    /// shooting on the full model; falls back to stage 2, and says why in `fallback`, when
    /// it does not converge to a verified, faster solution).
    #[arg(long, default_value = "full")]
    pub stage: Stage,
    /// Write the trajectory, sampled every `--dt` seconds, as CSV.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Sample spacing of `--out` [s], 0.0001 to 1 (at most 2 million samples).
    #[arg(long, default_value_t = 0.001)]
    pub dt: f64,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// `quality` (default: iterate to convergence or 600 + 5000 iterations) or `fast`
    /// (300 + 200 iterations: bounded effort for replanning in flight).
    #[arg(long, value_enum, default_value = "quality")]
    pub profile: ProfileArg,
    /// A camera file: report the perception figures of the plan (and with --perception,
    /// plan for them).
    #[arg(long)]
    pub camera: Option<PathBuf>,
    /// Perception objectives of stage 3: none, la, fov, pum, fov-pum, la-fov, la-pum,
    /// la-fov-pum (needs --camera and --stage full).
    #[arg(long, default_value = "none")]
    pub perception: Objectives,
    /// Stage 3's wall-clock budget [s]; past it the stage-2 plan is returned with the status
    /// `time_limit` (default 8 for a time-only plan, 60 with perception objectives).
    #[arg(long)]
    pub time_limit: Option<f64>,
    /// Write the perception pictures into this folder (needs --camera).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Override w_PUM (default: planner_worker's PerceptionWeights).
    #[arg(long)]
    pub pum_weight: Option<f64>,
    /// Override w_FOV.
    #[arg(long)]
    pub fov_weight: Option<f64>,
    /// Override w_LA.
    #[arg(long)]
    pub la_weight: Option<f64>,
    /// Override w_MR, the motion regularisation that comes with any objective.
    #[arg(long)]
    pub mr_weight: Option<f64>,
    /// Stage 3's warm start faces where the path is this many seconds ahead, 0 to 10 (0:
    /// stage 2's constant yaw). Default: t_LA for perception plans, 0 for time-only ones.
    #[arg(long)]
    pub warm_start_heading: Option<f64>,
}

impl PlanArgs {
    /// The perception weights with the command line's overrides.
    pub fn weights(&self) -> PerceptionWeights {
        let mut w = PerceptionWeights::default();
        for (value, field) in [
            (self.pum_weight, &mut w.pum),
            (self.fov_weight, &mut w.fov),
            (self.la_weight, &mut w.look_ahead),
            (self.mr_weight, &mut w.motion_regularisation),
        ] {
            if let Some(v) = value {
                *field = v;
            }
        }
        w
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ProfileArg {
    Quality,
    Fast,
}

impl ProfileArg {
    pub fn settings(self) -> PolySettings {
        match self {
            ProfileArg::Quality => PolySettings::default(),
            ProfileArg::Fast => PolySettings::fast(),
        }
    }
}

/// The figures `flightd plan` reports (the JSON field names are a contract).
#[derive(Serialize, Debug, Clone)]
pub struct PlanReport {
    pub total_time_s: f64,
    pub compute_time_s: f64,
    pub length_m: f64,
    pub peak_thrust_frac: f64,
    pub peak_rate_frac: f64,
    pub status: String,
    pub stage: String,
    pub mode: String,
    pub stage1_time_s: f64,
    pub iterations: usize,
    pub escalations: usize,
    pub segment_durations_s: Vec<f64>,
    /// When stages 1–2's first attempt failed: the recovery that planned it, and what the
    /// first attempt said (absent otherwise).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recovery: Option<String>,
    /// Stage 3 only: the solver's iterations are in `iterations`; these are added.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_defect_m: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stage2_time_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nodes: Option<usize>,
    /// Stage 3's own lap, also when it was not taken.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stage3_time_s: Option<f64>,
    /// Why the result is stage 2's although stage 3 was asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fallback: Option<String>,
    /// Stage 3's body-rate margin at the nodes (wider than the default 0.03 after a retry).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rate_margin: Option<f64>,
    /// The perception objectives planned for (`none` for time only).
    pub perception: String,
    /// With --camera: the perception figures of the planned trajectory.
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    pub vision: Option<PerceptionReport>,
}

/// Plan with the given settings and summarise.
pub fn plan_and_report(
    vehicle: &model::Vehicle,
    track: &model::Track,
    m: Mode,
    settings: &PolySettings,
) -> Result<(PlanReport, PolyPlan)> {
    let result =
        plan(vehicle, track, m, settings).with_context(|| format!("planning {}", track.name))?;
    let traj = result.stage2.sample(vehicle, result.yaw, 0.01);
    let report = PlanReport {
        total_time_s: result.stage2.duration(),
        compute_time_s: result.compute_time,
        length_m: traj.length(),
        peak_thrust_frac: result.peaks.thrust_frac,
        peak_rate_frac: result.peaks.rate_frac,
        status: if result.stage2.status.converged() {
            "converged".into()
        } else {
            format!("{:?}", result.stage2.status).to_lowercase()
        },
        stage: "poly".into(),
        mode: format!("{m:?}").to_lowercase(),
        stage1_time_s: result.stage1.duration(),
        iterations: result.stage1.iterations + result.stage2.iterations,
        escalations: result.escalations,
        segment_durations_s: result.stage2.segment_durations(),
        recovery: result.recovery.as_ref().map(ToString::to_string),
        max_defect_m: None,
        stage2_time_s: None,
        nodes: None,
        stage3_time_s: None,
        fallback: None,
        rate_margin: None,
        perception: "none".into(),
        vision: None,
    };
    Ok((report, result))
}

/// What stage 3 plans for besides time.
pub struct PerceptionRequest<'a> {
    pub camera: &'a model::Camera,
    pub objectives: Objectives,
    pub weights: PerceptionWeights,
}

/// Stage 3 from a stage-2 result, summarised in the same fields (and its own).
pub fn full_and_report(
    vehicle: &model::Vehicle,
    track: &model::Track,
    m: Mode,
    poly: &PolyPlan,
    mut report: PlanReport,
    settings: &FullSettings,
    perception: Option<&PerceptionRequest<'_>>,
) -> Result<(PlanReport, FullPlan)> {
    let landmarks = track.landmarks();
    let costs = match perception.filter(|p| p.objectives.any()) {
        Some(p) => Some(
            race_costs(
                Scene {
                    camera: p.camera,
                    landmarks: &landmarks,
                    settings: UncertaintySettings::default(),
                },
                p.objectives,
                p.weights.clone(),
                vehicle,
                track,
                m,
                poly,
                settings.race.dt,
            )
            .map_err(|e| anyhow::anyhow!("perception costs of {}: {e}", track.name))?,
        ),
        None => None,
    };
    let cost_list: Vec<&dyn StageCost> = match &costs {
        Some(c) => vec![c],
        None => Vec::new(),
    };
    report.perception = perception.map_or("none".into(), |p| p.objectives.to_string());
    let full = plan_full(vehicle, track, m, poly, settings, cost_list)
        .map_err(|e| anyhow::anyhow!("stage 3 of {}: {e}", track.name))?;
    let fine = &full.verification;
    report.stage = "full".into();
    report.stage2_time_s = Some(full.stage2_time);
    report.total_time_s = full.total_time;
    report.compute_time_s += full.compute_time;
    report.iterations = full.iterations;
    report.nodes = Some(full.nodes);
    report.stage3_time_s = Some(full.stage3_time);
    report.max_defect_m = Some(fine.max_defect_m);
    report.status = full.status.as_str().into();
    if full.fallback.is_none() {
        report.length_m = full.trajectory.length();
        report.peak_thrust_frac = fine.peak_thrust_frac;
        report.peak_rate_frac = fine.peak_rate_frac;
        report.segment_durations_s = full.trajectory.segment_durations.clone();
    }
    report.fallback = full.fallback.as_ref().map(ToString::to_string);
    report.rate_margin = Some(full.rate_margin);
    Ok((report, full))
}

/// The finest `--dt` [s]: a 20 s race is then 200 000 samples.
const MIN_DT_S: f64 = 1e-4;
/// The most samples `--out` (and stage 3's output) may hold.
const MAX_SAMPLES: f64 = 2e6;

pub fn run(args: &PlanArgs) -> Result<()> {
    anyhow::ensure!(
        (MIN_DT_S..=1.0).contains(&args.dt),
        "--dt must be within [{MIN_DT_S}, 1] s, got {:?}",
        args.dt
    );
    if let Some(h) = args.warm_start_heading {
        anyhow::ensure!(
            (0.0..=10.0).contains(&h),
            "--warm-start-heading must be within [0, 10] s, got {h:?}"
        );
    }
    let vehicle = config::load_vehicle(&args.vehicle)?;
    let track = config::load_track(&args.track)?;
    let camera = args
        .camera
        .as_deref()
        .map(config::load_camera)
        .transpose()?;
    anyhow::ensure!(
        !args.perception.any() || camera.is_some(),
        "--perception {} needs a camera: give --camera FILE",
        args.perception
    );
    anyhow::ensure!(
        !args.perception.any() || args.stage == Stage::Full,
        "--perception {} is planned by stage 3: use --stage full",
        args.perception
    );
    anyhow::ensure!(
        args.plot.is_none() || camera.is_some(),
        "--plot draws the perception figures: give --camera FILE"
    );
    let (report, result) = plan_and_report(&vehicle, &track, args.mode, &args.profile.settings())?;
    // A time-only stage 3 is never longer than stage 2; a perception plan may be, within
    // a factor of two here.
    let samples = 2.0 * result.stage2.duration() / args.dt;
    anyhow::ensure!(
        samples <= MAX_SAMPLES,
        "--dt {:?} s would sample the {:.1} s trajectory {samples:.0} times (at most {MAX_SAMPLES}): use a larger --dt",
        args.dt,
        result.stage2.duration()
    );
    let (report, traj) = match args.stage {
        Stage::Poly => {
            let traj = args
                .out
                .is_some()
                .then(|| result.stage2.sample(&vehicle, result.yaw, args.dt));
            (report, traj)
        }
        Stage::Full => {
            let mut settings = stage3_settings(
                args.perception,
                &args.weights(),
                FullSettings {
                    output_dt: args.dt,
                    ..Default::default()
                },
            );
            if let Some(h) = args.warm_start_heading {
                // Checked above: 0 is stage 2's constant yaw.
                settings.warm_start_heading = (h > 0.0).then_some(h);
            }
            if let Some(t) = args.time_limit {
                anyhow::ensure!(
                    t.is_finite() && t > 0.0,
                    "--time-limit must be a positive number of seconds, got {t}"
                );
                settings.solver.time_limit = Some(t);
                settings.perception_time_limit = Some(t);
            }
            let request = camera.as_ref().map(|camera| PerceptionRequest {
                camera,
                objectives: args.perception,
                weights: args.weights(),
            });
            let (report, full) = full_and_report(
                &vehicle,
                &track,
                args.mode,
                &result,
                report,
                &settings,
                request.as_ref(),
            )?;
            (report, Some(full.trajectory))
        }
    };
    let mut report = report;
    if let Some(camera) = &camera {
        let evaluated = match &traj {
            Some(t) => t.clone(),
            None => result.stage2.sample(&vehicle, result.yaw, 0.01),
        };
        let e = evaluate_trajectory(&evaluated, &track, camera);
        report.vision = Some(PerceptionReport::of(&e));
        if let Some(dir) = &args.plot {
            crate::evaluate::write_plots(dir, &track, camera, &evaluated, &e)?;
        }
    }
    if let (Some(out), Some(traj)) = (&args.out, traj) {
        std::fs::write(out, traj.to_csv())
            .with_context(|| format!("cannot write {}", out.display()))?;
    }
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "total time        {:.3} s ({} mode, stage {}; stage 1 alone {:.3} s)",
            report.total_time_s, report.mode, report.stage, report.stage1_time_s
        );
        println!(
            "computation       {:.3} s ({} iterations, {} escalations)",
            report.compute_time_s, report.iterations, report.escalations
        );
        println!("path length       {:.2} m", report.length_m);
        println!(
            "peak rotor thrust {:.1}% of its limit",
            100.0 * report.peak_thrust_frac
        );
        println!(
            "peak body rate    {:.1}% of its limit",
            100.0 * report.peak_rate_frac
        );
        println!("status            {}", report.status);
        if let Some(r) = &report.recovery {
            println!("stages 1-2        planned by the recovery {r}");
        }
        if let Some(d) = report.max_defect_m {
            println!(
                "stage 3           {} nodes, largest node defect {d:.1e} m (stage 2: {:.3} s)",
                report.nodes.unwrap_or(0),
                report.stage2_time_s.unwrap_or(f64::NAN)
            );
        }
        if let Some(v) = &report.vision {
            println!("perception        {}", report.perception);
            crate::evaluate::print_text(v);
        }
        if let Some(f) = &report.fallback {
            println!(
                "fell back to stage 2: {f} (stage 3 reached {:.3} s)",
                report.stage3_time_s.unwrap_or(f64::NAN)
            );
        }
    }
    Ok(())
}
