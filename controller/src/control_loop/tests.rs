use super::*;
use crate::mpctc::MpctcSettings;
use hal::messages::ReportedState;
use hal::{FcMode, LinkStatus};
use model::config;
use model::trajectory::TrajectorySample;
use nalgebra::Vector3;
use std::path::Path;
use std::time::Duration;

/// A HAL that reports a fixed hover state (or nothing, or NaN) and records commands.
struct ScriptedHal {
    state: Option<ReportedState>,
    sent: Vec<Command>,
}

impl Hal for ScriptedHal {
    fn state(&mut self) -> Option<ReportedState> {
        self.state
    }
    fn send(&mut self, command: &Command) -> Result<(), HalError> {
        self.sent.push(*command);
        Ok(())
    }
    fn link(&self) -> LinkStatus {
        LinkStatus {
            connected: true,
            armed: true,
            mode: FcMode::Offboard,
            state_age: Some(Duration::ZERO),
            ..LinkStatus::default()
        }
    }
}

#[test]
fn the_mission_clock_waits_while_the_vehicle_clock_stands_still() {
    let (mut l, mut hal) = hover_setup();
    l.settings.follow_vehicle_clock = Some(0.005);
    let set_time = |hal: &mut ScriptedHal, t: f64| {
        if let Some(s) = &mut hal.state {
            s.time = t;
        }
    };
    // Both clocks run for 0.1 s, ...
    for k in 0..10 {
        set_time(&mut hal, k as f64 * 0.01);
        l.tick(&mut hal).unwrap();
        l.clock.time += 0.01;
    }
    let before = l.reference_time();
    // ... the vehicle's stands still for 0.2 s of ours (its states repeat), then resumes.
    l.clock.time += 0.2;
    set_time(&mut hal, 0.10);
    let t = l.tick(&mut hal).unwrap().t;
    assert!(
        (t - before).abs() < 1e-9,
        "the mission ran on: {before} → {t}"
    );
    assert!((l.vehicle_clock_waits_s - 0.2).abs() < 1e-9);
    // Jitter below the tolerance never moves it.
    l.clock.time += 0.013;
    set_time(&mut hal, 0.11);
    let t2 = l.tick(&mut hal).unwrap().t;
    assert!((t2 - t - 0.013).abs() < 1e-9);
}

#[test]
fn by_default_the_mission_clock_is_the_loop_clock() {
    let (mut l, mut hal) = hover_setup();
    l.tick(&mut hal).unwrap();
    l.clock.time += 0.5;
    assert!((l.tick(&mut hal).unwrap().t - 0.5).abs() < 1e-9);
    assert_eq!(l.vehicle_clock_waits_s, 0.0);
}

fn hover_setup() -> (ControlLoop<MockClock>, ScriptedHal) {
    let v = config::load_vehicle(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml"),
    )
    .unwrap();
    let hover = v.hover_thrusts().unwrap();
    let p = Vector3::new(0.0, 0.0, 1.0);
    let traj = Trajectory {
        samples: (0..=300)
            .map(|k| TrajectorySample {
                t: k as f64 * 0.01,
                state: State::at_rest(p, hover),
                input: Vector4::zeros(),
            })
            .collect(),
        dt: 0.01,
        ..Trajectory::default()
    };
    let neutral = Command::RatesThrust {
        rates: Vector3::zeros(),
        collective: 0.0,
    };
    let l = ControlLoop::new(
        LoopSettings::default(),
        MockClock::default(),
        Mpctc::new(&v, MpctcSettings::default()),
        traj,
        neutral,
    );
    let hal = ScriptedHal {
        state: Some(ReportedState {
            time: 0.0,
            p,
            q: nalgebra::Vector4::new(1.0, 0.0, 0.0, 0.0),
            v: Vector3::zeros(),
            w: Vector3::zeros(),
        }),
        sent: Vec::new(),
    };
    (l, hal)
}

#[test]
fn every_tick_sends_a_command_even_without_a_usable_state() {
    let (mut l, mut hal) = hover_setup();
    for _ in 0..5 {
        l.wait_and_tick(&mut hal).unwrap();
    }
    let good = *hal.sent.last().unwrap();
    hal.state = None;
    let t = l.wait_and_tick(&mut hal).unwrap();
    assert!(t.held);
    hal.state = hal.state.or(Some(ReportedState {
        time: 0.0,
        p: Vector3::new(f64::NAN, 0.0, 1.0),
        q: nalgebra::Vector4::new(1.0, 0.0, 0.0, 0.0),
        v: Vector3::zeros(),
        w: Vector3::zeros(),
    }));
    let t = l.wait_and_tick(&mut hal).unwrap();
    assert!(t.held);
    assert_eq!(hal.sent.len(), 7, "one command per tick");
    assert_eq!(hal.sent[5], good);
    assert_eq!(hal.sent[6], good);
    assert_eq!(l.stats.held_commands, 2);
}

