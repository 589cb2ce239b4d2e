//! Vision in the loop for `flightd fly --vision`: the controller flies on a visual-inertial
//! estimate of position and velocity instead of the simulator's measurement, from the
//! ground on (the filter starts there, at rest, and learns the accelerometer's bias from the
//! gates in view during the mission's take-off and hover). Every tick the
//! accelerometer ([`sim::imu`]) propagates the filter ([`controller::vio`]); every third tick
//! (33 Hz) the camera takes a fix from the gate corners in view
//! ([`model::perception::localisation`]). The vehicle's attitude and body rates come from
//! the simulator's measurement as before, and the filter and the fix use that attitude:
//! the accelerometer and the image are the truth's, what is made of them the measurement's. This is the closed loop the paper's success rates are about: a
//! trajectory that looks away from the gates flies blind on its accelerometer.

use controller::control_loop::StateSource;
use controller::vio::{FixOutcome, Vio, VioSettings};
use hal::Hal;
use hal::messages::ReportedState;
use model::camera::Camera;
use model::math::rotation;
use model::perception::localisation::visual_fix;
use model::rng::Rng;
use nalgebra::{Vector3, Vector4};
use serde::Serialize;
use sim::imu::{Imu, ImuSettings};
use sim::lockstep::LockstepHal;

/// Camera frames every this many control ticks (33 Hz at 100 Hz).
const FRAME_EVERY_TICKS: usize = 3;

/// What the vision loop is made of.
#[derive(Clone, Debug)]
pub struct VisionSetup {
    pub camera: Camera,
    pub imu: ImuSettings,
    pub vio: VioSettings,
}

/// The vision figures of one flight (JSON field names are a contract).
#[derive(Serialize, Debug, Clone)]
pub struct EstimateReport {
    /// Distance between the estimate the controller flew on and the truth [m].
    pub mean_estimate_err_m: f64,
    pub max_estimate_err_m: f64,
    pub camera_frames: u64,
    pub fixes_taken: u64,
    /// Fixes the filter's outlier gate refused.
    pub fixes_rejected: u64,
    /// The longest stretch without a fix taken [s].
    pub longest_blind_s: f64,
    /// The accelerometer's bias this flight [m/s²] (drawn from the seed).
    pub imu_bias_m_s2: f64,
}

/// The simulated truth over one control tick.
#[derive(Clone, Copy)]
pub struct TickTruth<'a> {
    pub before: &'a model::State,
    pub after: &'a model::State,
}

/// The sensor, the filter and the books of one flight.
pub struct VisionLoop {
    camera: Camera,
    corners: Vec<Vector3<f64>>,
    imu: Imu,
    vio: Vio,
    rng: Rng,
    err_sum: f64,
    err_max: f64,
    ticks: u64,
    frames: u64,
    taken: u64,
    rejected: u64,
    last_fix_t: f64,
    longest_blind: f64,
}

impl VisionLoop {
    /// The filter starts at the vehicle's first state, `seed` draws the bias and the noise.
    pub fn new(
        setup: &VisionSetup,
        track: &model::Track,
        start: &model::State,
        gravity: f64,
        seed: u64,
    ) -> VisionLoop {
        let corners = track
            .landmarks()
            .into_iter()
            .flat_map(|l| l.corners)
            .collect();
        VisionLoop {
            camera: setup.camera.clone(),
            corners,
            imu: Imu::new(setup.imu, gravity, seed),
            vio: Vio::new(setup.vio, start.p, start.v, gravity),
            rng: Rng::new(seed ^ 0x00c4_3e7a),
            err_sum: 0.0,
            err_max: 0.0,
            ticks: 0,
            frames: 0,
            taken: 0,
            rejected: 0,
            last_fix_t: 0.0,
            longest_blind: 0.0,
        }
    }

    /// One image of the vehicle at `truth`, read with `attitude`: what the filter made of its
    /// fix, or `None` when it gave none.
    fn camera_frame(
        &mut self,
        truth: &model::State,
        attitude: &Vector4<f64>,
    ) -> Option<FixOutcome> {
        let fix = visual_fix(
            &self.camera,
            &self.corners,
            &truth.p,
            &truth.q,
            attitude,
            &mut self.rng,
        )?;
        Some(self.vio.correct(&fix.position, &fix.covariance))
    }

