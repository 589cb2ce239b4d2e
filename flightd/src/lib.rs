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
