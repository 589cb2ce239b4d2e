//! The comparison of the paper's Fig. 8: three square gates, the camera's optical axis
//! along the world x axis, and over a grid of camera positions in the xy-plane the three
//! uncertainty measures: Monte-Carlo PnP, the feature FIM (eq. 40) and the fast metric
//! (eq. 48), each in metres (det(Σ)^{1/6} for the two analytical ones).

use super::pnp::pnp_uncertainty;
use super::uncertainty::{
    Scene, UncertaintySettings, feature_fim_metric, pum_metric, uncertainty_m,
};
use super::visibility::CameraPose;
use crate::camera::Camera;
use crate::rng::Rng;
use crate::track::Landmark;
use nalgebra::{Matrix3, Vector3};

/// Fig. 8's scene: three 1.45 m square gates facing −x, spread in depth and across.
pub fn three_gates() -> Vec<Landmark> {
    [
        Vector3::new(6.0, -3.0, 0.0),
        Vector3::new(8.0, 0.5, 0.0),
        Vector3::new(5.0, 3.5, 0.0),
    ]
    .iter()
    .enumerate()
    .map(|(i, c)| {
        let h = 0.725;
        Landmark {
            gate: i,
            corners: [(h, h), (-h, h), (-h, -h), (h, -h)]
                .iter()
                .map(|(y, z)| c + Vector3::new(0.0, *y, *z))
                .collect(),
            centroid: *c,
            facing: Vector3::x(),
            size: 1.45,
        }
    })
    .collect()
}

/// The camera at `p` looking along world x (image right = −y, image down = −z).
pub fn looking_along_x(p: Vector3<f64>) -> CameraPose<f64> {
    CameraPose::new(
        p,
        Matrix3::from_columns(&[-Vector3::y(), -Vector3::z(), Vector3::x()]),
    )
}

/// One grid cell: position and the three measures (PnP `None` where it has no estimate).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cell {
    pub x: f64,
    pub y: f64,
    pub pnp_m: Option<f64>,
    pub fim_m: f64,
    pub fast_m: f64,
}

/// The far edge of the grid in front of the gates (the nearest is at x = 5).
pub const FIG8_X_MAX: f64 = 4.5;

/// The grid x ∈ [−4, x_max], y ∈ [−6, 6] with `n` × `n` cells.
pub fn grid(
    camera: &Camera,
    settings: &UncertaintySettings,
    x_max: f64,
    n: usize,
    draws: usize,
    seed: u64,
) -> Vec<Cell> {
    let landmarks = three_gates();
    let scene = Scene {
        camera,
        landmarks: &landmarks,
        settings: settings.clone(),
    };
    let corners: Vec<Vector3<f64>> = landmarks.iter().flat_map(|l| l.corners.clone()).collect();
    let mut rng = Rng::new(seed);
    let mut cells = Vec::with_capacity(n * n);
    for i in 0..n {
        for j in 0..n {
            let x = -4.0 + (x_max + 4.0) * (i as f64 + 0.5) / n as f64;
            let y = -6.0 + 12.0 * (j as f64 + 0.5) / n as f64;
            let pose = looking_along_x(Vector3::new(x, y, 0.0));
            cells.push(Cell {
                x,
                y,
                pnp_m: pnp_uncertainty(camera, &pose, &corners, draws, &mut rng),
                fim_m: uncertainty_m(feature_fim_metric(&scene, &pose)),
                fast_m: uncertainty_m(pum_metric(&scene, &pose)),
            });
        }
    }
    cells
}

/// Ranks with ties sharing their mean rank.
fn ranks(values: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
    let mut out = vec![0.0; values.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && values[order[j + 1]] == values[order[i]] {
            j += 1;
        }
        let rank = 0.5 * (i + j) as f64;
        for &k in &order[i..=j] {
            out[k] = rank;
        }
        i = j + 1;
    }
    out
}

/// Spearman's rank correlation of two equally long samples.
pub fn rank_correlation(a: &[f64], b: &[f64]) -> f64 {
    let (ra, rb) = (ranks(a), ranks(b));
    let n = ra.len() as f64;
    let (ma, mb) = (ra.iter().sum::<f64>() / n, rb.iter().sum::<f64>() / n);
    let cov: f64 = ra.iter().zip(&rb).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = ra.iter().map(|x| (x - ma) * (x - ma)).sum();
    let vb: f64 = rb.iter().map(|y| (y - mb) * (y - mb)).sum();
    cov / (va * vb).sqrt()
}

/// Rank correlation of a measure with the PnP uncertainty over the cells where PnP has an
/// estimate, and how many cells that is.
pub fn correlation_with_pnp(cells: &[Cell], measure: impl Fn(&Cell) -> f64) -> (f64, usize) {
    let (a, b): (Vec<f64>, Vec<f64>) = cells
        .iter()
        .filter_map(|c| c.pnp_m.map(|p| (measure(c), p)))
        .unzip();
    (rank_correlation(&a, &b), a.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rank_correlation_of_monotone_and_reversed_samples() {
        let a = [1.0, 2.0, 3.0, 4.0, 5.0];
        let b = [1.0, 4.0, 9.0, 16.0, 100.0];
        assert!((rank_correlation(&a, &b) - 1.0).abs() < 1e-12);
        let r: Vec<f64> = b.iter().rev().copied().collect();
        assert!((rank_correlation(&a, &r) + 1.0).abs() < 1e-12);
        // Ties share a rank.
        assert_eq!(ranks(&[2.0, 1.0, 2.0]), vec![1.5, 0.0, 1.5]);
    }

    /// The target: the fast metric ranks the Fig. 8 grid in front of the gates as
    /// the Monte-Carlo PnP uncertainty does (rank correlation ≥ 0.9).
    #[test]
    fn the_fast_metric_tracks_the_pnp_uncertainty_on_the_fig_8_grid() {
        let cam = crate::camera::fixtures::rpg();
        let cells = grid(
            &cam,
            &UncertaintySettings::default(),
            FIG8_X_MAX,
            20,
            100,
            5,
        );
        let (fast, n) = correlation_with_pnp(&cells, |c| c.fast_m);
        assert_eq!(
            n,
            cells.len(),
            "PnP has an estimate in every cell in front of the gates"
        );
        assert!(fast >= 0.9, "rank correlation {fast}");
    }
}
