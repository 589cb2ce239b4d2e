use super::*;
use model::state::State;
use nalgebra::Vector4;

/// A hover start, a planar square gate, a waypoint ball and the end, 12 nodes.
pub(crate) fn small_problem(costs: Vec<&dyn StageCost>) -> RaceProblem<'_> {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml");
    let vehicle = model::config::load_vehicle(&path).unwrap();
    let hover = vehicle.hover_thrusts().unwrap();
    let square = model::geometry::ConvexSet::Prism(model::geometry::Prism {
        origin: Vector3::new(1.0, 0.0, 1.0),
        rotation: nalgebra::Matrix3::identity(),
        vertices: model::geometry::regular_polygon(4, 0.5, 0.3),
        x_min: 0.0,
        x_max: 0.0,
    });
    let spec = RaceSpec {
        start: State::at_rest(Vector3::new(0.0, 0.0, 1.0), hover).to_vector(),
        end_position: Vector3::new(3.0, 0.0, 1.0),
        end_velocity: Vector3::zeros(),
        gates: vec![
            GateRows::from_set(&square),
            GateRows::Ball {
                center: Vector3::new(2.0, 0.5, 1.2),
                radius: 0.3,
            },
        ],
        segment_durations: vec![0.2, 0.2, 0.2],
    };
    let settings = RaceSettings {
        dt: 0.05,
        ..Default::default()
    };
    RaceProblem::new(
        Dynamics::new(vehicle),
        spec,
        settings,
        move |t| {
            let mut x =
                State::at_rest(Vector3::new(5.0 * t, 0.3 * t, 1.0 + 0.2 * t), hover).to_vector();
            x[idx::Q + 1] = 0.2;
            x[idx::W] = 1.5;
            x[idx::V] = 5.0;
            (x, Vector4::new(20.0, -10.0, 5.0, 0.0))
        },
        costs,
    )
}

/// A perception-like plug-in: h (‖p − c‖² + 10⁻⁴ ‖u‖²) (smooth in x, u and h).
struct PullTowards(Vector3<f64>);
impl StageCost for PullTowards {
    fn eval(&self, _n: usize, x: &StateVector, u: &Input, h: f64, g: &mut CostGradient) -> f64 {
        let d = x.fixed_rows::<3>(idx::P) - self.0;
        let c = d.norm_squared() + 1e-4 * u.norm_squared();
        for j in 0..3 {
            g.x[idx::P + j] += 2.0 * h * d[j];
        }
        for j in 0..4 {
            g.u[j] += 2e-4 * h * u[j];
        }
        g.h += c;
        h * c
    }
}

/// The floor row at the interior nodes only, at the start's height when that is lower
/// than the setting, and positive (violated) below it.
#[test]
fn interior_nodes_keep_above_a_floor_lowered_to_the_start() {
    let mut p = small_problem(vec![]);
    p.settings.min_height = 1.5;
    assert_eq!(p.height_floor(), 1.0, "the start hovers at 1 m");
    let n = p.intervals();
    assert!(!p.height_row(0) && !p.height_row(n) && p.height_row(1));
    // Stage 1 has no gate: its floor row is the last inequality.
    let k = 1;
    let d = p.dims(k);
    let mut y = vec![0.0; d.nv];
    p.initial(k, &mut y);
    let mut next = vec![0.0; p.dims(k + 1).nv];
    p.initial(k + 1, &mut next);
    y[idx::P + 2] = 0.8 / p.scale[idx::P + 2];
    let mut e = StageEval::new(d, next.len());
    p.eval(k, &y, Some(&next), &mut e, true);
    let r = d.ineq - 1;
    assert!((e.ineq[r] - 0.2).abs() < 1e-12, "{}", e.ineq[r]);
    assert_eq!(e.ineq_jac[(r, idx::P + 2)], -p.scale[idx::P + 2]);
}

#[test]
fn every_row_and_the_cost_match_central_differences() {
    let pull = PullTowards(Vector3::new(1.0, 1.0, 1.0));
    let p = small_problem(vec![&pull]);
    let n = p.stages();
    assert_eq!(n, 13);
    let ys: Vec<Vec<f64>> = (0..n)
        .map(|k| {
            let mut y = vec![0.0; p.dims(k).nv];
            p.initial(k, &mut y);
            y
        })
        .collect();
    for k in 0..n {
        let d = p.dims(k);
        let next_nv = if k + 1 < n { p.dims(k + 1).nv } else { 0 };
        let next = (k + 1 < n).then(|| ys[k + 1].as_slice());
        let mut e = StageEval::new(d, next_nv);
        p.eval(k, &ys[k], next, &mut e, true);
        let eps = 1e-6;
        for j in 0..d.nv {
            let (mut a, mut b) = (ys[k].clone(), ys[k].clone());
            a[j] += eps;
            b[j] -= eps;
            let (mut ea, mut eb) = (StageEval::new(d, next_nv), StageEval::new(d, next_nv));
            p.eval(k, &a, next, &mut ea, false);
            p.eval(k, &b, next, &mut eb, false);
            let fd = |x: f64, y: f64| (x - y) / (2.0 * eps);
            assert!(
                (fd(ea.cost, eb.cost) - e.grad[j]).abs() < 1e-6,
                "stage {k} cost/d{j}"
            );
            for r in 0..d.local {
                assert!(
                    (fd(ea.local[r], eb.local[r]) - e.local_jac[(r, j)]).abs() < 1e-6,
                    "stage {k} local {r}/d{j}"
                );
            }
            for r in 0..d.link {
                let err = (fd(ea.link[r], eb.link[r]) - e.link_jac[(r, j)]).abs();
                assert!(err < 1e-6, "stage {k} link {r}/d{j}: {err}");
            }
            for r in 0..d.ineq {
                assert!(
                    (fd(ea.ineq[r], eb.ineq[r]) - e.ineq_jac[(r, j)]).abs() < 1e-6,
                    "stage {k} ineq {r}/d{j}"
                );
            }
        }
        // The rows are linear in the next stage with the stated coefficients.
        if let Some(next) = next {
            for j in 0..next_nv {
                let mut a = next.to_vec();
                a[j] += 0.5;
                let mut ea = StageEval::new(d, next_nv);
                p.eval(k, &ys[k], Some(&a), &mut ea, false);
                for r in 0..d.link {
                    assert!(
                        ((ea.link[r] - e.link[r]) / 0.5 - e.link_jac_next[(r, j)]).abs() < 1e-12
                    );
                }
            }
        }
    }
}

