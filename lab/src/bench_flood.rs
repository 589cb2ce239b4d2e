//! `flightd bench flood`: the shipped daemon under a flood on its ground-station port.
//! Each run is one `flightd run` flying split_s twice in real time, first without and then
//! with `--rate` datagrams a second on flightd's ground-station port for the whole flight
//! (`flood.rs`'s mix): the controller's tick p99 of the two, the telemetry the ground
//! station still receives, and the router's once-a-second flood reports.

use crate::bench::finite_median as median;
use crate::daemon_session::{FlightOutcome, Session, SessionOptions};
use crate::flood::{Flood, FloodCounts};
use anyhow::{Context, Result, bail};
use serde::Serialize;
use std::time::Duration;

#[derive(clap::Args, Debug)]
pub struct BenchFloodArgs {
    /// Runs (pairs of flights; medians are reported).
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    /// The flood's datagrams a second.
    #[arg(long, default_value_t = 10_000.0)]
    pub rate: f64,
    /// What the daemon plans for (`flightd run --perception`).
    #[arg(long, default_value = "none")]
    pub perception: String,
    #[arg(long)]
    pub json: bool,
}

/// One flight's figures.
#[derive(Serialize, Debug, Clone)]
struct FlightFigures {
    passed: bool,
    gates_passed: u64,
    tick_p99_ms: f64,
    tick_median_ms: f64,
    /// Frames a second the ground station received while the vehicle flew.
    telemetry_per_s: f64,
}

/// The figures `flightd bench flood` prints (JSON field names are a contract).
#[derive(Serialize, Debug)]
struct FloodBench {
    runs: usize,
    rate_per_s: f64,
    /// Median over runs of the tick p99, unflooded (baseline) and flooded [ms] ...
    baseline_tick_p99_ms: f64,
    flooded_tick_p99_ms: f64,
    /// ... and of each run's flooded / unflooded ratio.
    tick_p99_ratio: f64,
    baseline_telemetry_per_s: f64,
    flooded_telemetry_per_s: f64,
    /// Flights that passed every gate and landed, of `runs` each.
    baseline_passed: usize,
    flooded_passed: usize,
    /// What the floods sent, and the rate they kept (median).
    flood_sent: u64,
    flood_rate_kept_per_s: f64,
    /// The router's "refused or dropped in the last second" lines during the flooded
    /// flights, and the flooded flights' seconds: about one a second, never one a frame.
    flood_log_lines: usize,
    flooded_seconds: f64,
    flights: Vec<(FlightFigures, FlightFigures)>,
}

/// A flight's figures; a flight whose controller wrote no summary (it failed) has no tick
/// figures (NaN) and counts as failed.
fn figures(o: &FlightOutcome) -> FlightFigures {
    let tick = |key: &str| o.summary_figure(key);
    FlightFigures {
        passed: o.passed() && o.summary.is_some(),
        gates_passed: o.gates_passed,
        tick_p99_ms: tick("tick_compute_p99_ms"),
        tick_median_ms: tick("tick_compute_median_ms"),
        telemetry_per_s: o.telemetry_frames as f64 / o.race_s.max(1e-9),
    }
}

pub fn run(args: &BenchFloodArgs) -> Result<()> {
    if args.runs == 0 {
        bail!("--runs must be at least 1");
    }
    let mut flights = Vec::new();
    let mut floods: Vec<FloodCounts> = Vec::new();
    let (mut log_lines, mut flooded_seconds) = (0usize, 0.0);
    for run in 0..args.runs {
        let mut session = Session::start(&SessionOptions {
            name: format!("flood-{run}"),
            lockstep: false,
            perception: args.perception.clone(),
            proxy: false,
            config: "configs/flightd.toml".into(),
            vehicle_params: Vec::new(),
        })?;
        session.wait_ready(Duration::from_secs(180))?;
        let calm = session.fly(&mut |_, _| {})?;
        let before = session.log_lines("in the last second").len();
        let target = session.flightd.context("flightd's ground-station port")?;
        let flood = Flood::start(target, args.rate, run as u64 + 1)?;
        let flooded = session.fly(&mut |_, _| {})?;
        let counts = flood.stop();
        log_lines += session.log_lines("in the last second").len() - before;
        flooded_seconds += counts.seconds;
        floods.push(counts);
        let pair = (figures(&calm), figures(&flooded));
        if !args.json {
            eprintln!(
                "run {}: tick p99 {:.3} ms calm, {:.3} ms flooded ({:.0} datagrams/s sent); telemetry {:.0}/s and {:.0}/s; gates {} and {}",
                run + 1,
                pair.0.tick_p99_ms,
                pair.1.tick_p99_ms,
                counts.per_s,
                pair.0.telemetry_per_s,
                pair.1.telemetry_per_s,
                pair.0.gates_passed,
                pair.1.gates_passed
            );
        }
        let clean = pair.0.passed && pair.1.passed;
        flights.push(pair);
        session.finish_run(run, clean)?;
    }
    let bench = FloodBench {
        runs: args.runs,
        rate_per_s: args.rate,
        baseline_tick_p99_ms: median(flights.iter().map(|f| f.0.tick_p99_ms).collect()),
        flooded_tick_p99_ms: median(flights.iter().map(|f| f.1.tick_p99_ms).collect()),
        tick_p99_ratio: median(
            flights
                .iter()
                .map(|f| f.1.tick_p99_ms / f.0.tick_p99_ms)
                .collect(),
        ),
        baseline_telemetry_per_s: median(flights.iter().map(|f| f.0.telemetry_per_s).collect()),
        flooded_telemetry_per_s: median(flights.iter().map(|f| f.1.telemetry_per_s).collect()),
        baseline_passed: flights.iter().filter(|f| f.0.passed).count(),
        flooded_passed: flights.iter().filter(|f| f.1.passed).count(),
        flood_sent: floods.iter().map(|c| c.sent).sum(),
        flood_rate_kept_per_s: median(floods.iter().map(|c| c.per_s).collect()),
        flood_log_lines: log_lines,
        flooded_seconds,
        flights,
    };
    if args.json {
        println!("{}", serde_json::to_string(&bench)?);
    } else {
        println!(
            "{} runs, {:.0} datagrams/s on flightd's ground-station port (kept {:.0}/s):",
            bench.runs, bench.rate_per_s, bench.flood_rate_kept_per_s
        );
        println!(
            "  tick p99 median {:.3} ms calm (baseline), {:.3} ms flooded: ratio {:.3}",
            bench.baseline_tick_p99_ms, bench.flooded_tick_p99_ms, bench.tick_p99_ratio
        );
        println!(
            "  telemetry at the ground station {:.0} frames/s calm, {:.0} flooded; every gate and landed: {}/{} calm, {}/{} flooded",
            bench.baseline_telemetry_per_s,
            bench.flooded_telemetry_per_s,
            bench.baseline_passed,
            bench.runs,
            bench.flooded_passed,
            bench.runs
        );
        println!(
            "  the router logged the flood {} times in {:.0} s of it",
            bench.flood_log_lines, bench.flooded_seconds
        );
    }
    Ok(())
}
