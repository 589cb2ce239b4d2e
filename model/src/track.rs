//! Race tracks: an ordered list of gates or waypoints between a start and an end state.
//!
//! Each gate yields one or more traversal sets (eqs. 4–7): a planar gate one polygon; a
//! prism (tunnel) of length L its entry face, `midpoints` sections inside, and its exit face;
//! a ball or waypoint one ball. In waypoint-passing mode (TOWP) every set is replaced by a
//! ball of the waypoint tolerance around its centre; in gate-traversing mode (TOGT) the sets
//! themselves are used, shrunk by the vehicle's collision radius.

use crate::geometry::{ConvexSet, GeometryError, Prism};
use nalgebra::{Matrix3, Vector2, Vector3, Vector4};

/// How the planner treats the track.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Time-optimal waypoint passing: balls of the waypoint tolerance around each set's centre.
    Towp,
    /// Time-optimal gate traversing: the gates' convex sets shrunk by the collision radius.
    Togt,
}

#[derive(Clone, Debug, PartialEq)]
pub enum GateShape {
    /// Convex polygon opening in the gate's local y-z plane, optionally swept into a prism
    /// (tunnel) of `length` along local x, centred on the gate position.
    Polygon {
        vertices: Vec<Vector2<f64>>,
        length: f64,
        midpoints: usize,
    },
    /// A spherical gate of the given radius (the centre must pass inside it).
    Ball { radius: f64 },
    /// A waypoint with a tolerance radius (not a physical object: never shrunk).
    Waypoint { tolerance: f64 },
}

#[derive(Clone, Debug, PartialEq)]
pub struct Gate {
    pub name: String,
    pub position: Vector3<f64>,
    /// Local → world rotation; local x is the direction of passage.
    pub rotation: Matrix3<f64>,
    pub shape: GateShape,
    /// Width of the solid frame around a polygon opening [m] (for collision in simulation).
    pub frame_width: f64,
    /// Thickness of the frame along the passage direction [m].
    pub frame_depth: f64,
}

/// A visual landmark: a gate's opening as seen by the camera (paper Sec. IV, eqs. 42–48).
#[derive(Clone, Debug, PartialEq)]
pub struct Landmark {
    pub gate: usize,
    /// Inner corners of the opening (the features), world frame.
    pub corners: Vec<Vector3<f64>>,
    pub centroid: Vector3<f64>,
    /// Direction of passage; the gate faces a camera looking along it.
    pub facing: Vector3<f64>,
    /// Characteristic size L: the side of a square of the opening's area.
    pub size: f64,
}

/// Boundary state of a track.
#[derive(Clone, Debug, PartialEq)]
pub struct TrackState {
    pub position: Vector3<f64>,
    pub velocity: Vector3<f64>,
    /// Attitude `[w, x, y, z]` (start only; the end attitude is free unless at rest).
    pub attitude: Vector4<f64>,
    pub body_rates: Vector3<f64>,
    /// Acceleration and jerk of the flat output (zero at rest; a replan from a flying state
    /// carries them so the new trajectory joins the old one with continuous thrust).
    pub acceleration: Vector3<f64>,
    pub jerk: Vector3<f64>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Track {
    pub name: String,
    pub start: TrackState,
    pub end: TrackState,
    /// Gates of one lap, in order.
    pub gates: Vec<Gate>,
    pub laps: usize,
    /// Tolerance radius for waypoint-passing mode [m].
    pub waypoint_tolerance: f64,
}

/// One constraint set of the planning problem with its origin.
#[derive(Clone, Debug, PartialEq)]
pub struct TraversalSet {
    /// Index of the gate in the flown sequence (laps unrolled).
    pub sequence_index: usize,
    pub gate_name: String,
    pub set: ConvexSet,
}

impl TrackState {
    /// At rest and level at `p`.
    pub fn at_rest(p: Vector3<f64>) -> TrackState {
        TrackState {
            position: p,
            velocity: Vector3::zeros(),
            attitude: Vector4::new(1.0, 0.0, 0.0, 0.0),
            body_rates: Vector3::zeros(),
            acceleration: Vector3::zeros(),
            jerk: Vector3::zeros(),
        }
    }
}

impl Gate {
    fn prism(&self, x_min: f64, x_max: f64, vertices: &[Vector2<f64>]) -> Prism {
        Prism {
            origin: self.position,
            rotation: self.rotation,
            vertices: vertices.to_vec(),
            x_min,
            x_max,
        }
    }

