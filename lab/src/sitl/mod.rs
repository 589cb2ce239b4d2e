//! `flightd sim`: the whole flight in software in the loop. Plan the configured track, start
//! the `sim` process (built-in physics behind a PX4-like flight controller, MAVLink over UDP)
//! and the `controller` process (MPCTC at 100 Hz over the same MAVLink a real flight
//! controller speaks), let it take off, race, hover and land, and report both sides.

use anyhow::{Context, Result, bail};
use flightd::children::{STOP_GRACE, request_stop, sibling};
use flightd::mass_check::MassRule;
use ipc::{PlanRequest, Profile, UpdateConnections};
use model::config;
use model::spec::Stage;
use model::trajectory::Trajectory;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod planner_load;
mod watch;
pub use planner_load::{LoadReport, PlannerLoad};
use watch::{MassReplan, watch_flight};

#[derive(clap::Args, Debug)]
pub struct SimArgs {
    /// The daemon configuration: vehicle, track, mode, link and controller settings.
    #[arg(long, default_value = "configs/flightd.toml")]
    pub config: PathBuf,
    /// Lockstep: the simulator advances one control period per setpoint (as fast as the
    /// machine allows, reproducible); default real time.
    #[arg(long)]
    pub lockstep: bool,
    /// Fly with the controller issue's model mismatch (mass +10%, drag ×1.5, 30 ms motors,
    /// measurement noise) instead of the nominal vehicle with 20 ms motors.
    #[arg(long)]
    pub mismatch: bool,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    #[command(flatten)]
    pub plan: crate::fly::FlightPlanArgs,
    /// Keep the processes' logs in this directory (default: a temporary one, removed after
    /// a successful flight).
    #[arg(long)]
    pub keep: Option<PathBuf>,
    /// Write the plan (`race.csv`), the simulator's ground-truth flight log (`flight.csv`)
    /// and the picture of planned against flown path (`flight.png`) here.
    #[arg(long, default_value = "flightd-sim-out")]
    pub out: PathBuf,
    #[arg(long)]
    pub json: bool,
    /// Perception objectives the planner worker plans the race for (stage 3 with the
    /// daemon configuration's camera): none, la, fov, pum, fov-pum, la-fov, la-pum,
    /// la-fov-pum (default: the configuration's `perception`).
    #[arg(long)]
    pub perception: Option<planner_worker::perception::Objectives>,
    /// `full` (stage 3 on the full model, time-optimal when no perception objective is
    /// asked for; stage 2, with a warning in the worker's log, when it does not converge in
    /// time to a verified plan faster than stage 2's) or `poly` (stage 2). Default: the
    /// configuration's `stage` (shipped: `full`). Perception objectives always plan with
    /// stage 3.
    #[arg(long)]
    pub stage: Option<model::spec::Stage>,
    /// Give the simulator a ground-station link too, as PX4 SITL has, e.g.
    /// `udpin:0.0.0.0:18570,127.0.0.1:14550` to watch the flight in QGroundControl (which
    /// listens on 14550). Default: none, so that several flights can run at once.
    #[arg(long)]
    pub gcs_link: Option<String>,
    /// Fly on the onboard visual-inertial estimate: the simulator mounts the configuration's
    /// camera with a gate detector (publishing over iceoryx2) and gives its accelerometer
    /// errors; the controller flies on the estimate from HIGHRES_IMU and the detections.
    #[arg(long)]
    pub vision: bool,
    /// With `--vision`: the accelerometer's scale-factor and misalignment error (standard
    /// deviation of each entry) and bias [m/s²].
    #[arg(long, default_value_t = 0.005)]
    pub imu_scale_sigma: f64,
    #[arg(long, default_value_t = 0.1)]
    pub imu_bias_sigma: f64,
    /// With `--vision`: the gate detector's errors.
    #[command(flatten)]
    pub detector: DetectorArgs,
    /// Fly this race (CSV from `flightd plan --out`) instead of asking the planner worker.
    #[arg(long)]
    pub race: Option<PathBuf>,
    /// A bad controller ↔ flight-controller link: a seeded loopback proxy between the
    /// controller and `sim` that loses, delays (± jitter, reordering) and duplicates
    /// datagrams, e.g. `loss=0.05,delay_ms=20,jitter_ms=10,duplicate=0,seed=1`.
    #[arg(long)]
    pub link: Option<String>,
    /// The link's loss probability (overrides `--link`'s).
    #[arg(long)]
    pub link_loss: Option<f64>,
    /// The link's one-way delay [ms] (overrides `--link`'s).
    #[arg(long)]
    pub link_delay_ms: Option<f64>,
    /// The link's jitter [ms], at most the delay (overrides `--link`'s).
    #[arg(long)]
    pub link_jitter_ms: Option<f64>,
    /// Keep a second planner worker (same binary and configuration: same niceness and
    /// CPUs) planning cold stage-3 races back to back for the whole flight, on both cores:
    /// the controller's tick under a worker planning in earnest (`flightd bench
    /// planner-load` compares it with a flight beside an idle worker).
    #[arg(long)]
    pub planner_load: bool,
    /// Print nothing (the caller reads the report).
    #[arg(skip)]
    pub quiet: bool,
}

