//! Every transition of the runner, flown on the simulator in-process (`LockstepHal`) with the
//! mock clock: a short mission (take-off to 1.5 m, a 2 m race, hovers) whose flights are a
//! pure function of their inputs.

use super::*;
use crate::control_loop::{
    CommandKind, FixedTrajectory, LoopSettings, Measured, MockClock, TrajectorySwitch,
};
use crate::mission::{MissionSettings, mission, transfer};
use crate::mpctc::{Mpctc, MpctcSettings};
use crate::test_support::rpg;
use hal::messages::px4;
use hal::{Command, FcMode, Hal};
use model::trajectory::Trajectory;
use nalgebra::Vector3;
use sim::lockstep::LockstepHal;
use sim::{Sim, SimSettings};

const NEUTRAL: Command = Command::RatesThrust {
    rates: Vector3::new(0.0, 0.0, 0.0),
    collective: 0.0,
};

/// A 2 m flight along x at 1.5 m, from rest to rest (the "race").
fn race() -> Trajectory {
    let v = rpg();
    let from = Vector3::new(0.0, 0.0, 1.5);
    let samples = transfer(&v, (from, 0.0), (from + Vector3::x() * 2.0, 0.0), 2.0, 0.01)
        .expect("the race is flyable");
    Trajectory::from_samples(samples, 0.01)
}

/// The simulator armed in offboard mode, and a runner for the mission from where it stands.
fn setup(command: CommandKind) -> (LockstepHal, MissionRunner<MockClock>) {
    let v = rpg();
    let mut hal = LockstepHal::new(
        Sim::new(&v, None, SimSettings::default()),
        0.01,
        v.thrust_max,
    );
    hal.handshake(&NEUTRAL, Duration::ZERO).expect("arms");
    let ground = hal.state().expect("a state").p;
    let settings = MissionSettings {
        hover_after: 0.5,
        ..MissionSettings::default()
    };
    let m = mission(&v, ground, 0.0, &race(), &settings).expect("a mission");
    let control = ControlLoop::new(
        LoopSettings {
            command,
            ..LoopSettings::default()
        },
        MockClock::default(),
        Mpctc::new(&v, MpctcSettings::default()),
        m.trajectory.clone(),
        NEUTRAL,
    );
    (
        hal,
        MissionRunner::new(control, m, RunnerSettings::lockstep()),
    )
}

/// Records the reports; answers with `command` from tick `command_at` on; stops at `stop_at`.
#[derive(Default)]
struct Recorder {
    phases: Vec<Phase>,
    ticks: u64,
    command_at: Option<(u64, GroundCommand)>,
    stop_at: Option<u64>,
    take_over_at: Option<u64>,
    max_error: f64,
    estimate: Option<crate::vision::EstimateStatus>,
}

impl Supervisor<LockstepHal> for Recorder {
    fn command(&mut self) -> Option<GroundCommand> {
        self.command_at
            .filter(|(at, _)| self.ticks >= *at)
            .map(|(_, c)| c)
    }
    fn status(&mut self, _hal: &mut LockstepHal, report: &StatusReport) {
        self.estimate = report.estimate.or(self.estimate);
        if self.phases.last() != Some(&report.phase) {
            self.phases.push(report.phase);
        }
    }
    fn after_tick(&mut self, hal: &mut LockstepHal, tick: &Tick, reference: &Trajectory) -> Flow {
        self.ticks += 1;
        if let Some(r) = reference.interpolate(tick.t) {
            let p = hal.sim.physics.state().p;
            self.max_error = self.max_error.max((p - r.state.p).norm());
        }
        if self.take_over_at == Some(self.ticks) {
            // The pilot's switch to position mode on the remote.
            let (now, s) = (hal.sim.time(), hal.sim.physics.state());
            hal.sim.fc.set_mode(px4::MAIN_POSCTL, 0, now, &s);
        }
        if self.stop_at == Some(self.ticks) {
            Flow::Stop
        } else {
            Flow::Continue
        }
    }
}

#[test]
fn a_mission_takes_off_races_and_lands_on_body_rates() {
    let (mut hal, mut runner) = setup(CommandKind::Rates);
    let mut rec = Recorder::default();
    let outcome = runner
        .fly(&mut hal, &mut Measured, &mut FixedTrajectory, &mut rec)
        .expect("flies");
    assert_eq!(outcome.ending, Ending::Finished);
    assert!(outcome.landed, "disarmed after the landing");
    assert_eq!(rec.phases, [Phase::Takeoff, Phase::Race, Phase::Landing]);
    let flown = runner.mission.trajectory.duration();
    assert!((outcome.ticks_in_flight as f64 * 0.01 - flown).abs() < 0.02);
    assert!(outcome.flight_time_s > flown, "the landing took time too");
    assert!(rec.max_error < 0.3, "tracked within {} m", rec.max_error);
    let summary = FlightSummary::of(&runner, &outcome);
    assert!(summary.landed && !summary.landed_on_command && summary.taken_over.is_none());
    assert_eq!(summary.held_commands, 0);
}

