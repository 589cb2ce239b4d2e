//! A lab flight: the shipped mission runner (`controller::mission_runner`) flying a race in
//! the in-process lockstep simulator, with the command mode of the configuration, from the
//! ground (take-off, hover, race, hover, the flight controller's landing), while a recorder
//! measures the race against its plan. `flightd fly`, `flightd bench controller` and
//! `flightd bench vision` fly this; only the recorder and the world are the lab's.

use crate::fly_vision::{VisionSetup, VisionState, mount};
use anyhow::{Context, Result};
use controller::control_loop::{
    ControlLoop, FixedTrajectory, LoopSettings, Measured, MockClock, Tick, neutral_command,
};
use controller::mission::{MissionSettings, mission, yaw_of};
use controller::mission_runner::{FlightSummary, Flow, MissionRunner, RunnerSettings, Supervisor};
use controller::mpctc::{Mpctc, MpctcSettings, TrackingWeights};
use controller::reference::{ClosestPoint, closest_time};
use hal::{FlightController, Hal};
use model::config::ControllerSettings;
use model::spec::CommandKind;
use model::trajectory::Trajectory;
use nalgebra::Vector3;
use serde::Serialize;
use sim::lockstep::LockstepHal;
use sim::{Sim, SimSettings};
use std::time::Duration;

/// How a lab flight flies: the simulated world, the law and its command, what the
/// controller measures.
pub struct FlyOptions<'a> {
    pub sim: SimSettings,
    /// The standard MPC instead of MPCTC.
    pub baseline: bool,
    pub weights: &'a TrackingWeights,
    /// What the controller sends (the configuration's `[flightd.controller] command`).
    pub command: CommandKind,
    /// Control period [s] (the configuration's `1 / rate_hz`).
    pub period: f64,
    /// The margin the plan kept (reported).
    pub margin: f64,
    /// Fly on a visual-inertial estimate of position and velocity (`--vision`).
    pub vision: Option<&'a VisionSetup>,
}

impl<'a> FlyOptions<'a> {
    /// As the configuration's controller flies: MPCTC with its weights, command and rate,
    /// on the measured state.
    pub fn configured(
        controller: &'a ControllerSettings,
        sim: SimSettings,
        margin: f64,
    ) -> FlyOptions<'a> {
        FlyOptions {
            sim,
            baseline: false,
            weights: &controller.weights,
            command: controller.command,
            period: 1.0 / controller.rate_hz,
            margin,
            vision: None,
        }
    }
}

/// The figures of a lab flight's race (JSON field names are a contract).
#[derive(Serialize, Debug)]
pub struct FlyReport {
    pub gates_passed: usize,
    pub gates_total: usize,
    pub crashed: bool,
    /// Distance to the time-indexed reference, over the race.
    pub mean_err_m: f64,
    pub max_err_m: f64,
    /// Distance to the closest reference point (what MPCTC minimises across the path).
    pub mean_contour_err_m: f64,
    pub max_contour_err_m: f64,
    /// The race flown, from its start to its end or the crash [s].
    pub flown_time_s: f64,
    pub planned_time_s: f64,
    pub controller: String,
    /// `rates` or `rotor_thrusts`.
    pub command: String,
    pub crash: Option<String>,
    /// Thrust and rate margin the plan kept (fraction of the limits).
    pub margin: f64,
    /// Smallest distance between the vehicle's collision ball and any gate frame over the
    /// race [m] (negative: it touched).
    pub min_frame_clearance_m: f64,
    /// The controller's online estimates at the end of the flight.
    pub estimated_mass_kg: f64,
    pub estimated_drag_scale: f64,
    /// With `--vision`: how well the estimate the controller flew on held over the race.
    pub vision: Option<crate::fly_vision::EstimateReport>,
    /// The whole flight as the mission runner saw it (take-off to landing).
    pub flight: FlightSummary,
}

/// One flight: the report, and the flown positions of the race next to the reference's.
pub struct LabFlight {
    pub report: FlyReport,
    /// (race time, flown position, time-indexed reference position).
    pub path: Vec<(f64, Vector3<f64>, Vector3<f64>)>,
    /// Every tick of the law in flight: its computation [s] and QP iterations.
    pub ticks: Vec<(f64, usize)>,
}

/// The lab's side of the flight: it watches the simulated truth after every tick.
struct Recorder<'a> {
    race: &'a Trajectory,
    race_start: f64,
    period: f64,
    collision_radius: f64,
    search: ClosestPoint,
    path: Vec<(f64, Vector3<f64>, Vector3<f64>)>,
    ticks: Vec<(f64, usize)>,
    sums: (f64, f64),
    max: (f64, f64),
    clearance: f64,
}

