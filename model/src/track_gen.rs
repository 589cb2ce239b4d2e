//! Seeded random race tracks for robustness tests and benchmarks, in two styles
//! ([`TrackStyle`]), each start and end at rest:
//!
//! - `classic` ([`random_track`]): polygon gates of random shape, size and orientation in a
//!   box, 6–10 m apart, the heading turning at most 1 rad between gates (the tracks stage 3
//!   was tuned on);
//! - `mixed` ([`mixed_track`]): what TOGT-Planner users write: triangles, rectangles,
//!   pentagons, hexagons, tunnels and balls, 6–15 gates, the heading turning by up to 180°
//!   between gates 3–20 m apart, gate centres 0.5–6 m high, a quarter of them closed loops
//!   flown for two laps.

use crate::geometry::{convex_polygon, regular_polygon};
use crate::math::rotation_from_rpy;
use crate::rng::Rng;
use crate::track::{Gate, GateShape, Track, TrackState};
use nalgebra::{Vector2, Vector3};
use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI, TAU};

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

/// The generators, as `flightd bench plan --random N --style S` names them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum TrackStyle {
    #[default]
    Classic,
    Mixed,
}

impl TrackStyle {
    pub const ALL: [TrackStyle; 2] = [TrackStyle::Classic, TrackStyle::Mixed];

    pub fn as_str(self) -> &'static str {
        match self {
            TrackStyle::Classic => "classic",
            TrackStyle::Mixed => "mixed",
        }
    }

    /// What the style's tracks are, in a few words (for the benchmark's table).
    pub fn describe(self) -> &'static str {
        match self {
            TrackStyle::Classic => "polygon gates, 5-20, turns up to 1 rad, 6-10 m apart",
            TrackStyle::Mixed => {
                "polygons, tunnels and balls, 6-15 gates, turns up to 180 deg, 3-20 m apart, some 2 laps"
            }
        }
    }

    /// The style's track of this seed (the classic one with 5 + seed mod 16 gates).
    pub fn track(self, seed: u64) -> Track {
        match self {
            TrackStyle::Classic => random_track(seed, 5 + (seed % 16) as usize),
            TrackStyle::Mixed => mixed_track(seed),
        }
    }
}

impl std::str::FromStr for TrackStyle {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        TrackStyle::ALL
            .into_iter()
            .find(|t| t.as_str() == s)
            .ok_or_else(|| format!("unknown track style `{s}` (classic or mixed)"))
    }
}

/// A random track of `gates` gates (one lap), the classic style.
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

/// Centre heights of the mixed style's gates [m] and its half-box [m].
const MIXED_Z: (f64, f64) = (0.5, 6.0);
const MIXED_BOX: f64 = 30.0;

/// A mixed-style gate: the opening (polygon, tunnel or ball) and the height its centre
/// needs to keep the opening above the ground.
fn mixed_shape(rng: &mut Rng) -> (GateShape, f64) {
    let size = uniform(rng, 1.2, 2.2);
    let pick = rng.next_u64() % 100;
    let polygon = |vertices: Vec<Vector2<f64>>| {
        convex_polygon(vertices).unwrap_or_else(|_| regular_polygon(4, 0.5 * size, 0.0))
    };
    let (h, w) = (0.5 * size, 0.5 * size * uniform(rng, 0.55, 1.0));
    let rectangle = vec![
        Vector2::new(-h, -w),
        Vector2::new(h, -w),
        Vector2::new(h, w),
        Vector2::new(-h, w),
    ];
    let shape = |vertices: Vec<Vector2<f64>>, length: f64, midpoints: usize| GateShape::Polygon {
        vertices: polygon(vertices),
        length,
        midpoints,
    };
    match pick {
        0..15 => (
            shape(
                vec![
                    Vector2::new(-0.6 * size, -0.45 * size),
                    Vector2::new(0.6 * size, -0.45 * size),
                    Vector2::new(0.0, 0.6 * size),
                ],
                0.0,
                0,
            ),
            0.45 * size,
        ),
        15..32 => (shape(rectangle, 0.0, 0), w),
        32..47 => (
            shape(
                regular_polygon(4, 0.5 * size * std::f64::consts::SQRT_2, FRAC_PI_4),
                0.0,
                0,
            ),
            h,
        ),
        47..62 => (
            shape(regular_polygon(5, 0.6 * size, FRAC_PI_2), 0.0, 0),
            0.6 * size,
        ),
        62..76 => (
            shape(regular_polygon(6, 0.55 * size, 0.0), 0.0, 0),
            0.55 * size,
        ),
        76..88 => {
            // A tunnel: a square or hexagonal section 1-3 m long, with a section inside.
            let section = if rng.next_u64().is_multiple_of(2) {
                regular_polygon(4, 0.5 * size * std::f64::consts::SQRT_2, FRAC_PI_4)
            } else {
                regular_polygon(6, 0.55 * size, 0.0)
            };
            let midpoints = (rng.next_u64() % 2) as usize;
            (
                shape(section, uniform(rng, 1.0, 3.0), midpoints),
                0.55 * size,
            )
        }
        _ => {
            let radius = uniform(rng, 0.5, 1.1);
            (GateShape::Ball { radius }, 0.0)
        }
    }
}

