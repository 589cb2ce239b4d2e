//! The Riccati interior point against dense KKT solves of the same problems.

use super::*;
use nalgebra::{DMatrix, DVector};

const NX: usize = 3;
const NU: usize = 2;
const N: usize = 6;

struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }
}

fn random_problem(seed: u64, bounded: bool) -> Mpc<NX, NU, N> {
    let mut g = Lcg(seed);
    let mut mpc = Mpc::<NX, NU, N>::new(QpSettings {
        max_iterations: 60,
        tolerance: 1e-10,
        ..Default::default()
    });
    let d = mpc.data_mut();
    let spd = |g: &mut Lcg, n: usize, eps: f64| {
        let m = DMatrix::from_fn(n, n, |_, _| g.next());
        &m * m.transpose() + DMatrix::identity(n, n) * eps
    };
    for k in 0..N {
        d.a[k] = SMatrix::from_fn(|i, j| if i == j { 1.0 } else { 0.0 } + 0.3 * g.next());
        d.b[k] = SMatrix::from_fn(|_, _| g.next());
        d.c[k] = SVector::from_fn(|_, _| 0.2 * g.next());
        let h = spd(&mut g, NX + NU, 0.5);
        d.q[k] = SMatrix::from_fn(|i, j| h[(i, j)]);
        d.r[k] = SMatrix::from_fn(|i, j| h[(NX + i, NX + j)]);
        d.s[k] = SMatrix::from_fn(|i, j| h[(NX + i, j)]);
        d.qv[k] = SVector::from_fn(|_, _| g.next());
        d.rv[k] = SVector::from_fn(|_, _| 3.0 * g.next());
        if bounded {
            d.u_lo[k] = SVector::repeat(-0.4);
            d.u_hi[k] = SVector::repeat(0.3);
        }
    }
    let h = spd(&mut g, NX, 0.5);
    d.q[N] = SMatrix::from_fn(|i, j| h[(i, j)]);
    d.qv[N] = SVector::from_fn(|_, _| g.next());
    d.x0 = SVector::from_fn(|_, _| g.next());
    if bounded {
        // State bounds just around the zero-input rollout: feasible (u = 0 is inside the
        // input box) and tight enough to be active at the optimum.
        let mut x = d.x0;
        for k in 0..N {
            x = d.a[k] * x + d.c[k];
            d.x_hi[k + 1][0] = x[0] + 0.05;
            d.x_lo[k + 1][1] = x[1] - 0.05;
        }
    }
    mpc
}

/// Dense z = [u0, x1, u1, x2, …, u_{N−1}, x_N]: offsets.
fn iu(k: usize) -> usize {
    k * (NU + NX)
}
fn ix(k: usize) -> usize {
    (k - 1) * (NU + NX) + NU
}