    /// The unshrunk sets this gate adds to the sequence, in flight order.
    pub fn traversal_sets(&self) -> Vec<ConvexSet> {
        match &self.shape {
            GateShape::Polygon {
                vertices,
                length,
                midpoints,
            } => {
                if *length <= 1e-3 {
                    return vec![ConvexSet::Prism(self.prism(0.0, 0.0, vertices))];
                }
                let (x0, x1) = (-0.5 * length, 0.5 * length);
                let mut sets = vec![ConvexSet::Prism(self.prism(x0, x0, vertices))];
                // Each midpoint section is the whole tunnel: the point only has to stay inside,
                // but it is ordered along the tunnel by its initial guess in the planner.
                for _ in 0..*midpoints {
                    sets.push(ConvexSet::Prism(self.prism(x0, x1, vertices)));
                }
                sets.push(ConvexSet::Prism(self.prism(x1, x1, vertices)));
                sets
            }
            GateShape::Ball { radius } => vec![ConvexSet::Ball {
                center: self.position,
                radius: *radius,
            }],
            GateShape::Waypoint { tolerance } => vec![ConvexSet::Ball {
                center: self.position,
                radius: *tolerance,
            }],
        }
    }

    /// Initial guesses for the traversal points (set centres, tunnel midpoints spread evenly).
    pub fn traversal_guesses(&self) -> Vec<Vector3<f64>> {
        match &self.shape {
            GateShape::Polygon {
                length, midpoints, ..
            } if *length > 1e-3 => {
                let axis = self.rotation.column(0).into_owned();
                let n = midpoints + 1;
                (0..=n)
                    .map(|i| self.position + axis * (-0.5 * length + length * i as f64 / n as f64))
                    .collect()
            }
            _ => self.traversal_sets().iter().map(|s| s.center()).collect(),
        }
    }

    /// The gate's opening as a visual landmark; `None` for balls and waypoints.
    pub fn landmark(&self, index: usize) -> Option<Landmark> {
        let GateShape::Polygon {
            vertices, length, ..
        } = &self.shape
        else {
            return None;
        };
        let entry = self.prism(-0.5 * length.max(0.0), -0.5 * length.max(0.0), vertices);
        Some(Landmark {
            gate: index,
            corners: entry.corners_at(entry.x_min),
            centroid: entry.centroid(),
            facing: entry.passage(),
            size: entry.area().sqrt(),
        })
    }
}

impl Track {
    /// The flown gate sequence with laps unrolled.
    pub fn sequence(&self) -> impl Iterator<Item = &Gate> {
        (0..self.laps).flat_map(move |_| self.gates.iter())
    }

    /// Constraint sets for the planner in the given mode, shrunk by `collision_radius` (TOGT).
    pub fn traversal_sets(
        &self,
        mode: Mode,
        collision_radius: f64,
    ) -> Result<Vec<TraversalSet>, (String, GeometryError)> {
        let mut out = Vec::new();
        for (i, gate) in self.sequence().enumerate() {
            for set in gate.traversal_sets() {
                let set = match (mode, &gate.shape) {
                    (_, GateShape::Waypoint { .. }) => set,
                    (Mode::Towp, _) => ConvexSet::Ball {
                        center: set.center(),
                        radius: self.waypoint_tolerance,
                    },
                    (Mode::Togt, _) => set
                        .shrink(collision_radius)
                        .map_err(|e| (gate.name.clone(), e))?,
                };
                out.push(TraversalSet {
                    sequence_index: i,
                    gate_name: gate.name.clone(),
                    set,
                });
            }
        }
        Ok(out)
    }

