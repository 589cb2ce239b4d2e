//! `flightd-lab`: the lab's commands, run as `flightd plan`, `flightd fly`, `flightd sim`,
//! `flightd evaluate`, `flightd bench ...`, `flightd track import`, `flightd vehicle import`
//! (the `flightd` daemon binary hands them here). Subcommands parse arguments, read files
//! and print; the work is done by the libraries, and every flight is the shipped mission
//! runner's.

mod bench;
mod bench_controller;
mod bench_flood;
mod bench_peer;
mod bench_perception;
mod bench_planner_load;
mod bench_random;
mod bench_replan;
mod bench_router;
mod bench_soak;
mod bench_vision;
mod daemon_session;
mod evaluate;
mod flood;
mod fly;
mod fly_vision;
mod lab_flight;
mod link_impairment;
mod plan;
mod plot;
mod sitl;
mod vision_plot;

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

#[global_allocator]
static ALLOCATOR: controller::alloc_count::Counting = controller::alloc_count::Counting;

#[derive(Parser)]
#[command(
    name = "flightd",
    bin_name = "flightd",
    version,
    about = "Perception-aware time-optimal flight stack for racing quadrotors"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Track files: import from peer formats.
    Track {
        #[command(subcommand)]
        action: ImportAction,
    },
    /// Fly a planned track with the shipped flight loop (the mission runner, the
    /// configuration's command mode) in the in-process lockstep simulator.
    Fly(fly::FlyArgs),
    /// Plan a time-optimal trajectory through a track and print its figures.
    Plan(plan::PlanArgs),
    /// The perception figures of a trajectory CSV: analytical and Monte-Carlo PnP position
    /// uncertainty every 0.05 s and the visible gates (and their pictures with --plot).
    Evaluate(evaluate::EvaluateArgs),
    /// The full software-in-the-loop flight: plan, start `sim` and `controller`, take off,
    /// race, land, report.
    Sim(sitl::SimArgs),
    /// Benchmarks that print medians over several runs against a baseline from the same run.
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
    /// Vehicle files: import from peer formats.
    Vehicle {
        #[command(subcommand)]
        action: ImportAction,
    },
}

#[derive(Subcommand)]
enum BenchWhat {
    /// The polynomial planner (stages 1–2) on the reference tracks.
    Plan(bench::BenchPlanArgs),
    /// The shipped flight loop's tick over split_s missions, and allocations in flight.
    Controller(bench_controller::BenchControllerArgs),
    /// The seed's Table III: split_s planned time-only and with each perception
    /// combination, in TOWP and TOGT, with the perception figures.
    Perception(bench_perception::BenchPerceptionArgs),
    /// Vision in the loop: each perception objective's plan flown on a visual-inertial
    /// estimate over many seeds and accelerometer scale errors; success rates.
    Vision(bench_vision::BenchVisionArgs),
    /// What flightd's MAVLink router adds to the controller's setpoint → state round trip.
    Router(bench_router::BenchRouterArgs),
    /// The shipped daemon flying split_s in real time with and without a flood on its
    /// ground-station port: tick p99, telemetry, the flood's reports.
    Flood(bench_flood::BenchFloodArgs),
    /// The shipped daemon flying split_s flight after flight in lockstep, each with a seeded
    /// fault: outcomes, orphans, leftover shared memory, flightd's memory and descriptors.
    Soak(bench_soak::BenchSoakArgs),
    /// The shipped daemon flying split_s in real time beside its idle worker, then beside a
    /// worker planning stage 3 on both cores: the controller's tick p99 of the two.
    PlannerLoad(bench_planner_load::BenchPlannerLoadArgs),
    /// Full-model replans in flight: the shipped stage-3 plan replanned warm from switch
    /// points over its first lap, against a cold stage-3 solve from the same states.
    Replan(bench_replan::BenchReplanArgs),
}

#[derive(Subcommand)]
enum ImportAction {
    /// Convert a TOGT-Planner or CPC YAML file to our TOML, written to stdout.
    Import {
        file: PathBuf,
        /// Name of the imported track or vehicle (default: the file stem).
        #[arg(long)]
        name: Option<String>,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // The one-shot commands print their results and only log warnings (the in-process
    // simulator of `fly` would otherwise narrate every gate).
    flightd::init_logging("warn");
    match cli.command {
        Command::Bench {
            what: BenchWhat::Controller(args),
        } => exit_code(bench_controller::run(&args)),
        Command::Bench {
            what: BenchWhat::Perception(args),
        } => exit_code(bench_perception::run(&args)),
        Command::Bench {
            what: BenchWhat::Vision(args),
        } => exit_code(bench_vision::run(&args)),
        Command::Bench {
            what: BenchWhat::Plan(args),
        } => exit_code(bench::run(&args)),
        Command::Bench {
            what: BenchWhat::Router(args),
        } => exit_code(bench_router::run(&args)),
        Command::Bench {
            what: BenchWhat::Flood(args),
        } => exit_code(bench_flood::run(&args)),
        Command::Bench {
            what: BenchWhat::Soak(args),
        } => exit_code(bench_soak::run(&args)),
        Command::Bench {
            what: BenchWhat::PlannerLoad(args),
        } => exit_code(bench_planner_load::run(&args)),
        Command::Bench {
            what: BenchWhat::Replan(args),
        } => exit_code(bench_replan::run(&args)),
        Command::Evaluate(args) => exit_code(evaluate::run_evaluate(&args)),
        Command::Fly(args) => exit_code(fly::run(&args)),
        Command::Sim(args) => exit_code(sitl::run(&args)),
        Command::Plan(args) => exit_code(plan::run(&args)),
        Command::Track {
            action: ImportAction::Import { file, name },
        } => import(&file, name, model::import::import_track),
        Command::Vehicle {
            action: ImportAction::Import { file, name },
        } => import(&file, name, model::import::import_vehicle),
    }
}

/// A command's result as the process's exit: 0, or 2 with the error and its causes.
fn exit_code(result: anyhow::Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

type Importer = fn(&str, &str, &str) -> Result<String, model::import::ImportError>;

fn import(file: &std::path::Path, name: Option<String>, importer: Importer) -> ExitCode {
    let shown = file.display().to_string();
    let text = match std::fs::read_to_string(file) {
        Ok(t) => t,
        Err(e) => {
            eprintln!("error: {shown}: cannot read: {e}");
            return ExitCode::from(2);
        }
    };
    let name = name.unwrap_or_else(|| {
        file.file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "imported".into())
    });
    let source = file
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or(shown.clone());
    match importer(&text, &name, &source) {
        Ok(toml) => {
            print!("{toml}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {shown}: {e}");
            ExitCode::from(2)
        }
    }
}
