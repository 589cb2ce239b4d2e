//! One MPCTC tick (reference search, linearisation of 20 nodes, warm QP) recovering from a
//! 0.6 m offset to a hover reference on the RPG model, closed loop; median / p99 / max over
//! 5 runs of 2000 ticks, against one RK4 step of the model measured in the same run.
//! `cargo bench -p controller --bench tick`

use controller::mpctc::{Mpctc, MpctcSettings};
use model::config;
use model::dynamics::{Dynamics, Input};
use model::state::{State, idx};
use model::trajectory::{Trajectory, TrajectorySample};
use nalgebra::{Vector3, Vector4};
use std::path::Path;
use std::time::Instant;

fn pct(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn main() {
    let v = config::load_vehicle(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml"),
    )
    .unwrap();
    let hover = v.hover_thrusts().unwrap();
    let p = Vector3::new(0.0, 0.0, 2.0);
    let samples = (0..=3000)
        .map(|k| TrajectorySample {
            t: k as f64 * 0.01,
            state: State::at_rest(p, hover),
            input: Vector4::zeros(),
        })
        .collect();
    let traj = Trajectory::from_samples(samples, 0.01);
    let dyn_ = Dynamics::new(v.clone());
    let (mut med, mut p99, mut max, mut base) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for run in 0..5 {
        let mut law = Mpctc::new(&v, MpctcSettings::default());
        let mut x = State::at_rest(p + Vector3::new(0.5, -0.3, 0.2), hover).to_vector();
        let mut ticks = Vec::with_capacity(2000);
        for tick in 0..2000 {
            if tick % 500 == 0 {
                // Knock it off the reference again so the QP keeps working.
                x[idx::P] += 0.4 * if run % 2 == 0 { 1.0 } else { -1.0 };
            }
            let t = Instant::now();
            let cmd = law.step(&x, &traj, tick as f64 * 0.01);
            ticks.push(t.elapsed().as_secs_f64());
            let u = (cmd.rotor_thrusts - x.fixed_rows::<4>(idx::F)) / 0.01;
            for _ in 0..10 {
                x = dyn_.rk4(&x, &u, 0.001);
            }
        }
        let mut rk = Vec::with_capacity(20000);
        let mut y = x;
        for _ in 0..20000 {
            let t = Instant::now();
            y = dyn_.rk4(&y, &Input::zeros(), 1e-4);
            rk.push(t.elapsed().as_secs_f64());
        }
        std::hint::black_box(y);
        med.push(pct(&mut ticks, 0.5));
        p99.push(pct(&mut ticks, 0.99));
        max.push(pct(&mut ticks, 1.0));
        base.push(pct(&mut rk, 0.5));
    }
    let (m, b) = (pct(&mut med, 0.5), pct(&mut base, 0.5));
    println!(
        "MPCTC tick (N = 20, RPG, warm QP): median {:.3} ms, p99 {:.3} ms, max {:.3} ms (medians of 5 runs)",
        m * 1e3,
        pct(&mut p99, 0.5) * 1e3,
        pct(&mut max, 0.5) * 1e3
    );
    println!(
        "baseline: one RK4 step of the model {:.2} µs; tick / step = {:.0}",
        b * 1e6,
        m / b
    );
}
