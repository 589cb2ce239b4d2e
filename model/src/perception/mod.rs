//! Perception: how well a camera on the vehicle can localise it from the track's gates
//! (paper Sec. IV), and the evaluation of a trajectory by that measure and by Monte-Carlo
//! PnP (Sec. VI-B).

pub mod dual;
pub mod evaluate;
pub mod heat_map;
pub mod hyper_dual;
pub mod localisation;
pub mod pnp;
pub mod uncertainty;
pub mod visibility;

pub use uncertainty::{Scene, UncertaintySettings, pum_metric, pum_with_gradient, uncertainty_m};
pub use visibility::CameraPose;

/// Shared by the unit tests of the camera-side measures.
#[cfg(test)]
pub(crate) mod fixtures {
    use nalgebra::Vector3;

    /// The inner corners of a 1.45 m square gate at `c`, facing along x.
    pub fn square_corners(c: Vector3<f64>) -> Vec<Vector3<f64>> {
        let h = 0.725;
        [(h, h), (-h, h), (-h, -h), (h, -h)]
            .iter()
            .map(|(y, z)| c + Vector3::new(0.0, *y, *z))
            .collect()
    }
}
