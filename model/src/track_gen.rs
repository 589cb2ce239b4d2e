//! Seeded random race tracks for robustness tests and benchmarks: `gates` convex gates of
//! random shape, size and orientation in a box, spaced and turned so that the track can be
//! flown, with the start and end at rest.

use crate::geometry::{convex_polygon, regular_polygon};
use crate::math::rotation_from_rpy;
use crate::rng::Rng;
use crate::track::{Gate, GateShape, Track, TrackState};
use nalgebra::{Vector2, Vector3};

/// Half-size of the horizontal box [m] and its height range [m].
const BOX: f64 = 18.0;
const Z_RANGE: (f64, f64) = (1.5, 5.0);

fn uniform(rng: &mut Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.uniform()
}

fn random_opening(rng: &mut Rng) -> Vec<Vector2<f64>> {
    let size = uniform(rng, 1.4, 2.4);
    let v = match rng.next_u64() % 5 {
        0 => {
            let h = 0.5 * size;
            vec![
                Vector2::new(-h, -h),
                Vector2::new(h, -h),
                Vector2::new(h, h),
                Vector2::new(-h, h),
            ]
        }
        1 => {
            let (w, h) = (0.5 * size, 0.5 * size * uniform(rng, 0.6, 1.0));
            vec![
                Vector2::new(-w, -h),
                Vector2::new(w, -h),
                Vector2::new(w, h),
                Vector2::new(-w, h),
            ]
        }
        2 => {
            let h = 0.6 * size;
            vec![
                Vector2::new(-h, -h),
                Vector2::new(h, -h),
                Vector2::new(0.0, h),
            ]
        }
        3 => regular_polygon(5, 0.6 * size, std::f64::consts::FRAC_PI_2),
        _ => regular_polygon(6, 0.5 * size, 0.0),
    };
    convex_polygon(v).unwrap_or_else(|_| regular_polygon(4, size * 0.5, 0.0))
}

/// A random track of `gates` gates (one lap).
pub fn random_track(seed: u64, gates: usize) -> Track {
    let mut rng = Rng::new(seed);
    let mut heading = uniform(&mut rng, -std::f64::consts::PI, std::f64::consts::PI);
    let mut p = Vector3::new(
        uniform(&mut rng, -5.0, 5.0),
        uniform(&mut rng, -5.0, 5.0),
        2.5,
    );
    let start = p - Vector3::new(heading.cos(), heading.sin(), 0.0) * 5.0;
    let mut list = Vec::with_capacity(gates);
    for i in 0..gates {
        if i > 0 {
            heading += uniform(&mut rng, -1.0, 1.0);
            let step = uniform(&mut rng, 6.0, 10.0);
            let mut next = p + Vector3::new(heading.cos(), heading.sin(), 0.0) * step;
            // Turn back towards the middle when leaving the box.
            if next.x.abs() > BOX || next.y.abs() > BOX {
                heading = (-p.y).atan2(-p.x) + uniform(&mut rng, -0.5, 0.5);
                next = p + Vector3::new(heading.cos(), heading.sin(), 0.0) * step;
            }
            next.z = (p.z + uniform(&mut rng, -1.5, 1.5)).clamp(Z_RANGE.0, Z_RANGE.1);
            p = next;
        }
        let yaw = heading + uniform(&mut rng, -0.4, 0.4);
        let (roll, pitch) = (
            uniform(&mut rng, -0.25, 0.25),
            uniform(&mut rng, -0.25, 0.25),
        );
        list.push(Gate {
            name: format!("r{}", i + 1),
            position: p,
            rotation: rotation_from_rpy(roll, pitch, yaw),
            shape: GateShape::Polygon {
                vertices: random_opening(&mut rng),
                length: 0.0,
                midpoints: 0,
            },
            frame_width: 0.2,
            frame_depth: 0.05,
        });
    }
    let end = p + Vector3::new(heading.cos(), heading.sin(), 0.0) * 6.0;
    Track {
        name: format!("random_{seed}_{gates}"),
        start: TrackState::at_rest(start),
        end: TrackState::at_rest(end),
        gates: list,
        laps: 1,
        waypoint_tolerance: 0.3,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::Mode;

    #[test]
    fn same_seed_same_track_and_every_gate_fits_a_vehicle() {
        assert_eq!(random_track(3, 8), random_track(3, 8));
        assert_ne!(random_track(3, 8), random_track(4, 8));
        for seed in 0..20 {
            let t = random_track(seed, 12);
            assert_eq!(t.gates.len(), 12);
            assert!(t.traversal_sets(Mode::Togt, 0.2).is_ok(), "seed {seed}");
            for w in t.gates.windows(2) {
                let d = (w[1].position - w[0].position).norm();
                assert!(d > 5.0 && d < 12.0, "seed {seed}: spacing {d}");
            }
        }
    }
}
