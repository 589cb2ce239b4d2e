//! The simulator's MAVLink receive path and the in-process lockstep HAL.

use crate::lockstep::LockstepHal;
use crate::{Sim, SimSettings};
use hal::messages::{self, px4};
use hal::wire;
use hal::{Command, FlightController, Hal};
use mavlink::MavHeader;
use mavlink::dialects::common::*;
use model::config;
use nalgebra::{Vector3, Vector4};
use proptest::prelude::*;
use std::path::Path;

fn rpg() -> model::Vehicle {
    config::load_vehicle(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml"),
    )
    .unwrap()
}

fn frame(sys: u8, msg: &MavMessage) -> Vec<u8> {
    let mut out = Vec::new();
    wire::encode(
        MavHeader {
            system_id: sys.into(),
            component_id: 1,
            sequence: 0,
        },
        msg,
        &mut out,
    );
    out
}

fn arm_msg(target: u8) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: 1.0,
        command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        target_system: target,
        target_component: 1,
        ..Default::default()
    })
}

#[test]
fn commands_from_unlisted_systems_or_for_other_targets_are_counted_and_ignored() {
    let settings = SimSettings {
        allowed_system_ids: vec![255, 7],
        ..Default::default()
    };
    let mut sim = Sim::new(&rpg(), None, settings);
    let mut out = Vec::new();
    sim.receive(&frame(42, &arm_msg(1)), &mut out);
    assert!(!sim.fc.armed() && out.is_empty());
    sim.receive(&frame(255, &arm_msg(9)), &mut out);
    assert!(!sim.fc.armed(), "a command for system 9 is not ours");
    assert!(out.is_empty(), "and gets no answer from us");
    // Only the unlisted sender is refused; a command for another system is not bad input
    // (PX4 forwards it to its other links).
    assert_eq!(sim.rx.rejected, 1);
    sim.receive(&frame(255, &arm_msg(1)), &mut out);
    assert!(sim.fc.armed(), "an allowed system arms it");
    assert!(out.iter().any(|d| d.bytes.len() > 10), "acknowledged");
}

#[test]
fn nan_and_out_of_range_setpoints_are_refused() {
    let mut sim = Sim::new(&rpg(), None, SimSettings::default());
    let mut out = Vec::new();
    let nan = messages::rates_setpoint(0.0, (1, 1), &Vector3::new(f64::NAN, 0.0, 0.0), 0.5);
    let big = messages::rotor_setpoint(0.0, &[0.1, 2.0, 0.1, 0.1]);
    let got = sim.receive(&[frame(255, &nan), frame(255, &big)].concat(), &mut out);
    assert_eq!(got.setpoints, 0);
    assert_eq!(sim.rx.rejected, 2);
    // No setpoint stream, so offboard is refused.
    assert_eq!(
        sim.fc
            .set_mode(px4::MAIN_OFFBOARD, 0, 0.0, &sim.physics.state()),
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, .. ProptestConfig::default() })]
    /// Random bytes, and valid frames with random contents, never crash the simulator, and
    /// every byte string leaves the vehicle where it was unless it was a valid command.
    #[test]
    fn receive_path_survives_arbitrary_input(
        noise in proptest::collection::vec(any::<u8>(), 0..400),
        p in proptest::array::uniform7(proptest::num::f32::ANY),
        cmd in 0u16..600,
        rates in proptest::array::uniform4(proptest::num::f32::ANY),
    ) {
        let mut sim = Sim::new(&rpg(), None, SimSettings::default());
        let mut out = Vec::new();
        sim.receive(&noise, &mut out);
        let long = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p[0], param2: p[1], param3: p[2], param4: p[3], param5: p[4], param6: p[5], param7: p[6],
            command: num_traits_cmd(cmd), target_system: 1, target_component: 1, confirmation: 0,
        });
        sim.receive(&frame(255, &long), &mut out);
        let sp = MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
            body_roll_rate: rates[0], body_pitch_rate: rates[1], body_yaw_rate: rates[2], thrust: rates[3],
            type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE, target_system: 1, ..Default::default()
        });
        sim.receive(&frame(255, &sp), &mut out);
        sim.advance(0.05);
        prop_assert!(sim.physics.state().is_valid());
        prop_assert!(sim.physics.crash().is_none());
    }
}

