//! Software-in-the-loop drone. [`physics`] is the world, [`fc`] the simulated flight
//! controller with PX4's [`params`], [`protocol`] and [`telemetry`] its MAVLink face on each
//! [`link`], [`Sim`] ties them together for the `sim` binary, and [`lockstep::LockstepHal`]
//! drives it in-process for deterministic tests. [`imu`] is the accelerometer a
//! visual-inertial estimate integrates.

pub mod camera;
pub mod fc;
pub mod flight_log;
pub mod imu;
pub mod link;
pub mod lockstep;
pub mod params;
pub mod physics;
pub mod protocol;
pub mod telemetry;

pub mod serve;
pub mod settings;

pub use settings::SimSettings;
pub mod sim;

pub use sim::{Outgoing, Sim};
#[cfg(test)]
mod protocol_tests;
#[cfg(test)]
mod sim_tests;