impl Supervisor<LockstepHal> for Recorder<'_> {
    fn after_tick(&mut self, hal: &mut LockstepHal, tick: &Tick, _: &Trajectory) -> Flow {
        // Reserved for the whole flight: the books do not allocate in the loop.
        if self.ticks.len() < self.ticks.capacity() {
            let iterations = tick.law.map_or(0, |c| c.iterations);
            self.ticks.push((tick.compute_s, iterations));
        }
        let physics = &hal.sim.physics;
        if physics.crash().is_some() {
            return Flow::Stop;
        }
        // The position the tick's command produced, against the race's reference then.
        let t = tick.t + self.period - self.race_start;
        if !(0.0..=self.race.duration()).contains(&t) {
            return Flow::Continue;
        }
        let p = physics.state().p;
        let Some(r) = self.race.interpolate(t).map(|s| s.state.p) else {
            return Flow::Continue;
        };
        let e = (p - r).norm();
        // Distance to the planned path, the same way for both laws (the law's own contour
        // error is relative to its reference, the clock point for the standard MPC).
        let i = self.search.update(&self.race.samples, &p, 100);
        let on_path = self
            .race
            .interpolate(closest_time(&self.race.samples, i, &p))
            .map_or(r, |s| s.state.p);
        let c = (p - on_path).norm();
        self.sums = (self.sums.0 + e, self.sums.1 + c);
        self.max = (self.max.0.max(e), self.max.1.max(c));
        if let Some((_, d)) = physics.nearest_frame(&p) {
            self.clearance = self.clearance.min(d - self.collision_radius);
        }
        if self.path.len() < self.path.capacity() {
            self.path.push((t, p, r));
        }
        Flow::Continue
    }
}

/// Fly the race `race` (from rest to rest) through `track` as the shipped controller
/// does: the mission runner, from the ground, in the lockstep simulator.
pub fn fly_plan(
    v: &model::Vehicle,
    track: &model::Track,
    race: &Trajectory,
    options: &FlyOptions<'_>,
) -> Result<LabFlight> {
    let settings = options.sim.clone();
    let seed = settings.seed;
    let mut hal = LockstepHal::new(
        Sim::new(v, Some(track), settings),
        options.period,
        v.thrust_max,
    );
    if let Some(setup) = options.vision {
        mount(&mut hal, setup, track, seed);
    }
    let neutral = neutral_command(options.command);
    hal.handshake(&neutral, Duration::ZERO)?;
    let ground = hal.state().context("the simulator reports no state")?;
    let m = mission(
        v,
        ground.p,
        yaw_of(&ground.q),
        race,
        &MissionSettings::default(),
    )?;
    // The motors' time constant is a property of the vehicle the controller is told about.
    let tau = hal.sim.settings.motor_time_constant;
    let law = Mpctc::new(
        v,
        MpctcSettings {
            period: options.period,
            baseline: options.baseline,
            weights: options.weights.clone(),
            motor_time_constant: tau,
            rate_lead: MpctcSettings::rate_lead_for(tau),
            ..MpctcSettings::default()
        },
    );
    let control = ControlLoop::new(
        LoopSettings {
            period: options.period,
            command: options.command,
            ..LoopSettings::default()
        },
        MockClock::default(),
        law,
        m.trajectory.clone(),
        neutral,
    );
    let race_start = m.race_start;
    let flight_ticks = (m.trajectory.duration() / options.period).ceil() as usize + 2;
    let mut runner = MissionRunner::new(control, m, RunnerSettings::lockstep());
    let mut recorder = Recorder {
        race,
        race_start,
        period: options.period,
        collision_radius: v.collision_radius,
        search: ClosestPoint::new(),
        path: Vec::with_capacity((race.duration() / options.period).ceil() as usize + 2),
        ticks: Vec::with_capacity(flight_ticks),
        sums: (0.0, 0.0),
        max: (0.0, 0.0),
        clearance: f64::INFINITY,
    };
    let (outcome, vision) = match options.vision {
        None => {
            let outcome =
                runner.fly(&mut hal, &mut Measured, &mut FixedTrajectory, &mut recorder)?;
            (outcome, None)
        }
        Some(setup) => {
            let window = (race_start, race_start + race.duration());
            let mut state = VisionState::new(setup, track, &hal, window, seed);
            let outcome = runner.fly(&mut hal, &mut state, &mut FixedTrajectory, &mut recorder)?;
            (outcome, Some((state.report(), state.status())))
        }
    };
    // A crash stops the flight (`Ending::Stopped`) without its landing.
    let crash = hal.sim.physics.crash().map(|c| c.to_string());
    let n = recorder.path.len().max(1) as f64;
    let (mass, drag_scale) = runner.control.law.estimated_parameters();
    let report = FlyReport {
        gates_passed: hal.sim.physics.gates_passed().len(),
        gates_total: hal.sim.physics.gates_total(),
        crashed: crash.is_some(),
        mean_err_m: recorder.sums.0 / n,
        max_err_m: recorder.max.0,
        mean_contour_err_m: recorder.sums.1 / n,
        max_contour_err_m: recorder.max.1,
        flown_time_s: recorder.path.last().map_or(0.0, |(t, _, _)| *t),
        planned_time_s: race.duration(),
        controller: if options.baseline { "mpc" } else { "mpctc" }.into(),
        command: options.command.name().into(),
        crash,
        margin: options.margin,
        min_frame_clearance_m: recorder.clearance,
        estimated_mass_kg: mass,
        estimated_drag_scale: drag_scale,
        vision: vision.as_ref().map(|(report, _)| report.clone()),
        flight: match &vision {
            Some((_, status)) => FlightSummary {
                state_source: "vision".into(),
                estimate: Some(controller::mission_runner::EstimateSummary::of(status)),
                ..FlightSummary::of(&runner, &outcome)
            },
            None => FlightSummary::of(&runner, &outcome),
        },
    };
    Ok(LabFlight {
        report,
        path: recorder.path,
        ticks: recorder.ticks,
    })
}
