//! Gates as solid objects: the opening a vehicle passes through and the frame around it.
//! The simulator crashes a vehicle on the frame and counts a gate as passed when the exit
//! plane is crossed inside the opening; flightd tells the ground station of each gate passed
//! by the same test on the positions the controller reports.

use crate::track::{Gate, GateShape, Track};
use crate::trajectory::Trajectory;
use nalgebra::{Matrix3, Vector2, Vector3};

/// A gate as a solid object: its opening and the border around it.
#[derive(Clone, Debug)]
pub struct SolidGate {
    name: String,
    origin: Vector3<f64>,
    rotation: Matrix3<f64>,
    /// Outward edge normals and offsets of the opening in local (y, z): n·q ≤ b inside.
    edges: Vec<(Vector2<f64>, f64)>,
    frame_width: f64,
    frame_depth: f64,
    length: f64,
    /// Balls and waypoints: passed when within this radius.
    radius: Option<f64>,
}

impl SolidGate {
    pub fn new(g: &Gate) -> SolidGate {
        let (edges, length, radius) = match &g.shape {
            GateShape::Polygon {
                vertices, length, ..
            } => (edges(vertices), *length, None),
            GateShape::Ball { radius } => (Vec::new(), 0.0, Some(*radius)),
            GateShape::Waypoint { tolerance } => (Vec::new(), 0.0, Some(*tolerance)),
        };
        SolidGate {
            name: g.name.clone(),
            origin: g.position,
            rotation: g.rotation,
            edges,
            frame_width: g.frame_width,
            frame_depth: g.frame_depth,
            length,
            radius,
        }
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    fn local(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.transpose() * (p - self.origin)
    }

    /// Signed distance (a lower bound outside) of an in-plane point to the opening's border.
    fn opening_distance(&self, q: &Vector2<f64>) -> f64 {
        self.edges
            .iter()
            .map(|(n, b)| n.dot(q) - b)
            .fold(f64::NEG_INFINITY, f64::max)
    }

    /// Does a ball of radius `r` at `p` touch the frame or a tunnel wall? The frame's cross
    /// section is the rectangle `|x| ≤ (length + depth)/2`, `0 ≤ d ≤ frame_width` in (distance
    /// along the passage, signed distance outward from the opening's edge); the ball touches
    /// it when its centre is closer than r to that rectangle.
    pub fn collides(&self, p: &Vector3<f64>, r: f64) -> bool {
        if self.radius.is_some() {
            return false;
        }
        let l = self.local(p);
        let dx = (l.x.abs() - 0.5 * (self.length + self.frame_depth)).max(0.0);
        if dx >= r {
            return false;
        }
        let d = self.opening_distance(&Vector2::new(l.y, l.z));
        let dd = (-d).max(d - self.frame_width).max(0.0);
        dx * dx + dd * dd < r * r
    }

    /// Distance from `p` to the frame's cross-section (what `collides` compares with the
    /// radius); infinite for balls and waypoints, which have no frame.
    pub fn frame_distance(&self, p: &Vector3<f64>) -> f64 {
        if self.radius.is_some() {
            return f64::INFINITY;
        }
        let l = self.local(p);
        let dx = (l.x.abs() - 0.5 * (self.length + self.frame_depth)).max(0.0);
        let d = self.opening_distance(&Vector2::new(l.y, l.z));
        let dd = (-d).max(d - self.frame_width).max(0.0);
        (dx * dx + dd * dd).sqrt()
    }

    /// Crossed the exit plane inside the opening (or came within a ball's radius) on the
    /// way from `from` to `to`.
    pub fn passed(&self, from: &Vector3<f64>, to: &Vector3<f64>) -> bool {
        if let Some(radius) = self.radius {
            // The closest point of the segment: positions sampled far apart (a controller's
            // 10 Hz reports at race speed are 1.5 m apart) still find a 0.3 m waypoint.
            let d = to - from;
            let s = if d.norm_squared() > 0.0 {
                ((self.origin - from).dot(&d) / d.norm_squared()).clamp(0.0, 1.0)
            } else {
                1.0
            };
            return (from + d * s - self.origin).norm() <= radius;
        }
        let exit = 0.5 * self.length;
        let (a, b) = (self.local(from), self.local(to));
        if !(a.x < exit && b.x >= exit) {
            return false;
        }
        let s = (exit - a.x) / (b.x - a.x);
        let c = a + (b - a) * s;
        self.opening_distance(&Vector2::new(c.y, c.z)) <= 0.0
    }
}

fn edges(v: &[Vector2<f64>]) -> Vec<(Vector2<f64>, f64)> {
    (0..v.len())
        .map(|i| {
            let d = v[(i + 1) % v.len()] - v[i];
            let n = Vector2::new(d.y, -d.x) / d.norm();
            (n, n.dot(&v[i]))
        })
        .collect()
}

/// The gates of a track in flight order (laps unrolled), passed one after another.
#[derive(Clone, Debug)]
pub struct GateSequence {
    gates: Vec<SolidGate>,
    order: Vec<usize>,
    passed: usize,
}

impl GateSequence {
    pub fn new(track: &Track) -> GateSequence {
        GateSequence {
            gates: track.gates.iter().map(SolidGate::new).collect(),
            order: (0..track.laps).flat_map(|_| 0..track.gates.len()).collect(),
            passed: 0,
        }
    }

