//! `sim`: a simulated quadrotor that behaves like a PX4 flight controller on MAVLink.
//!
//! `sim --vehicle configs/vehicles/rpg.toml --track configs/tracks/split_s.toml`
//!
//! With no link flags it serves PX4 SITL's two links: the offboard API on 14580 (talking to
//! 14540, where MAVSDK and our controller listen) and the ground station on 18570 (talking to
//! 14550, where QGroundControl listens).

use anyhow::{Context, Result, bail};
use clap::Parser;
use hal::transport;
use model::config;
use sim::camera::{CameraSettings, CameraSim};
use sim::imu::{Imu, ImuSettings};
use sim::link::LinkMode;
use sim::{Sim, SimSettings};

/// PX4 SITL's offboard-API link (`mavlink start -u 14580 -o 14540 -m onboard`).
const PX4_SITL_OFFBOARD: &str = "udpin:0.0.0.0:14580,127.0.0.1:14540";
/// PX4 SITL's ground-station link (`mavlink start -u 18570 -o 14550`).
const PX4_SITL_GCS: &str = "udpin:0.0.0.0:18570,127.0.0.1:14550";
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

#[derive(Parser)]
#[command(
    name = "sim",
    version,
    about = "Software-in-the-loop quadrotor with built-in physics, speaking MAVLink like a PX4 flight controller"
)]
struct Cli {
    /// Vehicle file (the nominal vehicle; mismatch scales apply on top).
    #[arg(long)]
    vehicle: PathBuf,
    /// Track file: its gates are solid (collisions) and counted when passed; the vehicle
    /// starts on the ground below the track's start.
    #[arg(long)]
    track: Option<PathBuf>,
    /// An offboard-API link (PX4's onboard mode), repeatable: e.g. udpin:127.0.0.1:14540, or
    /// PX4 SITL's `udpin:0.0.0.0:14580,127.0.0.1:14540` (listen on 14580, talk to 14540
    /// until a peer speaks). Default: PX4 SITL's, unless `--gcs` alone is given.
    #[arg(long)]
    mavlink: Vec<String>,
    /// A ground-station link (PX4's normal mode with SITL's rates), repeatable. Default, when
    /// no link flag is given: `udpin:0.0.0.0:18570,127.0.0.1:14550`.
    #[arg(long)]
    gcs: Vec<String>,
    /// Optional `[sim]` settings file; flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Advance the physics only when a setpoint arrives (one `lockstep_step` per setpoint).
    #[arg(long)]
    lockstep: bool,
    #[arg(long)]
    seed: Option<u64>,
    #[arg(long)]
    mass_scale: Option<f64>,
    #[arg(long)]
    inertia_scale: Option<f64>,
    #[arg(long)]
    drag_scale: Option<f64>,
    /// Motor time constant [s].
    #[arg(long)]
    motor_time_constant: Option<f64>,
    /// Mean wind `x,y,z` [m/s] (world, z up).
    #[arg(
        long,
        value_delimiter = ',',
        num_args = 3,
        allow_negative_numbers = true
    )]
    wind: Option<Vec<f64>>,
    /// Gust standard deviation [m/s].
    #[arg(long)]
    gust_std: Option<f64>,
    /// Position noise of the reported state [m].
    #[arg(long)]
    position_noise: Option<f64>,
    /// Stop after this much simulated time [s] (default: run until killed).
    #[arg(long)]
    duration: Option<f64>,
    /// Stop once the vehicle has flown (armed) and is disarmed again.
    #[arg(long)]
    until_disarmed: bool,
    /// At exit, write the ground-truth flight log (CSV, 100 Hz of simulated time) here.
    #[arg(long)]
    log: Option<PathBuf>,
    /// At exit, print one JSON object with the flight's outcome (gates, crash, time).
    #[arg(long)]
    json: bool,
    /// Mount this camera (a camera file) with a gate detector behind it, publishing each
    /// frame's gate corners (`GateDetections`) over iceoryx2 for the flight stack's
    /// instance `--ipc-instance`, as a detector node on the companion computer would.
    #[arg(long)]
    camera: Option<PathBuf>,
    /// The flight-stack instance whose detection service the camera publishes on.
    #[arg(long, default_value = "flightd")]
    ipc_instance: String,
    /// Camera frames per second.
    #[arg(long, default_value_t = CameraSettings::default().rate_hz)]
    camera_rate: f64,
    /// From exposure to the detections' release [s].
    #[arg(long, default_value_t = CameraSettings::default().latency_s)]
    camera_latency: f64,
    /// Probability that a corner in view is not detected.
    #[arg(long, default_value_t = CameraSettings::default().miss_probability)]
    miss_probability: f64,
    /// False detections per true one.
    #[arg(long, default_value_t = CameraSettings::default().false_rate)]
    false_rate: f64,
    /// Let corners behind nearer gates' frames be seen (no occlusion).
    #[arg(long)]
    no_occlusion: bool,
    /// Simulate the accelerometer's errors on HIGHRES_IMU: a constant bias, a scale-factor
    /// and misalignment error and white noise per reading, drawn from the seed (without it,
    /// HIGHRES_IMU reports the true mean specific force).
    #[arg(long)]
    imu_errors: bool,
    /// Standard deviation of each entry of the scale-factor and misalignment matrix (with
    /// `--imu-errors`).
    #[arg(long, default_value_t = ImuSettings::default().scale_sigma)]
    imu_scale_sigma: f64,
    /// Standard deviation of the accelerometer's bias per axis [m/s²] (with `--imu-errors`).
    #[arg(long, default_value_t = ImuSettings::default().bias_sigma)]
    imu_bias_sigma: f64,
    /// Exit when the parent process dies (test harnesses; Linux only).
    #[arg(long, hide = true)]
    exit_with_parent: bool,
}

