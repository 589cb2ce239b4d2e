//! Gates as solid objects: the opening a vehicle passes through and the frame around it.
//! The simulator crashes a vehicle on the frame and counts a gate as passed when the exit
//! plane is crossed inside the opening; flightd tells the ground station of each gate passed
//! by the same test on the positions the controller reports.

use crate::track::{Gate, GateShape, Track};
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
}