    /// Move from `from` to `to`: the next gate's name and its place in the sequence (1-based)
    /// if that passed it.
    pub fn advance(&mut self, from: &Vector3<f64>, to: &Vector3<f64>) -> Option<(&str, usize)> {
        let &next = self.order.get(self.passed)?;
        if !self.gates[next].passed(from, to) {
            return None;
        }
        self.passed += 1;
        Some((self.gates[next].name(), self.passed))
    }

    pub fn passed(&self) -> usize {
        self.passed
    }

    pub fn total(&self) -> usize {
        self.order.len()
    }

    /// Start over (a new flight).
    pub fn reset(&mut self) {
        self.passed = 0;
    }
}

/// What is wrong with a planned path among a track's solid gates.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum PathFault {
    #[error(
        "the path comes within {distance:.3} m of gate {gate}'s frame at {t:.2} s (the vehicle's radius is {radius:.3} m)"
    )]
    TouchesFrame {
        gate: String,
        t: f64,
        distance: f64,
        radius: f64,
    },
    #[error("the path does not pass gate {gate} (number {index} of {total} in flight order)")]
    MissesGate {
        gate: String,
        index: usize,
        total: usize,
    },
}

/// Checked points of a path at most this far apart in time [s]: at 15 m/s they are 0.15 m
/// apart, and a path that clears every frame at them comes no closer than 0.075 m less
/// between them.
const CHECK_STEP_S: f64 = 0.01;

/// The path's positions at most [`CHECK_STEP_S`] apart: its samples, or points
/// interpolated between coarser ones.
fn checked_points(path: &Trajectory) -> Vec<(f64, Vector3<f64>)> {
    if path.dt <= CHECK_STEP_S + 1e-12 {
        return path.samples.iter().map(|s| (s.t, s.state.p)).collect();
    }
    let n = (path.duration() / CHECK_STEP_S).ceil() as usize;
    (0..=n)
        .filter_map(|k| {
            let t = (k as f64 * CHECK_STEP_S).min(path.duration());
            path.interpolate(t).map(|s| (t, s.state.p))
        })
        .collect()
}

/// The first point of `path` where a ball of `radius` touches a frame of `gates` (the same
/// test as the simulator's crash).
pub fn frame_contact(gates: &[Gate], path: &Trajectory, radius: f64) -> Option<PathFault> {
    let solids: Vec<SolidGate> = gates.iter().map(SolidGate::new).collect();
    checked_points(path).into_iter().find_map(|(t, p)| {
        solids.iter().find_map(|g| {
            let distance = g.frame_distance(&p);
            (distance < radius).then(|| PathFault::TouchesFrame {
                gate: g.name().to_string(),
                t,
                distance,
                radius,
            })
        })
    })
}