    /// The track as a planner should see it when the vehicle must clear the gates' solid
    /// frames, not only cross the opening: every framed polygon gate becomes a tunnel that
    /// extends `clearance` beyond the frame's depth on both sides.
    ///
    /// Why: in TOGT the traversal point is constrained only in the gate plane, so a path that
    /// crosses it obliquely near an edge can pass a ball of the collision radius through the
    /// frame just before or after the plane (seen in flight on Split-S). Constraining the
    /// entry and exit faces of the slab in which a ball can touch the frame, and the convex
    /// set between them, keeps the whole crossing clear. Peers' figures assume planar gates,
    /// so the planner benchmarks do not use this.
    pub fn with_frame_clearance(&self, clearance: f64) -> Track {
        let mut track = self.clone();
        for gate in &mut track.gates {
            if gate.frame_width <= 0.0 {
                continue;
            }
            if let GateShape::Polygon { length, .. } = &mut gate.shape {
                *length = length.max(0.0) + gate.frame_depth + 2.0 * clearance;
            }
        }
        track
    }

    /// Landmarks of one lap (the same physical gates are flown every lap), each physical
    /// gate once: a track that writes its laps out gate by gate (CPC's 19 positions) lists
    /// one gate two or three times, and the camera sees it once. A landmark carries the
    /// index of the first gate standing there.
    pub fn landmarks(&self) -> Vec<Landmark> {
        let mut out: Vec<Landmark> = Vec::new();
        for (i, g) in self.gates.iter().enumerate() {
            if let Some(l) = g.landmark(i)
                && !out.iter().any(|o| same_place(o, &l))
            {
                out.push(l);
            }
        }
        out
    }

    /// The index of the first gate that stands where gate `i` stands (the one its landmark
    /// is named after); `i` itself for a gate listed once or without a landmark.
    pub fn landmark_gate(&self, i: usize) -> usize {
        let Some(mine) = self.gates.get(i).and_then(|g| g.landmark(i)) else {
            return i;
        };
        self.gates[..i]
            .iter()
            .enumerate()
            .position(|(j, g)| g.landmark(j).is_some_and(|l| same_place(&l, &mine)))
            .unwrap_or(i)
    }

    /// Length of the polyline start → gate centres (laps unrolled) → end.
    pub fn polyline_length(&self) -> f64 {
        let mut pts = vec![self.start.position];
        pts.extend(self.sequence().flat_map(|g| g.traversal_guesses()));
        pts.push(self.end.position);
        pts.windows(2).map(|w| (w[1] - w[0]).norm()).sum()
    }

