//! `flightd fly --lockstep`: plan a track, then fly it as the shipped controller does (the
//! mission runner, the configuration's command mode and weights) with MPCTC or the standard
//! MPC baseline, in the in-process lockstep simulator with model mismatch, and report.

use crate::lab_flight::{FlyOptions, FlyReport, LabFlight, fly_plan};
use crate::plot::FlownPath;
use anyhow::{Context, Result};
use controller::mpctc::TrackingWeights;
use model::config;
use model::spec::{CommandKind, Stage};
use model::trajectory::Trajectory;
use planner_worker::flight::{FlightPlanSettings, PlanSpec, plan_flight};
use planner_worker::perception::PerceptionWeights;
use sim::SimSettings;
use std::path::PathBuf;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Baseline {
    /// Standard time-indexed MPC on the same QP.
    Mpc,
}

#[derive(clap::Args, Debug)]
pub struct FlyArgs {
    /// Fly in the in-process lockstep simulator (the only mode of this command).
    #[arg(long, required = true)]
    pub lockstep: bool,
    #[arg(long, default_value = "configs/tracks/split_s.toml")]
    pub track: PathBuf,
    #[arg(long, default_value = "configs/vehicles/rpg.toml")]
    pub vehicle: PathBuf,
    /// The daemon configuration whose `[flightd.controller]` the flight uses (its command
    /// mode, weights and rate, as the shipped controller flies) and whose
    /// `[flightd.planner]` bounds stage 3's time.
    #[arg(long, default_value = "configs/flightd.toml")]
    pub config: PathBuf,
    /// Override the configuration's command: `rates` or `rotor_thrusts`.
    #[arg(long)]
    pub command: Option<CommandKind>,
    #[arg(long, default_value = "togt")]
    pub mode: model::spec::Mode,
    /// Fly the standard MPC instead of MPCTC.
    #[arg(long, value_enum)]
    pub baseline: Option<Baseline>,
    /// No model mismatch, motor lag or noise (the default flies with mass +10%, drag ×1.5,
    /// 30 ms motor lag and measurement noise).
    #[arg(long)]
    pub ideal: bool,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    #[command(flatten)]
    pub plan: FlightPlanArgs,
    /// Write the flown and planned positions as CSV.
    #[arg(long)]
    pub log: Option<PathBuf>,
    /// Fly both MPCTC and the standard MPC on the same plan and seed and draw their paths
    /// over the plan, top view (PNG).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
    /// Override the MPCTC weights Q_l and Q_c (the standard MPC's isotropic position weight
    /// is Q_c) and the clock pull. Defaults: the configuration's
    /// `[flightd.controller.weights]`.
    #[arg(long)]
    pub q_lag: Option<f64>,
    #[arg(long)]
    pub q_contour: Option<f64>,
    #[arg(long)]
    pub catch_up_s: Option<f64>,
    /// `poly` (stage 2, the default) or `full`: fly the time-optimal stage-3 plan on the
    /// same limits less the margin (stage 2, with a warning, when stage 3 is not taken).
    /// Not `full` by default as in `flightd sim`: `fly` flies a 10% heavier vehicle unless
    /// `--ideal`, and a stage-3 plan leaves it only the margin (8% is too little there).
    #[arg(long, default_value = "poly")]
    pub stage: Stage,
    /// Replan the rest of the track from this time of the plan [s], as the daemon does in
    /// flight (`planner_worker::flight::replan`), and fly the plan up to the switch, then
    /// the replan.
    #[arg(long)]
    pub replan_at: Option<f64>,
    /// Fly on a visual-inertial estimate of position and velocity (accelerometer and the
    /// gate corners the `--camera` sees) instead of the simulator's measurement.
    #[arg(long)]
    pub vision: bool,
    /// The camera of `--vision` and of `--perception`.
    #[arg(long, default_value = "configs/cameras/rpg.toml")]
    pub camera: PathBuf,
    /// Plan with these perception objectives (stage 3; none, la, fov, pum, fov-pum,
    /// la-fov, la-pum, la-fov-pum; default none).
    #[arg(long)]
    pub perception: Option<model::spec::Objectives>,
}

