//! The shared vehicle and world model of the flight stack.
//!
//! Everything here is pure computation with no I/O beyond parsing strings handed in by the
//! caller: the planner, the controller and the simulator all link this crate so that they
//! share one set of equations.
//!
//! Conventions (used throughout the workspace):
//! - World frame: x, y horizontal, **z up**, gravity `[0, 0, -g]`.
//! - Body frame: **FLU** (x forward, y left, z up); the collective thrust acts along body +z.
//! - Quaternions are `[w, x, y, z]` and rotate body vectors into the world (`v_w = R(q) v_b`).
//! - SI units everywhere in code; angles in configuration files are degrees.
//! - MAVLink's NED/FRD frames appear only in the `hal` and `sim` crates.

pub mod camera;
pub mod config;
pub mod dynamics;
pub mod flatness;
pub mod geometry;
pub mod import;
pub mod jet;
pub mod math;
pub mod perception;
pub mod rng;
pub mod solid_gate;
pub mod spec;
pub mod state;
pub mod track;
pub mod track_gen;
pub mod trajectory;
pub mod vehicle;

pub use camera::Camera;
pub use dynamics::{Dynamics, Input, StateVector};
pub use state::State;
pub use track::Track;
pub use vehicle::Vehicle;
