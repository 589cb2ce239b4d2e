//! Stage 1–2 results against the limits, the model and symmetry.

use super::planner::{PolySettings, plan};
use model::config;
use model::dynamics::{Dynamics, Input};
use model::track::{Gate, GateShape, Mode, Track, TrackState};
use nalgebra::{Matrix3, Vector3};
use std::path::Path;

fn configs() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs")
}

#[test]
fn multishape_plan_respects_limits_and_gates_and_matches_the_model() {
    let v = config::load_vehicle(&configs().join("vehicles/cpc.toml")).unwrap();
    let track = config::load_track(&configs().join("tracks/multishape_7g.toml")).unwrap();
    let r = plan(&v, &track, Mode::Togt, &PolySettings::default()).unwrap();
    assert!(
        r.peaks.thrust_frac <= 1.01 && r.peaks.rate_frac <= 1.01,
        "{:?}",
        r.peaks
    );
    assert!(
        r.stage2.duration() < r.stage1.duration(),
        "stage 2 improves on stage 1"
    );
    let sets = track
        .traversal_sets(Mode::Togt, v.collision_radius)
        .unwrap();
    assert_eq!(sets.len(), r.stage2.traversal_points.len());
    for (s, p) in sets.iter().zip(&r.stage2.traversal_points) {
        assert!(
            s.set.contains(p, 1e-6),
            "traversal point of {} outside its gate",
            s.gate_name
        );
    }
    // Integrating the model from sampled states with the sampled inputs stays on the trajectory.
    let traj = r.stage2.sample(&v, r.yaw, 1e-3);
    let dyn_ = Dynamics::new(v.clone());
    for start in (0..traj.samples.len() - 100).step_by(500) {
        let mut x = traj.samples[start].state.to_vector();
        for k in 0..100 {
            x = dyn_.rk4(&x, &Input::from(traj.samples[start + k].input), 1e-3);
        }
        let drift = (x.fixed_rows::<3>(0).into_owned() - traj.samples[start + 100].state.p).norm();
        assert!(
            drift < 0.01,
            "drift {drift} m over 0.1 s from t = {}",
            traj.samples[start].t
        );
    }
}

/// y ↦ −y with time reversal maps this track onto itself; without drag the dynamics are
/// time-reversible and the heading (+x) is kept, so the optimum must be symmetric too.
#[test]
fn mirror_symmetric_track_gives_a_mirror_symmetric_trajectory() {
    let mut v = config::load_vehicle(&configs().join("vehicles/rpg.toml")).unwrap();
    v.drag = Vector3::zeros();
    let ball = |y: f64| Gate {
        name: format!("b{y}"),
        position: Vector3::new(3.0, y, 2.0),
        rotation: Matrix3::identity(),
        shape: GateShape::Ball { radius: 0.6 },
        frame_width: 0.0,
        frame_depth: 0.0,
    };
    let track = Track {
        name: "sym".into(),
        start: TrackState::at_rest(Vector3::new(0.0, -5.0, 2.0)),
        end: TrackState::at_rest(Vector3::new(0.0, 5.0, 2.0)),
        gates: vec![ball(-2.0), ball(2.0)],
        laps: 1,
        waypoint_tolerance: 0.3,
    };
    let r = plan(&v, &track, Mode::Togt, &PolySettings::default()).unwrap();
    let seg = r.stage2.segment_durations();
    assert!((seg[0] - seg[2]).abs() < 0.03 * seg[0], "{seg:?}");
    let (a, b) = (r.stage2.traversal_points[0], r.stage2.traversal_points[1]);
    assert!(
        (a.x - b.x).abs() < 0.05 && (a.y + b.y).abs() < 0.05 && (a.z - b.z).abs() < 0.05,
        "{a} vs {b}"
    );
    let total = r.stage2.duration();
    for k in 1..10 {
        let t = total * k as f64 / 10.0;
        let p = r.stage2.flat_output(t, 0.0).p;
        let q = r.stage2.flat_output(total - t, 0.0).p;
        assert!(
            (p.x - q.x).abs() < 0.1 && (p.y + q.y).abs() < 0.1 && (p.z - q.z).abs() < 0.1,
            "t = {t}: {p} vs {q}"
        );
    }
}

#[test]
fn gate_too_small_for_the_vehicle_is_named() {
    let v = config::load_vehicle(&configs().join("vehicles/rpg.toml")).unwrap();
    let mut track = config::load_track(&configs().join("tracks/split_s.toml")).unwrap();
    track.gates[3].shape = GateShape::Polygon {
        vertices: model::config::shape_vertices("square", 0.0, 0.0, 0.3, 0.0).unwrap(),
        length: 0.0,
        midpoints: 0,
    };
    let err = plan(&v, &track, Mode::Togt, &PolySettings::default()).unwrap_err();
    assert!(err.to_string().contains("gate g4"), "{err}");
}

#[test]
fn togt_beats_towp_on_split_s() {
    let v = config::load_vehicle(&configs().join("vehicles/rpg.toml")).unwrap();
    let track = config::load_track(&configs().join("tracks/split_s.toml")).unwrap();
    let s = PolySettings::default();
    let togt = plan(&v, &track, Mode::Togt, &s).unwrap().stage2.duration();
    let towp = plan(&v, &track, Mode::Towp, &s).unwrap().stage2.duration();
    assert!(togt < towp, "TOGT {togt} s vs TOWP {towp} s");
}

#[test]
fn random_tracks_plan_within_the_limits() {
    let v = config::load_vehicle(&configs().join("vehicles/rpg.toml")).unwrap();
    for (seed, gates) in [(101, 5), (102, 9), (103, 14)] {
        let track = model::track_gen::random_track(seed, gates);
        let r = plan(&v, &track, Mode::Togt, &PolySettings::default())
            .unwrap_or_else(|e| panic!("seed {seed}: {e}"));
        assert!(
            r.peaks.thrust_frac <= 1.01 && r.peaks.rate_frac <= 1.01,
            "seed {seed}: {:?}",
            r.peaks
        );
    }
}
