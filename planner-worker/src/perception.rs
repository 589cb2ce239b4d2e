//! Perception objectives as stage costs of stage 3 (paper Sec. III-C/D, eqs. 12–17, 19–20):
//! position-uncertainty minimisation (PUM), field-of-view soft constraints (FOV),
//! look-ahead gaze (LA) and the motion regularisation that comes with any of them.
//!
//! Every term is an integrand: node k contributes h_k · L_k, so the sum is ∫ L_PA dt of
//! eq. (19a). Reconstructions from the OCR'd text (see `docs/PERCEPTION.md`):
//! - FOV (eqs. 12–13): the slacks are eliminated in closed form. min_s w s² subject to
//!   s ≥ g(x), s ≥ 0 is w max(0, g(x))², so the soft constraint becomes that squared hinge
//!   on |θ| − θ_max, |φ| − φ_max and (Z_min − Z)/d of the target gate's centre (the depth
//!   slack per metre of distance d, so that the three are of order one), and the stage
//!   structure keeps its size.
//! - LA (eqs. 14–15): w_LA (1 − exp(−λ a²)) with a = arccos(bᵀ z_c), b the unit vector
//!   from the vehicle to the warm start's position t_LA ahead (a fixed target, which keeps
//!   the stage structure), z_c the optical axis; squaring a keeps the cost smooth at a = 0.
//! - PUM: w_PUM (L_PUM − L_floor) with L_floor = 6 ln(0.01 m), i.e. the log-volume of the
//!   covariance above a 1 cm sphere: L_PUM itself turns negative below 1 m of uncertainty,
//!   and a negative integrand would reward flying slower.
//! - Motion regularisation (eqs. 16–17): w_MR ‖j‖², with the jerk of the thrust
//!   acceleration j = (R [ω]× e_z Σf + R e_z Σḟ) / m, so ‖j‖² = ((Σf)² (ω_x² + ω_y²) +
//!   (Σḟ)²) / m² (drag left out, as in eq. 16).

use crate::full::race::{CostGradient, CostHessian, StageCost, Z_H, Z_U};
use model::dynamics::{Input, StateVector};
use model::perception::dual::{Dual, Real, V3, constant3, dot3, norm3, scale3, sub3};
use model::perception::hyper_dual::HyperDual;
use model::perception::uncertainty::{Scene, pum_metric};
use model::perception::visibility::{CameraPose, view_angles};
use model::state::idx;
use nalgebra::Vector3;

pub use model::spec::Objectives;

/// Weights and horizons (paper Table V where it reads clearly; see `docs/PERCEPTION.md`).
#[derive(Clone, Debug, PartialEq)]
pub struct PerceptionWeights {
    /// w_MR of eq. (17) [s⁵/m²] (default 1e-5).
    pub motion_regularisation: f64,
    /// w_LA of eq. (15) (default 0.9).
    pub look_ahead: f64,
    /// t_LA of eq. (14) [s] (default 0.5).
    pub look_ahead_horizon_s: f64,
    /// λ of eq. (15) [1/rad²] (default 1).
    pub look_ahead_decay: f64,
    /// w_FOV of eq. (13) (default 0.05).
    pub fov: f64,
    /// The FOV constraint holds while the warm start is farther than this from its target
    /// gate [m] (default 1.5): through the gate itself it cannot.
    pub fov_min_distance_m: f64,
    /// w_PUM (default 0.02: our L_PUM − L_floor is of order 20, see docs/PERCEPTION.md).
    pub pum: f64,
}

impl Default for PerceptionWeights {
    fn default() -> Self {
        PerceptionWeights {
            motion_regularisation: 1e-5,
            look_ahead: 0.9,
            look_ahead_horizon_s: 0.5,
            look_ahead_decay: 1.0,
            fov: 0.05,
            fov_min_distance_m: 1.5,
            pum: 0.02,
        }
    }
}

