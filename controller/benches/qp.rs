//! The controller-size QP (17 states, 4 inputs, 20 stages) linearised about hover, with rotor
//! thrust, thrust-rate and body-rate bounds: median solve time over many solves, against one
//! unconstrained Riccati solve of the same problem measured in the same run.
//! `cargo bench -p controller --bench qp`

use controller::qp::{Mpc, QpSettings, QpStatus};
use model::config;
use model::dynamics::{Dynamics, Input};
use model::state::{State, idx};
use nalgebra::{SMatrix, SVector, Vector3};
use std::path::Path;
use std::time::Instant;

const NX: usize = 17;
const NU: usize = 4;
const N: usize = 20;

fn setup(mpc: &mut Mpc<NX, NU, N>, bounded: bool, offset: f64) {
    let v = config::load_vehicle(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml"),
    )
    .unwrap();
    let dyn_ = Dynamics::new(v.clone());
    let hover = v.hover_thrusts().unwrap();
    let x = State::at_rest(Vector3::new(0.0, 0.0, 1.0), hover).to_vector();
    let dt = 0.05;
    let (a, b) = dyn_.jacobians(&x, &Input::zeros());
    // Euler discretisation is enough for timing.
    let ad = SMatrix::<f64, NX, NX>::identity() + a * dt;
    let bd = b * dt;
    let d = mpc.data_mut();
    for k in 0..N {
        d.a[k] = ad;
        d.b[k] = bd;
        d.c[k] = SVector::zeros();
        d.q[k] = SMatrix::from_diagonal(&SVector::from_fn(|i, _| if i < 3 { 100.0 } else { 1.0 }));
        d.r[k] = SMatrix::identity() * 1e-3;
        d.qv[k] = SVector::zeros();
        d.qv[k][0] = -100.0 * (1.0 + offset);
        if bounded {
            d.u_lo[k] = SVector::repeat(-v.thrust_rate_max);
            d.u_hi[k] = SVector::repeat(v.thrust_rate_max);
        }
    }
    d.q[N] = d.q[N - 1] * 10.0;
    if bounded {
        for k in 1..=N {
            for i in 0..4 {
                d.x_lo[k][idx::F + i] = v.thrust_min;
                d.x_hi[k][idx::F + i] = v.thrust_max;
            }
            for i in 0..3 {
                d.x_lo[k][idx::W + i] = -v.body_rate_max[i];
                d.x_hi[k][idx::W + i] = v.body_rate_max[i];
            }
        }
    }
    d.x0 = x;
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let runs = 5;
    let solves = 400;
    println!(
        "QP 17x4x20 (hover linearisation, a 2 m step, box bounds, tolerance 1e-6, cold start); {runs} runs of {solves} solves"
    );
    let (mut ipm, mut lq, mut iters) = (Vec::new(), Vec::new(), Vec::new());
    let (mut warm_t, mut warm_it) = (Vec::new(), Vec::new());
    for _ in 0..runs {
        let mut bounded = Mpc::<NX, NU, N>::new(QpSettings {
            tolerance: 1e-6,
            ..QpSettings::default()
        });
        let mut free = Mpc::<NX, NU, N>::new(QpSettings::default());
        let (mut t_ipm, mut t_lq) = (Vec::new(), Vec::new());
        for s in 0..solves {
            setup(&mut bounded, true, (s % 7) as f64 * 0.3);
            setup(&mut free, false, (s % 7) as f64 * 0.3);
            let t = Instant::now();
            let st = bounded.solve();
            t_ipm.push(t.elapsed().as_secs_f64());
            assert_ne!(st, QpStatus::NumericalError);
            iters.push(bounded.iterations() as f64);
            let t = Instant::now();
            free.solve();
            t_lq.push(t.elapsed().as_secs_f64());
        }
        ipm.push(median(t_ipm));
        lq.push(median(t_lq));
        // Receding horizon: successive problems differ a little, each solve starts warm.
        let mut warm = Mpc::<NX, NU, N>::new(QpSettings {
            tolerance: 1e-6,
            ..QpSettings::default()
        });
        setup(&mut warm, true, 0.0);
        warm.solve();
        let mut t_warm = Vec::new();
        for s in 0..solves {
            setup(&mut warm, true, 0.002 * s as f64);
            let t = Instant::now();
            let st = warm.solve_warm();
            t_warm.push(t.elapsed().as_secs_f64());
            assert_ne!(st, QpStatus::NumericalError);
            warm_it.push(warm.iterations() as f64);
        }
        warm_t.push(median(t_warm));
    }
    let (i, l) = (median(ipm), median(lq));
    println!(
        "interior point (bounded):  median {:.1} µs, median {} iterations",
        i * 1e6,
        median(iters)
    );
    let w = median(warm_t);
    println!(
        "interior point, warm start (slowly moving target): median {:.1} µs, median {} iterations, ratio {:.1}",
        w * 1e6,
        median(warm_it),
        w / l
    );
    println!(
        "baseline: one Riccati LQ solve (no bounds): {:.1} µs   cold ratio {:.1}",
        l * 1e6,
        i / l
    );
}
