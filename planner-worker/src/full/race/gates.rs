//! The rows a traversal set puts on the node that ends its segment (paper eq. 53's gate
//! constraints): a planar gate's plane as equalities and its sides as inequalities, a
//! tunnel's faces as inequalities, a waypoint ball as one inequality.

use nalgebra::Vector3;

/// What a traversal set asks of the node that ends its segment.
#[derive(Clone, Debug, PartialEq)]
pub enum GateRows {
    /// a·p = b rows (the plane of a planar gate) and a·p ≤ b rows (its sides, or a tunnel).
    Halfspaces {
        planes: Vec<(Vector3<f64>, f64)>,
        sides: Vec<(Vector3<f64>, f64)>,
    },
    /// ‖p − c‖ ≤ r (TOWP).
    Ball { center: Vector3<f64>, radius: f64 },
}

impl GateRows {
    /// From a convex set: a prism's two opposite caps at one offset are a plane.
    pub fn from_set(set: &model::geometry::ConvexSet) -> GateRows {
        match set {
            model::geometry::ConvexSet::Ball { center, radius } => GateRows::Ball {
                center: *center,
                radius: *radius,
            },
            model::geometry::ConvexSet::Prism(prism) => {
                let h = prism.halfspaces();
                let rows: Vec<(Vector3<f64>, f64)> = h
                    .normals
                    .iter()
                    .copied()
                    .zip(h.offsets.iter().copied())
                    .collect();
                let n = rows.len();
                if prism.is_planar() && n >= 2 {
                    GateRows::Halfspaces {
                        planes: vec![rows[n - 2]],
                        sides: rows[..n - 2].to_vec(),
                    }
                } else {
                    GateRows::Halfspaces {
                        planes: Vec::new(),
                        sides: rows,
                    }
                }
            }
        }
    }

    pub(super) fn equalities(&self) -> usize {
        match self {
            GateRows::Halfspaces { planes, .. } => planes.len(),
            GateRows::Ball { .. } => 0,
        }
    }

    pub(super) fn inequalities(&self) -> usize {
        match self {
            GateRows::Halfspaces { sides, .. } => sides.len(),
            GateRows::Ball { .. } => 1,
        }
    }
}
