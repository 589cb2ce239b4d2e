//! Constraint elimination (as in GCOPTER): durations through a smooth positive map of a free
//! variable, and each traversal point through a smooth surjection from free variables onto its
//! convex set, so the optimiser is unconstrained.

// Index loops mirror the equations (rows, columns, coefficient orders) and read clearer.
#![allow(clippy::needless_range_loop)]

use model::geometry::ConvexSet;
use nalgebra::Vector3;

/// T(τ) > 0, C² at 0: `(τ/2 + 1) τ + 1` for τ ≥ 0, `1 / ((τ/2 − 1) τ + 1)` below. Returns (T, dT/dτ).
pub fn duration(tau: f64) -> (f64, f64) {
    if tau >= 0.0 {
        ((0.5 * tau + 1.0) * tau + 1.0, tau + 1.0)
    } else {
        let den = (0.5 * tau - 1.0) * tau + 1.0;
        (1.0 / den, (1.0 - tau) / (den * den))
    }
}

/// The inverse of [`duration`].
pub fn duration_inverse(t: f64) -> f64 {
    if t >= 1.0 {
        (2.0 * t - 1.0).sqrt() - 1.0
    } else {
        1.0 - (2.0 / t - 1.0).sqrt()
    }
}

/// A convex set as the image of free variables.
#[derive(Clone, Debug)]
pub enum SetMap {
    /// `p = Σ v_k ξ_k² / Σ ξ_k²`: the convex hull of the vertices (polygons and prisms).
    Hull(Vec<Vector3<f64>>),
    /// `p = c + r · 2ξ / (1 + ‖ξ‖²)`: the closed ball.
    Ball { center: Vector3<f64>, radius: f64 },
}

impl SetMap {
    pub fn from_set(set: &ConvexSet) -> SetMap {
        match set {
            ConvexSet::Prism(p) => SetMap::Hull(p.vertices_world()),
            ConvexSet::Ball { center, radius } => SetMap::Ball {
                center: *center,
                radius: *radius,
            },
        }
    }

    pub fn dim(&self) -> usize {
        match self {
            SetMap::Hull(v) => v.len(),
            SetMap::Ball { .. } => 3,
        }
    }

    pub fn forward(&self, xi: &[f64]) -> Vector3<f64> {
        match self {
            SetMap::Hull(v) => {
                let s: f64 = xi.iter().map(|x| x * x).sum::<f64>().max(1e-300);
                v.iter()
                    .zip(xi)
                    .map(|(vk, x)| vk * (x * x))
                    .sum::<Vector3<f64>>()
                    / s
            }
            SetMap::Ball { center, radius } => {
                let q = Vector3::new(xi[0], xi[1], xi[2]);
                center + q * (2.0 * radius / (1.0 + q.norm_squared()))
            }
        }
    }

    /// Add `(∂p/∂ξ)ᵀ gp` to `grad`.
    pub fn backward(&self, xi: &[f64], gp: &Vector3<f64>, grad: &mut [f64]) {
        match self {
            SetMap::Hull(v) => {
                let s: f64 = xi.iter().map(|x| x * x).sum::<f64>().max(1e-300);
                let p = self.forward(xi);
                for (k, vk) in v.iter().enumerate() {
                    grad[k] += 2.0 * xi[k] * gp.dot(&(vk - p)) / s;
                }
            }
            SetMap::Ball { radius, .. } => {
                let q = Vector3::new(xi[0], xi[1], xi[2]);
                let d = 1.0 + q.norm_squared();
                let g = gp * (2.0 * radius / d) - q * (4.0 * radius * q.dot(gp) / (d * d));
                for k in 0..3 {
                    grad[k] += g[k];
                }
            }
        }
    }

    /// Free variables whose image is (close to) `p`, for warm starts: barycentric weights of
    /// the nearest vertices for a hull, the inverse map for a ball.
    pub fn inverse(&self, p: &Vector3<f64>) -> Vec<f64> {
        match self {
            SetMap::Hull(v) => {
                // Barycentric weights: least squares on the simplex by accelerated projected
                // gradient (FISTA), on vertices centred for conditioning; then ξ = √w with a
                // whisper of every vertex so no direction of the gradient is lost.
                let n = v.len();
                let c = v.iter().sum::<Vector3<f64>>() / n as f64;
                let vc: Vec<Vector3<f64>> = v.iter().map(|vk| vk - c).collect();
                let target = p - c;
                let lip = 2.0 * vc.iter().map(|x| x.norm_squared()).sum::<f64>().max(1e-12);
                let mut w = vec![1.0 / n as f64; n];
                let mut y = w.clone();
                let mut t: f64 = 1.0;
                for _ in 0..3000 {
                    let q = vc
                        .iter()
                        .zip(&y)
                        .map(|(vk, yk)| vk * *yk)
                        .sum::<Vector3<f64>>()
                        - target;
                    let step: Vec<f64> = vc
                        .iter()
                        .zip(&y)
                        .map(|(vk, yk)| yk - 2.0 * vk.dot(&q) / lip)
                        .collect();
                    let next = project_simplex(&step);
                    let t_next = 0.5 * (1.0 + (1.0 + 4.0 * t * t).sqrt());
                    for k in 0..n {
                        y[k] = next[k] + (t - 1.0) / t_next * (next[k] - w[k]);
                    }
                    w = next;
                    t = t_next;
                }
                w.iter()
                    .map(|x| ((1.0 - 1e-9) * x + 1e-9 / n as f64).sqrt())
                    .collect()
            }
            SetMap::Ball { center, radius } => {
                // Solve r · 2s/(1+s²) = ρ for s ≤ 1 along the direction of p − c.
                let d = p - center;
                let rho = (d.norm() / radius).min(1.0 - 1e-9);
                if rho < 1e-12 {
                    return vec![0.0; 3];
                }
                let s = (1.0 - (1.0 - rho * rho).sqrt()) / rho;
                (d.normalize() * s).as_slice().to_vec()
            }
        }
    }
}

