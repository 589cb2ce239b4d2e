//! The shipped flight loop is a pure function of its inputs: two lockstep flights of the
//! mission runner with the mock clock from the same start give bit-identical commands
//! (take-off and the first seconds of the split_s race, with model mismatch and measurement
//! noise in the simulator).

use controller::control_loop::{
    CommandKind, ControlLoop, FixedTrajectory, LoopSettings, Measured, MockClock, Tick,
};
use controller::mission::{MissionSettings, mission};
use controller::mission_runner::{Flow, MissionRunner, RunnerSettings, Supervisor};
use controller::mpctc::{Mpctc, MpctcSettings};
use hal::{Command, FlightController, Hal};
use model::config;
use model::track::Mode;
use model::trajectory::Trajectory;
use planner_worker::poly::planner::{PolySettings, plan};
use sim::lockstep::LockstepHal;
use sim::{Sim, SimSettings};
use tests::config as cfg;

fn run(race: &model::trajectory::Trajectory, ticks: usize) -> Vec<Command> {
    let v = config::load_vehicle(&cfg("vehicles/rpg.toml")).unwrap();
    let track = config::load_track(&cfg("tracks/split_s.toml")).unwrap();
    let settings = SimSettings {
        seed: 11,
        mass_scale: 1.1,
        drag_scale: 1.5,
        motor_time_constant: 0.03,
        position_noise: 0.005,
        velocity_noise: 0.02,
        ..SimSettings::default()
    };
    let mut hal = LockstepHal::new(Sim::new(&v, Some(&track), settings), 0.01, v.thrust_max);
    let neutral = Command::RotorThrusts(nalgebra::Vector4::zeros());
    hal.handshake(&neutral, std::time::Duration::ZERO).unwrap();
    let ground = hal.state().unwrap().p;
    let m = mission(&v, ground, 0.0, race, &MissionSettings::default()).unwrap();
    let law = Mpctc::new(
        &v,
        MpctcSettings {
            motor_time_constant: 0.03,
            ..MpctcSettings::default()
        },
    );
    let control = ControlLoop::new(
        LoopSettings {
            command: CommandKind::RotorThrusts,
            ..LoopSettings::default()
        },
        MockClock::default(),
        law,
        m.trajectory.clone(),
        neutral,
    );
    let mut runner = MissionRunner::new(control, m, RunnerSettings::lockstep());
    let mut commands = Commands(Vec::new(), ticks);
    runner
        .fly(&mut hal, &mut Measured, &mut FixedTrajectory, &mut commands)
        .unwrap();
    commands.0
}

/// Records the first `.1` commands, then stops the flight.
struct Commands(Vec<Command>, usize);

impl<H> Supervisor<H> for Commands {
    fn after_tick(&mut self, _: &mut H, tick: &Tick, _: &Trajectory) -> Flow {
        self.0.push(tick.command);
        if self.0.len() < self.1 {
            Flow::Continue
        } else {
            Flow::Stop
        }
    }
}

#[test]
fn two_lockstep_runs_give_bit_identical_commands() {
    let v = config::load_vehicle(&cfg("vehicles/rpg.toml")).unwrap();
    let track = config::load_track(&cfg("tracks/split_s.toml")).unwrap();
    let planning = model::Vehicle {
        collision_radius: v.collision_radius + 0.1,
        ..v.clone()
    };
    let planned = plan(
        &planning,
        &track.with_frame_clearance(planning.collision_radius),
        Mode::Togt,
        &PolySettings {
            margin: 0.08,
            ..PolySettings::default()
        },
    )
    .unwrap();
    let race = planned.stage2.sample(&v, planned.yaw, 0.01);
    // Take-off (2.5 s), hover (1 s) and 2.5 s of racing.
    let a = run(&race, 600);
    let b = run(&race, 600);
    assert_eq!(a.len(), 600);
    let first_difference = a.iter().zip(&b).position(|(x, y)| x != y);
    assert_eq!(first_difference, None, "the runs diverge");
    // And the commands did something: the vehicle left the ground and raced.
    let Command::RotorThrusts(late) = a[550] else {
        panic!("rotor thrusts expected")
    };
    assert!(late.sum() > 0.5 * v.mass * v.gravity, "{late}");
}
