//! `flightd`: the flight daemon (`flightd run`, the systemd service) and configuration checks
//! (`flightd check`). The lab's commands (plan, fly, sim, evaluate, bench, track, vehicle)
//! live in `flightd-lab`, beside this binary; `flightd <lab command>` runs it, so that users
//! and scripts keep one name while the daemon links neither plotting nor the lab's counting
//! allocator.

use clap::{Parser, Subcommand};
use flightd::{check, daemon};
use std::ffi::OsString;
use std::path::PathBuf;
use std::process::ExitCode;

/// The lab's commands, run by `flightd-lab` (shown in `flightd --help`).
const LAB_COMMANDS: &str =
    "Lab commands (run by flightd-lab beside this binary; `flightd <command> --help`):
  plan      Plan a time-optimal trajectory through a track and print its figures
  fly       Fly a planned track with the shipped flight loop in the in-process lockstep simulator
  sim       The full software-in-the-loop flight: plan, start sim and controller, race, land
  evaluate  The perception figures of a trajectory CSV
  bench     Benchmarks (plan, controller, perception, vision, router): medians against a baseline
  track     Track files: import from peer formats
  vehicle   Vehicle files: import from peer formats";

#[derive(Parser)]
#[command(
    name = "flightd",
    version,
    about = "Perception-aware time-optimal flight stack for racing quadrotors",
    after_help = LAB_COMMANDS,
    allow_external_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Validate configuration files (vehicle, camera, track or daemon; the kind is detected)
    /// and print one summary line per file. Exit 0 when all are valid, 2 otherwise.
    Check {
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
    /// The daemon: supervise the planner worker (and with --fly the controller), notify
    /// systemd, stop cleanly on SIGTERM.
    Run(daemon::RunArgs),
    #[command(external_subcommand)]
    Lab(Vec<OsString>),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Command::Lab(args) = &cli.command {
        return lab(args);
    }
    // The daemon logs what it does; a check prints its results and only logs warnings.
    let default = if matches!(cli.command, Command::Run(_)) {
        "info"
    } else {
        "warn"
    };
    flightd::init_logging(default);
    match cli.command {
        Command::Check { files } => check::run(&files),
        Command::Run(args) => match daemon::run(&args) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("error: {e:#}");
                ExitCode::from(2)
            }
        },
        Command::Lab(_) => unreachable!("handled above"),
    }
}

/// Replace this process with `flightd-lab` and the same arguments (its exit is ours).
fn lab(args: &[OsString]) -> ExitCode {
    use std::os::unix::process::CommandExt;
    let path = match flightd::children::sibling("flightd-lab") {
        Ok(path) => path,
        Err(e) => {
            eprintln!(
                "error: `{}` is a lab command: {e:#}",
                args[0].to_string_lossy()
            );
            return ExitCode::from(2);
        }
    };
    let e = std::process::Command::new(&path).args(args).exec();
    eprintln!("error: cannot run {}: {e}", path.display());
    ExitCode::from(2)
}
