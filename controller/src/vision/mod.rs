//! The onboard visual-inertial estimate (issue 21): the flight controller's IMU stream and
//! the gate detector's frames in, the position and velocity the controller flies on out,
//! with the estimate's health.
//!
//! - `filter.rs`: the Kalman filter on p, v, the accelerometer's bias and its scale-factor
//!   and misalignment error;
//! - `history.rs`: the ring of recent estimates that lets a frame correct the instant it was
//!   exposed, however late the detector publishes it;
//! - `source.rs`: the mission runner's [`crate::control_loop::StateSource`], with the map of
//!   gate corners and the books;
//! - here: the health the runner acts on (a lost estimate ends the race and lands).

pub mod filter;
pub mod history;
pub mod source;
#[cfg(test)]
mod tests;

pub use filter::{FixOutcome, Vio, VioSettings};
pub use source::{DetectionFeed, IpcDetections, VisionSource};

/// Why the estimate is lost.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LostReason {
    /// The position's σ grew past `lost_sigma_m`.
    Uncertain,
    /// No IMU reading for `imu_timeout_s`.
    NoImu,
    /// The filter produced a non-finite number.
    NonFinite,
}

impl LostReason {
    pub fn describe(self) -> &'static str {
        match self {
            LostReason::Uncertain => "too uncertain",
            LostReason::NoImu => "no IMU readings",
            LostReason::NonFinite => "non-finite",
        }
    }
}

/// How far the estimate can be trusted.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum EstimateHealth {
    #[default]
    Good,
    /// Uncertain or without fixes for a while: still flown on, and the ground is told.
    Degraded,
    /// Not to be flown on: the mission runner ends the race and lands.
    Lost(LostReason),
}

impl EstimateHealth {
    /// The status message's code (`ipc::estimate_health`).
    pub fn code(self) -> u32 {
        match self {
            EstimateHealth::Good => ipc::estimate_health::GOOD,
            EstimateHealth::Degraded => ipc::estimate_health::DEGRADED,
            EstimateHealth::Lost(_) => ipc::estimate_health::LOST,
        }
    }
}

/// When the estimate degrades and when it is lost.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HealthSettings {
    /// Position σ above which the estimate is degraded [m] (default 0.15).
    pub degraded_sigma_m: f64,
    /// Time without a fix taken after which it is degraded [s] (default 1.0).
    pub degraded_blind_s: f64,
    /// Position σ above which it is lost [m] (default 0.35: a gate's opening leaves the
    /// vehicle a few tenths of a metre either side).
    pub lost_sigma_m: f64,
    /// Time without an IMU reading after which it is lost [s] (default 0.1).
    pub imu_timeout_s: f64,
}

impl Default for HealthSettings {
    fn default() -> Self {
        HealthSettings {
            degraded_sigma_m: 0.15,
            degraded_blind_s: 1.0,
            lost_sigma_m: 0.35,
            imu_timeout_s: 0.1,
        }
    }
}

/// The estimate's health and books, as the status reports them.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct EstimateStatus {
    pub health: EstimateHealth,
    /// √(trace P_pp / 3) [m].
    pub position_sigma_m: f64,
    /// Time since the last fix taken [s], and the longest such stretch so far.
    pub blind_s: f64,
    pub longest_blind_s: f64,
    /// The largest position σ so far [m].
    pub max_sigma_m: f64,
    /// The learnt scale error of the thrust axis, E_zz.
    pub scale_z: f64,
    pub frames: u64,
    pub fixes_taken: u64,
    /// Fixes the filter's outlier gate refused.
    pub fixes_rejected: u64,
    /// Corners the fix refused as false detections.
    pub corners_refused: u64,
    /// Corners whose gate or corner index the map does not know.
    pub corners_unmatched: u64,
    /// Frames older than the estimate's history, and frames that failed their checks.
    pub frames_stale: u64,
    pub frames_malformed: u64,
    /// IMU readings refused (a gap or a time stamp ahead of the state), and readings and
    /// frames beyond what one read takes (16 and 8).
    pub imu_rejected: u64,
    pub imu_dropped: u64,
    pub frames_dropped: u64,
}