/// Positions and passage headings of an open track: each gate 3-20 m from the last, the
/// heading turned by up to 180°, back towards the middle when leaving the box, and not
/// closer than 3 m to any earlier gate.
fn open_layout(rng: &mut Rng, gates: usize) -> Vec<(Vector3<f64>, f64)> {
    let mut heading = uniform(rng, -PI, PI);
    let mut p = Vector3::new(
        uniform(rng, -8.0, 8.0),
        uniform(rng, -8.0, 8.0),
        uniform(rng, 1.5, 4.0),
    );
    let mut out = vec![(p, heading)];
    while out.len() < gates {
        let mut placed = None;
        for _ in 0..30 {
            let mut turn = uniform(rng, -PI, PI);
            let step = uniform(rng, 3.0, 20.0);
            let mut next =
                p + Vector3::new((heading + turn).cos(), (heading + turn).sin(), 0.0) * step;
            if next.x.abs() > MIXED_BOX || next.y.abs() > MIXED_BOX {
                turn = (-p.y).atan2(-p.x) - heading + uniform(rng, -0.5, 0.5);
                next = p + Vector3::new((heading + turn).cos(), (heading + turn).sin(), 0.0) * step;
            }
            // Climbs of at most 0.4 m per metre flown.
            next.z =
                (p.z + uniform(rng, -1.0, 1.0) * (0.4 * step).min(3.0)).clamp(MIXED_Z.0, MIXED_Z.1);
            if out.iter().all(|(q, _)| (q - next).norm() >= 3.0) {
                placed = Some((next, heading + turn));
                break;
            }
        }
        // A crowded corner: go straight on, 10 m.
        let (next, h) = placed.unwrap_or_else(|| {
            (
                p + Vector3::new(heading.cos(), heading.sin(), 0.0) * 10.0,
                heading,
            )
        });
        p = next;
        heading = h;
        out.push((p, heading));
    }
    out
}

/// Positions and passage headings of a closed loop (flown for two laps): an ellipse of
/// 7-22 m by 6-15 m, its gates jittered by up to 2 m and their heights waving over 0.5-6 m,
/// the heading along the loop.
fn loop_layout(rng: &mut Rng, gates: usize) -> Vec<(Vector3<f64>, f64)> {
    let mut points = Vec::with_capacity(gates);
    // Drawn again until every gate is 3-20 m from the next, the last from the first too.
    for _ in 0..50 {
        points = loop_points(rng, gates);
        let spaced = (0..gates).all(|i| {
            let d = (points[(i + 1) % gates] - points[i]).norm();
            (3.0..=20.0).contains(&d)
        });
        if spaced {
            break;
        }
    }
    (0..gates)
        .map(|i| {
            let (prev, next) = (points[(i + gates - 1) % gates], points[(i + 1) % gates]);
            let d = next - prev;
            (points[i], d.y.atan2(d.x))
        })
        .collect()
}

fn loop_points(rng: &mut Rng, gates: usize) -> Vec<Vector3<f64>> {
    let (a, b) = (uniform(rng, 7.0, 22.0), uniform(rng, 6.0, 15.0));
    let turn = uniform(rng, -PI, PI);
    let sense = if rng.next_u64().is_multiple_of(2) {
        1.0
    } else {
        -1.0
    };
    let (zc, za, phase) = (
        uniform(rng, 2.0, 4.0),
        uniform(rng, 0.5, 2.0),
        uniform(rng, -PI, PI),
    );
    (0..gates)
        .map(|i| {
            let theta = sense * (TAU * i as f64 / gates as f64 + uniform(rng, -0.15, 0.15));
            let (x, y) = (
                a * theta.cos() + uniform(rng, -2.0, 2.0),
                b * theta.sin() + uniform(rng, -2.0, 2.0),
            );
            let z = zc + za * (2.0 * theta + phase).sin() + uniform(rng, -0.8, 0.8);
            Vector3::new(
                x * turn.cos() - y * turn.sin(),
                x * turn.sin() + y * turn.cos(),
                z.clamp(MIXED_Z.0, MIXED_Z.1),
            )
        })
        .collect()
}

