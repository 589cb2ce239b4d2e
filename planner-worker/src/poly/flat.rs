//! Differential flatness for the polynomial planner's penalties, forward and backward
//! (reverse mode, by hand), for a constant yaw and a horizontally isotropic drag
//! (`d_x = d_y`): the single-rotor thrusts and body rates of eq. (50) as functions of the
//! flat output's velocity, acceleration, jerk and snap, with their exact gradients.
//!
//! Forward (g gravity, d_h = d_x = d_y, d_v = d_z, x_c the fixed heading):
//! ```text
//! α = a + g e_z + d_h v,  α̇ = j + d_h a,  α̈ = s + d_h j
//! z = α/‖α‖ (and its first two time derivatives by the chain below)
//! attitude: tilt from e_z to z, then yaw ψ (as `model::flatness::flat_to_state`, GCOPTER)
//! with D = 1 + z_z, A = z_x sψ − z_y cψ, B = z_x cψ + z_y sψ, r = ż_z / D:
//! ω = (Ȧ − A r, Ḃ − B r, (z_y ż_x − z_x ż_y) / D),   ω̇ by one more derivative
//! c = ‖α‖ + (d_v − d_h) z_b·v        (collective thrust / m)
//! f = A⁻¹ [m c, J ω̇ + ω × J ω]        (eq. 2 inverted)
//! ```
//! `model::flatness` computes the same map with jets for any yaw and drag; the tests check
//! this one against it and the gradient against finite differences.

// Index loops mirror the equations (rows, columns, coefficient orders) and read clearer.
#![allow(clippy::needless_range_loop)]

use model::Vehicle;
use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};

/// A unit vector and its first two time derivatives from an unnormalised one (u, u̇, ü).
#[derive(Clone, Copy, Debug, Default)]
struct NormChain {
    u: [Vector3<f64>; 3],
    y: [Vector3<f64>; 3],
    m: f64,
    l1: f64,
    ld: f64,
}

impl NormChain {
    fn forward(u: [Vector3<f64>; 3]) -> NormChain {
        let m = u[0].norm();
        let y0 = u[0] / m;
        let l1 = y0.dot(&u[1]);
        let y1 = (u[1] - y0 * l1) / m;
        let ld = y1.dot(&u[1]) + y0.dot(&u[2]);
        let y2 = (u[2] - y0 * ld - y1 * (2.0 * l1)) / m;
        NormChain {
            u,
            y: [y0, y1, y2],
            m,
            l1,
            ld,
        }
    }

    /// Adjoints of (u0, u1, u2) from those of (y0, y1, y2) and of the norm m.
    fn backward(&self, mut yb: [Vector3<f64>; 3], mut mb: f64) -> [Vector3<f64>; 3] {
        let (u, y, m, l1, ld) = (&self.u, &self.y, self.m, self.l1, self.ld);
        let mut ub = [Vector3::zeros(); 3];
        // y2 = (u2 − ld y0 − 2 l1 y1) / m
        ub[2] += yb[2] / m;
        let mut ldb = -yb[2].dot(&y[0]) / m;
        yb[0] -= yb[2] * (ld / m);
        let mut l1b = -2.0 * yb[2].dot(&y[1]) / m;
        yb[1] -= yb[2] * (2.0 * l1 / m);
        mb -= yb[2].dot(&y[2]) / m;
        // ld = y1·u1 + y0·u2
        yb[1] += u[1] * ldb;
        ub[1] += y[1] * ldb;
        yb[0] += u[2] * ldb;
        ub[2] += y[0] * ldb;
        ldb = 0.0;
        let _ = ldb;
        // y1 = (u1 − l1 y0) / m
        ub[1] += yb[1] / m;
        l1b -= yb[1].dot(&y[0]) / m;
        yb[0] -= yb[1] * (l1 / m);
        mb -= yb[1].dot(&y[1]) / m;
        // l1 = y0·u1
        yb[0] += u[1] * l1b;
        ub[1] += y[0] * l1b;
        // y0 = u0 / m, m = ‖u0‖
        ub[0] += yb[0] / m;
        mb -= yb[0].dot(&y[0]) / m;
        ub[0] += y[0] * mb;
        ub
    }
}

/// Everything the backward pass needs from one forward evaluation.
#[derive(Clone, Debug, Default)]
pub struct FlatSample {
    z: NormChain,
    v: Vector3<f64>,
    /// Body rates and their derivative.
    pub w: Vector3<f64>,
    pub w_dot: Vector3<f64>,
    /// Mass-normalised collective thrust.
    pub collective: f64,
    /// Rotor thrusts.
    pub f: Vector4<f64>,
}

/// The constant part of the map.
#[derive(Clone, Debug)]
pub struct FlatMap {
    mass: f64,
    gravity: f64,
    drag_h: f64,
    drag_v: f64,
    inertia: Matrix3<f64>,
    alloc_inv: Matrix4<f64>,
    /// (sin ψ, cos ψ).
    sc: (f64, f64),
}