/// Solve the equality-constrained QP with extra rows fixing `fixed` (index, value), dense.
fn dense_solve(mpc: &Mpc<NX, NU, N>, fixed: &[(usize, f64)]) -> (DVector<f64>, DVector<f64>) {
    let d = mpc.data();
    let nz = N * (NU + NX);
    let mut h = DMatrix::zeros(nz, nz);
    let mut lin = DVector::zeros(nz);
    for k in 0..N {
        for i in 0..NU {
            for j in 0..NU {
                h[(iu(k) + i, iu(k) + j)] += d.r[k][(i, j)];
            }
            lin[iu(k) + i] += d.rv[k][i];
        }
        if k == 0 {
            let sx = d.s[0] * d.x0;
            for i in 0..NU {
                lin[iu(0) + i] += sx[i];
            }
        } else {
            for i in 0..NX {
                for j in 0..NX {
                    h[(ix(k) + i, ix(k) + j)] += d.q[k][(i, j)];
                }
                lin[ix(k) + i] += d.qv[k][i];
                for j in 0..NU {
                    h[(iu(k) + j, ix(k) + i)] += d.s[k][(j, i)];
                    h[(ix(k) + i, iu(k) + j)] += d.s[k][(j, i)];
                }
            }
        }
    }
    for i in 0..NX {
        for j in 0..NX {
            h[(ix(N) + i, ix(N) + j)] += d.q[N][(i, j)];
        }
        lin[ix(N) + i] += d.qv[N][i];
    }
    let rows = N * NX + fixed.len();
    let mut c = DMatrix::zeros(rows, nz);
    let mut e = DVector::zeros(rows);
    for k in 0..N {
        for i in 0..NX {
            let r = k * NX + i;
            c[(r, ix(k + 1) + i)] = 1.0;
            for j in 0..NU {
                c[(r, iu(k) + j)] = -d.b[k][(i, j)];
            }
            if k == 0 {
                e[r] = d.c[0][i] + (d.a[0] * d.x0)[i];
            } else {
                for j in 0..NX {
                    c[(r, ix(k) + j)] = -d.a[k][(i, j)];
                }
                e[r] = d.c[k][i];
            }
        }
    }
    for (n, (idx, val)) in fixed.iter().enumerate() {
        c[(N * NX + n, *idx)] = 1.0;
        e[N * NX + n] = *val;
    }
    let mut kkt = DMatrix::zeros(nz + rows, nz + rows);
    kkt.view_mut((0, 0), (nz, nz)).copy_from(&h);
    kkt.view_mut((0, nz), (nz, rows)).copy_from(&c.transpose());
    kkt.view_mut((nz, 0), (rows, nz)).copy_from(&c);
    let mut rhs = DVector::zeros(nz + rows);
    rhs.rows_mut(0, nz).copy_from(&(-lin));
    rhs.rows_mut(nz, rows).copy_from(&e);
    let sol = kkt.lu().solve(&rhs).expect("dense KKT solvable");
    (
        sol.rows(0, nz).into_owned(),
        sol.rows(nz, rows).into_owned(),
    )
}

fn as_dense(mpc: &Mpc<NX, NU, N>) -> DVector<f64> {
    let mut z = DVector::zeros(N * (NU + NX));
    for k in 0..N {
        for i in 0..NU {
            z[iu(k) + i] = mpc.u()[k][i];
        }
        for i in 0..NX {
            z[ix(k + 1) + i] = mpc.x()[k + 1][i];
        }
    }
    z
}

#[test]
fn riccati_matches_the_dense_solution_without_bounds() {
    for seed in 1..6 {
        let mut mpc = random_problem(seed, false);
        mpc.check().unwrap();
        assert_eq!(mpc.solve(), QpStatus::Converged);
        let (dense, _) = dense_solve(&mpc, &[]);
        let diff = (as_dense(&mpc) - dense).amax();
        assert!(diff < 1e-9, "seed {seed}: {diff}");
    }
}

#[test]
fn interior_point_satisfies_the_kkt_conditions_with_active_bounds() {
    let mut active_total = 0;
    for seed in 10..20 {
        let mut mpc = random_problem(seed, true);
        let status = mpc.solve();
        assert_eq!(
            status,
            QpStatus::Converged,
            "seed {seed} after {} iterations",
            mpc.iterations()
        );
        assert!(mpc.bound_violation() < 1e-7);
        let z = as_dense(&mpc);
        // Active bounds, with their sense (+1 upper, −1 lower), identified as the interior
        // point sees them: the multiplier exceeds the slack.
        let d = mpc.data();
        let mut fixed = Vec::new();
        let mut sense = Vec::new();
        for k in 0..N {
            let ud = &mpc.ud[k];
            for i in 0..NU {
                if ud.has_lo[i] > 0.0 && ud.lo_l[i] > ud.lo_s[i] {
                    fixed.push((iu(k) + i, d.u_lo[k][i]));
                    sense.push(-1.0);
                }
                if ud.has_hi[i] > 0.0 && ud.hi_l[i] > ud.hi_s[i] {
                    fixed.push((iu(k) + i, d.u_hi[k][i]));
                    sense.push(1.0);
                }
            }
            let xd = &mpc.xd[k + 1];
            for i in 0..NX {
                if xd.has_lo[i] > 0.0 && xd.lo_l[i] > xd.lo_s[i] {
                    fixed.push((ix(k + 1) + i, d.x_lo[k + 1][i]));
                    sense.push(-1.0);
                }
                if xd.has_hi[i] > 0.0 && xd.hi_l[i] > xd.hi_s[i] {
                    fixed.push((ix(k + 1) + i, d.x_hi[k + 1][i]));
                    sense.push(1.0);
                }
            }
        }
        active_total += fixed.len();
        // With the active set fixed, the dense equality-constrained optimum is our point ...
        let (dense, mult) = dense_solve(&mpc, &fixed);
        let gap = (&dense - &z).amax();
        // Degenerate bounds (active with a vanishing multiplier) converge like √μ; the solver
        // stops at μ ≤ 1e-10, so its point is within ~1e-5 of the exact optimum.
        assert!(gap < 1e-5, "seed {seed}: {gap}, {} active", fixed.len());
        // ... and every active bound pushes the right way (a KKT certificate of optimality).
        for (n, sgn) in sense.iter().enumerate() {
            let y = mult[N * NX + n];
            assert!(
                y * sgn >= -1e-6,
                "seed {seed}: multiplier {y} of an active bound has the wrong sign"
            );
        }
    }
    assert!(
        active_total > 10,
        "the test problems must have active bounds ({active_total})"
    );
}