#[test]
fn a_land_command_ends_the_race_and_hands_over_to_the_landing() {
    let (mut hal, mut runner) = setup(CommandKind::Rates);
    let mut rec = Recorder {
        command_at: Some((400, GroundCommand::Land)),
        ..Recorder::default()
    };
    let outcome = runner
        .fly(&mut hal, &mut Measured, &mut FixedTrajectory, &mut rec)
        .expect("flies");
    assert_eq!(outcome.ending, Ending::LandCommand);
    assert_eq!(outcome.ticks_in_flight, 400, "polled at the status rate");
    assert!(outcome.landed);
    assert!(FlightSummary::of(&runner, &outcome).landed_on_command);
}

#[test]
fn a_take_over_stops_every_setpoint_and_mode_change() {
    let (mut hal, mut runner) = setup(CommandKind::Rates);
    let mut rec = Recorder {
        take_over_at: Some(300),
        ..Recorder::default()
    };
    let outcome = runner
        .fly(&mut hal, &mut Measured, &mut FixedTrajectory, &mut rec)
        .expect("a take-over is an ending, not an error");
    assert_eq!(outcome.ending, Ending::TakenOver(FcMode::Position));
    assert_eq!(outcome.ticks_in_flight, 300);
    let frames = hal.link().tx_frames;
    assert_eq!(hal.link().mode, FcMode::Position);
    assert!(matches!(hal.send(&NEUTRAL), Err(HalError::TakenOver(_))));
    assert_eq!(hal.link().tx_frames, frames, "nothing more went out");
    assert!(!outcome.landed, "still in the air, the pilot's");
    assert_eq!(
        FlightSummary::of(&runner, &outcome).taken_over.as_deref(),
        Some("Position")
    );
}

#[test]
fn a_stopped_flight_does_not_land() {
    let (mut hal, mut runner) = setup(CommandKind::RotorThrusts);
    let mut rec = Recorder {
        stop_at: Some(50),
        ..Recorder::default()
    };
    let outcome = runner
        .fly(&mut hal, &mut Measured, &mut FixedTrajectory, &mut rec)
        .expect("flies");
    assert_eq!(outcome.ending, Ending::Stopped);
    assert_eq!(outcome.ticks_in_flight, 50);
    assert_eq!(hal.link().mode, FcMode::Offboard, "no landing asked for");
}

/// Offers a replan at `offer_tick` (asked for at `ask_tick`), switching at loop time `at`.
struct ScriptedReplans {
    polls: u64,
    ask_tick: u64,
    offer_tick: u64,
    at: f64,
    trajectory: Option<Trajectory>,
    awaiting: bool,
    current: u64,
    gone_after: Option<u64>,
}

impl TrajectorySource for ScriptedReplans {
    fn poll(&mut self) -> Option<TrajectorySwitch> {
        self.polls += 1;
        if self.polls == self.ask_tick {
            self.awaiting = true;
        }
        if self.polls < self.offer_tick {
            return None;
        }
        let trajectory = self.trajectory.take()?;
        self.awaiting = false;
        self.current = 2;
        Some(TrajectorySwitch {
            trajectory,
            at: self.at,
        })
    }
    fn current_plan(&self) -> u64 {
        self.current
    }
    fn awaiting(&self) -> bool {
        self.awaiting
    }
    fn give_up(&mut self) {
        self.awaiting = false;
    }
    fn gone(&mut self) -> Option<Duration> {
        self.gone_after
            .filter(|after| self.polls >= *after)
            .map(|_| Duration::from_secs(5))
    }
}

fn replan_of(runner: &MissionRunner<MockClock>, at: f64) -> Trajectory {
    // The rest of the mission from `at`, on its own clock: what a replanner would send.
    let m = &runner.mission.trajectory;
    let samples = m
        .samples
        .iter()
        .filter(|s| s.t >= at - 1e-9)
        .map(|s| model::trajectory::TrajectorySample { t: s.t - at, ..*s })
        .collect();
    Trajectory::from_samples(samples, m.dt)
}

#[test]
fn a_lockstep_hold_waits_for_the_replan_and_switches_at_its_time() {
    let (mut hal, mut runner) = setup(CommandKind::Rates);
    let at = runner.mission.race_start + 0.5;
    let mut plans = ScriptedReplans {
        polls: 0,
        ask_tick: 360,
        // Polled again in the hold (every 2 ms): the world stands still meanwhile.
        offer_tick: 380,
        at,
        trajectory: Some(replan_of(&runner, at)),
        awaiting: false,
        current: 1,
        gone_after: None,
    };
    let mut rec = Recorder::default();
    let outcome = runner
        .fly(&mut hal, &mut Measured, &mut plans, &mut rec)
        .expect("flies");
    assert_eq!(outcome.ending, Ending::Finished);
    assert_eq!(runner.control.switches, 1);
    assert_eq!(runner.control.late_switches, 0, "held, so not late");
    assert_eq!(runner.flown(), FlownPlan { id: 2, start: 0.0 });
    // The hold polled while the world stood still: fewer ticks than polls.
    assert!(plans.polls > outcome.ticks_in_flight);
    assert!(
        rec.max_error < 0.3,
        "no jump at the switch: {} m",
        rec.max_error
    );
}