fn settings(cli: &Cli) -> Result<SimSettings> {
    let mut s = match &cli.config {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read {}", p.display()))?;
            SimSettings::from_toml(&text).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?
        }
        None => SimSettings::default(),
    };
    if let Some(v) = cli.seed {
        s.seed = v;
    }
    for (slot, v) in [
        (&mut s.mass_scale, cli.mass_scale),
        (&mut s.inertia_scale, cli.inertia_scale),
        (&mut s.drag_scale, cli.drag_scale),
        (&mut s.motor_time_constant, cli.motor_time_constant),
        (&mut s.gust_std, cli.gust_std),
        (&mut s.position_noise, cli.position_noise),
    ] {
        if let Some(v) = v {
            *slot = v;
        }
    }
    if let Some(w) = &cli.wind {
        s.wind = [w[0], w[1], w[2]];
    }
    s.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(s)
}

/// Set by SIGTERM / SIGINT: the service loop ends and the summary is still written (a
/// supervisor that stops the simulator, `flightd sim` after a flight that never landed,
/// still gets its account of the flight).
static STOP: std::sync::OnceLock<Arc<AtomicBool>> = std::sync::OnceLock::new();

extern "C" fn on_stop_signal(_: libc::c_int) {
    // An atomic store only: safe in a signal handler.
    if let Some(stop) = STOP.get() {
        stop.store(true, Ordering::Relaxed);
    }
}