impl PerceptionWeights {
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("motion_regularisation", self.motion_regularisation),
            ("look_ahead", self.look_ahead),
            ("look_ahead_horizon_s", self.look_ahead_horizon_s),
            ("look_ahead_decay", self.look_ahead_decay),
            ("fov", self.fov),
            ("fov_min_distance_m", self.fov_min_distance_m),
            ("pum", self.pum),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!(
                    "perception weight `{name}` must be finite and ≥ 0, not {v}"
                ));
            }
        }
        Ok(())
    }
}

/// The warm-start heading a plan with these objectives uses: stage 2 flies a constant yaw,
/// far from any perception optimum; facing the path t_LA ahead cut the look-ahead plan on
/// split_s from 287 to 57 iterations (PUM: 147 to 140). `None` for time-only plans.
pub fn warm_start_heading(objectives: Objectives, weights: &PerceptionWeights) -> Option<f64> {
    objectives
        .any()
        .then_some(weights.look_ahead_horizon_s)
        .filter(|h| *h > 0.0)
}

/// Stage 3's body-rate margin for perception plans (see [`stage3_settings`]).
pub const PERCEPTION_RATE_MARGIN: f64 = 0.05;

/// Stage 3's settings for a plan with these objectives, from `base`: the warm-start heading
/// of [`warm_start_heading`], and for any perception objective the solver's step damping
/// (`IpmSettings::step_damping`: the perception costs change faster along a Newton step
/// than their quadratic model; split_s TOWP with PUM took 246 iterations without it), a
/// non-monotone line search from the first iteration (`IpmSettings::nonmonotone_after`),
/// and at least [`PERCEPTION_RATE_MARGIN`] of the body-rate limits free at the nodes.
pub fn stage3_settings(
    objectives: Objectives,
    weights: &PerceptionWeights,
    base: crate::full::FullSettings,
) -> crate::full::FullSettings {
    // A perception plan takes 2–3× a time-only one, so a second solve for a rate overshoot
    // between the nodes costs it most: keep a 5% rate margin from the start instead. With
    // 3% and the retry, PUM on split_s TOGT took 21–24 s instead of 14 s.
    let race = if objectives.any() {
        crate::full::race::RaceSettings {
            rate_margin: base.race.rate_margin.max(PERCEPTION_RATE_MARGIN),
            ..base.race
        }
    } else {
        base.race
    };
    crate::full::FullSettings {
        warm_start_heading: warm_start_heading(objectives, weights),
        solver: crate::full::IpmSettings {
            step_damping: objectives.any(),
            nonmonotone_after: if objectives.any() {
                0
            } else {
                base.solver.nonmonotone_after
            },
            ..base.solver
        },
        race,
        ..base
    }
}

/// L_floor of the PUM integrand: the log-volume of a 1 cm covariance sphere.
fn pum_floor() -> f64 {
    6.0 * 0.01f64.ln()
}

/// The perception stage costs of one race.
pub struct PerceptionCosts<'a> {
    pub scene: Scene<'a>,
    pub objectives: Objectives,
    pub weights: PerceptionWeights,
    pub mass: f64,
    /// Per node: the warm start's position t_LA ahead.
    pub look_ahead_target: Vec<Vector3<f64>>,
    /// Per node: the centre of the gate the FOV constraint keeps in view, if any.
    pub fov_target: Vec<Option<Vector3<f64>>>,
    /// Hand the solver the attitude terms' Hessian block over (p, q) projected onto the
    /// positive semidefinite cone (`full::psd`) rather than the exact one (default true;
    /// false to compare with differences).
    ///
    /// Why: −ln det of the fused information, the visibility sigmoids and the look-ahead
    /// angle are far from convex in position and attitude. Their exact block made the whole
    /// KKT matrix indefinite, and the inertia correction added the same δ_w (0.01–0.8 on
    /// split_s TOGT with PUM) to every stage's Hessian: 209 iterations against 35
    /// time-only; convexified here, 91. The solver's own projection of whole stage blocks
    /// on an inertia failure (`IpmSettings::project_stages`) alone took 136: it also
    /// convexifies the dynamics' curvature, which this block does not need.
    pub convexify: bool,
}