#[test]
fn a_silent_replanner_ends_the_hold_and_the_plan_flies_on() {
    let (mut hal, mut runner) = setup(CommandKind::Rates);
    let mut plans = ScriptedReplans {
        polls: 0,
        ask_tick: 360,
        offer_tick: u64::MAX,
        at: 0.0,
        trajectory: None,
        awaiting: false,
        current: 1,
        gone_after: Some(365),
    };
    let outcome = runner
        .fly(
            &mut hal,
            &mut Measured,
            &mut plans,
            &mut Recorder::default(),
        )
        .expect("flies");
    assert_eq!(outcome.ending, Ending::Finished);
    assert_eq!(runner.control.switches, 0);
    assert!(!plans.awaiting);
}

#[test]
fn two_flights_from_the_same_start_are_identical() {
    let fly = || {
        let (mut hal, mut runner) = setup(CommandKind::Rates);
        let outcome = runner
            .fly(
                &mut hal,
                &mut Measured,
                &mut FixedTrajectory,
                &mut Unsupervised,
            )
            .expect("flies");
        (outcome.flight_time_s, hal.sim.physics.state().to_vector())
    };
    assert_eq!(fly(), fly());
}

#[test]
fn the_race_start_waits_for_the_ground_station() {
    let (mut hal, _) = setup(CommandKind::Rates);
    let mut start = Recorder {
        command_at: Some((0, GroundCommand::Start)),
        ..Recorder::default()
    };
    let r = wait_for_start(
        &mut hal,
        &NEUTRAL,
        &mut start,
        true,
        1,
        Duration::from_secs(5),
    );
    assert_eq!(r.expect("waits"), Start::Race);
    assert_eq!(start.phases, [Phase::Armed]);
    assert!(hal.link().armed);

    let mut disarm = Recorder {
        command_at: Some((0, GroundCommand::Disarm)),
        ..Recorder::default()
    };
    let r = wait_for_start(
        &mut hal,
        &NEUTRAL,
        &mut disarm,
        true,
        1,
        Duration::from_secs(5),
    );
    assert_eq!(r.expect("waits"), Start::Disarmed("disarm command".into()));
    assert!(!hal.link().armed, "disarmed on the ground");
}

/// A camera that sees nothing: the estimate flies on its accelerometer alone.
struct Blind;

impl crate::vision::DetectionFeed<LockstepHal> for Blind {
    fn frames(
        &mut self,
        _hal: &mut LockstepHal,
        _take: &mut dyn FnMut(&ipc::detections::GateDetections),
    ) {
    }
}

#[test]
fn a_lost_estimate_ends_the_race_and_the_flight_controller_lands() {
    use crate::vision::{HealthSettings, LostReason, VioSettings, VisionSource};
    let (mut hal, mut runner) = setup(CommandKind::Rates);
    let gravity = hal.sim.physics.gravity();
    hal.sim.set_imu(sim::imu::Imu::new(
        sim::imu::ImuSettings::default(),
        gravity,
        3,
    ));
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    let track = model::config::load_track(&dir.join("tracks/split_s.toml")).expect("a track");
    let camera = model::config::load_camera(&dir.join("cameras/rpg.toml")).expect("a camera");
    let mut source = VisionSource::new(
        Blind,
        camera,
        &track,
        VioSettings::default(),
        HealthSettings::default(),
        gravity,
    );
    let mut rec = Recorder::default();
    let outcome = runner
        .fly(&mut hal, &mut source, &mut FixedTrajectory, &mut rec)
        .expect("flies");
    assert_eq!(outcome.ending, Ending::EstimateLost(LostReason::Uncertain));
    let planned = (runner.mission.trajectory.duration() / 0.01) as u64;
    assert!(outcome.ticks_in_flight < planned, "ended early");
    assert!(outcome.landed, "the flight controller landed");
    assert!(hal.sim.physics.crash().is_none());
    assert_eq!(rec.phases.last(), Some(&Phase::Landing));
    // The last status before the landing said so.
    let said = rec.estimate.expect("the status carried the estimate");
    assert_eq!(
        said.health,
        crate::vision::EstimateHealth::Lost(LostReason::Uncertain)
    );
    assert!(said.position_sigma_m > HealthSettings::default().lost_sigma_m);
    assert_eq!(said.fixes_taken, 0);
    let summary = FlightSummary::of(&runner, &outcome);
    assert_eq!(summary.estimate_lost.as_deref(), Some("too uncertain"));
}