/// The first gate of `track`'s sequence that `path` does not pass, by the flight's own test
/// (the exit plane crossed inside the opening, in order).
pub fn missed_gate(track: &Track, path: &Trajectory) -> Option<PathFault> {
    let mut sequence = GateSequence::new(track);
    for w in checked_points(path).windows(2) {
        sequence.advance(&w[0].1, &w[1].1);
    }
    (sequence.passed() < sequence.total()).then(|| {
        let gate = &sequence.gates[sequence.order[sequence.passed()]];
        PathFault::MissesGate {
            gate: gate.name().to_string(),
            index: sequence.passed() + 1,
            total: sequence.total(),
        }
    })
}

/// A plan is flyable among the gates when the vehicle's ball touches no frame and it passes
/// every gate in order: what the optimiser only imposes at its traversal points.
pub fn path_fault(track: &Track, path: &Trajectory, radius: f64) -> Option<PathFault> {
    frame_contact(&track.gates, path, radius).or_else(|| missed_gate(track, path))
}

/// The part `[lo, hi]` of the segment parameter s ∈ [0, 1] where every `α + β s ≤ 0` holds
/// (empty: `lo > hi`).
fn clip(rows: impl Iterator<Item = (f64, f64)>) -> (f64, f64) {
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    for (alpha, beta) in rows {
        if beta.abs() < 1e-12 {
            if alpha > 0.0 {
                return (1.0, 0.0);
            }
        } else if beta > 0.0 {
            hi = hi.min(-alpha / beta);
        } else {
            lo = lo.max(-alpha / beta);
        }
    }
    (lo, hi)
}

impl SolidGate {
    /// Does the frame hide what lies at `to` from an eye at `from`: does the segment between
    /// them pass through the frame's solid (the ring between the opening and its outer
    /// border, `frame_width` wide, over the frame's depth and a tunnel's length)? Balls and
    /// waypoints hide nothing. A point on the frame itself (a corner of this gate's opening)
    /// is not hidden by its own gate here: call this for the other gates.
    pub fn hides(&self, from: &Vector3<f64>, to: &Vector3<f64>) -> bool {
        if self.radius.is_some() {
            return false;
        }
        let (a, b) = (self.local(from), self.local(to));
        let d = b - a;
        let half = 0.5 * (self.length + self.frame_depth);
        // The slab of the frame's depth along the passage: |x| ≤ half.
        let slab = [(a.x - half, d.x), (-a.x - half, -d.x)];
        // In the plane: n·q − b ≤ offset for every edge (offset 0: the opening; w: the border).
        let ring = |offset: f64| {
            self.edges.iter().map(move |(n, e)| {
                let n3 = Vector3::new(0.0, n.x, n.y);
                (n3.dot(&a) - e - offset, n3.dot(&d))
            })
        };
        let outer = clip(slab.into_iter().chain(ring(self.frame_width)));
        if outer.0 > outer.1 {
            return false;
        }
        let opening = clip(slab.into_iter().chain(ring(0.0)));
        // The opening lies inside the border: hidden unless the segment's part within the
        // border is all within the opening.
        let inside = (opening.1 - opening.0).max(0.0);
        (outer.1 - outer.0) > inside + 1e-9
    }
}

