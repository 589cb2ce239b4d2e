//! The solver on problems with known answers.

use super::ipm::{IpmSettings, SolverStatus, solve};
use super::ocp::{StageDims, StageEval, StageMultipliers, StagedNlp};
use nalgebra::DMatrix;

/// Minimum time of a 1-D double integrator with |a| ≤ a_max from rest at 0 to rest at L:
/// bang-bang, T* = 2 √(L / a_max); exact on N equal steps when N is even (the switch falls
/// on a node). Stage k < N: y = [p, v, h, a]; stage N: [p, v].
struct DoubleIntegrator {
    n: usize,
    length: f64,
    a_max: f64,
    exact_hessian: bool,
}

impl StagedNlp for DoubleIntegrator {
    fn stages(&self) -> usize {
        self.n + 1
    }

    fn dims(&self, k: usize) -> StageDims {
        let last = k == self.n;
        StageDims {
            nv: if last { 2 } else { 4 },
            local: if k == 0 || last { 2 } else { 0 },
            link: if last {
                0
            } else if k + 1 < self.n {
                3
            } else {
                2
            },
            ineq: if last { 0 } else { 4 },
        }
    }

    fn initial(&self, k: usize, y: &mut [f64]) {
        y[0] = self.length * k as f64 / self.n as f64;
        y[1] = 0.0;
        if k < self.n {
            y[2] = 4.0 / self.n as f64;
            y[3] = 0.0;
        }
    }

    fn hessian(
        &self,
        k: usize,
        y: &[f64],
        m: &StageMultipliers<'_>,
        out: &mut DMatrix<f64>,
    ) -> bool {
        if !self.exact_hessian || k == self.n {
            return false;
        }
        out.fill(0.0);
        let (h, a) = (y[2], y[3]);
        let (l0, l1) = (m.link[0], m.link[1]);
        // −λ0 (p + h v + ½ h² a) − λ1 (v + h a)
        out[(1, 2)] = -l0;
        out[(2, 1)] = -l0;
        out[(2, 2)] = -l0 * a;
        out[(2, 3)] = -l0 * h - l1;
        out[(3, 2)] = -l0 * h - l1;
        true
    }

    fn eval(&self, k: usize, y: &[f64], next: Option<&[f64]>, e: &mut StageEval, _d: bool) {
        if k == 0 {
            e.local[0] = y[0];
            e.local[1] = y[1];
            e.local_jac[(0, 0)] = 1.0;
            e.local_jac[(1, 1)] = 1.0;
        }
        if k == self.n {
            e.local[0] = y[0] - self.length;
            e.local[1] = y[1];
            e.local_jac[(0, 0)] = 1.0;
            e.local_jac[(1, 1)] = 1.0;
            return;
        }
        let (p, v, h, a) = (y[0], y[1], y[2], y[3]);
        e.cost = h;
        e.grad[2] = 1.0;
        let nx = next.expect("a next stage");
        e.link[0] = nx[0] - (p + h * v + 0.5 * h * h * a);
        e.link_jac
            .row_mut(0)
            .copy_from_slice(&[-1.0, -h, -(v + h * a), -0.5 * h * h]);
        e.link_jac_next[(0, 0)] = 1.0;
        e.link[1] = nx[1] - (v + h * a);
        e.link_jac.row_mut(1).copy_from_slice(&[0.0, -1.0, -a, -h]);
        e.link_jac_next[(1, 1)] = 1.0;
        if k + 1 < self.n {
            e.link[2] = nx[2] - h;
            e.link_jac[(2, 2)] = -1.0;
            e.link_jac_next[(2, 2)] = 1.0;
        }
        let rows = [
            (a - self.a_max, 3, 1.0),
            (-self.a_max - a, 3, -1.0),
            (h - 10.0, 2, 1.0),
            (1e-3 - h, 2, -1.0),
        ];
        for (r, (g, c, d)) in rows.into_iter().enumerate() {
            e.ineq[r] = g;
            e.ineq_jac[(r, c)] = d;
        }
    }
}

#[test]
fn a_double_integrator_flies_bang_bang_in_its_closed_form_minimum_time() {
    for (n, length, a_max, exact_hessian) in [(10, 1.0, 1.0, true), (40, 5.0, 2.0, true)] {
        let p = DoubleIntegrator {
            n,
            length,
            a_max,
            exact_hessian,
        };
        let r = solve(&p, &IpmSettings::default());
        assert_eq!(r.status, SolverStatus::Converged, "{r:?}");
        let t_star = 2.0 * (length / a_max).sqrt();
        assert!(
            (r.objective - t_star).abs() < 1e-5,
            "T = {} vs {t_star}",
            r.objective
        );
        // Full acceleration, then full braking.
        for k in 0..n {
            let want = if k < n / 2 { a_max } else { -a_max };
            assert!(
                (r.y[k][3] - want).abs() < 1e-3 * a_max,
                "a_{k} = {}",
                r.y[k][3]
            );
        }
        assert!(r.constraint_violation < 1e-8);
    }
}

#[test]
fn a_cancelled_solve_stops_at_once_with_its_status() {
    let p = DoubleIntegrator {
        n: 10,
        length: 1.0,
        a_max: 1.0,
        exact_hessian: true,
    };
    let flag = super::settings::CancelFlag::default();
    flag.0.store(true, std::sync::atomic::Ordering::Relaxed);
    let settings = IpmSettings {
        cancel: Some(flag),
        ..IpmSettings::default()
    };
    let r = solve(&p, &settings);
    assert_eq!(r.status, SolverStatus::Cancelled);
    assert_eq!(r.iterations, 0);
}

/// The random track of seed 1 (6 gates, RPG vehicle) overshoots the body-rate limit between
/// the nodes at the default 3% margin; the retry with the margin widened passes the check.
#[test]
fn a_rate_overshoot_between_the_nodes_is_solved_again_with_a_wider_margin() {
    use super::race::RaceSettings;
    use super::{FullSettings, plan_full};
    use crate::poly::planner::{PolySettings, plan};
    use model::track::Mode;
    let vehicle = model::config::load_vehicle(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml"),
    )
    .expect("the shipped RPG vehicle loads");
    let track = model::track_gen::random_track(1, 6);
    let poly = plan(&vehicle, &track, Mode::Togt, &PolySettings::default()).expect("stage 2");
    let once = FullSettings {
        race: RaceSettings {
            rate_retry: false,
            ..RaceSettings::default()
        },
        ..FullSettings::default()
    };
    let first = plan_full(&vehicle, &track, Mode::Togt, &poly, &once, Vec::new()).expect("stage 3");
    assert!(
        first
            .fallback
            .as_ref()
            .is_some_and(|f| f.to_string().contains("body rates")),
        "{:?}",
        first.fallback
    );
    let retried = plan_full(
        &vehicle,
        &track,
        Mode::Togt,
        &poly,
        &FullSettings::default(),
        Vec::new(),
    )
    .expect("stage 3");
    assert_eq!(retried.fallback, None);
    assert!(retried.rate_margin > 0.04, "{}", retried.rate_margin);
    assert!(retried.verification.peak_rate_frac <= 1.0 + 1e-4);
    assert!(retried.total_time < retried.stage2_time);
    assert!(retried.iterations > first.iterations);
}