/// A mixed-style track (see the module's documentation); the seed picks the gate count,
/// the layout (open, or a loop flown twice) and every gate.
pub fn mixed_track(seed: u64) -> Track {
    let mut rng = Rng::new(seed.wrapping_mul(0x2545_F491_4F6C_DD1D) ^ 0x006D_6978_6564);
    let gates = 6 + (rng.next_u64() % 10) as usize;
    let laps = if rng.uniform() < 0.25 { 2 } else { 1 };
    let layout = if laps > 1 {
        loop_layout(&mut rng, gates)
    } else {
        open_layout(&mut rng, gates)
    };
    let mut list = Vec::with_capacity(gates);
    for (i, (p, heading)) in layout.iter().enumerate() {
        let (shape, half_height) = mixed_shape(&mut rng);
        let yaw = heading + uniform(&mut rng, -0.5, 0.5);
        let (roll, pitch) = (uniform(&mut rng, -0.6, 0.6), uniform(&mut rng, -0.3, 0.3));
        let mut position = *p;
        position.z = position.z.max(half_height + 0.3);
        let framed = matches!(shape, GateShape::Polygon { .. });
        list.push(Gate {
            name: format!("m{}", i + 1),
            position,
            rotation: rotation_from_rpy(roll, pitch, yaw),
            shape,
            frame_width: if framed { 0.2 } else { 0.0 },
            frame_depth: if framed { 0.05 } else { 0.0 },
        });
    }
    let facing = |g: &Gate| {
        let x = g.rotation.column(0);
        Vector3::new(x[0], x[1], 0.0)
            .try_normalize(1e-6)
            .unwrap_or(Vector3::x())
    };
    let (first, last) = (&list[0], &list[gates - 1]);
    let mut start = first.position - facing(first) * uniform(&mut rng, 3.0, 6.0);
    let mut end = last.position + facing(last) * uniform(&mut rng, 4.0, 8.0);
    start.z = uniform(&mut rng, 1.0, 2.5);
    end.z = end.z.clamp(1.0, MIXED_Z.1);
    Track {
        name: format!("mixed_{seed}"),
        start: TrackState::at_rest(start),
        end: TrackState::at_rest(end),
        gates: list,
        laps,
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

    #[test]
    fn mixed_tracks_have_every_kind_of_gate_within_their_ranges() {
        assert_eq!(mixed_track(5), mixed_track(5));
        let (mut tunnels, mut balls, mut loops, mut sharp) = (0, 0, 0, 0);
        for seed in 0..60 {
            let t = mixed_track(seed);
            assert!((6..=15).contains(&t.gates.len()), "seed {seed}");
            assert!(t.traversal_sets(Mode::Togt, 0.25).is_ok(), "seed {seed}");
            loops += usize::from(t.laps == 2);
            for g in &t.gates {
                assert!((0.5..=6.0 + 1e-9).contains(&g.position.z), "seed {seed}");
                match &g.shape {
                    GateShape::Ball { .. } => balls += 1,
                    GateShape::Polygon { length, .. } if *length > 0.0 => tunnels += 1,
                    _ => {}
                }
            }
            for w in t.gates.windows(3) {
                let (a, b) = (w[1].position - w[0].position, w[2].position - w[1].position);
                let d = a.norm();
                assert!((3.0..=20.5).contains(&d), "seed {seed}: spacing {d}");
                if a.xy().angle(&b.xy()) > 2.5 {
                    sharp += 1;
                }
            }
        }
        assert!(
            tunnels > 20 && balls > 20,
            "{tunnels} tunnels, {balls} balls"
        );
        assert!((8..=25).contains(&loops), "{loops} loops of 60");
        assert!(sharp > 10, "{sharp} turns beyond 143 degrees");
        assert_eq!("mixed".parse::<TrackStyle>(), Ok(TrackStyle::Mixed));
        assert!(
            "wild"
                .parse::<TrackStyle>()
                .unwrap_err()
                .contains("classic or mixed")
        );
    }
}
