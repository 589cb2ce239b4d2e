//! Software-in-the-loop drone. [`physics`] is the world, [`fc`] the simulated flight
//! controller, [`endpoint`] its MAVLink face, [`Sim`] ties them together for the `sim`
//! binary, and [`lockstep::LockstepHal`] drives it in-process for deterministic tests.
//! [`imu`] is the accelerometer a visual-inertial estimate integrates.

pub mod fc;
pub mod flight_log;
pub mod imu;
pub mod lockstep;
pub mod physics;

pub mod serve;
pub mod settings;

pub use settings::SimSettings;
pub mod sim;

pub use sim::Sim;
#[cfg(test)]
mod sim_tests;