    pub fn gate_count(&self) -> usize {
        self.gates.len() * self.laps
    }
}

/// Two landmarks of the same physical gate: the same corners, to a micrometre.
fn same_place(a: &Landmark, b: &Landmark) -> bool {
    a.corners.len() == b.corners.len()
        && a.corners
            .iter()
            .zip(&b.corners)
            .all(|(x, y)| (x - y).norm() < 1e-6)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::regular_polygon;

    #[test]
    fn a_gate_listed_once_per_lap_is_one_landmark() {
        let square = |x: f64| Gate {
            name: format!("g{x}"),
            position: Vector3::new(x, 0.0, 2.0),
            rotation: Matrix3::identity(),
            shape: GateShape::Polygon {
                vertices: regular_polygon(4, 1.0, std::f64::consts::FRAC_PI_4),
                length: 0.0,
                midpoints: 0,
            },
            frame_width: 0.2,
            frame_depth: 0.05,
        };
        let track = Track {
            name: "written out".into(),
            start: TrackState::at_rest(Vector3::zeros()),
            end: TrackState::at_rest(Vector3::zeros()),
            gates: vec![
                square(5.0),
                square(10.0),
                square(5.0),
                square(10.0),
                square(5.0),
            ],
            laps: 1,
            waypoint_tolerance: 0.3,
        };
        let landmarks = track.landmarks();
        assert_eq!(landmarks.len(), 2);
        assert_eq!(landmarks.iter().map(|l| l.gate).collect::<Vec<_>>(), [0, 1]);
        let named: Vec<usize> = (0..5).map(|i| track.landmark_gate(i)).collect();
        assert_eq!(named, [0, 1, 0, 1, 0]);
    }

    fn tunnel() -> Gate {
        Gate {
            name: "tunnel".into(),
            position: Vector3::new(5.0, 0.0, 2.0),
            rotation: Matrix3::identity(),
            shape: GateShape::Polygon {
                vertices: regular_polygon(5, 2.0, std::f64::consts::FRAC_PI_2),
                length: 16.0,
                midpoints: 1,
            },
            frame_width: 0.2,
            frame_depth: 0.05,
        }
    }

    #[test]
    fn tunnel_gives_entry_midpoints_and_exit() {
        let g = tunnel();
        let sets = g.traversal_sets();
        assert_eq!(sets.len(), 3);
        let guesses = g.traversal_guesses();
        assert!((guesses[0] - Vector3::new(-3.0, 0.0, 2.0)).norm() < 1e-12);
        assert!((guesses[1] - Vector3::new(5.0, 0.0, 2.0)).norm() < 1e-12);
        assert!((guesses[2] - Vector3::new(13.0, 0.0, 2.0)).norm() < 1e-12);
        for (s, p) in sets.iter().zip(&guesses) {
            assert!(s.contains(p, 1e-9));
        }
    }

    #[test]
    fn frame_clearance_turns_a_framed_plane_gate_into_a_slab_around_its_frame() {
        let plane = Gate {
            shape: GateShape::Polygon {
                vertices: regular_polygon(4, 1.0, 0.0),
                length: 0.0,
                midpoints: 0,
            },
            ..tunnel()
        };
        let track = Track {
            name: "t".into(),
            start: TrackState::at_rest(Vector3::zeros()),
            end: TrackState::at_rest(Vector3::new(20.0, 0.0, 2.0)),
            gates: vec![
                plane.clone(),
                Gate {
                    frame_width: 0.0,
                    ..plane
                },
            ],
            laps: 1,
            waypoint_tolerance: 0.3,
        };
        let cleared = track.with_frame_clearance(0.3);
        let sets = cleared.gates[0].traversal_sets();
        assert_eq!(sets.len(), 2, "entry and exit faces");
        let guesses = cleared.gates[0].traversal_guesses();
        assert!((guesses[0].x - (5.0 - 0.325)).abs() < 1e-12);
        assert!((guesses[1].x - (5.0 + 0.325)).abs() < 1e-12);
        // A gate without a frame is left planar.
        assert_eq!(cleared.gates[1], track.gates[1]);
    }

    #[test]
    fn towp_replaces_gates_by_tolerance_balls_and_laps_unroll() {
        let track = Track {
            name: "t".into(),
            start: TrackState::at_rest(Vector3::zeros()),
            end: TrackState::at_rest(Vector3::new(20.0, 0.0, 2.0)),
            gates: vec![tunnel()],
            laps: 2,
            waypoint_tolerance: 0.3,
        };
        let towp = track.traversal_sets(Mode::Towp, 0.2).unwrap();
        assert_eq!(towp.len(), 6);
        assert!(
            towp.iter()
                .all(|s| matches!(s.set, ConvexSet::Ball { radius, .. } if radius == 0.3))
        );
        assert_eq!(towp[5].sequence_index, 1);
        let togt = track.traversal_sets(Mode::Togt, 0.2).unwrap();
        assert!(togt.iter().all(|s| matches!(s.set, ConvexSet::Prism(_))));
        let err = track.traversal_sets(Mode::Togt, 5.0).unwrap_err();
        assert_eq!(err.0, "tunnel");
    }

    #[test]
    fn landmark_of_a_square_gate_has_its_corners_and_side() {
        let g = Gate {
            shape: GateShape::Polygon {
                vertices: vec![
                    Vector2::new(-0.725, -0.725),
                    Vector2::new(0.725, -0.725),
                    Vector2::new(0.725, 0.725),
                    Vector2::new(-0.725, 0.725),
                ],
                length: 0.0,
                midpoints: 0,
            },
            ..tunnel()
        };
        let l = g.landmark(3).unwrap();
        assert_eq!(l.corners.len(), 4);
        assert!((l.size - 1.45).abs() < 1e-12);
        assert!((l.centroid - g.position).norm() < 1e-12);
        assert_eq!(l.facing, Vector3::x());
    }
}
