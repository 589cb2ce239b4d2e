//! Hardware abstraction: the vehicle's state in, rotor-thrust or rate + thrust commands out.
//!
//! [`Hal`] is what the controller talks to. [`MavlinkHal`] drives a real flight controller
//! (or `sim`, which behaves like one on the wire) over MAVLink 2; `sim::LockstepHal` drives
//! the simulator library in-process for deterministic tests. Frame conversion (NED/FRD ↔ our
//! z-up world and FLU body) happens here and in `sim` only.

pub mod frames;
pub mod mavlink_hal;
pub mod messages;
pub mod router;
pub mod signing;
pub mod timesync;
pub mod transport;
pub mod wire;

pub use mavlink_hal::{HalSettings, MavlinkHal};
pub use messages::ReportedState;

use nalgebra::{Vector3, Vector4};
use std::time::Duration;

/// A command to the vehicle, in physical units.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Command {
    /// Rotor thrusts [N], in the rotor order of the vehicle file.
    RotorThrusts(Vector4<f64>),
    /// Body rates (FLU) [rad/s] and collective thrust [N], for flight controllers in rate mode.
    RatesThrust {
        rates: Vector3<f64>,
        collective: f64,
    },
}

impl Command {
    /// True when every value is finite.
    pub fn is_finite(&self) -> bool {
        match self {
            Command::RotorThrusts(f) => f.iter().all(|x| x.is_finite()),
            Command::RatesThrust { rates, collective } => {
                collective.is_finite() && rates.iter().all(|x| x.is_finite())
            }
        }
    }
}

/// The flight controller's mode as far as the stack cares.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum FcMode {
    #[default]
    Unknown,
    Manual,
    Position,
    Hold,
    Land,
    Offboard,
}

impl FcMode {
    pub fn from_px4(custom: u32) -> FcMode {
        use messages::px4::{
            MAIN_ALTCTL, MAIN_AUTO, MAIN_MANUAL, MAIN_OFFBOARD, MAIN_POSCTL, SUB_AUTO_LAND,
            SUB_AUTO_LOITER, decode,
        };
        match decode(custom) {
            (MAIN_MANUAL, _) => FcMode::Manual,
            (MAIN_POSCTL | MAIN_ALTCTL, _) => FcMode::Position,
            (MAIN_AUTO, SUB_AUTO_LOITER) => FcMode::Hold,
            (MAIN_AUTO, SUB_AUTO_LAND) => FcMode::Land,
            (MAIN_OFFBOARD, _) => FcMode::Offboard,
            _ => FcMode::Unknown,
        }
    }
}

/// Health of the link to the flight controller.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LinkStatus {
    /// A message arrived within the configured timeout.
    pub connected: bool,
    pub armed: bool,
    pub mode: FcMode,
    /// Age of the newest state: from its time stamp on the flight controller's clock once
    /// TIMESYNC has measured that clock (a late datagram is old whenever it arrives), else
    /// since it arrived.
    pub state_age: Option<Duration>,
    /// One-way link latency measured by TIMESYNC (half the median round trip).
    pub latency: Option<Duration>,
    /// States that arrived after a newer one (a reordering link), not taken.
    pub out_of_order_states: u64,
    /// The flight controller's frames lost in each of the last two whole seconds (the
    /// smaller), from the gaps in their sequence numbers (as QGroundControl's link
    /// quality), 0 to 1. flightd's router hands the controller every frame of the flight
    /// controller for it, whoever it is addressed to.
    pub loss: Option<f64>,
    /// The states missing against the rate measured in the handshake, over each of the last
    /// two whole seconds (the smaller of the two: one bad second is not a bad link), 0 to 1.
    /// What the controller flies on, whoever else shares the link.
    pub state_loss: Option<f64>,
    /// The flight controller left offboard mode after we had switched to it (a pilot's
    /// take-over or a failsafe), and the mode it went to. From then on we send no setpoint
    /// and no mode change.
    pub taken_over: Option<FcMode>,
    pub rx: wire::RxStats,
    pub tx_frames: u64,
    pub tx_errors: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum HalError {
    #[error("cannot open the MAVLink link `{address}`: {source}")]
    Open {
        address: String,
        source: std::io::Error,
    },
    #[error("{0}")]
    Timeout(String),
    /// No heartbeat from the flight controller: nothing is connected, or not there.
    #[error("{0}")]
    NoHeartbeat(String),
    #[error("the flight controller refused {what}: {result}")]
    Refused { what: String, result: String },
    #[error("command has non-finite values: {0:?}")]
    NonFinite(Command),
    #[error(
        "the flight controller left offboard mode for {0:?} (a pilot's take-over or a failsafe): no more setpoints or mode changes from us"
    )]
    TakenOver(FcMode),
    #[error(
        "the flight controller streams ODOMETRY at {measured_hz:.1} Hz; the controller needs at least {needed_hz:.0} Hz (asked for {asked_hz:.0} Hz with SET_MESSAGE_INTERVAL): raise the rate on the flight controller's companion link"
    )]
    StateRate {
        measured_hz: f64,
        needed_hz: f64,
        asked_hz: f64,
    },
    #[error("link error: {0}")]
    Io(#[from] std::io::Error),
}

/// What the controller needs from the vehicle.
pub trait Hal {
    /// The newest state, after taking in whatever arrived.
    fn state(&mut self) -> Option<ReportedState>;
    /// Send one command. Non-finite commands are refused, not sent.
    fn send(&mut self, command: &Command) -> Result<(), HalError>;
    fn link(&self) -> LinkStatus;
    /// The IMU readings taken in with the last [`Hal::state`] and not yet given out, oldest
    /// first (a flight controller that streams none gives none).
    fn imu_samples(&mut self, _take: &mut dyn FnMut(messages::ImuSample)) {}
}

/// What a mission needs of the flight controller beyond the setpoint stream: getting into
/// offboard flight, waiting for the vehicle (a lockstep simulator advances on setpoints),
/// and handing it back for landing. [`MavlinkHal`] speaks it over MAVLink; the simulator's
/// in-process `sim::lockstep::LockstepHal` serves it directly.
pub trait FlightController: Hal {
    /// Stream `neutral` until the flight controller takes offboard mode, switch, arm.
    fn handshake(&mut self, neutral: &Command, timeout: Duration) -> Result<(), HalError>;
    /// A state newer than `after` (the flight controller's clock), waiting up to `timeout`.
    fn wait_state(&mut self, after: f64, timeout: Duration) -> Option<ReportedState>;
    /// Take in what arrives for up to `timeout` without sending (the pause between held
    /// setpoints while the flight controller lands).
    fn idle(&mut self, timeout: Duration) -> Result<(), HalError>;
    /// Switch the flight controller to its own landing (PX4: AUTO.LAND).
    fn land(&mut self) -> Result<(), HalError>;
    /// Disarm on the ground.
    fn disarm(&mut self) -> Result<(), HalError>;
}