impl FlatMap {
    /// `None` if the rotor layout is degenerate. Horizontal drag is taken as the mean of
    /// d_x and d_y (exact when they are equal, as in every shipped vehicle).
    pub fn new(v: &Vehicle, yaw: f64) -> Option<FlatMap> {
        Some(FlatMap {
            mass: v.mass,
            gravity: v.gravity,
            drag_h: 0.5 * (v.drag.x + v.drag.y),
            drag_v: v.drag.z,
            inertia: v.inertia_matrix(),
            alloc_inv: v.allocation_inverse()?,
            sc: yaw.sin_cos(),
        })
    }

    /// Body rates and their derivative from z and its first two derivatives.
    fn rates(&self, z: &[Vector3<f64>; 3]) -> (Vector3<f64>, Vector3<f64>) {
        let (sp, cp) = self.sc;
        let (z0, z1, z2) = (&z[0], &z[1], &z[2]);
        let d = 1.0 + z0.z;
        let lin_a = |v: &Vector3<f64>| v.x * sp - v.y * cp;
        let lin_b = |v: &Vector3<f64>| v.x * cp + v.y * sp;
        let (a0, a1, a2) = (lin_a(z0), lin_a(z1), lin_a(z2));
        let (b0, b1, b2) = (lin_b(z0), lin_b(z1), lin_b(z2));
        let r = z1.z / d;
        let rd = z2.z / d - z1.z * z1.z / (d * d);
        let e = z0.y * z1.x - z0.x * z1.y;
        let ed = z0.y * z2.x - z0.x * z2.y;
        let w = Vector3::new(a1 - a0 * r, b1 - b0 * r, e / d);
        let w_dot = Vector3::new(
            a2 - a1 * r - a0 * rd,
            b2 - b1 * r - b0 * rd,
            ed / d - e * z1.z / (d * d),
        );
        (w, w_dot)
    }

    /// Adjoints of (z0, z1, z2) from those of ω and ω̇ (the partials of [`Self::rates`]).
    fn rates_backward(
        &self,
        z: &[Vector3<f64>; 3],
        wb: &Vector3<f64>,
        wdb: &Vector3<f64>,
    ) -> [Vector3<f64>; 3] {
        let (sp, cp) = self.sc;
        let (z0, z1, z2) = (&z[0], &z[1], &z[2]);
        let d = 1.0 + z0.z;
        let (d2, d3) = (d * d, d * d * d);
        let ua = Vector3::new(sp, -cp, 0.0);
        let ubv = Vector3::new(cp, sp, 0.0);
        let (a0, a1) = (ua.dot(z0), ua.dot(z1));
        let (b0, b1) = (ubv.dot(z0), ubv.dot(z1));
        let r = z1.z / d;
        let rd = z2.z / d - z1.z * z1.z / d2;
        let e = z0.y * z1.x - z0.x * z1.y;
        let ed = z0.y * z2.x - z0.x * z2.y;
        let mut g = [Vector3::zeros(); 3];
        // ω_x = A1 − A0 r, ω_y = B1 − B0 r
        for (u, c0, c1, bw, bwd) in [(ua, a0, a1, wb.x, wdb.x), (ubv, b0, b1, wb.y, wdb.y)] {
            // ω term
            g[1] += u * bw;
            g[1].z -= bw * c0 / d;
            g[0] -= u * (bw * r);
            g[0].z += bw * c0 * z1.z / d2;
            // ω̇ = C2 − C1 r − C0 ṙ
            g[2] += u * bwd;
            g[2].z -= bwd * c0 / d;
            g[1] -= u * (bwd * r);
            g[1].z += bwd * (-c1 / d + 2.0 * c0 * z1.z / d2);
            g[0] -= u * (bwd * rd);
            g[0].z += bwd * (c1 * z1.z / d2 - c0 * (-z2.z / d2 + 2.0 * z1.z * z1.z / d3));
        }
        // ω_z = E / D with E = z0y z1x − z0x z1y
        let de0 = Vector3::new(-z1.y, z1.x, 0.0);
        let de1 = Vector3::new(z0.y, -z0.x, 0.0);
        g[0] += de0 * (wb.z / d);
        g[1] += de1 * (wb.z / d);
        g[0].z -= wb.z * e / d2;
        // ω̇_z = Ė / D − E ż_z / D² with Ė = z0y z2x − z0x z2y
        let ded0 = Vector3::new(-z2.y, z2.x, 0.0);
        g[2] += de1 * (wdb.z / d);
        g[0] += ded0 * (wdb.z / d) - de0 * (wdb.z * z1.z / d2);
        g[1] -= de1 * (wdb.z * z1.z / d2);
        g[1].z -= wdb.z * e / d2;
        g[0].z += wdb.z * (-ed / d2 + 2.0 * e * z1.z / d3);
        g
    }

