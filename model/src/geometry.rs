//! Convex traversal sets (paper Sec. III-B.3–4, eq. 6): planar polygons of any number of
//! vertices, prisms (a polygon swept along its normal, for tunnels) and balls, with their
//! halfspace form `A p ≤ b` and the shrinking by the vehicle's collision radius.
//!
//! A polygon lives in the local y-z plane of its frame; local x is the direction of passage.
//! Vertices are given counter-clockwise in (y, z) (the loader reorders clockwise input).

use nalgebra::{Matrix3, Vector2, Vector3};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    #[error("a polygon needs at least 3 vertices, got {0}")]
    TooFewVertices(usize),
    #[error("the polygon is not convex (the turn at vertex {0} goes the other way)")]
    NotConvex(usize),
    #[error("the polygon is degenerate (zero area or repeated vertices)")]
    Degenerate,
    #[error(
        "nothing is left after shrinking by the collision radius {radius} m (the opening's inradius is {inradius:.3} m)"
    )]
    NothingLeft { radius: f64, inradius: f64 },
}

/// Halfspaces `a_iᵀ p ≤ b_i` with unit normals `a_i`.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Halfspaces {
    pub normals: Vec<Vector3<f64>>,
    pub offsets: Vec<f64>,
}

impl Halfspaces {
    fn push(&mut self, a: Vector3<f64>, b: f64) {
        self.normals.push(a);
        self.offsets.push(b);
    }

    /// Largest violation `max_i (a_iᵀ p − b_i)`; ≤ 0 inside.
    pub fn max_violation(&self, p: &Vector3<f64>) -> f64 {
        self.normals
            .iter()
            .zip(&self.offsets)
            .map(|(a, b)| a.dot(p) - b)
            .fold(f64::NEG_INFINITY, f64::max)
    }
}

/// A convex polygon in the local y-z plane, swept along local x over `[x_min, x_max]`
/// (a planar gate when `x_min == x_max`).
#[derive(Clone, Debug, PartialEq)]
pub struct Prism {
    pub origin: Vector3<f64>,
    /// Local → world rotation; column 0 is the direction of passage.
    pub rotation: Matrix3<f64>,
    /// Counter-clockwise vertices in local (y, z).
    pub vertices: Vec<Vector2<f64>>,
    pub x_min: f64,
    pub x_max: f64,
}

/// A convex set a trajectory point must lie in.
#[derive(Clone, Debug, PartialEq)]
pub enum ConvexSet {
    Prism(Prism),
    Ball { center: Vector3<f64>, radius: f64 },
}

/// Signed area of a polygon (positive when counter-clockwise).
pub fn signed_area(v: &[Vector2<f64>]) -> f64 {
    let n = v.len();
    (0..n).map(|i| cross2(&v[i], &v[(i + 1) % n])).sum::<f64>() / 2.0
}

fn cross2(a: &Vector2<f64>, b: &Vector2<f64>) -> f64 {
    a.x * b.y - a.y * b.x
}

/// Check convexity and orientation; returns the vertices counter-clockwise.
pub fn convex_polygon(mut v: Vec<Vector2<f64>>) -> Result<Vec<Vector2<f64>>, GeometryError> {
    if v.len() < 3 {
        return Err(GeometryError::TooFewVertices(v.len()));
    }
    let area = signed_area(&v);
    let scale = v.iter().map(|p| p.norm()).fold(0.0, f64::max).max(1e-9);
    if area.abs() < 1e-9 * scale * scale {
        return Err(GeometryError::Degenerate);
    }
    if area < 0.0 {
        v.reverse();
    }
    let n = v.len();
    for i in 0..n {
        let e0 = v[(i + 1) % n] - v[i];
        let e1 = v[(i + 2) % n] - v[(i + 1) % n];
        if e0.norm() < 1e-9 * scale {
            return Err(GeometryError::Degenerate);
        }
        if cross2(&e0, &e1) < -1e-12 * scale * scale {
            return Err(GeometryError::NotConvex((i + 1) % n));
        }
    }
    Ok(v)
}

/// Outward unit normals and offsets of the edges of a counter-clockwise polygon: `n·x ≤ b`.
fn edge_halfplanes(v: &[Vector2<f64>]) -> Vec<(Vector2<f64>, f64)> {
    let n = v.len();
    (0..n)
        .filter_map(|i| {
            let d = v[(i + 1) % n] - v[i];
            let len = d.norm();
            (len > 0.0).then(|| {
                let normal = Vector2::new(d.y, -d.x) / len;
                (normal, normal.dot(&v[i]))
            })
        })
        .collect()
}