#[test]
fn non_finite_data_is_rejected_before_solving() {
    let mut mpc = random_problem(3, true);
    mpc.data_mut().a[2][(1, 1)] = f64::NAN;
    assert_eq!(mpc.check(), Err(QpError::NonFinite("dynamics")));
    let mut mpc = random_problem(3, true);
    mpc.data_mut().u_lo[1][0] = 2.0;
    assert_eq!(mpc.check(), Err(QpError::EmptyBounds("input bounds")));
}

#[test]
fn iteration_cap_is_reported() {
    let mut mpc = random_problem(12, true);
    mpc.settings.max_iterations = 2;
    assert_eq!(mpc.solve(), QpStatus::MaxIterations);
    assert_eq!(mpc.iterations(), 2);
}

#[test]
fn warm_start_reaches_the_same_optimum_in_fewer_iterations() {
    let mut cold = random_problem(15, true);
    assert_eq!(cold.solve(), QpStatus::Converged);
    let cold_iterations = cold.iterations();
    // Perturb the linear costs slightly, as the next tick of a controller would.
    let mut warm = random_problem(15, true);
    assert_eq!(warm.solve(), QpStatus::Converged);
    for k in 0..N {
        warm.data_mut().rv[k] *= 1.01;
        cold.data_mut().rv[k] *= 1.01;
    }
    assert_eq!(cold.solve(), QpStatus::Converged);
    assert_eq!(warm.solve_warm(), QpStatus::Converged);
    let gap = (as_dense(&cold) - as_dense(&warm)).amax();
    assert!(gap < 1e-5, "{gap}");
    assert!(
        warm.iterations() < cold_iterations,
        "warm {} vs cold {}",
        warm.iterations(),
        cold_iterations
    );
}

#[test]
fn a_declared_skyline_gives_the_dense_solution_and_a_broken_one_is_rejected() {
    let mut dense = random_problem(21, true);
    for a in dense.data_mut().a.iter_mut() {
        a[(1, 0)] = 0.0;
        a[(2, 0)] = 0.0;
        a[(2, 1)] = 0.0;
    }
    let mut sky = random_problem(21, true);
    {
        let d = sky.data_mut();
        d.a.clone_from(&dense.data().a);
        d.a_rows = [1, 2, NX];
    }
    assert_eq!(sky.check(), Ok(()));
    assert_eq!(dense.solve(), QpStatus::Converged);
    assert_eq!(sky.solve(), QpStatus::Converged);
    for (a, b) in dense.x().iter().zip(sky.x()) {
        assert!((a - b).amax() < 1e-9, "{a} vs {b}");
    }
    sky.data_mut().a[3][(2, 0)] = 0.5;
    assert_eq!(sky.check(), Err(QpError::Skyline));
}
