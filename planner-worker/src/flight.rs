//! The plan a flight tracks, as flightd, the worker process and the tests request it: stage
//! 2 with a thrust and rate margin for the controller, and the gates shrunk (and their frames
//! cleared) by more than the vehicle's radius. A trajectory at the limits leaves the
//! controller nothing to correct with; one that only crosses the gate planes can clip a frame
//! just before or after (`Track::with_frame_clearance`).

use crate::poly::planner::{PlanError, PolySettings, plan};
use model::Vehicle;
use model::track::{Mode, Track};
use model::trajectory::Trajectory;

/// How to plan for flight, with the defaults `flightd fly` and `flightd sim` use.
#[derive(Clone, Debug)]
pub struct FlightPlanSettings {
    /// Fraction of the rotor-thrust and body-rate limits kept in reserve (default 0.08).
    pub margin: f64,
    /// Clearance beyond the collision radius from gate frames [m] (default 0.1).
    pub gate_clearance: f64,
    /// Output sample spacing [s] (default 0.01: the controller's rate).
    pub dt: f64,
    pub poly: PolySettings,
}

impl Default for FlightPlanSettings {
    fn default() -> Self {
        FlightPlanSettings {
            margin: 0.08,
            gate_clearance: 0.1,
            dt: 0.01,
            poly: PolySettings::default(),
        }
    }
}

/// A planned flight: the sampled trajectory, its duration and the computation time.
#[derive(Clone, Debug)]
pub struct FlightPlan {
    pub trajectory: Trajectory,
    pub total_time: f64,
    pub compute_time: f64,
}

pub fn plan_for_flight(
    vehicle: &Vehicle,
    track: &Track,
    mode: Mode,
    settings: &FlightPlanSettings,
) -> Result<FlightPlan, PlanError> {
    let planning = Vehicle {
        collision_radius: vehicle.collision_radius + settings.gate_clearance,
        ..vehicle.clone()
    };
    let planned = plan(
        &planning,
        &track.with_frame_clearance(planning.collision_radius),
        mode,
        &PolySettings {
            margin: settings.margin,
            ..settings.poly.clone()
        },
    )?;
    Ok(FlightPlan {
        trajectory: planned.stage2.sample(vehicle, planned.yaw, settings.dt),
        total_time: planned.stage2.duration(),
        compute_time: planned.compute_time,
    })
}
