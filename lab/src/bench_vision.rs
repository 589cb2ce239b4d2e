//! `flightd bench vision`: the paper's closed-loop question on the real processes. Each
//! perception objective's plan of the configured track (stage 3, planned once here) is flown
//! by `flightd sim --lockstep --vision` — the `sim` process with its camera, gate detector
//! and accelerometer errors, the `controller` process on its visual-inertial estimate,
//! detections over iceoryx2, MAVLink over UDP — over `--runs` seeds at each level of the
//! accelerometer's scale-factor and misalignment error; a run succeeds when it passes every
//! gate without touching a frame and lands. The same seeds on the flight controller's own
//! estimate (the simulator's measurement) are the control.

use crate::fly::plan_race;
use anyhow::{Context, Result};
use clap::Parser;
use model::config;
use model::spec::{Mode, Stage};
use planner_worker::flight::{FlightPlanSettings, PlanSpec};
use planner_worker::perception::Objectives;
use serde::Serialize;
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug)]
pub struct BenchVisionArgs {
    /// Seeds per plan and error level.
    #[arg(long, default_value_t = 10)]
    pub runs: u64,
    /// Standard deviations of the accelerometer's scale-factor and misalignment entries,
    /// comma-separated (0.01 = 1%).
    #[arg(long, value_delimiter = ',', default_values_t = [0.0, 0.005, 0.01])]
    pub scale: Vec<f64>,
    /// Standard deviation of the accelerometer's bias [m/s²].
    #[arg(long, default_value_t = 0.1)]
    pub bias: f64,
    #[command(flatten)]
    pub detector: crate::sitl::DetectorArgs,
    /// The plans to compare, comma-separated (`none` is the time-optimal baseline).
    #[arg(long, value_delimiter = ',', default_values_t = [Objectives::NONE, "pum".parse::<Objectives>().unwrap_or_default()])]
    pub perception: Vec<Objectives>,
    /// The daemon configuration: vehicle, camera, track, controller.
    #[arg(long, default_value = "configs/flightd.toml")]
    pub config: PathBuf,
    /// Fly this track instead of the configuration's.
    #[arg(long)]
    pub track: Option<PathBuf>,
    /// Keep the plans (`race-PLAN.csv`) and every flight's logs (`PLAN-SCALE-SEED/`: the
    /// processes' logs, the simulator's truth, the estimate) here.
    #[arg(long)]
    pub keep: Option<PathBuf>,
    /// The picture of success rate against error level per plan.
    #[arg(long, default_value = "bench-vision.png")]
    pub plot: PathBuf,
    #[arg(long)]
    pub json: bool,
}

/// One plan at one error level, over the seeds (JSON field names are a contract).
#[derive(Serialize, Debug, Clone)]
pub struct Row {
    pub perception: String,
    /// False: the control, flown on the flight controller's estimate.
    pub vision: bool,
    pub scale_sigma: Option<f64>,
    pub bias_sigma_m_s2: f64,
    pub false_rate: f64,
    pub occlusion: bool,
    pub runs: u64,
    /// Every gate, no frame touched, landed.
    pub successes: u64,
    pub crashes: u64,
    /// Flights whose estimate was lost (they ended the race and landed).
    pub estimates_lost: u64,
    /// Medians over the runs.
    pub mean_estimate_err_m: f64,
    pub max_estimate_err_m: f64,
    pub longest_blind_s: f64,
    pub fix_fraction: f64,
    pub fixes_rejected: f64,
    pub corners_refused: f64,
    /// The flown plan, start to rest [s].
    pub plan_duration_s: f64,
}

/// `flightd sim`'s arguments as a user would type them.
#[derive(Parser)]
struct SimCommand {
    #[command(flatten)]
    args: crate::sitl::SimArgs,
}

fn median_of(v: Vec<f64>) -> f64 {
    let v: Vec<f64> = v.into_iter().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        f64::NAN
    } else {
        crate::bench::median(v)
    }
}

