//! The messages of the flight processes (`flightd`, `planner-worker`, `controller`) and the
//! iceoryx2 services that carry them, in one place so every process agrees on layout and
//! service settings.
//!
//! Every payload is plain data: `#[repr(C)]`, fixed size, no pointers, valid when all-zero,
//! and starts with the protocol version, so a process built from another revision is told
//! so instead of misreading memory. Large payloads (a trajectory is about a megabyte) are
//! written in place in the loaned shared memory (see [`PlanResult::write_into`]); receiving
//! is zero-copy.

pub mod detections;
pub mod instance;
pub mod messages;
pub mod process;
pub mod services;

pub use detections::*;
/// Why a node's `wait` returned early (an interrupting signal, or a termination request).
pub use iceoryx2::node::NodeWaitFailure;
pub use instance::{InstanceError, InstanceLock};
pub use messages::*;
pub use services::*;