/// Intersection of half-planes `n·x ≤ b` (convex clipping of a large square).
fn clip(halfplanes: &[(Vector2<f64>, f64)], extent: f64) -> Vec<Vector2<f64>> {
    let mut poly = vec![
        Vector2::new(-extent, -extent),
        Vector2::new(extent, -extent),
        Vector2::new(extent, extent),
        Vector2::new(-extent, extent),
    ];
    for (n, b) in halfplanes {
        let mut out = Vec::with_capacity(poly.len() + 1);
        for i in 0..poly.len() {
            let (p, q) = (poly[i], poly[(i + 1) % poly.len()]);
            let (dp, dq) = (n.dot(&p) - b, n.dot(&q) - b);
            if dp <= 0.0 {
                out.push(p);
            }
            if (dp < 0.0 && dq > 0.0) || (dp > 0.0 && dq < 0.0) {
                out.push(p + (q - p) * (dp / (dp - dq)));
            }
        }
        poly = out;
        if poly.is_empty() {
            break;
        }
    }
    poly
}

/// Radius of the largest circle inside a convex polygon (bisection on the shrink distance).
pub fn inradius(v: &[Vector2<f64>]) -> f64 {
    let planes = edge_halfplanes(v);
    let extent = v.iter().map(|p| p.amax()).fold(1.0, f64::max) * 4.0;
    let (mut lo, mut hi) = (0.0, extent);
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        let shrunk: Vec<_> = planes.iter().map(|(n, b)| (*n, b - mid)).collect();
        let poly = clip(&shrunk, extent);
        if poly.len() >= 3 && signed_area(&poly) > 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

impl Prism {
    fn world(&self, x: f64, yz: &Vector2<f64>) -> Vector3<f64> {
        self.origin + self.rotation * Vector3::new(x, yz.x, yz.y)
    }

    pub fn is_planar(&self) -> bool {
        self.x_max - self.x_min <= 0.0
    }

    /// Direction of passage (local x) in the world.
    pub fn passage(&self) -> Vector3<f64> {
        self.rotation.column(0).into_owned()
    }

    /// Centroid of the polygon (area-weighted), at the middle of the sweep.
    pub fn centroid(&self) -> Vector3<f64> {
        let v = &self.vertices;
        let n = v.len();
        let a = signed_area(v);
        let mut c = Vector2::zeros();
        for i in 0..n {
            let (p, q) = (v[i], v[(i + 1) % n]);
            c += (p + q) * cross2(&p, &q);
        }
        c /= 6.0 * a;
        self.world(0.5 * (self.x_min + self.x_max), &c)
    }

    /// Polygon corners at local x (world frame).
    pub fn corners_at(&self, x: f64) -> Vec<Vector3<f64>> {
        self.vertices.iter().map(|v| self.world(x, v)).collect()
    }

    /// All vertices of the set (both caps of a prism; one face of a planar polygon).
    pub fn vertices_world(&self) -> Vec<Vector3<f64>> {
        let mut out = self.corners_at(self.x_min);
        if !self.is_planar() {
            out.extend(self.corners_at(self.x_max));
        }
        out
    }

    pub fn area(&self) -> f64 {
        signed_area(&self.vertices)
    }

    /// Halfspace form: the side faces, then the two caps (for a planar polygon the caps
    /// coincide and pin the point to the plane).
    pub fn halfspaces(&self) -> Halfspaces {
        let mut h = Halfspaces::default();
        for (n, b) in edge_halfplanes(&self.vertices) {
            let a = self.rotation * Vector3::new(0.0, n.x, n.y);
            h.push(a, b + a.dot(&self.origin));
        }
        let ax = self.passage();
        h.push(ax, self.x_max + ax.dot(&self.origin));
        h.push(-ax, -self.x_min - ax.dot(&self.origin));
        h
    }

    /// Shrink the side walls by `r` (the caps stay: a gate plane is not a wall).
    pub fn shrink(&self, r: f64) -> Result<Prism, GeometryError> {
        if r <= 0.0 {
            return Ok(self.clone());
        }
        let planes: Vec<_> = edge_halfplanes(&self.vertices)
            .into_iter()
            .map(|(n, b)| (n, b - r))
            .collect();
        let extent = self.vertices.iter().map(|p| p.amax()).fold(1.0, f64::max) * 4.0;
        let poly = clip(&planes, extent);
        let too_small = || GeometryError::NothingLeft {
            radius: r,
            inradius: inradius(&self.vertices),
        };
        if poly.len() < 3 || signed_area(&poly) < 1e-12 {
            return Err(too_small());
        }
        // Drop near-duplicate vertices the clipping can leave at sharp corners.
        let mut cleaned: Vec<Vector2<f64>> = Vec::with_capacity(poly.len());
        for p in poly {
            if cleaned
                .last()
                .is_none_or(|q: &Vector2<f64>| (p - q).norm() > 1e-9)
            {
                cleaned.push(p);
            }
        }
        if cleaned.len() > 1 && (cleaned[0] - cleaned[cleaned.len() - 1]).norm() <= 1e-9 {
            cleaned.pop();
        }
        if cleaned.len() < 3 {
            return Err(too_small());
        }
        Ok(Prism {
            vertices: cleaned,
            ..self.clone()
        })
    }
}

impl ConvexSet {
    pub fn center(&self) -> Vector3<f64> {
        match self {
            ConvexSet::Prism(p) => p.centroid(),
            ConvexSet::Ball { center, .. } => *center,
        }
    }

    /// Halfspace form; `None` for a ball (the other class of the paper, eq. 4).
    pub fn halfspaces(&self) -> Option<Halfspaces> {
        match self {
            ConvexSet::Prism(p) => Some(p.halfspaces()),
            ConvexSet::Ball { .. } => None,
        }
    }

    /// Containment with an absolute tolerance (planar polygons need one for the plane).
    pub fn contains(&self, p: &Vector3<f64>, tol: f64) -> bool {
        match self {
            ConvexSet::Prism(prism) => prism.halfspaces().max_violation(p) <= tol,
            ConvexSet::Ball { center, radius } => (p - center).norm() <= radius + tol,
        }
    }

    /// The set shrunk by the collision radius `r` (error if nothing is left).
    pub fn shrink(&self, r: f64) -> Result<ConvexSet, GeometryError> {
        match self {
            ConvexSet::Prism(p) => Ok(ConvexSet::Prism(p.shrink(r)?)),
            ConvexSet::Ball { center, radius } => {
                if r >= *radius {
                    Err(GeometryError::NothingLeft {
                        radius: r,
                        inradius: *radius,
                    })
                } else {
                    Ok(ConvexSet::Ball {
                        center: *center,
                        radius: radius - r,
                    })
                }
            }
        }
    }
}

/// Regular polygon with circumradius `r`, one vertex at angle `start` (radians, in the y-z
/// plane measured from +y towards +z), counter-clockwise.
pub fn regular_polygon(n: usize, r: f64, start: f64) -> Vec<Vector2<f64>> {
    (0..n)
        .map(|i| {
            let a = start + std::f64::consts::TAU * i as f64 / n as f64;
            Vector2::new(r * a.cos(), r * a.sin())
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::rotation_from_rpy;

    fn shapes() -> Vec<(&'static str, Vec<Vector2<f64>>)> {
        vec![
            (
                "triangle",
                vec![
                    Vector2::new(-1.2, -1.2),
                    Vector2::new(1.2, -1.2),
                    Vector2::new(0.0, 1.2),
                ],
            ),
            (
                "rectangle",
                vec![
                    Vector2::new(-0.8, -0.5),
                    Vector2::new(0.8, -0.5),
                    Vector2::new(0.8, 0.5),
                    Vector2::new(-0.8, 0.5),
                ],
            ),
            (
                "pentagon",
                regular_polygon(5, 2.0, std::f64::consts::FRAC_PI_2),
            ),
            ("hexagon", regular_polygon(6, 1.5, 0.0)),
            (
                "irregular",
                vec![
                    Vector2::new(0.0, -1.0),
                    Vector2::new(1.5, -0.5),
                    Vector2::new(1.0, 1.0),
                    Vector2::new(-0.7, 0.8),
                    Vector2::new(-1.0, 0.0),
                ],
            ),
        ]
    }

    fn prism(v: Vec<Vector2<f64>>, x_min: f64, x_max: f64) -> Prism {
        Prism {
            origin: Vector3::new(1.0, -2.0, 3.0),
            rotation: rotation_from_rpy(0.2, -0.3, 1.1),
            vertices: convex_polygon(v).unwrap(),
            x_min,
            x_max,
        }
    }

    #[test]
    fn every_shape_contains_its_centroid_and_vertices_but_not_outside_points() {
        for (name, v) in shapes() {
            for (x0, x1) in [(0.0, 0.0), (-8.0, 8.0)] {
                let set = ConvexSet::Prism(prism(v.clone(), x0, x1));
                assert!(set.contains(&set.center(), 1e-9), "{name}");
                let ConvexSet::Prism(p) = &set else {
                    unreachable!()
                };
                for c in p.vertices_world() {
                    assert!(set.contains(&c, 1e-9), "{name} vertex");
                    // Pushed outward from the centroid within the plane: outside.
                    let out = c
                        + (c - p.corners_at(x0).iter().sum::<Vector3<f64>>()
                            / p.vertices.len() as f64)
                            * 0.05;
                    let out = out + p.passage() * (p.passage().dot(&(c - out)));
                    assert!(!set.contains(&out, 1e-9), "{name} outside");
                }
                // Off the plane of a planar gate: outside; inside a tunnel: inside.
                let off = set.center() + p.passage() * 0.5;
                assert_eq!(set.contains(&off, 1e-9), x1 > x0, "{name} along passage");
            }
        }
    }

    #[test]
    fn shrinking_moves_every_edge_inward_by_the_radius() {
        for (name, v) in shapes() {
            let p = prism(v, 0.0, 0.0);
            let r = 0.2;
            let s = p.shrink(r).unwrap();
            let outer = p.halfspaces();
            // Every shrunk vertex is at least r inside every original side face.
            for c in s.vertices_world() {
                for (a, b) in outer
                    .normals
                    .iter()
                    .zip(&outer.offsets)
                    .take(p.vertices.len())
                {
                    assert!(a.dot(&c) - b <= -r + 1e-9, "{name}");
                }
            }
            // And the shrunk set reaches exactly r from some edge (it is not over-shrunk).
            let inner = s.halfspaces();
            let c = s.centroid();
            let sides = s.vertices.len();
            assert!(
                inner
                    .normals
                    .iter()
                    .zip(&inner.offsets)
                    .take(sides)
                    .all(|(a, b)| a.dot(&c) < *b),
                "{name}"
            );
            assert!(
                (inradius(&p.vertices) - inradius(&s.vertices) - r).abs() < 1e-6,
                "{name}"
            );
        }
    }

    #[test]
    fn shrinking_past_the_inradius_is_an_error() {
        let square = prism(
            vec![
                Vector2::new(-0.5, -0.5),
                Vector2::new(0.5, -0.5),
                Vector2::new(0.5, 0.5),
                Vector2::new(-0.5, 0.5),
            ],
            0.0,
            0.0,
        );
        assert!((inradius(&square.vertices) - 0.5).abs() < 1e-9);
        assert!(matches!(
            square.shrink(0.6),
            Err(GeometryError::NothingLeft { .. })
        ));
        let ball = ConvexSet::Ball {
            center: Vector3::zeros(),
            radius: 0.3,
        };
        assert!(ball.shrink(0.3).is_err());
        assert!(
            ball.shrink(0.1)
                .unwrap()
                .contains(&Vector3::new(0.19, 0.0, 0.0), 0.0)
        );
    }

    #[test]
    fn clockwise_input_is_reordered_and_non_convex_rejected() {
        let cw = vec![
            Vector2::new(0.0, 1.0),
            Vector2::new(1.0, 0.0),
            Vector2::new(0.0, -1.0),
            Vector2::new(-1.0, 0.0),
        ];
        let ccw = convex_polygon(cw).unwrap();
        assert!(signed_area(&ccw) > 0.0);
        let dart = vec![
            Vector2::new(0.0, 0.0),
            Vector2::new(2.0, -1.0),
            Vector2::new(0.5, 0.0),
            Vector2::new(2.0, 1.0),
        ];
        assert!(matches!(
            convex_polygon(dart),
            Err(GeometryError::NotConvex(_))
        ));
        assert!(matches!(
            convex_polygon(vec![Vector2::zeros(), Vector2::x()]),
            Err(GeometryError::TooFewVertices(2))
        ));
        let line = vec![
            Vector2::new(0.0, 0.0),
            Vector2::new(1.0, 0.0),
            Vector2::new(2.0, 0.0),
        ];
        assert!(matches!(
            convex_polygon(line),
            Err(GeometryError::Degenerate)
        ));
    }
}