impl PerceptionCosts<'_> {
    /// The perception integrand over position and attitude (PUM, FOV, LA), as a dual.
    fn attitude_terms<S: Real>(&self, node: usize, p: V3<S>, q: [S; 4]) -> S {
        let w = &self.weights;
        let cam = self.scene.camera;
        let pose = CameraPose::of_vehicle(cam, p, q);
        let mut l = S::cst(0.0);
        if self.objectives.pum {
            l = l + (pum_metric(&self.scene, &pose) - pum_floor()) * w.pum;
        }
        if self.objectives.fov
            && let Some(Some(target)) = self.fov_target.get(node)
        {
            let pc = pose.to_camera(constant3(target));
            let (az, el) = view_angles(pc);
            let hinge2 = |g: S| if g.re() > 0.0 { g * g } else { S::cst(0.0) };
            let abs = |x: S| (x * x + 1e-6).sqrt();
            // The depth slack per metre of distance, so that all three are of order one
            // (a gate behind the camera is already penalised by its azimuth near π).
            let distance = norm3(pc) + 1e-9;
            let violation = hinge2(abs(az) - cam.azimuth_max)
                + hinge2(abs(el) - cam.elevation_max)
                + hinge2((-pc[2] + cam.depth_min) / distance);
            l = l + violation * w.fov;
        }
        if self.objectives.la
            && let Some(target) = self.look_ahead_target.get(node)
        {
            let to = sub3(constant3(target), p);
            let n = norm3(to);
            if n.re() > 1e-6 {
                let b = scale3(to, S::cst(1.0) / n);
                let c = dot3(b, pose.optical_axis());
                // arccos is singular at ±1; a²'s derivative is not: stop just short of it.
                let c = if c.re() > 1.0 - 1e-12 {
                    S::cst(1.0 - 1e-12)
                } else if c.re() < -1.0 + 1e-12 {
                    S::cst(-1.0 + 1e-12)
                } else {
                    c
                };
                let a = c.acos();
                l = l + (-(-(a * a) * w.look_ahead_decay).exp() + 1.0) * w.look_ahead;
            }
        }
        l
    }
}

/// Position and attitude of a state as the seven seeded inputs of the attitude terms
/// (`seed(value, input)`: [`Dual::seed`] for the gradient, [`HyperDual::seed`] for the
/// Hessian as well).
fn seeded<S: Real>(x: &StateVector, seed: impl Fn(f64, usize) -> S) -> ([S; 3], [S; 4]) {
    let p = std::array::from_fn(|i| seed(x[idx::P + i], i));
    let q = std::array::from_fn(|i| seed(x[idx::Q + i], 3 + i));
    (p, q)
}