fn stop_on_signals() -> Arc<AtomicBool> {
    let stop = STOP
        .get_or_init(|| Arc::new(AtomicBool::new(false)))
        .clone();
    for signal in [libc::SIGTERM, libc::SIGINT] {
        // SAFETY: the handler only stores to an atomic that lives for the whole process.
        unsafe {
            libc::signal(signal, on_stop_signal as *const () as libc::sighandler_t);
        }
    }
    stop
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    if cli.exit_with_parent {
        // SAFETY: prctl with PR_SET_PDEATHSIG takes a signal number and has no memory effects.
        unsafe {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
        }
    }
    let vehicle = config::load_vehicle(&cli.vehicle)?;
    let track = cli
        .track
        .as_ref()
        .map(|p| config::load_track(p))
        .transpose()?;
    let settings = settings(&cli)?;
    if let Some(d) = cli.duration
        && !(d.is_finite() && d > 0.0)
    {
        bail!("--duration must be a positive number of seconds");
    }
    let (onboard, gcs) = if cli.mavlink.is_empty() && cli.gcs.is_empty() {
        (
            vec![PX4_SITL_OFFBOARD.to_string()],
            vec![PX4_SITL_GCS.to_string()],
        )
    } else {
        (cli.mavlink.clone(), cli.gcs.clone())
    };
    let seed = settings.seed;
    let mut sim = Sim::new(&vehicle, track.as_ref(), settings);
    if cli.imu_errors {
        let imu = ImuSettings {
            scale_sigma: cli.imu_scale_sigma,
            bias_sigma: cli.imu_bias_sigma,
            ..ImuSettings::default()
        };
        if !(imu.scale_sigma >= 0.0 && imu.scale_sigma < 0.5 && imu.bias_sigma >= 0.0) {
            bail!("--imu-scale-sigma must be in [0, 0.5) and --imu-bias-sigma non-negative");
        }
        sim.set_imu(Imu::new(imu, vehicle.gravity, seed));
    }
    // The camera's publisher lives as long as the serving loop.
    let mut publisher = None;
    if let Some(path) = &cli.camera {
        let Some(track) = &track else {
            bail!("--camera needs --track: the detector finds the track's gates");
        };
        let camera = config::load_camera(path)?;
        let camera_settings = CameraSettings {
            rate_hz: cli.camera_rate,
            latency_s: cli.camera_latency,
            miss_probability: cli.miss_probability,
            false_rate: cli.false_rate,
            occlusion: !cli.no_occlusion,
        };
        camera_settings
            .validate()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        sim.set_camera(CameraSim::new(camera, track, camera_settings, seed));
        let node = ipc::node("sim-camera")?;
        let port = ipc::detections::detection_publisher(&node, &cli.ipc_instance)?;
        publisher = Some((node, port));
    }
    let mut transports = Vec::new();
    for (i, (address, mode)) in onboard
        .iter()
        .map(|a| (a, LinkMode::Onboard))
        .chain(gcs.iter().map(|a| (a, LinkMode::GroundStation)))
        .enumerate()
    {
        transports.push(
            transport::open(address)
                .with_context(|| format!("cannot serve MAVLink on {address}"))?,
        );
        // Link 0 exists from the start (onboard); the rest are added in order.
        if i == 0 && mode != LinkMode::Onboard {
            bail!("the first link must be an offboard-API link (--mavlink)");
        }
        if i > 0 {
            sim.add_link(mode);
        }
    }
    if cli.log.is_some() {
        sim.enable_log(0.01);
    }
    tracing::info!(
        vehicle = vehicle.name,
        track = track.as_ref().map(|t| t.name.as_str()).unwrap_or("none"),
        links = ?onboard.iter().chain(&gcs).collect::<Vec<_>>(),
        lockstep = cli.lockstep,
        "sim ready"
    );

    let mut links: Vec<&mut dyn transport::Transport> =
        transports.iter_mut().map(|t| t.as_mut() as _).collect();
    let mut dropped = 0u64;
    let stop = stop_on_signals();
    let served = sim::serve::run_with_camera(
        &mut sim,
        &mut links,
        &sim::serve::ServeOptions {
            lockstep: cli.lockstep,
            duration: cli.duration,
            stop: Some(stop.clone()),
            until_disarmed: cli.until_disarmed,
        },
        &mut |frame| {
            if let Some((_, port)) = &publisher
                && ipc::detections::publish(port, frame).is_err()
            {
                dropped += 1;
            }
        },
    );
    if dropped > 0 {
        tracing::warn!(dropped, "camera frames the detection service did not take");
    }
    let passed = sim.physics.gates_passed().len();
    if let (Some(path), Some(csv)) = (&cli.log, sim.log_csv()) {
        std::fs::write(path, csv)
            .with_context(|| format!("cannot write the flight log {}", path.display()))?;
    }
    if cli.json {
        let outcome = serde_json::json!({
            "gates_passed": passed,
            "gates_total": sim.physics.gates_total(),
            "crashed": sim.physics.crash().is_some(),
            "crash": sim.physics.crash().map(|c| c.to_string()),
            "sim_time_s": sim.time(),
            "clock_slip_s": served.clock_slip_s,
            "clock_slips": served.clock_slips,
            "stopped_by_signal": stop.load(Ordering::Relaxed),
            // The truth of the landing: disarmed, on the ground, whole (a controller on a
            // lossy link may miss the heartbeat that says so).
            "landed": !sim.fc.armed() && sim.physics.on_ground() && sim.physics.crash().is_none(),
            "gates": sim.physics.gates_passed()
                .map(|(name, t)| serde_json::json!({"gate": name, "t": t}))
                .collect::<Vec<_>>(),
        });
        println!("{outcome}");
    }
    tracing::info!(
        time = sim.time(),
        gates_passed = passed,
        gates_total = sim.physics.gates_total(),
        crashed = sim.physics.crash().is_some(),
        "sim stopped"
    );
    Ok(())
}
