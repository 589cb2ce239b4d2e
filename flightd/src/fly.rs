//! `flightd fly --lockstep`: plan a track, then fly it with the MPCTC (or the standard MPC
//! baseline) in the in-process lockstep simulator with model mismatch, and report.

use anyhow::{Context, Result};
use controller::mpctc::{Mpctc, MpctcSettings, TrackingWeights};
use hal::{Command, Hal};
use model::config;
use model::track::Mode;
use model::trajectory::Trajectory;
use nalgebra::Vector3;
use planner_worker::flight::FlightPlanSettings;
use serde::Serialize;
use sim::lockstep::LockstepHal;
use sim::{Sim, SimSettings};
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
    #[arg(long, value_enum, default_value = "togt")]
    pub mode: crate::plan::ModeArg,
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
    /// is Q_c) and the clock pull. Defaults: `TrackingWeights::default()`, which the shipped
    /// `[flightd.controller.weights]` spells out; `fly` does not read flightd.toml.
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
    #[arg(long, value_enum, default_value = "poly")]
    pub stage: crate::plan::StageArg,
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
    pub perception: Option<planner_worker::perception::Objectives>,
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

/// The figures `flightd fly` reports (JSON field names are a contract).
#[derive(Serialize, Debug)]
pub struct FlyReport {
    pub gates_passed: usize,
    pub gates_total: usize,
    pub crashed: bool,
    /// Distance to the time-indexed reference.
    pub mean_err_m: f64,
    pub max_err_m: f64,
    /// Distance to the closest reference point (what MPCTC minimises across the path).
    pub mean_contour_err_m: f64,
    pub max_contour_err_m: f64,
    pub flown_time_s: f64,
    pub planned_time_s: f64,
    pub controller: String,
    pub crash: Option<String>,
    /// Thrust and rate margin the plan kept (fraction of the limits).
    pub margin: f64,
    /// Smallest distance between the vehicle's collision ball and any gate frame [m]
    /// (negative: it touched).
    pub min_frame_clearance_m: f64,
    /// The controller's online estimates at the end of the flight.
    pub estimated_mass_kg: f64,
    pub estimated_drag_scale: f64,
    /// With `--vision`: how well the estimate the controller flew on held.
    pub vision: Option<crate::fly_vision::VisionReport>,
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

/// One flight: the flown positions next to the reference's at the same tick.
pub struct Flight {
    pub report: FlyReport,
    /// (t, flown position, time-indexed reference position).
    pub path: Vec<(f64, Vector3<f64>, Vector3<f64>)>,
}

pub fn run(args: &FlyArgs) -> Result<()> {
    let v = config::load_vehicle(&args.vehicle)?;
    let track = config::load_track(&args.track)?;
    args.plan.check()?;
    let mode = match args.mode {
        crate::plan::ModeArg::Towp => Mode::Towp,
        crate::plan::ModeArg::Togt => Mode::Togt,
    };
    let plan_settings = FlightPlanSettings {
        margin: args.plan.margin,
        gate_clearance: args.plan.gate_clearance,
        ..FlightPlanSettings::default()
    };
    let objectives = args.perception.unwrap_or_default();
    // Only a flight that sees or plans to see needs the camera file.
    let camera = if args.vision || objectives.any() {
        Some(config::load_camera(&args.camera)?)
    } else {
        None
    };
    let plan = plan_for_flight(
        &v,
        &track,
        mode,
        &plan_settings,
        args.stage,
        objectives,
        camera.as_ref(),
    )?;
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
    let defaults = TrackingWeights::default();
    let weights = TrackingWeights {
        q_lag: args.q_lag.unwrap_or(defaults.q_lag),
        q_contour: args.q_contour.unwrap_or(defaults.q_contour),
        catch_up_s: args.catch_up_s.unwrap_or(defaults.catch_up_s),
        ..defaults
    };
    anyhow::ensure!(
        weights.q_lag.is_finite()
            && weights.q_lag > 0.0
            && weights.q_contour.is_finite()
            && weights.q_contour > 0.0
            && (0.0..=1.0).contains(&weights.catch_up_s),
        "--q-lag and --q-contour must be positive and finite, --catch-up-s within [0, 1] s"
    );
    let vision = camera
        .filter(|_| args.vision)
        .map(|camera| crate::fly_vision::VisionSetup {
            camera,
            imu: Default::default(),
            vio: Default::default(),
        });
    let options = FlyOptions {
        sim: settings,
        baseline,
        weights: &weights,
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
        crate::plot::corner_cutting(path, &track, &traj, mpctc, mpc)
            .with_context(|| format!("cannot draw {}", path.display()))?;
    }
    print_report(&flight.report, &track.name, args.json)
}

/// The plan a flight tracks (`planner_worker::flight`): stage 2 with a thrust and rate
/// `margin`, gates shrunk and frames cleared by `gate_clearance` beyond the radius; with
/// `Full` or perception `objectives`, then stage 3 on the same limits, time-optimal or with
/// the objectives for `camera` (stage 2's plan, with a warning on stderr, when stage 3 is
/// not taken). Objectives need the camera, and plan with stage 3 whatever `stage` says.
pub fn plan_for_flight(
    v: &model::Vehicle,
    track: &model::Track,
    mode: Mode,
    settings: &FlightPlanSettings,
    stage: crate::plan::StageArg,
    objectives: planner_worker::perception::Objectives,
    camera: Option<&model::Camera>,
) -> Result<planner_worker::flight::FlightPlan> {
    let planning = || format!("planning {}", track.name);
    let stage = if objectives.any() {
        crate::plan::StageArg::Full
    } else {
        stage
    };
    let plan = match stage {
        crate::plan::StageArg::Poly => {
            planner_worker::flight::plan_for_flight(v, track, mode, settings)
                .with_context(planning)?
        }
        crate::plan::StageArg::Full => {
            let (plan, fallback) = planner_worker::flight::plan_perception_for_flight(
                v,
                track,
                mode,
                settings,
                camera,
                objectives,
                &Default::default(),
            )
            .with_context(planning)?;
            if let Some(why) = fallback {
                eprintln!("flightd fly: stage 3 not taken, flying stage 2: {why}");
            }
            plan
        }
    };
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

/// How `fly_plan` flies: the simulated world, the law, and what the controller measures.
pub struct FlyOptions<'a> {
    pub sim: SimSettings,
    /// The standard MPC instead of MPCTC.
    pub baseline: bool,
    pub weights: &'a TrackingWeights,
    /// The margin the plan kept (reported).
    pub margin: f64,
    /// Fly on a visual-inertial estimate of position and velocity (`--vision`).
    pub vision: Option<&'a crate::fly_vision::VisionSetup>,
}

/// Fly `traj` in the lockstep simulator with MPCTC (or the standard MPC), from its first
/// state, for its duration.
pub fn fly_plan(
    v: &model::Vehicle,
    track: &model::Track,
    traj: &Trajectory,
    options: &FlyOptions<'_>,
) -> Result<Flight> {
    let (baseline, margin) = (options.baseline, options.margin);
    let settings = options.sim.clone();
    let seed = settings.seed;
    let mut hal = LockstepHal::new(Sim::new(v, Some(track), settings), 0.01, v.thrust_max);
    let hover = v.hover_thrusts().context("the vehicle cannot hover")?;
    hal.handshake(&Command::RotorThrusts(hover))?;
    // Start in the air at the trajectory's first state (take-off belongs to the daemon).
    hal.sim.physics.set_state(&traj.samples[0].state, false);
    // The report sampled before the move would otherwise be the first measurement.
    hal.sim.sample_report();
    // The motors' time constant is a property of the vehicle the controller is told about.
    let motor_time_constant = hal.sim.settings.motor_time_constant;
    let mut law = Mpctc::new(
        v,
        MpctcSettings {
            baseline,
            weights: options.weights.clone(),
            motor_time_constant,
            ..MpctcSettings::default()
        },
    );
    let mut f = traj.samples[0].state.f;
    let (mut sum, mut max, mut csum, mut cmax, mut n) = (0.0, 0.0f64, 0.0, 0.0f64, 0usize);
    let mut clearance = f64::INFINITY;
    let mut path = Vec::new();
    let ticks = (traj.duration() / 0.01).round() as usize;
    let mut path_search = controller::reference::ClosestPoint::new();
    let mut vision = options.vision.map(|setup| {
        let start = &traj.samples[0].state;
        let mut l = crate::fly_vision::VisionLoop::new(setup, track, start, v.gravity, seed);
        l.settle(start, crate::fly_vision::SETTLE_S, 0.01);
        l
    });
    for tick in 0..ticks {
        let Some(s) = hal.state() else { break };
        // Position and velocity: measured, or the visual-inertial estimate.
        let (p, vel) = vision.as_ref().map_or((s.p, s.v), |l| l.estimate());
        // Rotor thrusts are not measured: the controller uses what it commanded.
        let x = model::State {
            p,
            q: s.q,
            v: vel,
            w: s.w,
            f,
        }
        .to_vector();
        let cmd = law.step(&x, traj, tick as f64 * 0.01);
        f = cmd.expected_thrusts;
        // The vision loop's accelerometer reads the truth's change over the tick.
        let before = vision.as_ref().map(|_| hal.sim.physics.state());
        hal.send(&Command::RotorThrusts(cmd.rotor_thrusts))?;
        // A crash stops the vehicle within the tick: no reading to integrate.
        if let (Some(l), Some(before)) = (vision.as_mut(), before.as_ref())
            && hal.sim.physics.crash().is_none()
        {
            let after = hal.sim.physics.state();
            let truth = crate::fly_vision::TickTruth {
                before,
                after: &after,
            };
            l.after_tick(truth, &s.q, 0.01, tick, (tick + 1) as f64 * 0.01);
        }
        let p = hal.sim.physics.state().p;
        let r = traj.samples[(tick + 1).min(traj.samples.len() - 1)].state.p;
        let e = (p - r).norm();
        sum += e;
        max = max.max(e);
        // Distance to the planned path, measured here the same way for both controllers (the
        // law's own contour error is relative to its reference, the clock point for the MPC).
        let i = path_search.update(&traj.samples, &p, 100);
        let on_path = traj
            .interpolate(controller::reference::closest_time(&traj.samples, i, &p))
            .map_or(r, |s| s.state.p);
        let c = (p - on_path).norm();
        csum += c;
        cmax = cmax.max(c);
        n += 1;
        if let Some((_, d)) = hal.sim.physics.nearest_frame(&p) {
            clearance = clearance.min(d - v.collision_radius);
        }
        path.push(((tick + 1) as f64 * 0.01, p, r));
        if hal.sim.physics.crash().is_some() {
            break;
        }
    }
    let (mass, drag_scale) = law.estimated_parameters();
    let report = FlyReport {
        gates_passed: hal.sim.physics.gates_passed().len(),
        gates_total: hal.sim.physics.gates_total(),
        crashed: hal.sim.physics.crash().is_some(),
        mean_err_m: sum / n.max(1) as f64,
        max_err_m: max,
        mean_contour_err_m: csum / n.max(1) as f64,
        max_contour_err_m: cmax,
        flown_time_s: hal.sim.time(),
        planned_time_s: traj.duration(),
        controller: if baseline {
            "mpc".into()
        } else {
            "mpctc".into()
        },
        crash: hal.sim.physics.crash().map(|c| c.to_string()),
        margin,
        min_frame_clearance_m: clearance,
        estimated_mass_kg: mass,
        estimated_drag_scale: drag_scale,
        vision: vision.map(|l| l.report()),
    };
    Ok(Flight { report, path })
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