impl StageCost for PerceptionCosts<'_> {
    fn eval(&self, node: usize, x: &StateVector, u: &Input, h: f64, g: &mut CostGradient) -> f64 {
        if !self.objectives.any() {
            return 0.0;
        }
        let (p, q) = seeded(x, Dual::<7>::seed);
        let l = self.attitude_terms(node, p, q);
        for i in 0..3 {
            g.x[idx::P + i] += h * l.g[i];
        }
        for i in 0..4 {
            g.x[idx::Q + i] += h * l.g[3 + i];
        }
        // Motion regularisation (eqs. 16–17).
        let m2 = self.mass * self.mass;
        let (wx, wy) = (x[idx::W], x[idx::W + 1]);
        let f: f64 = (0..4).map(|i| x[idx::F + i]).sum();
        let df: f64 = u.sum();
        let w = self.weights.motion_regularisation;
        let jerk2 = (f * f * (wx * wx + wy * wy) + df * df) / m2;
        for i in 0..4 {
            g.x[idx::F + i] += w * h * 2.0 * f * (wx * wx + wy * wy) / m2;
            g.u[i] += w * h * 2.0 * df / m2;
        }
        g.x[idx::W] += w * h * 2.0 * f * f * wx / m2;
        g.x[idx::W + 1] += w * h * 2.0 * f * f * wy / m2;
        let integrand = l.v + w * jerk2;
        g.h += integrand;
        h * integrand
    }

    /// The attitude terms' exact Hessian over p and q in one second-order dual evaluation
    /// ([`HyperDual`]), the regularisation analytically. It replaced forward differences of
    /// the dual gradient (eight dual evaluations per node, a step to choose): PUM on split_s
    /// TOGT takes the same 56 iterates to the same plan in the same seconds (the perception
    /// block is about 3 ms of a 30 ms iteration either way).
    fn hessian(
        &self,
        node: usize,
        x: &StateVector,
        u: &Input,
        h: f64,
        out: &mut CostHessian,
    ) -> bool {
        if !self.objectives.any() {
            return true;
        }
        let col = |i: usize| if i < 3 { idx::P + i } else { idx::Q + i - 3 };
        let (p, q) = seeded(x, HyperDual::seed);
        let terms = self.attitude_terms(node, p, q);
        let g0 = terms.g;
        let block = nalgebra::DMatrix::from_fn(7, 7, |i, j| h * terms.hessian(i, j));
        let block = if self.convexify {
            crate::full::psd::project_psd(&block)
        } else {
            block
        };
        for i in 0..7 {
            for j in 0..7 {
                out[(col(i), col(j))] += block[(i, j)];
            }
            out[(col(i), Z_H)] += g0[i];
            out[(Z_H, col(i))] += g0[i];
        }
        // Motion regularisation: w h ((Σf)² a + (Σḟ)²) / m², a = ω_x² + ω_y².
        let w = self.weights.motion_regularisation / (self.mass * self.mass);
        let (wx, wy) = (x[idx::W], x[idx::W + 1]);
        let a = wx * wx + wy * wy;
        let f: f64 = (0..4).map(|i| x[idx::F + i]).sum();
        let df: f64 = u.sum();
        let wxy = [(idx::W, wx), (idx::W + 1, wy)];
        for i in 0..4 {
            let fi = idx::F + i;
            for j in 0..4 {
                out[(fi, idx::F + j)] += w * h * 2.0 * a;
                out[(Z_U + i, Z_U + j)] += w * h * 2.0;
            }
            for (wc, wv) in wxy {
                out[(fi, wc)] += w * h * 4.0 * f * wv;
                out[(wc, fi)] += w * h * 4.0 * f * wv;
            }
            out[(fi, Z_H)] += w * 2.0 * f * a;
            out[(Z_H, fi)] += w * 2.0 * f * a;
            out[(Z_U + i, Z_H)] += w * 2.0 * df;
            out[(Z_H, Z_U + i)] += w * 2.0 * df;
        }
        for (wc, wv) in wxy {
            out[(wc, wc)] += w * h * 2.0 * f * f;
            out[(wc, Z_H)] += w * 2.0 * f * f * wv;
            out[(Z_H, wc)] += w * 2.0 * f * f * wv;
        }
        true
    }
}