#[test]
fn a_late_tick_uses_the_actual_time_and_counts_a_miss() {
    let (mut l, mut hal) = hover_setup();
    let a = l.wait_and_tick(&mut hal).unwrap();
    assert!((a.t - 0.01).abs() < 1e-12);
    // The process was descheduled for 35 ms.
    l.clock.time += 0.035;
    let b = l.wait_and_tick(&mut hal).unwrap();
    assert!((b.t - 0.045).abs() < 1e-12, "{}", b.t);
    assert_eq!(l.stats.deadline_misses, 1);
    // The schedule restarts from the late tick instead of bursting.
    let c = l.wait_and_tick(&mut hal).unwrap();
    assert!((c.t - 0.055).abs() < 1e-12, "{}", c.t);
    assert!(!b.held && !c.held);
}

#[test]
fn a_switch_takes_over_at_its_time_without_a_jump_in_the_command() {
    let (mut l, mut hal) = hover_setup();
    for _ in 0..50 {
        l.wait_and_tick(&mut hal).unwrap();
    }
    // The replacement is the same hover from 0.7 s on, taking over at t = 0.7.
    let mut next = l.trajectory.clone();
    next.samples.truncate(200);
    for (k, s) in next.samples.iter_mut().enumerate() {
        s.t = k as f64 * 0.01;
    }
    struct Once(Option<TrajectorySwitch>);
    impl TrajectorySource for Once {
        fn poll(&mut self) -> Option<TrajectorySwitch> {
            self.0.take()
        }
    }
    let mut source = Once(Some(TrajectorySwitch {
        trajectory: next,
        at: 0.7,
    }));
    let mut before = None;
    for _ in 0..30 {
        let tick = l.wait_and_tick_with(&mut hal, &mut source).unwrap();
        if l.switches == 0 {
            before = Some(tick.command);
            assert!(tick.t < 0.7 + 1e-9);
        } else {
            // Reference time restarts at the new trajectory's zero.
            assert!(tick.t < 0.25, "{}", tick.t);
        }
    }
    assert_eq!(l.switches, 1);
    assert_eq!(l.trajectory.samples.len(), 200);
    let (
        Some(Command::RatesThrust { collective: a, .. }),
        Command::RatesThrust { collective: b, .. },
    ) = (before, *hal.sent.last().unwrap())
    else {
        panic!("rate commands expected")
    };
    assert!((a - b).abs() < 0.05 * a, "collective {a} → {b}");
}

#[test]
fn a_source_is_told_when_its_switch_is_refused() {
    let (mut l, mut hal) = hover_setup();
    for _ in 0..50 {
        l.wait_and_tick(&mut hal).unwrap();
    }
    struct Late(Option<TrajectorySwitch>, u32);
    impl TrajectorySource for Late {
        fn poll(&mut self) -> Option<TrajectorySwitch> {
            self.0.take()
        }
        fn refused(&mut self) {
            self.1 += 1;
        }
    }
    let mut source = Late(
        Some(TrajectorySwitch {
            trajectory: l.trajectory.clone(),
            at: l.reference_time() - 0.3,
        }),
        0,
    );
    l.wait_and_tick_with(&mut hal, &mut source).unwrap();
    assert_eq!((source.1, l.switches, l.late_switches), (1, 0, 1));
}

#[test]
fn a_switch_offered_after_its_time_is_refused_and_the_plan_flown_on() {
    let (mut l, mut hal) = hover_setup();
    for _ in 0..50 {
        l.wait_and_tick(&mut hal).unwrap();
    }
    let now = l.reference_time();
    let before = l.trajectory.samples.len();
    let mut next = l.trajectory.clone();
    next.samples.truncate(200);
    // Due 0.2 s ago: refused. Due one period ago: still taken.
    l.offer(TrajectorySwitch {
        trajectory: next.clone(),
        at: now - 0.2,
    });
    l.wait_and_tick(&mut hal).unwrap();
    assert_eq!((l.switches, l.late_switches), (0, 1));
    assert_eq!(l.trajectory.samples.len(), before);
    let at = l.reference_time() - 0.01;
    l.offer(TrajectorySwitch {
        trajectory: next,
        at,
    });
    l.wait_and_tick(&mut hal).unwrap();
    assert_eq!((l.switches, l.late_switches), (1, 1));
    assert_eq!(l.trajectory.samples.len(), 200);
}

#[test]
fn compute_quantiles_come_from_the_histogram() {
    let mut s = LoopStats::default();
    for i in 0..100 {
        s.record_compute(i as f64 * 1e-5 + 5e-6);
    }
    assert!((s.compute_quantile(0.5) - 50e-5).abs() < 1e-12);
    assert!((s.compute_quantile(0.99) - 99e-5).abs() < 1e-12);
    assert!((s.compute_quantile(1.0) - 100e-5).abs() < 1e-12);
}