    /// Forward map from velocity, acceleration, jerk and snap.
    pub fn forward(
        &self,
        v: &Vector3<f64>,
        a: &Vector3<f64>,
        j: &Vector3<f64>,
        s: &Vector3<f64>,
    ) -> FlatSample {
        let dh = self.drag_h;
        let alpha = [
            a + Vector3::new(0.0, 0.0, self.gravity) + v * dh,
            j + a * dh,
            s + j * dh,
        ];
        let z = NormChain::forward(alpha);
        let (w, w_dot) = self.rates(&z.y);
        let collective = z.m + (self.drag_v - dh) * z.y[0].dot(v);
        let tau = self.inertia * w_dot + w.cross(&(self.inertia * w));
        let f = self.alloc_inv * Vector4::new(self.mass * collective, tau.x, tau.y, tau.z);
        FlatSample {
            z,
            v: *v,
            w,
            w_dot,
            collective,
            f,
        }
    }

    /// Gradients with respect to (v, a, j, s) from those of the rotor thrusts `fb` and the
    /// body rates `wb`.
    pub fn backward(
        &self,
        s: &FlatSample,
        fb: &Vector4<f64>,
        wb: &Vector3<f64>,
    ) -> [Vector3<f64>; 4] {
        let dh = self.drag_h;
        let z0 = s.z.y[0];
        let mut vb = Vector3::zeros();
        // f = A⁻¹ [m c, τ]
        let wrench = self.alloc_inv.transpose() * fb;
        let cb = self.mass * wrench[0];
        let taub = Vector3::new(wrench[1], wrench[2], wrench[3]);
        // τ = J ω̇ + ω × J ω
        let wdb = self.inertia * taub;
        let h = self.inertia * s.w;
        let wb = wb + h.cross(&taub) + self.inertia * taub.cross(&s.w);
        // c = n + δ z0·v
        let delta = self.drag_v - dh;
        let nb = cb;
        vb += z0 * (cb * delta);
        let mut zb = self.rates_backward(&s.z.y, &wb, &wdb);
        zb[0] += s.v * (cb * delta);
        // z from α
        let ab = s.z.backward(zb, nb);
        [
            vb + ab[0] * dh,
            ab[0] + ab[1] * dh,
            ab[1] + ab[2] * dh,
            ab[2],
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::flatness::{FlatOutput, flat_to_state};

    fn vehicle() -> Vehicle {
        let mut v = model::config::load_vehicle(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml"),
        )
        .unwrap();
        v.drag = Vector3::new(0.3, 0.3, 0.12);
        v
    }

    fn inputs() -> [Vector3<f64>; 4] {
        [
            Vector3::new(6.0, -3.0, 1.0),
            Vector3::new(8.0, 5.0, -4.0),
            Vector3::new(-30.0, 12.0, 20.0),
            Vector3::new(150.0, -80.0, 40.0),
        ]
    }

    #[test]
    fn forward_matches_the_model_flatness_map() {
        let v = vehicle();
        let map = FlatMap::new(&v, 0.4).unwrap();
        let [vel, a, j, s] = inputs();
        let out = map.forward(&vel, &a, &j, &s);
        let y = FlatOutput {
            v: vel,
            a,
            jerk: j,
            snap: s,
            yaw: [0.4, 0.0, 0.0, 0.0],
            ..Default::default()
        };
        let reference = flat_to_state(&v, &y).unwrap();
        assert!(
            (out.w - reference.state.w).norm() < 1e-9,
            "{} vs {}",
            out.w,
            reference.state.w
        );
        assert!((out.w_dot - reference.w_dot).norm() < 1e-8);
        assert!(
            (out.f - reference.state.f).norm() < 1e-9,
            "{} vs {}",
            out.f,
            reference.state.f
        );
        assert!((out.collective - reference.collective_acc).abs() < 1e-12);
    }

    #[test]
    fn backward_matches_finite_differences() {
        let v = vehicle();
        let map = FlatMap::new(&v, -1.1).unwrap();
        let x = inputs();
        let fb = Vector4::new(0.3, -1.2, 0.7, 2.0);
        let wb = Vector3::new(-0.4, 0.9, 1.5);
        let loss = |x: &[Vector3<f64>; 4]| {
            let o = map.forward(&x[0], &x[1], &x[2], &x[3]);
            fb.dot(&o.f) + wb.dot(&o.w)
        };
        let grad = map.backward(&map.forward(&x[0], &x[1], &x[2], &x[3]), &fb, &wb);
        for k in 0..4 {
            for i in 0..3 {
                let h = 1e-6 * (1.0 + x[k][i].abs());
                let (mut xp, mut xm) = (x, x);
                xp[k][i] += h;
                xm[k][i] -= h;
                let fd = (loss(&xp) - loss(&xm)) / (2.0 * h);
                assert!(
                    (grad[k][i] - fd).abs() < 1e-5 * (1.0 + fd.abs()),
                    "input {k}[{i}]: {} vs {fd}",
                    grad[k][i]
                );
            }
        }
    }
}