/// The simulated gate detector's errors (`sim`'s flags of the same names).
#[derive(clap::Args, Debug, Clone)]
pub struct DetectorArgs {
    /// False detections per true one, and the probability of missing a corner.
    #[arg(long, default_value_t = 0.01)]
    pub false_rate: f64,
    #[arg(long, default_value_t = 0.05)]
    pub miss_probability: f64,
    /// Nearer gates' frames do not hide corners.
    #[arg(long)]
    pub no_occlusion: bool,
}

impl DetectorArgs {
    /// The flags that give `sim` (or `flightd sim`) these errors.
    pub fn flags(&self) -> Vec<String> {
        let mut out = vec![
            "--false-rate".to_string(),
            self.false_rate.to_string(),
            "--miss-probability".to_string(),
            self.miss_probability.to_string(),
        ];
        if self.no_occlusion {
            out.push("--no-occlusion".into());
        }
        out
    }
}

/// The figures `flightd sim` prints (JSON field names are a contract).
#[derive(Serialize, Debug)]
pub struct SitlReport {
    pub gates_passed: u64,
    /// The controller link's impairment and what the proxy did (none: a perfect loopback).
    pub link: Option<LinkReport>,
    /// The controller ended the race for a degraded link (how), and the link's one-way
    /// latency (TIMESYNC) at the end [ms].
    pub link_degraded: Option<String>,
    pub link_latency_ms: Option<f64>,
    pub gates_total: u64,
    pub crashed: bool,
    pub crash: Option<String>,
    pub landed: bool,
    /// The lap, first gate to last, as flown (the simulator's gate times) and as planned
    /// (the plan's samples through the same gate test).
    pub flown_time_s: Option<f64>,
    pub planned_time_s: Option<f64>,
    /// Contouring error (distance to the planned path), mean and max over the flight.
    pub mean_err_m: f64,
    pub max_err_m: f64,
    pub tick_p99_ms: f64,
    /// Real time: ticks that started more than a period late. Lockstep: ticks whose
    /// computation exceeded the 10 ms period.
    pub deadline_misses: u64,
    /// The planned race, start to rest at the end.
    pub planned_race_time_s: f64,
    /// Time between the first and the last gate as the simulator saw it.
    pub first_to_last_gate_s: Option<f64>,
    pub flight_time_s: f64,
    pub mean_contour_err_m: f64,
    pub max_contour_err_m: f64,
    pub tick_compute_median_ms: f64,
    pub tick_compute_p99_ms: f64,
    /// Ticks whose computation exceeded the period (in either mode).
    pub compute_overruns: u64,
    pub held_commands: u64,
    /// The mass the controller measured, when it was over the configured one by more than
    /// `supervisor.replan_mass_error` and the rest of the race was replanned for it.
    pub measured_mass_kg: Option<f64>,
    /// The controller's last mass estimate in the race [kg] (the configured vehicle's mass
    /// is what was planned for).
    pub estimated_mass_kg: f64,
    /// Replans in flight (for the measured mass) that took over, and that the controller
    /// refused for arriving after their switch time.
    pub replans_flown: u64,
    pub refused_replans: u64,
    /// The planner of the replan flown last: `full` (stage 3 on the full model, warm from
    /// the flown plan's solution) or `poly` (stage 2); null without one.
    pub replanned_stage: Option<String>,
    /// How the planner worker ended, if it exited in flight (no replans after that).
    pub planner_worker_exit: Option<String>,
    pub loop_allocations_per_tick: f64,
    pub lockstep: bool,
    pub mismatch: bool,
    /// Real time: how long the simulated world stood still because the simulator process
    /// woke up late (the host, not the flight), and how often.
    pub sim_clock_slip_s: f64,
    pub sim_clock_slips: u64,
    /// Why the controller process stopped early, if it did (its last log line).
    pub controller_error: Option<String>,
    /// The perception objectives the race was planned for, and the flown plan's mean (with a
    /// replan in flight: plan 1 up to the switch, the replan after it)
    /// analytical position uncertainty with the configured camera (eq. 48, every 0.05 s).
    pub perception: String,
    pub planned_mean_uncertainty_m: f64,
    /// The planner that made the flown plan: `full` (stage 3) or `poly` (stage 2), and
    /// whether stage 3 was asked for and the worker fell back to stage 2 (its log says why).
    pub planned_stage: String,
    pub stage3_fallback: bool,
    /// What the controller flew on (`odometry`, `vision`); with vision, whether the estimate
    /// was lost (the race ended and the flight controller landed), the estimate's books from
    /// the controller, and its distance from the simulator's truth over the flight.
    pub state_source: String,
    pub estimate_lost: Option<String>,
    pub estimate: Option<serde_json::Value>,
    pub mean_estimate_err_m: Option<f64>,
    pub max_estimate_err_m: Option<f64>,
    /// With `--planner-load`: what the second, loading worker planned during the flight.
    pub planner_load: Option<LoadReport>,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct LinkReport {
    pub impairment: crate::link_impairment::Impairment,
    pub counts: crate::link_impairment::LinkCounts,
}

impl SimArgs {
    /// `--link` with the separate flags over it; `None` for a perfect link.
    pub fn impairment(&self) -> Result<Option<crate::link_impairment::Impairment>> {
        let mut imp = match &self.link {
            Some(spec) => crate::link_impairment::Impairment::parse(spec)?,
            None => crate::link_impairment::Impairment::default(),
        };
        imp.loss = self.link_loss.unwrap_or(imp.loss);
        imp.delay_ms = self.link_delay_ms.unwrap_or(imp.delay_ms);
        imp.jitter_ms = self.link_jitter_ms.unwrap_or(imp.jitter_ms);
        imp.check()?;
        Ok((!imp.is_perfect()).then_some(imp))
    }
}

/// The (t, x, y, z) leading each row of a CSV log with a header (the simulator's
/// `flight.csv`, the controller's `estimate.csv`); rows that do not parse are skipped.
fn positions(csv: &str) -> Vec<(f64, nalgebra::Vector3<f64>)> {
    csv.lines()
        .skip(1)
        .filter_map(|line| {
            let v: Vec<f64> = line
                .split(',')
                .take(4)
                .map(|x| x.parse().unwrap_or(f64::NAN))
                .collect();
            (v.len() == 4 && v.iter().all(|x| x.is_finite()))
                .then(|| (v[0], nalgebra::Vector3::new(v[1], v[2], v[3])))
        })
        .collect()
}

/// The estimate's distance from the truth: `estimate.csv` (t, x, y, z, σ) against the
/// simulator's `flight.csv` (t, x, y, z, ...), matched by time; (mean, max).
fn estimate_error(estimate: &Path, truth: &Path) -> Option<(f64, f64)> {
    let rows = |p: &Path| std::fs::read_to_string(p).ok().map(|text| positions(&text));
    let (est, truth) = (rows(estimate)?, rows(truth)?);
    let (mut sum, mut max, mut n) = (0.0, 0.0f64, 0usize);
    let mut j = 0;
    for (t, p) in &est {
        // The nearest row of the truth (its log's clock is offset by a physics step).
        while j + 1 < truth.len() && (truth[j + 1].0 - t).abs() <= (truth[j].0 - t).abs() {
            j += 1;
        }
        let Some((tt, pt)) = truth.get(j) else { break };
        if (tt - t).abs() > 0.006 {
            continue;
        }
        let e = (p - pt).norm();
        sum += e;
        max = max.max(e);
        n += 1;
    }
    (n > 0).then(|| (sum / n as f64, max))
}

/// The objectives to plan for: the command line's, else the configuration's.
fn perception_of(args: &SimArgs, cfg: &model::config::DaemonConfig) -> model::spec::Objectives {
    args.perception.unwrap_or(cfg.perception)
}

pub(crate) fn free_udp_port() -> Result<u16> {
    let s = std::net::UdpSocket::bind("127.0.0.1:0").context("no free UDP port")?;
    Ok(s.local_addr()?.port())
}

/// Stop the child when we leave (done, error or panic): SIGTERM first so it can shut down
/// cleanly (iceoryx2 removes its ports), SIGKILL after a second.
pub(crate) struct Guard(pub(crate) Option<Child>);

impl Drop for Guard {
    fn drop(&mut self) {
        let Some(c) = &mut self.0 else { return };
        request_stop(c.id());
        let deadline = Instant::now() + STOP_GRACE;
        while Instant::now() < deadline {
            if matches!(c.try_wait(), Ok(Some(_))) {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = c.kill();
        let _ = c.wait();
    }
}

fn json_of(stdout: &[u8], who: &str, log: &Path) -> Result<serde_json::Value> {
    let text = String::from_utf8_lossy(stdout);
    let line = text
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('{'))
        .with_context(|| format!("{who} printed no summary (its log: {})", log.display()))?;
    serde_json::from_str(line).with_context(|| format!("{who}'s summary is not JSON"))
}

/// Write `race.csv`, `flight.csv` (copied from the simulator's log) and `flight.png` into
/// `out`; returns the picture's path. `race_start` is the plan's t = 0 on the flight log's
/// clock (from the first gate), if known.
fn write_flight_record(
    out: &Path,
    track: &model::track::Track,
    traj: &Trajectory,
    flight_log: &Path,
    race_start: Option<f64>,
) -> Result<PathBuf> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    std::fs::write(out.join("race.csv"), traj.to_csv())?;
    let csv = std::fs::read_to_string(flight_log).with_context(|| {
        format!(
            "no flight log from the simulator ({})",
            flight_log.display()
        )
    })?;
    std::fs::write(out.join("flight.csv"), &csv)?;
    let flown = positions(&csv);
    let png = out.join("flight.png");
    crate::plot::planned_vs_flown(
        &png,
        track,
        traj,
        &flown,
        race_start.unwrap_or(0.0),
        &format!("{}: plan (black) and flight (blue), top view", track.name),
    )?;
    Ok(png)
}

/// Ask the instance's planner worker for the flight plan and wait for its answer.
fn plan_with_worker(
    instance: &str,
    cfg: &model::config::DaemonConfig,
    objectives: planner_worker::perception::Objectives,
    args: &SimArgs,
    full_model: bool,
    worker: &mut Child,
    log: &Path,
) -> Result<(Trajectory, u32)> {
    let (mode, planner) = (cfg.mode, &cfg.planner);
    let node = ipc::node("flightd")?;
    let requests = ipc::request_publisher(&node, instance)?;
    let results = ipc::result_subscriber(&node, instance)?;
    let id = 1;
    let stage = if full_model { Stage::Full } else { Stage::Poly };
    let request = PlanRequest::new(
        id,
        mode,
        Profile::Quality,
        args.plan.margin,
        args.plan.gate_clearance,
    )
    .planning(stage, objectives)
    .with_time_limits(
        planner.stage3_time_limit_s,
        planner.perception_time_limit_s,
        planner.replan_time_limit_s,
    );
    ipc::send_request(&requests, request)?;
    // A stage-3 plan may take the worker its whole budget after stages 1-2's seconds.
    let budget = planner
        .stage3_time_limit_s
        .max(planner.perception_time_limit_s);
    let deadline = Instant::now() + Duration::from_secs_f64(2.0 * budget + 120.0);
    loop {
        // The request is kept for the worker until it subscribes; this delivers it then.
        requests.update_connections()?;
        while let Some(sample) = results.receive()? {
            if sample.id == id {
                let traj = sample
                    .to_trajectory()
                    .with_context(|| format!("the planner worker (log: {})", log.display()))?;
                return Ok((traj, sample.stage));
            }
        }
        if let Some(status) = worker.try_wait()? {
            bail!(
                "the planner worker exited ({status}) before answering (log: {})",
                log.display()
            );
        }
        if Instant::now() > deadline {
            bail!(
                "no plan from the planner worker within 120 s (log: {})",
                log.display()
            );
        }
        if node.wait(Duration::from_millis(10)).is_err() {
            bail!("interrupted while planning");
        }
    }
}

/// The whole SITL flight through the processes; its report (printed unless `quiet`).
pub fn fly(args: &SimArgs) -> Result<SitlReport> {
    args.plan.check()?;
    let impairment = args.impairment()?;
    let cfg = config::load_daemon(&args.config)?;
    let dir = match &args.keep {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("flightd-sim-{}", std::process::id())),
    };
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    // One service instance per run: parallel runs (tests) do not see each other.
    let instance = format!("sim-{}", std::process::id());
    let worker_log = dir.join("planner-worker.log");
    let worker = Command::new(sibling("planner-worker")?)
        .arg("--config")
        .arg(&args.config)
        .args(["--instance", &instance, "--exit-with-parent"])
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&worker_log)?)
        .spawn()
        .context("cannot start planner-worker")?;
    let mut worker = Guard(Some(worker));
    let objectives = perception_of(args, &cfg);
    let full_model = args.stage.unwrap_or(cfg.stage) == Stage::Full;
    let (traj, planned_stage) = match &args.race {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read {}", path.display()))?;
            let traj = Trajectory::from_csv(&text)
                .map_err(anyhow::Error::msg)
                .with_context(|| format!("{}", path.display()))?;
            (traj, if full_model || objectives.any() { 3 } else { 2 })
        }
        None => plan_with_worker(
            &instance,
            &cfg,
            objectives,
            args,
            full_model,
            worker.0.as_mut().context("planner worker gone")?,
            &worker_log,
        )?,
    };
    let race = dir.join("race.csv");
    std::fs::write(&race, traj.to_csv())
        .with_context(|| format!("cannot write {}", race.display()))?;
    let port = free_udp_port()?;
    let motor_time_constant = if args.mismatch { 0.03 } else { 0.02 };
    let (sim_log, ctl_log) = (dir.join("sim.log"), dir.join("controller.log"));
    let flight_log = dir.join("flight.csv");

    let mut sim = Command::new(sibling("sim")?);
    sim.arg("--vehicle")
        .arg(&cfg.vehicle_path)
        .arg("--track")
        .arg(&cfg.track_path)
        .arg("--mavlink")
        .arg(format!("udpin:127.0.0.1:{port}"))
        .args(["--seed", &args.seed.to_string()])
        .args(["--motor-time-constant", &motor_time_constant.to_string()])
        .arg("--log")
        .arg(&flight_log)
        .args(["--until-disarmed", "--json", "--exit-with-parent"]);
    if args.mismatch {
        sim.args(["--mass-scale", "1.1", "--drag-scale", "1.5"])
            .args(["--position-noise", "0.005"]);
    }
    if args.lockstep {
        sim.arg("--lockstep");
    }
    if let Some(gcs) = &args.gcs_link {
        sim.args(["--gcs", gcs]);
    }
    if args.vision {
        sim.arg("--camera")
            .arg(&cfg.camera_path)
            .args(["--ipc-instance", &instance, "--imu-errors"])
            .args(["--imu-scale-sigma", &args.imu_scale_sigma.to_string()])
            .args(["--imu-bias-sigma", &args.imu_bias_sigma.to_string()])
            .args(args.detector.flags());
    }
    let sim = sim
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(&sim_log)?)
        .spawn()
        .context("cannot start sim")?;
    let mut sim = Guard(Some(sim));
    // The controller talks to the simulator through the bad link, if there is one.
    let proxy = impairment
        .map(|imp| crate::link_impairment::LinkProxy::start(([127, 0, 0, 1], port).into(), imp))
        .transpose()?;
    let controller_port = proxy.as_ref().map_or(port, |p| p.address.port());

    let mut ctl = Command::new(sibling("controller")?);
    // The controller takes the trajectory from the worker over shared memory (race.csv is
    // the same trajectory, kept for the post-mortem).
    ctl.arg("--config")
        .arg(&args.config)
        .args(["--ipc-instance", &instance])
        .arg("--mavlink")
        .arg(format!("udpout:127.0.0.1:{controller_port}"))
        .args(["--motor-time-constant", &motor_time_constant.to_string()])
        .args(["--json", "--exit-with-parent"]);
    if args.lockstep {
        ctl.arg("--lockstep");
    }
    let estimate_log = dir.join("estimate.csv");
    if args.vision {
        ctl.args(["--state-source", "vision"])
            .arg("--estimate-log")
            .arg(&estimate_log);
    }
    if args.race.is_some() {
        ctl.arg("--trajectory").arg(&race);
    }
    if !args.json && !args.quiet {
        eprintln!(
            "flying {} ({:.2} s race) in {} SITL; logs in {}",
            cfg.track.name,
            traj.duration(),
            if args.lockstep {
                "lockstep"
            } else {
                "real-time"
            },
            dir.display()
        );
    }
    let ctl = ctl
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(&ctl_log)?)
        .spawn()
        .context("cannot start controller")?;
    let mut ctl = Guard(Some(ctl));
    let load = if args.planner_load {
        let margins = (args.plan.margin, args.plan.gate_clearance);
        let log = dir.join("planner-load.log");
        Some(planner_load::PlannerLoad::start(
            &args.config,
            &cfg,
            margins,
            &log,
        )?)
    } else {
        None
    };
    let rule = MassReplan {
        base: PlanRequest::new(
            1,
            cfg.mode,
            Profile::Quality,
            args.plan.margin,
            args.plan.gate_clearance,
        ),
        switch_ahead_s: cfg.supervisor.replan_switch_ahead_s,
        rule: MassRule {
            planned_kg: cfg.vehicle.mass,
            bound: cfg.supervisor.replan_mass_error,
            persist_s: cfg.supervisor.replan_mass_duration_s,
        },
    };
    let seen = watch_flight(
        &instance,
        ctl.0.as_mut().context("controller gone")?,
        worker.0.as_mut().context("planner worker gone")?,
        traj.duration(),
        !args.json,
        &rule,
    )?;
    let planner_load = load.map(|l| l.stop()).transpose()?;
    let ctl_out = ctl
        .0
        .take()
        .context("controller gone")?
        .wait_with_output()
        .context("waiting for the controller")?;
    // A failed controller (it names why on its last log line) still leaves the simulator's
    // account of what happened, which is reported with it.
    let (controller, controller_error) = if ctl_out.status.success() {
        (json_of(&ctl_out.stdout, "the controller", &ctl_log)?, None)
    } else {
        let log = std::fs::read_to_string(&ctl_log).unwrap_or_default();
        let last = log.lines().last().unwrap_or("").to_string();
        (serde_json::Value::Null, Some(last))
    };
    // The simulator stops by itself once the vehicle is disarmed on the ground (a vehicle
    // armed on the ground and never flown: after PX4's COM_DISARM_PRFLT, 10 s). Past that it
    // is asked to stop (it still reports how the flight ended), then killed.
    let mut child = sim.0.take().context("sim already gone")?;
    let asked_at = Instant::now() + Duration::from_secs(12);
    let mut asked = false;
    while child.try_wait()?.is_none() {
        if !asked && Instant::now() > asked_at {
            request_stop(child.id());
            asked = true;
        }
        if Instant::now() > asked_at + STOP_GRACE + Duration::from_secs(1) {
            let _ = child.kill();
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let sim_out = child.wait_with_output()?;
    let link = impairment
        .zip(proxy.map(|p| p.stop()))
        .map(|(impairment, counts)| LinkReport { impairment, counts });
    let outcome = json_of(&sim_out.stdout, "the simulator", &sim_log)?;

    let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    let u = |v: &serde_json::Value, k: &str| v[k].as_u64().unwrap_or(0);
    let gates = outcome["gates"].as_array().cloned().unwrap_or_default();
    let gate_time = |g: Option<&serde_json::Value>| g.and_then(|g| g["t"].as_f64());
    let flown_lap = gate_time(gates.last())
        .zip(gate_time(gates.first()))
        .map(|(b, a)| b - a);
    // What the controller flew: the race, and from the switch on the replan it took.
    let flown_plan = match &seen.replan {
        Some((rest, at, _)) if u(&controller, "replans_flown") > 0 => {
            let spliced = crate::fly::splice(&traj, rest, *at);
            std::fs::write(&race, spliced.to_csv())
                .with_context(|| format!("cannot write {}", race.display()))?;
            spliced
        }
        _ => traj.clone(),
    };
    let traj = flown_plan;
    let planned_gates = sim::physics::Physics::new(
        &cfg.vehicle,
        Some(&cfg.track),
        cfg.track.start.position,
        &sim::SimSettings::default(),
    )
    .gate_times_along(
        &traj
            .samples
            .iter()
            .map(|s| (s.t, s.state.p))
            .collect::<Vec<_>>(),
    );
    let planned_lap = planned_gates
        .last()
        .zip(planned_gates.first())
        .map(|(b, a)| b.1 - a.1);
    let (mean_err, max_err) = (
        f(&controller, "mean_contour_err_m"),
        f(&controller, "max_contour_err_m"),
    );
    let overruns = u(&controller, "compute_overruns");
    let estimate_err = args
        .vision
        .then(|| estimate_error(&estimate_log, &flight_log))
        .flatten();
    let report = SitlReport {
        link,
        gates_passed: u(&outcome, "gates_passed"),
        gates_total: u(&outcome, "gates_total"),
        crashed: outcome["crashed"].as_bool().unwrap_or(true),
        crash: outcome["crash"].as_str().map(String::from),
        // The simulator's truth (disarmed on the ground, whole); a controller on a lossy
        // link may miss the heartbeat that shows the disarm.
        landed: outcome["landed"]
            .as_bool()
            .or_else(|| controller["landed"].as_bool())
            .unwrap_or(false),
        flown_time_s: flown_lap,
        planned_time_s: planned_lap,
        mean_err_m: mean_err,
        max_err_m: max_err,
        tick_p99_ms: f(&controller, "tick_compute_p99_ms"),
        deadline_misses: if args.lockstep {
            overruns
        } else {
            u(&controller, "deadline_misses")
        },
        planned_race_time_s: traj.duration(),
        first_to_last_gate_s: flown_lap,
        flight_time_s: f(&controller, "flight_time_s"),
        mean_contour_err_m: mean_err,
        max_contour_err_m: max_err,
        tick_compute_median_ms: f(&controller, "tick_compute_median_ms"),
        tick_compute_p99_ms: f(&controller, "tick_compute_p99_ms"),
        compute_overruns: overruns,
        held_commands: u(&controller, "held_commands"),
        measured_mass_kg: seen.measured_mass,
        estimated_mass_kg: seen.estimated_mass,
        planner_worker_exit: seen.worker_exit,
        replans_flown: u(&controller, "replans_flown"),
        refused_replans: u(&controller, "refused_replans"),
        replanned_stage: seen
            .replan
            .as_ref()
            .filter(|_| u(&controller, "replans_flown") > 0)
            .map(|(.., stage)| if *stage == 3 { "full" } else { "poly" }.into()),
        loop_allocations_per_tick: f(&controller, "loop_allocations_per_tick"),
        lockstep: args.lockstep,
        mismatch: args.mismatch,
        sim_clock_slip_s: f(&outcome, "clock_slip_s"),
        sim_clock_slips: u(&outcome, "clock_slips"),
        controller_error,
        perception: objectives.to_string(),
        planned_stage: if planned_stage == 3 { "full" } else { "poly" }.into(),
        stage3_fallback: (full_model || objectives.any()) && planned_stage != 3,
        planned_mean_uncertainty_m: crate::evaluate::evaluate_analytical(
            &traj,
            &cfg.track,
            &cfg.camera,
        )
        .uncertainty
        .mean,
        state_source: if args.vision { "vision" } else { "odometry" }.into(),
        estimate_lost: controller["estimate_lost"].as_str().map(String::from),
        link_degraded: controller["link_degraded"].as_str().map(String::from),
        link_latency_ms: controller["link_latency_ms"].as_f64(),
        // A failed controller printed no summary; its estimate's books are beside its log.
        estimate: Some(controller["estimate"].clone())
            .filter(|v| !v.is_null())
            .or_else(|| {
                let text = std::fs::read_to_string(estimate_log.with_extension("json")).ok()?;
                serde_json::from_str(&text).ok()
            }),
        mean_estimate_err_m: estimate_err.map(|e| e.0),
        max_estimate_err_m: estimate_err.map(|e| e.1),
        planner_load,
    };
    // The flight's record for the user: plan, ground truth, and the picture of both.
    let picture = write_flight_record(&args.out, &cfg.track, &traj, &dir.join("flight.csv"), {
        let first = |g: Option<&serde_json::Value>| gate_time(g);
        first(gates.first())
            .zip(planned_gates.first())
            .map(|(flown, planned)| flown - planned.1)
    });
    if let Err(e) = &picture {
        eprintln!(
            "flightd sim: the flight record in {}: {e:#}",
            args.out.display()
        );
    }
    if args.quiet {
    } else if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "{}: {}/{} gates{}, {}; race {:.2} s planned by stage {}{}{}",
            cfg.track.name,
            report.gates_passed,
            report.gates_total,
            report
                .crash
                .as_ref()
                .map(|c| format!(", crashed: {c}"))
                .unwrap_or_default(),
            if report.landed {
                "landed"
            } else {
                "NOT landed"
            },
            report.planned_race_time_s,
            if planned_stage == 3 { 3 } else { 2 },
            if report.stage3_fallback {
                " (stage 3 was asked for and not taken; the worker's log says why)"
            } else {
                ""
            },
            match (report.planned_time_s, report.flown_time_s) {
                (Some(p), Some(f)) =>
                    format!("; lap (first to last gate) {p:.2} s planned, {f:.2} s flown"),
                _ => String::new(),
            }
        );
        println!(
            "contouring error mean {:.3} m, max {:.3} m; tick compute median {:.3} ms, p99 {:.3} ms; {} deadline misses, {} held commands",
            report.mean_contour_err_m,
            report.max_contour_err_m,
            report.tick_compute_median_ms,
            report.tick_compute_p99_ms,
            report.deadline_misses,
            report.held_commands
        );
        if let Some(kg) = report.measured_mass_kg {
            println!(
                "the vehicle measured {kg:.3} kg against the {:.3} kg planned for: the rest of the race was replanned for it",
                cfg.vehicle.mass
            );
        }
        if report.replans_flown + report.refused_replans > 0 {
            println!(
                "replans in flight: {} flown, {} refused (they arrived after their switch time)",
                report.replans_flown, report.refused_replans
            );
        }
        if report.sim_clock_slips > 0 {
            println!(
                "the simulator woke up late {} times; its world stood still for {:.0} ms in all (the host, not the flight)",
                report.sim_clock_slips,
                report.sim_clock_slip_s * 1e3
            );
        }
        if let Ok(png) = &picture {
            println!("flight log and picture: {}", png.display());
        }
    }
    if let Some(e) = &report.controller_error {
        // A crash stops the simulator, which the controller sees as a lost link 3.5 s
        // later: the crash, on the same line, says which came first.
        let crash = report.crash.as_ref().map_or(String::new(), |c| {
            format!("; the simulator saw a crash: {c}")
        });
        eprintln!(
            "the controller stopped early: {e}{crash} (logs in {})",
            dir.display()
        );
    }
    let failed = report.crashed || report.gates_passed < report.gates_total || !report.landed;
    // A failed flight keeps its logs for the post-mortem.
    if args.keep.is_none() && !failed {
        let _ = std::fs::remove_dir_all(&dir);
    }
    Ok(report)
}

/// `flightd sim`: fly, report, and exit 3 when the flight failed.
pub fn run(args: &SimArgs) -> Result<()> {
    let report = fly(args)?;
    if failed(&report) {
        std::process::exit(3);
    }
    Ok(())
}

/// Not every gate, a crash, or not landed.
pub fn failed(report: &SitlReport) -> bool {
    report.crashed || report.gates_passed < report.gates_total || !report.landed
}
