//! `flightd bench vision`: the paper's closed-loop question in simulation. Each perception
//! objective's plan of the track (stage 3, RPG vehicle and camera) is flown with vision in
//! the loop (`flightd fly --vision`: the controller on a visual-inertial estimate) over
//! `--runs` seeds at each level of the accelerometer's scale-factor and misalignment error
//! (what a filter cannot learn in the hover before the race: it grows and turns with the
//! thrust); a run succeeds when it passes every gate without touching a frame. The
//! time-only plan of the same run is the baseline, and each plan flown on the simulator's
//! measurement (no vision) the control.

use crate::bench::median;
use crate::fly::plan_race;
use crate::fly_vision::VisionSetup;
use crate::lab_flight::{FlyOptions, fly_plan};
use anyhow::{Context, Result};
use controller::vio::VioSettings;
use model::config;
use model::spec::{Mode, Stage};
use planner_worker::flight::{FlightPlanSettings, PlanSpec};
use planner_worker::perception::Objectives;
use serde::Serialize;
use sim::SimSettings;
use sim::imu::ImuSettings;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct BenchVisionArgs {
    /// Seeds per plan and error level.
    #[arg(long, default_value_t = 10)]
    pub runs: u64,
    /// Standard deviations of the accelerometer's scale-factor and misalignment entries,
    /// comma-separated (0.01 = 1%).
    #[arg(long, value_delimiter = ',', default_values_t = [0.0, 0.005, 0.01, 0.02])]
    pub scale: Vec<f64>,
    /// Standard deviation of the accelerometer's bias [m/s²].
    #[arg(long, default_value_t = 0.1)]
    pub bias: f64,
    /// The plans to compare, comma-separated (`none` is the time-optimal baseline).
    #[arg(long, value_delimiter = ',', default_values_t = [Objectives::NONE, "pum".parse::<Objectives>().unwrap_or_default()])]
    pub perception: Vec<Objectives>,
    #[arg(long, default_value = "configs/tracks/split_s.toml")]
    pub track: PathBuf,
    #[arg(long)]
    pub json: bool,
}

/// One plan at one error level, over the seeds (JSON field names are a contract).
#[derive(Serialize, Debug)]
struct Row {
    perception: String,
    /// False: the control, flown on the simulator's measurement.
    vision: bool,
    scale_sigma: Option<f64>,
    bias_sigma_m_s2: f64,
    runs: u64,
    successes: u64,
    /// Medians over the runs.
    mean_estimate_err_m: f64,
    max_estimate_err_m: f64,
    longest_blind_s: f64,
    fix_fraction: f64,
    fixes_rejected: f64,
    /// The flown plan, start to rest [s].
    plan_duration_s: f64,
}