/// The same cost with its own (analytic) Hessian, for the solver's other path.
struct PullWithHessian(PullTowards);
impl StageCost for PullWithHessian {
    fn eval(&self, n: usize, x: &StateVector, u: &Input, h: f64, g: &mut CostGradient) -> f64 {
        self.0.eval(n, x, u, h, g)
    }
    fn hessian(
        &self,
        _n: usize,
        x: &StateVector,
        u: &Input,
        h: f64,
        out: &mut CostHessian,
    ) -> bool {
        let d = x.fixed_rows::<3>(idx::P) - self.0.0;
        for j in 0..3 {
            out[(idx::P + j, idx::P + j)] += 2.0 * h;
            out[(idx::P + j, Z_H)] += 2.0 * d[j];
            out[(Z_H, idx::P + j)] += 2.0 * d[j];
        }
        for j in 0..4 {
            out[(Z_U + j, Z_U + j)] += 2e-4 * h;
            out[(Z_U + j, Z_H)] += 2e-4 * u[j];
            out[(Z_H, Z_U + j)] += 2e-4 * u[j];
        }
        true
    }
}

#[test]
fn the_stage_hessian_matches_differences_of_the_jacobians() {
    let pull = PullTowards(Vector3::new(1.0, 1.0, 1.0));
    let own = PullWithHessian(PullTowards(Vector3::new(1.0, 1.0, 1.0)));
    // Differenced plug-in cost, then one with its own Hessian.
    for cost in [&pull as &dyn StageCost, &own] {
        stage_hessian_matches_differences(cost);
    }
}

fn stage_hessian_matches_differences(cost: &dyn StageCost) {
    let mut p = small_problem(vec![cost]);
    // A square gate's node, the waypoint ball's (its row has curvature), a plain node
    // and the last one (no dynamics); then with a regularisation large enough to see.
    assert!(matches!(
        p.gate_at(8).map(|g| &p.spec.gates[g]),
        Some(GateRows::Ball { .. })
    ));
    for input_weight in [p.settings.input_weight, 1.0] {
        p.settings.input_weight = input_weight;
        for k in [4, 8, 9, p.intervals()] {
            stage_hessian_matches_differences_at(&p, k);
        }
    }
}

fn stage_hessian_matches_differences_at(p: &RaceProblem<'_>, k: usize) {
    let d = p.dims(k);
    let mut y = vec![0.0; d.nv];
    p.initial(k, &mut y);
    let next = if k < p.intervals() {
        vec![0.0; p.dims(k + 1).nv]
    } else {
        Vec::new()
    };
    let (local, link, ineq) = (
        vec![0.0; d.local],
        (0..d.link)
            .map(|i| 0.1 * i as f64 - 0.7)
            .collect::<Vec<_>>(),
        // Distinct multipliers: the half-way rates enter as z⁺ − z⁻, and the ball's
        // row must be read from its own index.
        (0..d.ineq)
            .map(|i| 0.05 + 0.03 * i as f64)
            .collect::<Vec<_>>(),
    );
    let m = StageMultipliers {
        local: &local,
        link: &link,
        ineq: &ineq,
    };
    let mut hess = DMatrix::zeros(d.nv, d.nv);
    assert!(p.hessian(k, &y, &m, &mut hess));
    // Reference: central differences of the full Jacobian's transpose times λ.
    let grad = |y: &[f64]| {
        let mut e = StageEval::new(d, next.len());
        p.eval(k, y, (!next.is_empty()).then_some(&next[..]), &mut e, true);
        let mut g = nalgebra::DVector::from_column_slice(&e.grad);
        g += e
            .link_jac
            .tr_mul(&nalgebra::DVector::from_column_slice(&link));
        g += e
            .ineq_jac
            .tr_mul(&nalgebra::DVector::from_column_slice(&ineq));
        g
    };
    let eps = 1e-5;
    for j in 0..d.nv {
        let (mut a, mut b) = (y.clone(), y.clone());
        a[j] += eps;
        b[j] -= eps;
        let col = (grad(&a) - grad(&b)) / (2.0 * eps);
        for i in 0..d.nv {
            let want = 0.5 * (col[i] + hess[(j, i)]);
            assert!(
                (hess[(i, j)] - col[i]).abs() < 1e-4 * (1.0 + want.abs()),
                "H[{i},{j}] {} vs {}",
                hess[(i, j)],
                col[i]
            );
        }
    }
}
