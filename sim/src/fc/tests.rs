//! The simulated flight controller's loops and failsafes, flown on the physics.

use super::*;
use crate::physics::Physics;
use crate::settings::SimSettings;
use model::config;
use std::path::Path;

fn controller(v: &Vehicle, tau: f64, offboard_timeout: f64, hold: f64) -> FlightController {
    FlightController::new(
        v,
        tau,
        Params::px4_defaults(offboard_timeout, 10.0, 1),
        hold,
        Vector3::zeros(),
    )
}

fn rpg() -> Vehicle {
    config::load_vehicle(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml"),
    )
    .unwrap()
}

fn fly(
    fc: &mut FlightController,
    p: &mut Physics,
    seconds: f64,
    mut each: impl FnMut(&mut FlightController, f64),
) {
    for _ in 0..(seconds / p.dt()).round() as usize {
        each(fc, p.time());
        let cmd = fc.update(p.time(), &p.state(), p.on_ground());
        p.command_motors(&cmd);
        p.step();
    }
}

#[test]
fn offboard_needs_a_setpoint_stream() {
    let v = rpg();
    let mut fc = controller(&v, 0.02, 0.5, 3.0);
    let s = State::at_rest(Vector3::zeros(), Vector4::zeros());
    assert_eq!(
        fc.set_mode(px4::MAIN_OFFBOARD, 0, 0.0, &s),
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED
    );
    fc.on_setpoint(
        Setpoint::Rates {
            rates: Vector3::zeros(),
            thrust: 0.0,
        },
        0.0,
    );
    assert_eq!(
        fc.set_mode(px4::MAIN_OFFBOARD, 0, 0.1, &s),
        MavResult::MAV_RESULT_ACCEPTED
    );
}

#[test]
fn rate_mode_hover_thrust_keeps_level_flight() {
    let v = rpg();
    let settings = SimSettings::default();
    let mut p = Physics::new(&v, None, Vector3::zeros(), &settings);
    let mut fc = controller(&v, settings.motor_time_constant, 0.5, 3.0);
    let hover = v.mass * v.gravity / (4.0 * v.thrust_max * 4.0) * 4.0;
    fc.on_setpoint(
        Setpoint::Rates {
            rates: Vector3::zeros(),
            thrust: hover * 1.1,
        },
        0.0,
    );
    assert_eq!(
        fc.set_mode(px4::MAIN_OFFBOARD, 0, 0.0, &p.state()),
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert_eq!(
        fc.command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            0.0,
            &p.state(),
            true,
            false
        ),
        MavResult::MAV_RESULT_ACCEPTED
    );
    fly(&mut fc, &mut p, 1.0, |fc, t| {
        fc.on_setpoint(
            Setpoint::Rates {
                rates: Vector3::zeros(),
                thrust: hover * 1.1,
            },
            t,
        )
    });
    let s = p.state();
    assert!(s.p.z > 0.2, "climbs with 10% extra thrust: {}", s.p);
    assert!(
        s.w.norm() < 1e-6 && s.p.x.abs() < 1e-6,
        "stays level: {}",
        s.w
    );
}

#[test]
fn lost_setpoints_hold_then_land_then_disarm() {
    let v = rpg();
    let settings = SimSettings::default();
    let mut p = Physics::new(&v, None, Vector3::zeros(), &settings);
    let mut s = State::at_rest(
        Vector3::new(0.0, 0.0, 2.0),
        Vector4::repeat(v.mass * v.gravity / 4.0),
    );
    s.v = Vector3::new(1.0, 0.0, 0.0);
    p.set_state(&s, false);
    let mut fc = controller(&v, settings.motor_time_constant, 0.5, 2.0);
    let hover = v.mass * v.gravity / (4.0 * v.thrust_max);
    fc.on_setpoint(
        Setpoint::Rates {
            rates: Vector3::zeros(),
            thrust: hover,
        },
        0.0,
    );
    fc.set_mode(px4::MAIN_OFFBOARD, 0, 0.0, &p.state());
    fc.command(
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        0.0,
        &p.state(),
        false,
        false,
    );
    fly(&mut fc, &mut p, 0.7, |_, _| {});
    assert_eq!(fc.mode(), Mode::Hold);
    fly(&mut fc, &mut p, 1.5, |_, _| {});
    assert_eq!(fc.mode(), Mode::Hold, "holds for hold_before_land");
    let held = p.state().p;
    assert!((held.z - 2.0).abs() < 0.3, "holds altitude: {held}");
    fly(&mut fc, &mut p, 8.0, |_, _| {});
    assert!(
        p.on_ground() && p.crash().is_none(),
        "lands softly: {:?}",
        p.crash()
    );
    assert!(!fc.armed(), "disarms after landing");
    let events = fc.take_events().join("; ");
    assert!(
        events.contains("lost") && events.contains("landing") && events.contains("disarmed"),
        "{events}"
    );
}

#[test]
fn disarming_in_the_air_needs_force() {
    let v = rpg();
    let mut fc = controller(&v, 0.02, 0.5, 3.0);
    let s = State::at_rest(Vector3::new(0.0, 0.0, 3.0), Vector4::zeros());
    fc.command(
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        0.0,
        &s,
        false,
        false,
    );
    assert_eq!(
        fc.command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [0.0; 7],
            0.0,
            &s,
            false,
            false
        ),
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED
    );
    assert_eq!(
        fc.command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [0.0, 21196.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            0.0,
            &s,
            false,
            false
        ),
        MavResult::MAV_RESULT_ACCEPTED
    );
}
