//! The estimator against finite differences, on a recorded sequence with a known scale
//! error, and its delayed fixes.

use super::filter::{Estimate, ImuInput, NX, StateVector, Vio, VioSettings, acceleration, idx};
use super::history::History;
use model::rng::Rng;
use nalgebra::{Matrix3, Vector3, Vector4};

const G: f64 = 9.81;

fn some_state() -> StateVector {
    let mut x = StateVector::zeros();
    for i in 0..NX {
        x[i] = 0.01 * ((i * 7 % 11) as f64 - 5.0);
    }
    x[idx::V] = 3.0;
    x
}

fn some_input() -> ImuInput {
    let q = Vector4::new(0.9, 0.1, -0.3, 0.2).normalize();
    ImuInput {
        accel: Vector3::new(0.4, -0.7, 18.0),
        r_wb: model::math::rotation(&q),
        dt: 0.01,
    }
}

#[test]
fn the_transition_jacobian_matches_finite_differences() {
    let vio = Vio::new(VioSettings::default(), G);
    let (x, input) = (some_state(), some_input());
    let (_, f) = vio.transition(&x, &input);
    let h = 1e-6;
    for j in 0..NX {
        let (mut up, mut down) = (x, x);
        up[j] += h;
        down[j] -= h;
        let column = (vio.transition(&up, &input).0 - vio.transition(&down, &input).0) / (2.0 * h);
        for i in 0..NX {
            assert!(
                (column[i] - f[(i, j)]).abs() < 1e-7,
                "∂x{i}/∂x{j}: {} by differences, {} analytic",
                column[i],
                f[(i, j)]
            );
        }
    }
    // And the acceleration's own Jacobian in (b, E).
    let gravity = Vector3::new(0.0, 0.0, -G);
    let (_, jac) = acceleration(&x, &input, &gravity);
    for j in 0..12 {
        let (mut up, mut down) = (x, x);
        up[idx::B + j] += h;
        down[idx::B + j] -= h;
        let d = (acceleration(&up, &input, &gravity).0 - acceleration(&down, &input, &gravity).0)
            / (2.0 * h);
        assert!((d - jac.column(j)).norm() < 1e-7, "column {j}");
    }
}

/// A recorded sequence: a vehicle swinging about on thrust that changes from 0.1 g to 2 g,
/// read by an accelerometer with a known scale error and bias, fixed by the camera at 30 Hz
/// with 10 cm of noise (and 10% of the fixes absurd).
struct Recording {
    readings: Vec<(Vector3<f64>, Matrix3<f64>)>,
    truth: Vec<Vector3<f64>>,
    fixes: Vec<Option<Vector3<f64>>>,
}

fn record(scale: &Matrix3<f64>, bias: &Vector3<f64>, seconds: f64) -> Recording {
    let mut rng = Rng::new(21);
    let dt = 0.01;
    let n = (seconds / dt) as usize;
    let mut rec = Recording {
        readings: Vec::new(),
        truth: Vec::new(),
        fixes: Vec::new(),
    };
    for k in 0..=n {
        let t = k as f64 * dt;
        // Position (3 sin .8t, 2 sin 1.3t, 2 + sin 3t): the vertical swing takes the thrust
        // from 0.1 g to 1.9 g.
        let p = Vector3::new(
            3.0 * (0.8 * t).sin(),
            2.0 * (1.3 * t).sin(),
            2.0 + (3.0 * t).sin(),
        );
        rec.truth.push(p);
        if k == n {
            break;
        }
        // The mean acceleration over [t, t + dt] (exact for the sines) and the attitude at
        // its middle, tilted along the thrust.
        let tm = t + 0.5 * dt;
        let mean = |w: f64| (0.5 * w * dt).sin() / (0.5 * w * dt);
        let a = Vector3::new(
            -3.0 * 0.64 * (0.8 * tm).sin() * mean(0.8),
            -2.0 * 1.69 * (1.3 * tm).sin() * mean(1.3),
            -9.0 * (3.0 * tm).sin() * mean(3.0),
        );
        let thrust_dir = (a + Vector3::new(0.0, 0.0, G)).normalize();
        let tilt_axis = Vector3::z().cross(&thrust_dir);
        let angle = tilt_axis.norm().asin();
        let r = if angle > 1e-9 {
            nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(tilt_axis), angle)
                .into_inner()
        } else {
            Matrix3::identity()
        };
        let f_body = r.transpose() * (a + Vector3::new(0.0, 0.0, G));
        let reading = scale * f_body + bias + rng.gaussian3(0.2);
        rec.readings.push((reading, r));
        let fix = k % 3 == 0;
        rec.fixes.push(fix.then(|| {
            if rng.uniform() < 0.1 {
                p + Vector3::new(3.0, -2.0, 1.0)
            } else {
                p + rng.gaussian3(0.1)
            }
        }));
    }
    rec
}