/// How a flight plan leaves the controller room (`fly`, `sim`).
#[derive(clap::Args, Debug, Clone, Copy)]
pub struct FlightPlanArgs {
    /// Fraction of the rotor thrust and body-rate limits the plan keeps in reserve for the
    /// controller (0.08: the standard MPC still gets round, MPCTC has room to correct).
    #[arg(long, default_value_t = planner_worker::flight::DEFAULT_MARGIN)]
    pub margin: f64,
    /// Clearance [m] beyond the collision radius the plan keeps from every gate frame.
    #[arg(long, default_value_t = planner_worker::flight::DEFAULT_GATE_CLEARANCE)]
    pub gate_clearance: f64,
}

impl FlightPlanArgs {
    pub fn check(&self) -> Result<()> {
        if !(0.0..0.9).contains(&self.margin)
            || !(0.0..f64::INFINITY).contains(&self.gate_clearance)
        {
            anyhow::bail!(
                "--margin must be in [0, 0.9) and --gate-clearance non-negative (got {} and {})",
                self.margin,
                self.gate_clearance
            );
        }
        Ok(())
    }
}

/// The mismatch of the controller issue: mass +10%, drag ×1.5, 30 ms motor lag, noise.
pub fn mismatch(seed: u64) -> SimSettings {
    SimSettings {
        seed,
        mass_scale: 1.1,
        drag_scale: 1.5,
        motor_time_constant: 0.03,
        position_noise: 0.005,
        velocity_noise: 0.02,
        attitude_noise: 0.005,
        rate_noise: 0.02,
        ..SimSettings::default()
    }
}

pub fn run(args: &FlyArgs) -> Result<()> {
    let v = config::load_vehicle(&args.vehicle)?;
    let track = config::load_track(&args.track)?;
    args.plan.check()?;
    let daemon = config::load_daemon(&args.config)?;
    let controller = daemon.controller;
    // Stage 3's budgets as the daemon's worker has them.
    let plan_settings = FlightPlanSettings {
        margin: args.plan.margin,
        gate_clearance: args.plan.gate_clearance,
        stage3_time_limit_s: daemon.planner.stage3_time_limit_s,
        perception_time_limit_s: daemon.planner.perception_time_limit_s,
        replan_time_limit_s: daemon.planner.replan_time_limit_s,
        ..FlightPlanSettings::default()
    };
    let spec = PlanSpec {
        mode: args.mode,
        stage: args.stage,
        objectives: args.perception.unwrap_or_default(),
        settings: plan_settings.clone(),
    };
    // Only a flight that sees or plans to see needs the camera file.
    let camera = if args.vision || spec.objectives.any() {
        Some(config::load_camera(&args.camera)?)
    } else {
        None
    };
    let plan = plan_race(&v, &track, &spec, camera.as_ref())?;
    let mode = args.mode;
    let traj = match args.replan_at {
        None => plan.trajectory,
        Some(at) => {
            let (rest, switch) =
                planner_worker::flight::replan(&v, &track, mode, &plan_settings, &plan, at)
                    .with_context(|| format!("replanning {} from {at} s", track.name))?;
            splice(&plan.trajectory, &rest.trajectory, switch)
        }
    };
    let settings = if args.ideal {
        SimSettings {
            seed: args.seed,
            motor_time_constant: 0.0,
            ..SimSettings::default()
        }
    } else {
        mismatch(args.seed)
    };
    let baseline = args.baseline.is_some();
    let defaults = controller.weights.clone();
    let weights = TrackingWeights {
        q_lag: args.q_lag.unwrap_or(defaults.q_lag),
        q_contour: args.q_contour.unwrap_or(defaults.q_contour),
        catch_up_s: args.catch_up_s.unwrap_or(defaults.catch_up_s),
        ..defaults
    };
    let (lo, hi) = TrackingWeights::RANGE;
    for (flag, w) in [
        ("--q-lag", weights.q_lag),
        ("--q-contour", weights.q_contour),
    ] {
        anyhow::ensure!(
            (lo..=hi).contains(&w),
            "{flag} must be within [{lo:?}, {hi:?}] (beyond it the QP is too ill-conditioned to fly), got {w:?}"
        );
    }
    anyhow::ensure!(
        (0.0..=1.0).contains(&weights.catch_up_s),
        "--catch-up-s must be within [0, 1] s, got {:?}",
        weights.catch_up_s
    );
    let vision = camera
        .filter(|_| args.vision)
        .map(crate::fly_vision::VisionSetup::with_camera);
    let options = FlyOptions {
        sim: settings,
        baseline,
        weights: &weights,
        command: args.command.unwrap_or(controller.command),
        period: 1.0 / controller.rate_hz,
        margin: args.plan.margin,
        vision: vision.as_ref(),
    };
    let flight = fly_plan(&v, &track, &traj, &options)?;
    if let Some(path) = &args.log {
        let mut log = String::from("t,px,py,pz,rx,ry,rz\n");
        for (t, p, r) in &flight.path {
            log.push_str(&format!(
                "{t:.2},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4}\n",
                p.x, p.y, p.z, r.x, r.y, r.z
            ));
        }
        std::fs::write(path, log).with_context(|| format!("cannot write {}", path.display()))?;
    }
    if let Some(path) = &args.plot {
        let other = fly_plan(
            &v,
            &track,
            &traj,
            &FlyOptions {
                baseline: !baseline,
                sim: options.sim.clone(),
                ..options
            },
        )?;
        let (mpctc, mpc) = if baseline {
            (&other, &flight)
        } else {
            (&flight, &other)
        };
        fn drawn<'a>(f: &'a LabFlight, name: &str) -> FlownPath<'a> {
            FlownPath {
                legend: format!(
                    "{name}: contouring mean {:.3} m, {}/{} gates{}",
                    f.report.mean_contour_err_m,
                    f.report.gates_passed,
                    f.report.gates_total,
                    if f.report.crashed { ", crashed" } else { "" }
                ),
                path: &f.path,
            }
        }
        let (mpctc, mpc) = (drawn(mpctc, "MPCTC"), drawn(mpc, "standard MPC"));
        crate::plot::corner_cutting(path, &track, &traj, &mpctc, &mpc)
            .with_context(|| format!("cannot draw {}", path.display()))?;
    }
    print_report(&flight.report, &track.name, args.json)?;
    // A crash or a missed gate fails the command, as it fails `flightd sim`.
    if flight.report.crashed || flight.report.gates_passed < flight.report.gates_total {
        std::process::exit(3);
    }
    Ok(())
}

