//! The control law allocates nothing after start-up: a counting global allocator (it works in
//! release builds, unlike assert_no_alloc's default) around 10 000 closed-loop ticks.

use controller::alloc_count::{Counting, allocations};
use controller::mpctc::{Mpctc, MpctcSettings};
use model::config;
use model::dynamics::Dynamics;
use model::state::{State, idx};
use model::trajectory::{Trajectory, TrajectorySample};
use nalgebra::{Vector3, Vector4};
use std::path::Path;

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn ten_thousand_ticks_allocate_nothing() {
    let v = config::load_vehicle(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml"),
    )
    .unwrap();
    let hover = v.hover_thrusts().unwrap();
    // A circle of radius 3 m at 1.5 rad/s: a moving reference keeps the QP busy.
    let samples: Vec<TrajectorySample> = (0..=12_000)
        .map(|k| {
            let t = k as f64 * 0.01;
            let mut s = State::at_rest(
                Vector3::new(3.0 * (1.5 * t).cos(), 3.0 * (1.5 * t).sin(), 2.0),
                hover,
            );
            s.v = Vector3::new(-4.5 * (1.5 * t).sin(), 4.5 * (1.5 * t).cos(), 0.0);
            TrajectorySample {
                t,
                state: s,
                input: Vector4::zeros(),
            }
        })
        .collect();
    let traj = Trajectory::from_samples(samples, 0.01);
    let dyn_ = Dynamics::new(v.clone());
    let mut law = Mpctc::new(&v, MpctcSettings::default());
    let mut x = traj.samples[0].state.to_vector();
    let mut run = |ticks: std::ops::Range<usize>, x: &mut model::dynamics::StateVector| {
        for tick in ticks {
            let cmd = law.step(x, &traj, tick as f64 * 0.01);
            let u = (cmd.rotor_thrusts - x.fixed_rows::<4>(idx::F)) / 0.01;
            for _ in 0..10 {
                *x = dyn_.rk4(x, &u, 0.001);
            }
        }
    };
    run(0..50, &mut x);
    let before = allocations();
    run(50..10_050, &mut x);
    let after = allocations();
    assert_eq!(
        after - before,
        0,
        "the control law allocated {} times in 10 000 ticks",
        after - before
    );
    // It kept to the path (MPCTC may lag in time, not in space).
    let p = x.fixed_rows::<3>(idx::P).into_owned();
    let off_path = ((p.x * p.x + p.y * p.y).sqrt() - 3.0)
        .abs()
        .max((p.z - 2.0).abs());
    assert!(off_path < 0.2, "{off_path} m off the circle at {p}");
}
