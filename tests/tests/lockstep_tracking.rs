//! The controller flying a planned split_s trajectory in the in-process lockstep simulator.

use controller::mpctc::{Mpctc, MpctcSettings};
use hal::{Command, Hal};
use model::config;
use model::track::Mode;
use planner_worker::poly::planner::{PolySettings, plan};
use sim::lockstep::LockstepHal;
use sim::{Sim, SimSettings};
use tests::config as cfg;

struct Flight {
    /// Distance to the time-indexed reference (includes the lag MPCTC allows).
    mean_err: f64,
    max_err: f64,
    /// Distance to the closest reference point, as the controller sees it.
    mean_contour: f64,
    gates: usize,
    total: usize,
    crashed: bool,
}

fn fly(settings: SimSettings, baseline: bool) -> Flight {
    let v = config::load_vehicle(&cfg("vehicles/rpg.toml")).unwrap();
    let track = config::load_track(&cfg("tracks/split_s.toml")).unwrap();
    // Planned with a 15% thrust and rate margin and gates shrunk by 0.1 m more than the
    // vehicle's radius: the controller needs authority and room to correct.
    let planning_vehicle = model::Vehicle {
        collision_radius: v.collision_radius + 0.1,
        ..v.clone()
    };
    let planned = plan(
        &planning_vehicle,
        &track,
        Mode::Togt,
        &PolySettings {
            margin: 0.15,
            ..PolySettings::default()
        },
    )
    .unwrap();
    let traj = planned.stage2.sample(&v, planned.yaw, 0.01);
    let mut hal = LockstepHal::new(Sim::new(&v, Some(&track), settings), 0.01, v.thrust_max);
    let hover = v.hover_thrusts().unwrap();
    hal.handshake(&Command::RotorThrusts(hover)).unwrap();
    // Start in the air at the trajectory's first state (take-off is the daemon's job).
    hal.sim.physics.set_state(&traj.samples[0].state, false);
    let mut law = Mpctc::new(
        &v,
        MpctcSettings {
            baseline,
            ..MpctcSettings::default()
        },
    );
    let mut f = traj.samples[0].state.f;
    let (mut sum, mut max, mut contour, mut n) = (0.0, 0.0f64, 0.0, 0usize);
    let ticks = (traj.duration() / 0.01) as usize;
    for tick in 0..ticks {
        let s = hal.state().unwrap();
        // The rotor thrusts are not measured: the controller uses what it commanded.
        let x = model::State {
            p: s.p,
            q: s.q,
            v: s.v,
            w: s.w,
            f,
        }
        .to_vector();
        let cmd = law.step(&x, &traj, tick as f64 * 0.01);
        f = cmd.rotor_thrusts;
        hal.send(&Command::RotorThrusts(cmd.rotor_thrusts)).unwrap();
        let r = &traj.samples[(tick + 1).min(traj.samples.len() - 1)].state.p;
        let e = (hal.sim.physics.state().p - r).norm();
        sum += e;
        max = max.max(e);
        contour += cmd.contour_error;
        n += 1;
        if hal.sim.physics.crash().is_some() {
            break;
        }
    }
    Flight {
        mean_err: sum / n as f64,
        max_err: max,
        mean_contour: contour / n as f64,
        gates: hal.sim.physics.gates_passed().len(),
        total: hal.sim.physics.gates_total(),
        crashed: hal.sim.physics.crash().is_some(),
    }
}

#[test]
fn mpctc_flies_split_s_through_every_gate_without_mismatch() {
    let f = fly(
        SimSettings {
            motor_time_constant: 0.0,
            ..SimSettings::default()
        },
        false,
    );
    eprintln!(
        "split_s, no mismatch: mean contouring error {:.3} m; to the time-indexed reference mean {:.3} m, max {:.3} m; gates {}/{}",
        f.mean_contour, f.mean_err, f.max_err, f.gates, f.total
    );
    assert!(
        !f.crashed && f.gates == f.total,
        "gates {}/{}, crashed {}",
        f.gates,
        f.total,
        f.crashed
    );
    assert!(
        f.mean_contour < 0.05,
        "mean contouring error {}",
        f.mean_contour
    );
}
