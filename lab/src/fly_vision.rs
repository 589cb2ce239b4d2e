//! Vision in the loop for `flightd fly --vision`: the controller flies on the onboard
//! visual-inertial estimate (`controller::vision::VisionSource`, the flight process's own)
//! instead of the simulator's measurement, from the ground on. The in-process simulator
//! carries the same camera and detector (`sim::camera`) and accelerometer errors
//! (`sim::imu`) as the `sim` process; here its frames reach the estimate directly instead of
//! over iceoryx2. The lab's part is the books: the estimate against the truth.

use controller::control_loop::StateSource;
use controller::vision::{
    DetectionFeed, EstimateStatus, HealthSettings, VioSettings, VisionSource,
};
use hal::messages::ReportedState;
use ipc::detections::GateDetections;
use model::camera::Camera;
use serde::Serialize;
use sim::camera::{CameraSettings, CameraSim};
use sim::imu::{Imu, ImuSettings};
use sim::lockstep::LockstepHal;

/// What the vision loop is made of.
#[derive(Clone, Debug)]
pub struct VisionSetup {
    pub camera: Camera,
    pub imu: ImuSettings,
    pub detector: CameraSettings,
    pub vio: VioSettings,
    pub health: HealthSettings,
}

impl VisionSetup {
    pub fn with_camera(camera: Camera) -> VisionSetup {
        VisionSetup {
            camera,
            imu: ImuSettings::default(),
            detector: CameraSettings::default(),
            vio: VioSettings::default(),
            health: HealthSettings::default(),
        }
    }
}

/// The vision figures of one flight (JSON field names are a contract).
#[derive(Serialize, Debug, Clone)]
pub struct EstimateReport {
    /// Distance between the estimate the controller flew on and the truth over the race
    /// [m].
    pub mean_estimate_err_m: f64,
    pub max_estimate_err_m: f64,
    pub camera_frames: u64,
    pub fixes_taken: u64,
    /// Fixes the filter's outlier gate refused, and corners refused as false detections.
    pub fixes_rejected: u64,
    pub corners_refused: u64,
    /// The longest stretch without a fix taken [s].
    pub longest_blind_s: f64,
    /// The accelerometer's bias this flight [m/s²] (drawn from the seed).
    pub imu_bias_m_s2: f64,
    /// The estimate was lost, and why (the race ended and the flight controller landed).
    pub lost: Option<String>,
}

/// The in-process simulator's camera frames.
pub struct SimulatorCamera;

impl DetectionFeed<LockstepHal> for SimulatorCamera {
    fn frames(&mut self, hal: &mut LockstepHal, take: &mut dyn FnMut(&GateDetections)) {
        hal.take_detections(take);
    }
}

/// Put the setup's camera and accelerometer on the simulated vehicle.
pub fn mount(hal: &mut LockstepHal, setup: &VisionSetup, track: &model::Track, seed: u64) {
    let gravity = hal.sim.physics.gravity();
    hal.sim.set_imu(Imu::new(setup.imu, gravity, seed));
    hal.sim.set_camera(CameraSim::new(
        setup.camera.clone(),
        track,
        setup.detector,
        seed,
    ));
}

/// The shipped estimate as the lab flight's state source, with the truth beside it.
pub struct VisionState {
    source: VisionSource<SimulatorCamera>,
    /// Mission times of the race's start and end: the error books cover the race.
    race: (f64, f64),
    imu_bias: f64,
    err_sum: f64,
    err_max: f64,
    ticks: u64,
    t0: Option<f64>,
}

impl VisionState {
    pub fn new(
        setup: &VisionSetup,
        track: &model::Track,
        hal: &LockstepHal,
        race: (f64, f64),
        seed: u64,
    ) -> VisionState {
        let gravity = hal.sim.physics.gravity();
        VisionState {
            source: VisionSource::new(
                SimulatorCamera,
                setup.camera.clone(),
                track,
                setup.vio,
                setup.health,
                gravity,
            ),
            race,
            imu_bias: Imu::new(setup.imu, gravity, seed).bias().norm(),
            err_sum: 0.0,
            err_max: 0.0,
            ticks: 0,
            t0: None,
        }
    }

    /// The estimate's books, as the controller process reports them.
    pub fn status(&self) -> EstimateStatus {
        self.source.status()
    }

    pub fn report(&self) -> EstimateReport {
        let s = self.source.status();
        EstimateReport {
            mean_estimate_err_m: self.err_sum / self.ticks.max(1) as f64,
            max_estimate_err_m: self.err_max,
            camera_frames: s.frames,
            fixes_taken: s.fixes_taken,
            fixes_rejected: s.fixes_rejected,
            corners_refused: s.corners_refused,
            longest_blind_s: s.longest_blind_s,
            imu_bias_m_s2: self.imu_bias,
            lost: match s.health {
                controller::vision::EstimateHealth::Lost(r) => Some(r.describe().into()),
                _ => None,
            },
        }
    }
}

impl StateSource<LockstepHal> for VisionState {
    fn read(&mut self, hal: &mut LockstepHal) -> Option<ReportedState> {
        let state = self.source.read(hal)?;
        let t0 = *self.t0.get_or_insert(state.time);
        // The mission's clock starts with the first state.
        let t = state.time - t0;
        if (self.race.0..=self.race.1).contains(&t) {
            let err = (state.p - hal.sim.physics.state().p).norm();
            self.err_sum += err;
            self.err_max = self.err_max.max(err);
            self.ticks += 1;
        }
        Some(state)
    }

    fn estimate(&self) -> Option<EstimateStatus> {
        self.source.estimate_status()
    }
}
