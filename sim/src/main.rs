//! `sim`: a simulated quadrotor that behaves like a PX4 flight controller on MAVLink.
//!
//! `sim --vehicle configs/vehicles/rpg.toml --track configs/tracks/split_s.toml --mavlink udpin:127.0.0.1:14540`

use anyhow::{Context, Result, bail};
use clap::Parser;
use hal::transport;
use model::config;
use sim::{Sim, SimSettings};
use std::path::PathBuf;
use std::time::{Duration, Instant};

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
    /// MAVLink address to serve, e.g. udpin:127.0.0.1:14540.
    #[arg(long, default_value = "udpin:127.0.0.1:14540")]
    mavlink: String,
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
    if let Some(d) = cli.duration {
        if !(d.is_finite() && d > 0.0) {
            bail!("--duration must be a positive number of seconds");
        }
    }
    let mut link = transport::open(&cli.mavlink)
        .with_context(|| format!("cannot serve MAVLink on {}", cli.mavlink))?;
    let lockstep_step = settings.lockstep_step;
    let mut sim = Sim::new(&vehicle, track.as_ref(), settings);
    tracing::info!(
        vehicle = vehicle.name,
        track = track.as_ref().map(|t| t.name.as_str()).unwrap_or("none"),
        mavlink = cli.mavlink,
        lockstep = cli.lockstep,
        "sim ready"
    );

    let mut buf = vec![0u8; 4096];
    let mut out: Vec<Vec<u8>> = Vec::new();
    let started = Instant::now();
    let mut last_log = 0.0;
    let mut last_announce = Instant::now();
    loop {
        if cli.duration.is_some_and(|d| sim.time() >= d) {
            break;
        }
        let timeout = if cli.lockstep {
            Duration::from_millis(100)
        } else {
            // Sleep in the socket until the next physics step is due.
            let due = sim.time() + sim.physics.dt();
            Duration::from_secs_f64((due - started.elapsed().as_secs_f64()).max(0.0))
        };
        let n = match link.recv(&mut buf, timeout) {
            Ok(n) => n,
            Err(e) => {
                tracing::warn!("receive error: {e}");
                std::thread::sleep(Duration::from_millis(10));
                0
            }
        };
        let got = if n > 0 {
            sim.receive(&buf[..n], &mut out)
        } else {
            Default::default()
        };
        if cli.lockstep {
            if got.setpoints > 0 {
                sim.advance(lockstep_step * got.setpoints as f64);
                sim.telemetry(&mut out, true);
            } else if last_announce.elapsed() > Duration::from_millis(200) {
                // Time stands still; keep telling clients we are here.
                last_announce = Instant::now();
                sim.announce(&mut out);
            }
        } else {
            let wall = started.elapsed().as_secs_f64();
            let mut stepped = false;
            while sim.time() + sim.physics.dt() <= wall {
                sim.step();
                stepped = true;
            }
            if stepped {
                sim.sample_report();
            }
            sim.telemetry(&mut out, false);
        }
        for datagram in out.drain(..) {
            // Before any client has spoken there is nobody to send to: not an error.
            let _ = link.send(&datagram);
        }
        if sim.time() - last_log >= 1.0 {
            last_log = sim.time();
            let s = sim.physics.state();
            tracing::info!(
                time = format!("{:.1}", sim.time()),
                position = format!("[{:.2}, {:.2}, {:.2}]", s.p.x, s.p.y, s.p.z),
                speed = format!("{:.2}", s.v.norm()),
                armed = sim.fc.armed(),
                mode = ?sim.fc.mode(),
                rx_errors = sim.rx.errors(),
                "state"
            );
        }
    }
    let passed = sim.physics.gates_passed().len();
    tracing::info!(
        time = sim.time(),
        gates_passed = passed,
        gates_total = sim.physics.gates_total(),
        crashed = sim.physics.crash().is_some(),
        "sim stopped"
    );
    Ok(())
}