#[test]
fn the_filter_learns_a_known_scale_error_and_refuses_the_absurd_fixes() {
    // 1.5% too much on the thrust axis, 0.8% of it leaking into x.
    let mut scale = Matrix3::identity();
    scale[(2, 2)] = 1.015;
    scale[(0, 2)] = 0.008;
    let bias = Vector3::new(0.05, -0.08, 0.1);
    let rec = record(&scale, &bias, 30.0);
    let vio = Vio::new(VioSettings::default(), G);
    let mut est = Estimate::new(&vio.settings, rec.truth[0], Vector3::new(2.4, 2.6, 3.0));
    let mut rejected = 0;
    let mut err_late = 0.0f64;
    for (k, (reading, r)) in rec.readings.iter().enumerate() {
        let input = ImuInput {
            accel: *reading,
            r_wb: *r,
            dt: 0.01,
        };
        vio.predict(&mut est, &input);
        if let Some(fix) = rec.fixes[k] {
            let cov = Matrix3::identity() * 0.01;
            if vio.correct(&mut est, &fix, &cov, 0.0) == super::FixOutcome::Rejected {
                rejected += 1;
            }
        }
        if k > 2000 {
            err_late = err_late.max((est.position() - rec.truth[k + 1]).norm());
        }
    }
    assert!(
        err_late < 0.2,
        "position error up to {err_late} m in the last 10 s"
    );
    let expected = Matrix3::identity() - scale.try_inverse().expect("invertible");
    let learnt = est.scale_error();
    assert!(
        (learnt[(2, 2)] - expected[(2, 2)]).abs() < 0.004,
        "E_zz {} against {}",
        learnt[(2, 2)],
        expected[(2, 2)]
    );
    assert!(
        (learnt[(0, 2)] - expected[(0, 2)]).abs() < 0.004,
        "E_xz {} against {}",
        learnt[(0, 2)],
        expected[(0, 2)]
    );
    assert!(
        (est.bias() - bias).norm() < 0.1,
        "bias {} against {bias}",
        est.bias()
    );
    // About one fix in ten was absurd; every one of them refused, hardly an honest one.
    let absurd = rec
        .fixes
        .iter()
        .zip(&rec.truth)
        .filter(|(f, p)| f.is_some_and(|f| (f - **p).norm() > 2.0))
        .count();
    assert!(absurd > 50, "{absurd}");
    assert!(
        (absurd..=absurd + 3).contains(&rejected),
        "{rejected} refused, {absurd} absurd"
    );
    assert!(est.p.cholesky().is_some(), "covariance positive definite");
}

#[test]
fn a_late_frame_corrects_the_instant_it_was_exposed() {
    let vio = Vio::new(VioSettings::default(), G);
    let level = Vector4::new(1.0, 0.0, 0.0, 0.0);
    let start = Estimate::new(&vio.settings, Vector3::zeros(), Vector3::zeros());
    let hover = ImuInput {
        accel: Vector3::new(0.0, 0.0, G),
        r_wb: Matrix3::identity(),
        dt: 0.01,
    };
    let mut late = History::new(0.0, start, level);
    let mut on_time = History::new(0.0, start, level);
    let fix = Vector3::new(0.1, 0.0, 0.0);
    let cov = Matrix3::identity() * 0.01;
    for k in 1..=10 {
        late.push(&vio, hover, k as f64 * 0.01, level);
        on_time.push(&vio, hover, k as f64 * 0.01, level);
        if k == 5 {
            on_time.correct_at(&vio, 0.05, &fix, &cov);
        }
    }
    // The frame of t = 0.05 s arrives at 0.1 s: the same estimate as if it had come at once.
    late.correct_at(&vio, 0.05, &fix, &cov);
    assert!((late.latest().x - on_time.latest().x).norm() < 1e-12);
    assert!((late.latest().p - on_time.latest().p).norm() < 1e-12);
    // A frame older than the history corrects nothing, nor one stamped ahead of the
    // newest reading (a detector's clock ahead of the flight controller's).
    assert!(late.correct_at(&vio, -1.0, &fix, &cov).is_none());
    assert!(late.correct_at(&vio, 0.5, &fix, &cov).is_none());
    assert!(
        late.correct_at(&vio, 0.11, &fix, &cov).is_some(),
        "within the slack"
    );
}