/// The plan a flight tracks (`planner_worker::flight::plan_flight`): stage 2 with a thrust
/// and rate margin, gates shrunk and frames cleared beyond the radius; stage 3 on the same
/// limits when the spec asks (stage 2's plan, with a warning on stderr, when stage 3 is not
/// taken). Objectives need the camera.
pub fn plan_race(
    v: &model::Vehicle,
    track: &model::Track,
    spec: &PlanSpec,
    camera: Option<&model::Camera>,
) -> Result<planner_worker::flight::FlightPlan> {
    let (plan, fallback) = plan_flight(v, track, camera, spec, &PerceptionWeights::default())
        .with_context(|| format!("planning {}", track.name))?;
    if let Some(why) = fallback {
        eprintln!("flightd: stage 3 not taken, flying stage 2: {why}");
    }
    Ok(plan)
}

/// The flown reference of a replan: `first` up to `switch`, then `rest` (which starts
/// there), on `first`'s sample grid, as the controller switches between them in flight.
pub(crate) fn splice(first: &Trajectory, rest: &Trajectory, switch: f64) -> Trajectory {
    let end = switch + rest.duration();
    let n = (end / first.dt).ceil() as usize;
    let samples = (0..=n)
        .filter_map(|k| {
            let t = k as f64 * first.dt;
            let mut s = if t < switch {
                first.interpolate(t)?
            } else {
                rest.interpolate(t - switch)?
            };
            s.t = t;
            Some(s)
        })
        .collect();
    Trajectory::from_samples(samples, first.dt)
}

fn print_report(report: &FlyReport, track: &str, json: bool) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string(report)?);
        return Ok(());
    }
    println!(
        "{} on {track}: {}/{} gates{}",
        report.controller,
        report.gates_passed,
        report.gates_total,
        report
            .crash
            .as_ref()
            .map(|c| format!(", crashed: {c}"))
            .unwrap_or_default()
    );
    println!(
        "tracking error: mean {:.3} m, max {:.3} m (time-indexed); contouring mean {:.3} m, max {:.3} m",
        report.mean_err_m, report.max_err_m, report.mean_contour_err_m, report.max_contour_err_m
    );
    println!(
        "flown {:.2} s of a {:.2} s plan (margin {:.0}%), closest to a frame {:.3} m, estimated mass {:.3} kg, drag ×{:.2}",
        report.flown_time_s,
        report.planned_time_s,
        report.margin * 100.0,
        report.min_frame_clearance_m,
        report.estimated_mass_kg,
        report.estimated_drag_scale
    );
    Ok(())
}