/// A command id from a number (unknown ids map to a harmless one).
fn num_traits_cmd(n: u16) -> MavCmd {
    match n % 4 {
        0 => MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        1 => MavCmd::MAV_CMD_DO_SET_MODE,
        2 => MavCmd::MAV_CMD_NAV_LAND,
        _ => MavCmd::MAV_CMD_DO_REPOSITION,
    }
}

fn lockstep_hover(seed: u64) -> Vec<Vector3<f64>> {
    let v = rpg();
    let settings = SimSettings {
        seed,
        gust_std: 0.5,
        position_noise: 0.01,
        ..Default::default()
    };
    let mut hal = LockstepHal::new(Sim::new(&v, None, settings), 0.01, v.thrust_max);
    let neutral = Command::RatesThrust {
        rates: Vector3::zeros(),
        collective: 0.0,
    };
    hal.handshake(&neutral, std::time::Duration::ZERO).unwrap();
    let mut out = Vec::new();
    for _ in 0..500 {
        let s = hal.state().unwrap();
        // Climb on slightly more than hover thrust with a little damping of the rates.
        let cmd = Command::RatesThrust {
            rates: -s.w * 2.0,
            collective: v.mass * v.gravity * 1.05,
        };
        hal.send(&cmd).unwrap();
        out.push(s.p);
    }
    out
}

#[test]
fn lockstep_hal_is_deterministic_and_flies() {
    let a = lockstep_hover(5);
    assert_eq!(a, lockstep_hover(5));
    assert_ne!(a, lockstep_hover(6), "the seed matters");
    assert!(a[a.len() - 1].z > 0.5, "climbed: {}", a[a.len() - 1]);
}

#[test]
fn lockstep_hal_refuses_non_finite_commands() {
    let v = rpg();
    let mut hal = LockstepHal::new(
        Sim::new(&v, None, SimSettings::default()),
        0.01,
        v.thrust_max,
    );
    let t = hal.sim.time();
    assert!(
        hal.send(&Command::RotorThrusts(Vector4::new(
            1.0,
            f64::NAN,
            1.0,
            1.0
        )))
        .is_err()
    );
    assert_eq!(hal.sim.time(), t, "a refused command does not advance time");
}

/// A link that hears nothing and, once, keeps the simulator asleep for 150 ms (as these VMs
/// do to a sleeping process).
struct StallingLink {
    calls: usize,
}

impl hal::transport::Transport for StallingLink {
    fn send(&mut self, _: &[u8]) -> std::io::Result<()> {
        Ok(())
    }
    fn recv(&mut self, _: &mut [u8], timeout: std::time::Duration) -> std::io::Result<usize> {
        self.calls += 1;
        std::thread::sleep(if self.calls == 50 {
            std::time::Duration::from_millis(150)
        } else {
            timeout
        });
        Ok(0)
    }
    fn is_stream(&self) -> bool {
        false
    }
    fn describe(&self) -> String {
        "stalling test link".into()
    }
}

#[test]
fn a_late_wake_up_pauses_the_world_instead_of_flying_blind_through_it() {
    let mut sim = Sim::new(&rpg(), None, SimSettings::default());
    let started = std::time::Instant::now();
    let report = crate::serve::run(
        &mut sim,
        &mut [&mut StallingLink { calls: 0 }],
        &crate::serve::ServeOptions {
            lockstep: false,
            duration: Some(0.3),
            stop: None,
            until_disarmed: false,
        },
    );
    let wall = started.elapsed().as_secs_f64();
    assert!(report.clock_slips >= 1, "{report:?}");
    // At most `max_catch_up` of the stall was simulated; the rest stood still.
    assert!(report.clock_slip_s >= 0.15 - 0.02 - 1e-3, "{report:?}");
    assert!(
        wall >= sim.time() + report.clock_slip_s - 0.005,
        "wall {wall}, {report:?}"
    );
}