    /// Position and velocity to fly on.
    pub fn estimate(&self) -> (Vector3<f64>, Vector3<f64>) {
        (self.vio.position(), self.vio.velocity())
    }

    /// After tick `tick` (ending at time `t`, `dt` long) of the `truth`, with the attitude
    /// the controller measured at its start. On camera ticks the image taken at the start
    /// corrects the estimate (the controller flew that tick on the estimate before it: a
    /// tick of camera latency); then the accelerometer's reading propagates it. The image
    /// and the attitude belong to the same instant: an attitude 10 ms old turns the
    /// bearings by up to 0.1 rad at these body rates.
    /// Only ticks with `count` enter the books (the race's).
    pub fn after_tick(
        &mut self,
        truth: TickTruth<'_>,
        measured_attitude: &Vector4<f64>,
        dt: f64,
        tick: usize,
        t: f64,
        count: bool,
    ) {
        let (before, after) = (truth.before, truth.after);
        if tick % FRAME_EVERY_TICKS == FRAME_EVERY_TICKS - 1 {
            let outcome = self.camera_frame(before, measured_attitude);
            if outcome == Some(FixOutcome::Taken) {
                self.last_fix_t = t - dt;
            }
            if count {
                self.frames += 1;
                match outcome {
                    Some(FixOutcome::Taken) => self.taken += 1,
                    Some(FixOutcome::Rejected) => self.rejected += 1,
                    None => {}
                }
            }
        }
        let reading = self.imu.read(&rotation(&before.q), &before.v, &after.v, dt);
        self.vio.predict(&reading, &rotation(measured_attitude), dt);
        if !count {
            return;
        }
        self.longest_blind = self.longest_blind.max(t - self.last_fix_t);
        let err = (self.vio.position() - after.p).norm();
        self.err_sum += err;
        self.err_max = self.err_max.max(err);
        self.ticks += 1;
    }

    pub fn report(&self) -> EstimateReport {
        EstimateReport {
            mean_estimate_err_m: self.err_sum / self.ticks.max(1) as f64,
            max_estimate_err_m: self.err_max,
            camera_frames: self.frames,
            fixes_taken: self.taken,
            fixes_rejected: self.rejected,
            longest_blind_s: self.longest_blind,
            imu_bias_m_s2: self.imu.bias().norm(),
        }
    }
}

/// The vision loop as the mission runner's state source: position and velocity from the
/// filter, attitude and body rates as measured; the filter runs on after every command with
/// the truth of the tick that followed.
pub struct VisionState {
    filter: VisionLoop,
    period: f64,
    /// Mission times of the race's start and end: the books cover the race.
    race: (f64, f64),
    tick: usize,
    /// The truth and the measured attitude at the latest read (the tick's start).
    before: Option<(model::State, Vector4<f64>)>,
}

impl VisionState {
    pub fn new(filter: VisionLoop, period: f64, race: (f64, f64)) -> VisionState {
        VisionState {
            filter,
            period,
            race,
            tick: 0,
            before: None,
        }
    }

    pub fn report(&self) -> EstimateReport {
        self.filter.report()
    }
}

impl StateSource<LockstepHal> for VisionState {
    fn read(&mut self, hal: &mut LockstepHal) -> Option<ReportedState> {
        let measured = hal.state()?;
        self.before = Some((hal.sim.physics.state(), measured.q));
        let (p, v) = self.filter.estimate();
        Some(ReportedState { p, v, ..measured })
    }

    fn sent(&mut self, hal: &mut LockstepHal, _command: &hal::Command) {
        let Some((before, attitude)) = self.before.take() else {
            return;
        };
        // A crash stops the vehicle within the tick: no reading to integrate.
        if hal.sim.physics.crash().is_some() {
            return;
        }
        let after = hal.sim.physics.state();
        let t = (self.tick + 1) as f64 * self.period;
        let count = (self.race.0..=self.race.1).contains(&t);
        let truth = TickTruth {
            before: &before,
            after: &after,
        };
        self.filter
            .after_tick(truth, &attitude, self.period, self.tick, t, count);
        self.tick += 1;
    }
}