/// The costs of a race, laid out on stage 3's nodes (spacing `dt`): the warm start, stage
/// 2 of `poly`, gives each node its look-ahead point and, in each segment, the gate it
/// flies to is the FOV target while the warm start is far enough from it.
#[allow(clippy::too_many_arguments)]
pub fn race_costs<'a>(
    scene: Scene<'a>,
    objectives: Objectives,
    weights: PerceptionWeights,
    vehicle: &model::Vehicle,
    track: &model::Track,
    mode: model::track::Mode,
    poly: &crate::poly::planner::PolyPlan,
    dt: f64,
) -> Result<PerceptionCosts<'a>, String> {
    weights.validate()?;
    let stage2 = &poly.stage2;
    let end = stage2.duration();
    let position = |t: f64| stage2.flat_output(t.clamp(0.0, end), poly.yaw).p;
    let segment_durations = &stage2.segment_durations();
    let sets = track
        .traversal_sets(mode, vehicle.collision_radius)
        .map_err(|(gate, e)| format!("gate {gate}: {e}"))?;
    let (nodes, _) = crate::full::race::node_layout(segment_durations, dt);
    let times = crate::full::race::node_times(segment_durations, dt);
    let total: f64 = segment_durations.iter().sum();
    let gates = track.gates.len().max(1);
    let mut look_ahead_target = Vec::with_capacity(times.len());
    let mut fov_target = Vec::with_capacity(times.len());
    let mut k = 0;
    for (s, n) in nodes.iter().enumerate() {
        // The landmark of the gate this segment flies to (the scene's: the gates as they
        // stand, also when `track` has its frames cleared for planning).
        let centre = sets.get(s).and_then(|set| {
            // A gate written out once per lap is one landmark, named after its first entry.
            let gate = track.landmark_gate(set.sequence_index % gates);
            scene
                .landmarks
                .iter()
                .find(|l| l.gate == gate)
                .map(|l| l.centroid)
        });
        for _ in 0..*n {
            let t = times[k];
            let p = position(t);
            look_ahead_target.push(position((t + weights.look_ahead_horizon_s).min(total)));
            fov_target.push(centre.filter(|c| (c - p).norm() >= weights.fov_min_distance_m));
            k += 1;
        }
    }
    // The last node ends the race: nothing ahead to look at.
    look_ahead_target.push(position(total));
    fov_target.push(None);
    Ok(PerceptionCosts {
        scene,
        objectives,
        weights,
        mass: vehicle.mass,
        look_ahead_target,
        fov_target,
        convexify: true,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::perception::UncertaintySettings;
    use model::track::Landmark;

    /// The shipped RPG camera, mounted 5 cm ahead of and 2 cm above the centre of mass so
    /// that the lever arm enters the gradients too.
    fn camera() -> model::Camera {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/cameras/rpg.toml");
        let mut camera = model::config::load_camera(&path).unwrap();
        camera.position_body = Vector3::new(0.05, 0.0, 0.02);
        camera
    }

    fn gate(c: Vector3<f64>) -> Landmark {
        let h = 0.725;
        Landmark {
            gate: 0,
            corners: [(h, h), (-h, h), (-h, -h), (h, -h)]
                .iter()
                .map(|(y, z)| c + Vector3::new(0.0, *y, *z))
                .collect(),
            centroid: c,
            facing: Vector3::x(),
            size: 1.45,
        }
    }

    #[test]
    fn the_stage_cost_gradient_matches_finite_differences_for_every_objective() {
        let cam = camera();
        let landmarks = [
            gate(Vector3::new(5.0, 1.0, 2.0)),
            gate(Vector3::new(8.0, -3.0, 1.0)),
        ];
        let mut x = StateVector::zeros();
        x[idx::P] = 0.5;
        x[idx::P + 2] = 1.5;
        let q = model::math::quat_from_rotation(&model::math::rotation_from_rpy(0.3, -0.2, 1.2));
        x.fixed_rows_mut::<4>(idx::Q).copy_from(&q);
        x.fixed_rows_mut::<3>(idx::W)
            .copy_from(&Vector3::new(2.0, -1.0, 0.5));
        for i in 0..4 {
            x[idx::F + i] = 3.0 + i as f64;
        }
        let u = Input::new(40.0, -20.0, 10.0, 5.0);
        for o in Objectives::all().into_iter().skip(1) {
            let costs = PerceptionCosts {
                scene: Scene {
                    camera: &cam,
                    landmarks: &landmarks,
                    settings: UncertaintySettings::default(),
                },
                objectives: o,
                weights: PerceptionWeights::default(),
                mass: 0.7,
                look_ahead_target: vec![Vector3::new(3.0, 2.0, 2.0)],
                // Out of view (yawed 69° away), so the FOV hinge is active.
                fov_target: vec![Some(Vector3::new(6.0, -1.0, 1.0))],
                convexify: false,
            };
            let h = 0.02;
            let mut g = CostGradient::default();
            let c = costs.eval(0, &x, &u, h, &mut g);
            assert!(c > 0.0, "{o}");
            let eps = 1e-6;
            let cost_at = |x: &StateVector, u: &Input, h: f64| {
                costs.eval(0, x, u, h, &mut CostGradient::default())
            };
            for i in 0..17 {
                let (mut xp, mut xm) = (x, x);
                xp[i] += eps;
                xm[i] -= eps;
                let fd = (cost_at(&xp, &u, h) - cost_at(&xm, &u, h)) / (2.0 * eps);
                assert!(
                    (g.x[i] - fd).abs() < 1e-6 * (1.0 + fd.abs()),
                    "{o} x{i}: {} vs {fd}",
                    g.x[i]
                );
            }
            for i in 0..4 {
                let (mut up, mut um) = (u, u);
                up[i] += eps;
                um[i] -= eps;
                let fd = (cost_at(&x, &up, h) - cost_at(&x, &um, h)) / (2.0 * eps);
                assert!((g.u[i] - fd).abs() < 1e-6 * (1.0 + fd.abs()), "{o} u{i}");
            }
            let fd = (cost_at(&x, &u, h + eps) - cost_at(&x, &u, h - eps)) / (2.0 * eps);
            assert!((g.h - fd).abs() < 1e-6 * (1.0 + fd.abs()), "{o} h");

            // The Hessian against central differences of the gradient over z = [x, u, h].
            let mut hess = CostHessian::zeros();
            assert!(costs.hessian(0, &x, &u, h, &mut hess));
            let grad_at = |z: &[f64; 22]| {
                let xs = StateVector::from_fn(|i, _| z[i]);
                let us = Input::from_fn(|i, _| z[Z_U + i]);
                let mut g = CostGradient::default();
                costs.eval(0, &xs, &us, z[Z_H], &mut g);
                let mut out = [0.0; 22];
                out[..17].copy_from_slice(g.x.as_slice());
                out[Z_U..Z_H].copy_from_slice(g.u.as_slice());
                out[Z_H] = g.h;
                out
            };
            let mut z = [0.0; 22];
            z[..17].copy_from_slice(x.as_slice());
            z[Z_U..Z_H].copy_from_slice(u.as_slice());
            z[Z_H] = h;
            let eps = 1e-5;
            for j in 0..22 {
                let (mut zp, mut zm) = (z, z);
                zp[j] += eps;
                zm[j] -= eps;
                let (gp, gm) = (grad_at(&zp), grad_at(&zm));
                for i in 0..22 {
                    let fd = (gp[i] - gm[i]) / (2.0 * eps);
                    assert!(
                        (hess[(i, j)] - fd).abs() < 1e-4 * (1.0 + fd.abs()),
                        "{o} H[{i}][{j}]: {} vs {fd}",
                        hess[(i, j)]
                    );
                }
            }

            // Convexified, the (p, q) block is the exact one plus a positive semidefinite
            // correction, and itself positive semidefinite; the rest is unchanged.
            let costs = PerceptionCosts {
                convexify: true,
                ..costs
            };
            let mut convex = CostHessian::zeros();
            assert!(costs.hessian(0, &x, &u, h, &mut convex));
            let pq = |i: usize| if i < 3 { idx::P + i } else { idx::Q + i - 3 };
            let block =
                |m: &CostHessian| nalgebra::SMatrix::<f64, 7, 7>::from_fn(|i, j| m[(pq(i), pq(j))]);
            let (exact, projected) = (block(&hess), block(&convex));
            let min_eig = |m: nalgebra::SMatrix<f64, 7, 7>| m.symmetric_eigenvalues().min();
            assert!(min_eig(projected) >= -1e-12, "{o}: {}", min_eig(projected));
            assert!(min_eig(projected - exact) >= -1e-12, "{o}");
            for i in 0..22 {
                for j in 0..22 {
                    let in_block = |r: usize| {
                        (idx::P..idx::P + 3).contains(&r) || (idx::Q..idx::Q + 4).contains(&r)
                    };
                    if !(in_block(i) && in_block(j)) {
                        assert_eq!(convex[(i, j)], hess[(i, j)], "{o} H[{i}][{j}]");
                    }
                }
            }
        }
    }
}