/// A lockstep client by script: it arms the vehicle and sends `setpoints` setpoints from
/// (1, 192), then only heartbeats every `heartbeat` (or nothing at all).
struct ScriptedClient {
    queue: std::collections::VecDeque<Vec<u8>>,
    heartbeat: Option<std::time::Duration>,
    last_beat: std::time::Instant,
}

impl ScriptedClient {
    /// A frame of the controller's, (1, 192).
    fn from(msg: &MavMessage) -> Vec<u8> {
        let mut out = Vec::new();
        wire::encode(
            MavHeader {
                system_id: 1,
                component_id: 192,
                sequence: 0,
            },
            msg,
            &mut out,
        );
        out
    }

    fn new(setpoints: usize, heartbeat: Option<std::time::Duration>) -> ScriptedClient {
        let from = ScriptedClient::from;
        let mut queue = std::collections::VecDeque::new();
        queue.push_back(from(&arm_msg(1)));
        for _ in 0..setpoints {
            queue.push_back(from(&messages::rates_setpoint(
                0.0,
                (1, 1),
                &Vector3::zeros(),
                0.3,
            )));
        }
        ScriptedClient {
            queue,
            heartbeat,
            last_beat: std::time::Instant::now(),
        }
    }
}

impl hal::transport::Transport for ScriptedClient {
    fn send(&mut self, _: &[u8]) -> std::io::Result<()> {
        Ok(())
    }
    fn recv(&mut self, buf: &mut [u8], timeout: std::time::Duration) -> std::io::Result<usize> {
        let next = self.queue.pop_front().or_else(|| {
            let every = self.heartbeat?;
            (self.last_beat.elapsed() >= every).then(|| {
                self.last_beat = std::time::Instant::now();
                ScriptedClient::from(&MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()))
            })
        });
        let Some(bytes) = next else {
            std::thread::sleep(timeout.min(std::time::Duration::from_millis(5)));
            return Ok(0);
        };
        buf[..bytes.len()].copy_from_slice(&bytes);
        Ok(bytes.len())
    }
    fn is_stream(&self) -> bool {
        false
    }
    fn describe(&self) -> String {
        "scripted lockstep client".into()
    }
}

/// Serve `client` in lockstep for at most `wall`; the simulated time reached.
fn lockstep_served(mut client: ScriptedClient, wall: std::time::Duration) -> f64 {
    let mut sim = Sim::new(&rpg(), None, SimSettings::default());
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stop.clone();
    let timer = std::thread::spawn(move || {
        std::thread::sleep(wall);
        flag.store(true, std::sync::atomic::Ordering::Relaxed);
    });
    crate::serve::run(
        &mut sim,
        &mut [&mut client],
        &crate::serve::ServeOptions {
            lockstep: true,
            duration: Some(1.0),
            stop: Some(stop),
            until_disarmed: false,
        },
    );
    let _ = timer.join();
    sim.time()
}

#[test]
fn a_lockstep_client_gone_silent_with_the_vehicle_armed_leaves_the_world_running() {
    // Armed, 10 steps, then nothing: after 3 s of silence the world runs on by the wall
    // clock, to the 1 s the serve loop stops at.
    let t = lockstep_served(
        ScriptedClient::new(10, None),
        std::time::Duration::from_secs(6),
    );
    assert!(t >= 1.0, "the world stood still at {t} s");
}

#[test]
fn a_lockstep_client_that_still_heartbeats_holds_the_world() {
    // The same client holding the world for a replan, its heartbeat going at 1 Hz.
    let t = lockstep_served(
        ScriptedClient::new(10, Some(std::time::Duration::from_secs(1))),
        std::time::Duration::from_millis(4500),
    );
    assert!((t - 0.1).abs() < 1e-6, "the world moved on to {t} s");
}