pub fn run(args: &BenchVisionArgs) -> Result<()> {
    anyhow::ensure!(args.runs >= 1, "--runs must be at least 1");
    anyhow::ensure!(
        args.scale
            .iter()
            .chain([
                &args.bias,
                &args.detector.false_rate,
                &args.detector.miss_probability
            ])
            .all(|b| b.is_finite() && *b >= 0.0),
        "--scale, --bias, --false-rate and --miss-probability must be non-negative"
    );
    let work = args.keep.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("flightd-bench-vision-{}", std::process::id()))
    });
    std::fs::create_dir_all(&work).with_context(|| format!("cannot create {}", work.display()))?;
    let config_path = configuration(args, &work)?;
    let cfg = config::load_daemon(&config_path)?;
    let mut rows = Vec::new();
    for &objectives in &args.perception {
        let spec = PlanSpec {
            mode: Mode::Togt,
            stage: Stage::Full,
            objectives,
            settings: FlightPlanSettings::default(),
        };
        let plan = plan_race(&cfg.vehicle, &cfg.track, &spec, Some(&cfg.camera))
            .with_context(|| format!("planning {objectives}"))?;
        let race = work.join(format!("race-{objectives}.csv"));
        std::fs::write(&race, plan.trajectory.to_csv())?;
        let duration = plan.trajectory.duration();
        // The control first: the same seeds on the flight controller's estimate.
        let levels = std::iter::once(None).chain(args.scale.iter().map(|&s| Some(s)));
        for scale in levels {
            let mut reports = Vec::new();
            for seed in 1..=args.runs {
                let logs = args.keep.as_ref().map(|k| {
                    k.join(format!(
                        "{objectives}-{}-{seed}",
                        scale.map_or("odometry".into(), |s| format!("{s}"))
                    ))
                });
                let r = fly_one(args, &config_path, &race, &work, seed, scale, logs)?;
                eprintln!(
                    "{objectives} scale {scale:?} seed {seed}: {}/{} gates{}{}{}",
                    r.gates_passed,
                    r.gates_total,
                    r.crash
                        .as_ref()
                        .map(|c| format!(", crashed: {c}"))
                        .unwrap_or_default(),
                    r.estimate_lost
                        .as_ref()
                        .map(|c| format!(", estimate lost ({c})"))
                        .unwrap_or_default(),
                    if r.landed { ", landed" } else { ", NOT landed" },
                );
                reports.push(r);
            }
            rows.push(row(args, objectives, scale, duration, &reports));
        }
    }
    if args.keep.is_none() {
        let _ = std::fs::remove_dir_all(&work);
    }
    if let Err(e) = plot_success(&args.plot, &rows) {
        eprintln!("bench vision: the picture {}: {e:#}", args.plot.display());
    }
    if args.json {
        println!("{}", serde_json::to_string(&rows)?);
        return Ok(());
    }
    print_table(args, &cfg.track.name, &rows);
    Ok(())
}

/// The configuration to fly: `--config`, or with `--track` a copy of it in `work` naming
/// that track (and the configuration's other files by absolute path).
fn configuration(args: &BenchVisionArgs, work: &Path) -> Result<PathBuf> {
    let Some(track) = &args.track else {
        return Ok(args.config.clone());
    };
    let track = track
        .canonicalize()
        .with_context(|| format!("no track {}", track.display()))?;
    let text = std::fs::read_to_string(&args.config)
        .with_context(|| format!("cannot read {}", args.config.display()))?;
    let dir = args.config.parent().unwrap_or(Path::new("."));
    let dir = dir.canonicalize().unwrap_or_else(|_| dir.to_path_buf());
    let mut out = String::new();
    for line in text.lines() {
        let key = line.split('=').next().unwrap_or("").trim();
        let value = line.split('"').nth(1);
        let line = match (key, value) {
            ("track", Some(_)) => format!("track = \"{}\"", track.display()),
            ("vehicle" | "camera", Some(v)) => format!("{key} = \"{}\"", dir.join(v).display()),
            _ => line.to_string(),
        };
        out.push_str(&line);
        out.push('\n');
    }
    let copy = work.join("flightd.toml");
    std::fs::write(&copy, out)?;
    Ok(copy)
}

/// One lockstep SITL flight of `race` for `seed`: on vision at `scale`, or the control.
fn fly_one(
    args: &BenchVisionArgs,
    config: &Path,
    race: &Path,
    work: &Path,
    seed: u64,
    scale: Option<f64>,
    logs: Option<PathBuf>,
) -> Result<crate::sitl::SitlReport> {
    let mut argv: Vec<String> = vec![
        "sim".into(),
        "--config".into(),
        config.display().to_string(),
        "--lockstep".into(),
        "--seed".into(),
        seed.to_string(),
        "--race".into(),
        race.display().to_string(),
        "--out".into(),
        work.join("out").display().to_string(),
    ];
    if let Some(scale) = scale {
        argv.extend(
            [
                "--vision",
                "--imu-scale-sigma",
                &scale.to_string(),
                "--imu-bias-sigma",
                &args.bias.to_string(),
            ]
            .map(String::from),
        );
        argv.extend(args.detector.flags());
    }
    if let Some(logs) = logs {
        argv.extend(["--keep".to_string(), logs.display().to_string()]);
    }
    let mut sim = SimCommand::try_parse_from(&argv)?.args;
    sim.quiet = true;
    crate::sitl::fly(&sim)
}

