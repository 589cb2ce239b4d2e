//! Perception: how well a camera on the vehicle can localise it from the track's gates
//! (paper Sec. IV), and the evaluation of a trajectory by that measure and by Monte-Carlo
//! PnP (Sec. VI-B).

pub mod dual;
pub mod evaluate;
pub mod heat_map;
pub mod localisation;
pub mod pnp;
pub mod uncertainty;
pub mod visibility;

pub use uncertainty::{Scene, UncertaintySettings, pum_metric, pum_with_gradient, uncertainty_m};
pub use visibility::CameraPose;