/// Whether the point `to` (a corner of gate `own`, or none) is hidden from `from` by the frame
/// of another gate.
pub fn hidden(
    gates: &[SolidGate],
    own: Option<usize>,
    from: &Vector3<f64>,
    to: &Vector3<f64>,
) -> bool {
    gates
        .iter()
        .enumerate()
        .any(|(i, g)| Some(i) != own && g.hides(from, to))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square_track() -> Track {
        let text = r#"
[track]
name = "one"
laps = 2
[track.start]
position = [-5.0, 0.0, 1.0]
[track.end]
position = [5.0, 0.0, 1.0]
[[track.gate]]
name = "g1"
shape = "square"
side = 1.0
position = [0.0, 0.0, 1.0]
rpy_deg = [0.0, 0.0, 0.0]
frame_width = 0.3
"#;
        let source = crate::config::Source {
            name: "one.toml",
            text,
            dir: None,
        };
        match crate::config::parse(&source) {
            Ok(crate::config::ConfigFile::Track(t)) => t,
            other => panic!("not a track: {other:?}"),
        }
    }

    #[test]
    fn a_gate_is_passed_through_its_opening_along_its_direction_only() {
        let t = square_track();
        let g = SolidGate::new(&t.gates[0]);
        let (before, after) = (Vector3::new(-0.5, 0.1, 1.1), Vector3::new(0.5, 0.1, 1.1));
        assert!(g.passed(&before, &after));
        assert!(!g.passed(&after, &before), "backwards");
        let (beside, beside_after) = (Vector3::new(-0.5, 0.8, 1.0), Vector3::new(0.5, 0.8, 1.0));
        assert!(
            !g.passed(&beside, &beside_after),
            "through the frame, not the opening"
        );
        assert!(
            g.collides(&Vector3::new(0.0, 0.6, 1.0), 0.2),
            "on the frame"
        );
        assert!(
            !g.collides(&Vector3::new(0.0, 0.0, 1.0), 0.2),
            "in the middle"
        );
        assert!((g.frame_distance(&Vector3::new(0.0, 0.3, 1.0)) - 0.2).abs() < 1e-12);
    }

    #[test]
    fn a_waypoint_is_passed_by_a_segment_through_it_even_with_both_ends_outside() {
        let mut t = square_track();
        t.gates[0].shape = GateShape::Waypoint { tolerance: 0.3 };
        let g = SolidGate::new(&t.gates[0]);
        let (a, b) = (Vector3::new(-0.8, 0.1, 1.0), Vector3::new(0.8, 0.1, 1.0));
        assert!(g.passed(&a, &b));
        let (c, d) = (Vector3::new(-0.8, 0.5, 1.0), Vector3::new(0.8, 0.5, 1.0));
        assert!(!g.passed(&c, &d));
        assert!(g.passed(&Vector3::new(0.1, 0.0, 1.0), &Vector3::new(0.1, 0.0, 1.0)));
    }

    /// A straight path at 1 m height along x, sampled every 10 ms, offset by `y`.
    fn straight_path(y: f64, x0: f64, x1: f64) -> Trajectory {
        let n = 200;
        let samples = (0..=n)
            .map(|k| {
                let s = k as f64 / n as f64;
                let mut state = crate::State::at_rest(
                    Vector3::new(x0 + (x1 - x0) * s, y, 1.0),
                    nalgebra::Vector4::zeros(),
                );
                state.v = Vector3::new((x1 - x0) / 2.0, 0.0, 0.0);
                crate::trajectory::TrajectorySample {
                    t: 2.0 * s,
                    state,
                    input: nalgebra::Vector4::zeros(),
                }
            })
            .collect();
        Trajectory::from_samples(samples, 0.01)
    }

    #[test]
    fn a_path_through_the_opening_is_clear_and_one_through_the_frame_is_named() {
        let mut t = square_track();
        t.laps = 1;
        assert_eq!(path_fault(&t, &straight_path(0.0, -5.0, 5.0), 0.2), None);
        // 0.6 m off centre: the 0.2 m ball overlaps the frame (opening ±0.5 m).
        match path_fault(&t, &straight_path(0.6, -5.0, 5.0), 0.2) {
            Some(PathFault::TouchesFrame {
                gate, t, distance, ..
            }) => {
                assert_eq!(gate, "g1");
                assert!((t - 1.0).abs() < 0.05, "at the gate, half-way: {t}");
                assert!(distance < 0.2);
            }
            other => panic!("expected a frame contact, got {other:?}"),
        }
        // Well beside the gate: no frame, but the gate is not passed.
        let beside = straight_path(3.0, -5.0, 5.0);
        assert_eq!(frame_contact(&t.gates, &beside, 0.2), None);
        assert_eq!(
            path_fault(&t, &beside, 0.2),
            Some(PathFault::MissesGate {
                gate: "g1".into(),
                index: 1,
                total: 1
            })
        );
        // Sampled 0.5 s apart (2.5 m) with no sample near the gate, the same path through
        // the frame is still caught.
        let mut coarse = straight_path(0.6, -5.0, 5.0);
        coarse.samples = coarse.samples.into_iter().skip(25).step_by(50).collect();
        assert!(coarse.samples.iter().all(|s| s.state.p.x.abs() > 1.0));
        coarse.dt = 0.5;
        assert!(matches!(
            frame_contact(&t.gates, &coarse, 0.2),
            Some(PathFault::TouchesFrame { .. })
        ));
        // Two laps need two passes: one straight pass leaves the second.
        t.laps = 2;
        assert!(matches!(
            missed_gate(&t, &straight_path(0.0, -5.0, 5.0)),
            Some(PathFault::MissesGate { index: 2, .. })
        ));
    }

    #[test]
    fn the_sequence_counts_each_lap_and_ignores_repeated_crossings_at_the_end() {
        let mut seq = GateSequence::new(&square_track());
        let (a, b) = (Vector3::new(-0.5, 0.0, 1.0), Vector3::new(0.5, 0.0, 1.0));
        assert_eq!(seq.total(), 2);
        assert_eq!(seq.advance(&a, &a), None);
        assert_eq!(seq.advance(&a, &b), Some(("g1", 1)));
        assert_eq!(seq.advance(&a, &b), Some(("g1", 2)));
        assert_eq!(seq.advance(&a, &b), None, "the track is done");
        seq.reset();
        assert_eq!(seq.passed(), 0);
    }

    /// A 1 m square opening with a 0.2 m frame, 5 cm deep, facing +x at `x` on the x axis.
    fn square_at(x: f64) -> SolidGate {
        let half = 0.5;
        SolidGate {
            name: "g".into(),
            origin: Vector3::new(x, 0.0, 1.0),
            rotation: Matrix3::identity(),
            edges: edges(&[
                Vector2::new(-half, -half),
                Vector2::new(half, -half),
                Vector2::new(half, half),
                Vector2::new(-half, half),
            ]),
            frame_width: 0.2,
            frame_depth: 0.05,
            length: 0.0,
            radius: None,
        }
    }

    #[test]
    fn a_nearer_frame_hides_what_lies_behind_it_but_not_what_its_opening_shows() {
        let near = square_at(3.0);
        let eye = Vector3::new(0.0, 0.0, 1.0);
        // Straight through the opening to a point behind: seen.
        assert!(!near.hides(&eye, &Vector3::new(6.0, 0.2, 1.1)));
        // Through the frame's ring (0.6 m off the axis at the gate, inside the 0.7 m border).
        assert!(near.hides(&eye, &Vector3::new(6.0, 1.2, 1.0)));
        // Past the outer border: seen.
        assert!(!near.hides(&eye, &Vector3::new(6.0, 2.0, 1.0)));
        // In front of the gate: nothing between.
        assert!(!near.hides(&eye, &Vector3::new(2.0, 0.6, 1.0)));
        // The other gates only: a corner of the nearer gate itself is not hidden by it.
        let far = square_at(6.0);
        let corner = Vector3::new(6.0, 0.5, 1.5);
        let gates = [near, far];
        assert!(
            !hidden(&gates, Some(1), &eye, &corner),
            "seen through the near opening"
        );
        let hidden_corner = Vector3::new(6.0, 1.2, 1.0);
        assert!(hidden(&gates, Some(1), &eye, &hidden_corner));
    }

    #[test]
    fn a_grazing_line_along_the_frame_plane_and_balls_hide_nothing_they_should_not() {
        let g = square_at(3.0);
        // Along the gate's plane, through its ring: hidden (the frame is in the way).
        assert!(g.hides(&Vector3::new(3.0, -2.0, 1.0), &Vector3::new(3.0, 2.0, 1.0)));
        // Along the plane but through the opening only (from inside to inside): seen.
        assert!(!g.hides(&Vector3::new(3.0, -0.3, 1.0), &Vector3::new(3.0, 0.3, 1.0)));
        let ball = SolidGate {
            radius: Some(0.5),
            ..square_at(3.0)
        };
        assert!(!ball.hides(&Vector3::new(0.0, 0.0, 1.0), &Vector3::new(6.0, 1.2, 1.0)));
    }
}