pub fn run(args: &BenchVisionArgs) -> Result<()> {
    anyhow::ensure!(args.runs >= 1, "--runs must be at least 1");
    anyhow::ensure!(
        args.scale
            .iter()
            .chain([&args.bias])
            .all(|b| b.is_finite() && *b >= 0.0),
        "--scale and --bias must be non-negative"
    );
    let v = config::load_vehicle(&PathBuf::from("configs/vehicles/rpg.toml"))?;
    let camera = config::load_camera(&PathBuf::from("configs/cameras/rpg.toml"))?;
    let track = config::load_track(&args.track)?;
    let settings = FlightPlanSettings::default();
    // Flown as the shipped controller flies: the configuration's command, weights and rate.
    let controller = config::load_daemon(&PathBuf::from("configs/flightd.toml"))?.controller;
    let mut rows = Vec::new();
    for &objectives in &args.perception {
        let spec = PlanSpec {
            mode: Mode::Togt,
            stage: Stage::Full,
            objectives,
            settings: settings.clone(),
        };
        let plan = plan_race(&v, &track, &spec, Some(&camera))
            .with_context(|| format!("planning {objectives}"))?;
        let traj = plan.trajectory;
        // The control first: the same seeds on the simulator's measurement (no vision).
        let levels = std::iter::once(None).chain(args.scale.iter().map(|&s| Some(s)));
        let bias = args.bias;
        for scale in levels {
            let setup = scale.map(|scale| VisionSetup {
                camera: camera.clone(),
                imu: ImuSettings {
                    bias_sigma: bias,
                    scale_sigma: scale,
                    ..ImuSettings::default()
                },
                // The filter knows its accelerometer's class: its bias prior is the spread
                // the bias is drawn from (not below the default's 0.15).
                vio: VioSettings {
                    bias_prior: bias.max(VioSettings::default().bias_prior),
                    ..VioSettings::default()
                },
            });
            let mut books = Vec::new();
            for seed in 1..=args.runs {
                // The nominal vehicle: only the localisation differs between the plans.
                let sim = SimSettings {
                    seed,
                    motor_time_constant: 0.0,
                    ..SimSettings::default()
                };
                let options = FlyOptions {
                    vision: setup.as_ref(),
                    ..FlyOptions::configured(&controller, sim, settings.margin)
                };
                let r = fly_plan(&v, &track, &traj, &options)?.report;
                let ok = !r.crashed && r.gates_passed == r.gates_total;
                eprintln!(
                    "{objectives} scale {scale:?} seed {seed}: {}",
                    r.crash
                        .as_deref()
                        .unwrap_or(if ok { "passed" } else { "missed a gate" }),
                );
                books.push((ok, r.vision));
            }
            let m = |f: &dyn Fn(&crate::fly_vision::EstimateReport) -> f64| {
                let v: Vec<f64> = books
                    .iter()
                    .filter_map(|(_, v)| v.as_ref().map(f))
                    .collect();
                if v.is_empty() { f64::NAN } else { median(v) }
            };
            rows.push(Row {
                perception: objectives.to_string(),
                vision: scale.is_some(),
                scale_sigma: scale,
                bias_sigma_m_s2: bias,
                runs: args.runs,
                successes: books.iter().filter(|b| b.0).count() as u64,
                mean_estimate_err_m: m(&|v| v.mean_estimate_err_m),
                max_estimate_err_m: m(&|v| v.max_estimate_err_m),
                longest_blind_s: m(&|v| v.longest_blind_s),
                fix_fraction: m(&|v| v.fixes_taken as f64 / v.camera_frames.max(1) as f64),
                fixes_rejected: m(&|v| v.fixes_rejected as f64),
                plan_duration_s: traj.duration(),
            });
        }
    }
    if args.json {
        println!("{}", serde_json::to_string(&rows)?);
        return Ok(());
    }
    println!(
        "{} (RPG, TOGT, nominal vehicle), vision in the loop, accelerometer bias {} m/s²: {} seeds per row; medians",
        track.name, args.bias, args.runs
    );
    println!(
        "{:<11} {:>9} {:>8} {:>9} {:>10} {:>10} {:>9} {:>6}",
        "perception", "scale", "success", "plan [s]", "est. mean", "est. max", "blind", "fixes"
    );
    for r in &rows {
        let scale = r
            .scale_sigma
            .map_or("no vision".into(), |s| format!("{:.1}%", s * 100.0));
        let estimate = if r.vision {
            format!(
                "{:>8.3} m {:>8.3} m {:>7.2} s {:>5.0}%",
                r.mean_estimate_err_m,
                r.max_estimate_err_m,
                r.longest_blind_s,
                r.fix_fraction * 100.0
            )
        } else {
            format!("{:>10} {:>10} {:>9} {:>6}", "-", "-", "-", "-")
        };
        println!(
            "{:<11} {:>9} {:>5}/{:<2} {:>9.3} {estimate}",
            r.perception, scale, r.successes, r.runs, r.plan_duration_s
        );
    }
    Ok(())
}