/// Euclidean projection onto the probability simplex.
fn project_simplex(u: &[f64]) -> Vec<f64> {
    let mut s = u.to_vec();
    s.sort_by(|a, b| b.total_cmp(a));
    let (mut cum, mut theta) = (0.0, 0.0);
    for (j, x) in s.iter().enumerate() {
        cum += x;
        let candidate = (cum - 1.0) / (j + 1) as f64;
        if x - candidate > 0.0 {
            theta = candidate;
        }
    }
    u.iter().map(|x| (x - theta).max(0.0)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::geometry::{Prism, regular_polygon};
    use model::math::rotation_from_rpy;

    fn pentagon_tunnel() -> ConvexSet {
        ConvexSet::Prism(Prism {
            origin: Vector3::new(1.0, 2.0, 3.0),
            rotation: rotation_from_rpy(0.1, 0.2, -1.0),
            vertices: regular_polygon(5, 1.5, 1.0),
            x_min: -4.0,
            x_max: 4.0,
        })
    }

    #[test]
    fn duration_map_is_positive_smooth_and_invertible() {
        for tau in [-50.0, -3.0, -0.5, 0.0, 0.5, 3.0, 50.0] {
            let (t, dt) = duration(tau);
            assert!(t > 0.0 && dt > 0.0);
            assert!((duration_inverse(t) - tau).abs() < 1e-9 * (1.0 + tau.abs()));
            let h = 1e-6;
            assert!(
                ((duration(tau + h).0 - duration(tau - h).0) / (2.0 * h) - dt).abs()
                    < 1e-5 * (1.0 + dt)
            );
        }
    }

    #[test]
    fn every_map_lands_in_its_set_for_any_input() {
        let sets = [
            pentagon_tunnel(),
            ConvexSet::Ball {
                center: Vector3::new(-1.0, 0.0, 2.0),
                radius: 0.3,
            },
        ];
        let mut seed = 0.3f64;
        for set in &sets {
            let map = SetMap::from_set(set);
            for _ in 0..500 {
                let xi: Vec<f64> = (0..map.dim())
                    .map(|_| {
                        seed = (seed * 9.17 + 0.31).fract();
                        (seed - 0.5) * 40.0
                    })
                    .collect();
                assert!(set.contains(&map.forward(&xi), 1e-9));
            }
        }
    }

    #[test]
    fn every_point_of_the_set_is_reached() {
        let set = pentagon_tunnel();
        let map = SetMap::from_set(&set);
        let ConvexSet::Prism(p) = &set else {
            unreachable!()
        };
        let verts = p.vertices_world();
        // Points inside: convex combinations of vertices; the inverse finds a preimage.
        for k in 0..verts.len() {
            let target = verts[k] * 0.6 + verts[(k + 3) % verts.len()] * 0.3 + p.centroid() * 0.1;
            let xi = map.inverse(&target);
            assert!((map.forward(&xi) - target).norm() < 1e-6, "vertex mix {k}");
        }
        let ball = SetMap::Ball {
            center: Vector3::zeros(),
            radius: 2.0,
        };
        for target in [
            Vector3::new(1.999, 0.0, 0.0),
            Vector3::new(0.3, -0.4, 1.0),
            Vector3::zeros(),
        ] {
            assert!((ball.forward(&ball.inverse(&target)) - target).norm() < 1e-6);
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        let gp = Vector3::new(0.4, -1.0, 0.7);
        for map in [
            SetMap::from_set(&pentagon_tunnel()),
            SetMap::Ball {
                center: Vector3::new(1.0, 1.0, 1.0),
                radius: 0.7,
            },
        ] {
            let xi: Vec<f64> = (0..map.dim())
                .map(|k| 0.3 + 0.2 * k as f64 * if k % 2 == 0 { 1.0 } else { -1.0 })
                .collect();
            let mut g = vec![0.0; map.dim()];
            map.backward(&xi, &gp, &mut g);
            for k in 0..map.dim() {
                let (mut a, mut b) = (xi.clone(), xi.clone());
                a[k] += 1e-6;
                b[k] -= 1e-6;
                let fd = gp.dot(&(map.forward(&a) - map.forward(&b))) / 2e-6;
                assert!((g[k] - fd).abs() < 1e-6, "{k}: {} vs {fd}", g[k]);
            }
        }
    }
}
