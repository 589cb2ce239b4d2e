//! The flight daemon as a library: supervision of the flight processes, the ground-station
//! link, the MAVLink router and the ground commands as pure state machines
//! ([`daemon::commands`]), the mass-replan rule ([`mass_check`]), and configuration checks
//! ([`check`]). The `flightd` binary wires them; the lab tools (`flightd-lab`: plan, fly,
//! sim, bench, evaluate) use the same pieces without the daemon linking theirs (plotting,
//! the counting allocator).

pub mod check;
pub mod children;
pub mod daemon;
pub mod mass_check;

/// Log to stderr at `default` level unless `RUST_LOG` says otherwise (both binaries).
pub fn init_logging(default: &str) {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| default.into()),
        )
        .with_writer(std::io::stderr)
        .init();
}