fn row(
    args: &BenchVisionArgs,
    objectives: Objectives,
    scale: Option<f64>,
    duration: f64,
    reports: &[crate::sitl::SitlReport],
) -> Row {
    let est = |k: &str| -> Vec<f64> {
        reports
            .iter()
            .filter_map(|r| r.estimate.as_ref().and_then(|e| e[k].as_f64()))
            .collect()
    };
    let fix_fraction = reports
        .iter()
        .filter_map(|r| {
            let e = r.estimate.as_ref()?;
            Some(e["fixes_taken"].as_f64()? / e["camera_frames"].as_f64()?.max(1.0))
        })
        .collect();
    Row {
        perception: objectives.to_string(),
        vision: scale.is_some(),
        scale_sigma: scale,
        bias_sigma_m_s2: args.bias,
        false_rate: args.detector.false_rate,
        occlusion: !args.detector.no_occlusion,
        runs: reports.len() as u64,
        successes: reports.iter().filter(|r| !crate::sitl::failed(r)).count() as u64,
        crashes: reports.iter().filter(|r| r.crashed).count() as u64,
        estimates_lost: reports.iter().filter(|r| r.estimate_lost.is_some()).count() as u64,
        mean_estimate_err_m: median_of(
            reports
                .iter()
                .filter_map(|r| r.mean_estimate_err_m)
                .collect(),
        ),
        max_estimate_err_m: median_of(
            reports
                .iter()
                .filter_map(|r| r.max_estimate_err_m)
                .collect(),
        ),
        longest_blind_s: median_of(est("longest_blind_s")),
        fix_fraction: median_of(fix_fraction),
        fixes_rejected: median_of(est("fixes_rejected")),
        corners_refused: median_of(est("corners_refused")),
        plan_duration_s: duration,
    }
}

fn print_table(args: &BenchVisionArgs, track: &str, rows: &[Row]) {
    println!(
        "{track} (configured vehicle and camera, TOGT, stage 3) on the real processes in lockstep: accelerometer bias {} m/s², {} false detections per true one, occlusion {}; {} seeds per row; medians",
        args.bias,
        args.detector.false_rate,
        if args.detector.no_occlusion {
            "off"
        } else {
            "on"
        },
        args.runs
    );
    println!(
        "{:<11} {:>9} {:>8} {:>6} {:>5} {:>9} {:>10} {:>10} {:>9} {:>6}",
        "perception",
        "scale",
        "success",
        "lost",
        "crash",
        "plan [s]",
        "est. mean",
        "est. max",
        "blind",
        "fixes"
    );
    for r in rows {
        let scale = r
            .scale_sigma
            .map_or("odometry".into(), |s| format!("{:.1}%", s * 100.0));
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
            "{:<11} {:>9} {:>5}/{:<2} {:>6} {:>5} {:>9.3} {estimate}",
            r.perception,
            scale,
            r.successes,
            r.runs,
            r.estimates_lost,
            r.crashes,
            r.plan_duration_s
        );
    }
}

/// Success rate against the scale error, one line per plan (the control at no vision is
/// drawn as a point at −0.1%).
fn plot_success(out: &Path, rows: &[Row]) -> Result<()> {
    use plotters::prelude::*;
    crate::plot::ensure_font()?;
    let max_scale = rows
        .iter()
        .filter_map(|r| r.scale_sigma)
        .fold(0.0f64, f64::max)
        .max(0.005);
    let root = BitMapBackend::new(out, (900, 600)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "vision in the loop: success rate against accelerometer scale error",
            ("sans-serif", 20),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(-0.15..max_scale * 100.0 + 0.1, 0.0..105.0)?;
    chart
        .configure_mesh()
        .x_desc("scale-factor and misalignment σ [%] (at −0.1: the control, no vision)")
        .y_desc("success [%]")
        .label_style(("sans-serif", 14))
        .draw()?;
    let mut plans: Vec<&str> = rows.iter().map(|r| r.perception.as_str()).collect();
    plans.dedup();
    for (i, plan) in plans.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        let rate = |r: &Row| 100.0 * r.successes as f64 / r.runs.max(1) as f64;
        let points: Vec<(f64, f64)> = rows
            .iter()
            .filter(|r| r.perception == *plan)
            .map(|r| (r.scale_sigma.map_or(-0.1, |s| s * 100.0), rate(r)))
            .collect();
        chart
            .draw_series(LineSeries::new(
                points.iter().copied().filter(|p| p.0 >= 0.0),
                color.stroke_width(2),
            ))?
            .label(*plan)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], color.stroke_width(2)));
        chart.draw_series(points.iter().map(|p| Circle::new(*p, 5, color.filled())))?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerLeft)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()?;
    root.present().context("writing the PNG")?;
    Ok(())
}
