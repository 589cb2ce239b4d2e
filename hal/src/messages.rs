//! The messages the stack exchanges with a flight controller, built and read in one place so
//! the HAL and the simulated flight controller cannot disagree on fields, units or frames.
//!
//! - State (FC → us): ODOMETRY in MAV_FRAME_LOCAL_NED with the quaternion FRD→NED, velocity in
//!   NED and body rates in FRD; HIGHRES_IMU (specific force and gyro in FRD).
//! - Rate + thrust setpoint (us → FC): SET_ATTITUDE_TARGET with ATTITUDE_IGNORE, body rates
//!   in FRD and the normalised collective thrust `f_T / (4 f_max)` in [0, 1].
//! - Per-rotor setpoint (us → FC): HIL_ACTUATOR_CONTROLS (as PX4 sends to its simulators) or
//!   SET_ACTUATOR_CONTROL_TARGET (group 0), `controls[i] = f_i / f_max` in [0, 1], in the
//!   rotor order of the vehicle file.

use crate::frames::{flip, flip_quaternion, to_f32, vec3};
use mavlink::dialects::common::*;
use nalgebra::{Vector3, Vector4};

/// PX4's custom mode encoding: main mode in bits 16–23, sub mode in bits 24–31.
pub mod px4 {
    pub const MAIN_MANUAL: u8 = 1;
    pub const MAIN_POSCTL: u8 = 3;
    pub const MAIN_AUTO: u8 = 4;
    pub const MAIN_OFFBOARD: u8 = 6;
    pub const SUB_AUTO_LOITER: u8 = 3;
    pub const SUB_AUTO_LAND: u8 = 6;

    pub fn custom_mode(main: u8, sub: u8) -> u32 {
        u32::from(main) << 16 | u32::from(sub) << 24
    }

    pub fn decode(custom: u32) -> (u8, u8) {
        (((custom >> 16) & 0xFF) as u8, ((custom >> 24) & 0xFF) as u8)
    }
}

/// A vehicle state as the flight controller reports it (world z-up, body FLU).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReportedState {
    /// Flight-controller clock [s].
    pub time: f64,
    pub p: Vector3<f64>,
    pub q: Vector4<f64>,
    pub v: Vector3<f64>,
    pub w: Vector3<f64>,
}

pub fn odometry(s: &ReportedState) -> MavMessage {
    let q = flip_quaternion(&s.q);
    let p = flip(&s.p);
    let v = flip(&s.v);
    let w = flip(&s.w);
    let mut cov = [f32::NAN; 21];
    cov[0] = f32::NAN; // unknown covariance, as the message defines it
    MavMessage::ODOMETRY(ODOMETRY_DATA {
        time_usec: (s.time * 1e6).round() as u64,
        x: p.x as f32,
        y: p.y as f32,
        z: p.z as f32,
        q: to_f32(&q),
        vx: v.x as f32,
        vy: v.y as f32,
        vz: v.z as f32,
        rollspeed: w.x as f32,
        pitchspeed: w.y as f32,
        yawspeed: w.z as f32,
        pose_covariance: cov,
        velocity_covariance: cov,
        frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
        child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
        reset_counter: 0,
        estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_NAIVE,
        quality: 100,
    })
}

/// Read an ODOMETRY; `None` for non-finite values, another frame, or a degenerate quaternion.
pub fn parse_odometry(o: &ODOMETRY_DATA) -> Option<ReportedState> {
    if o.frame_id != MavFrame::MAV_FRAME_LOCAL_NED {
        return None;
    }
    let q = Vector4::new(
        f64::from(o.q[0]),
        f64::from(o.q[1]),
        f64::from(o.q[2]),
        f64::from(o.q[3]),
    );
    let p = vec3([o.x, o.y, o.z]);
    let v = vec3([o.vx, o.vy, o.vz]);
    let w = vec3([o.rollspeed, o.pitchspeed, o.yawspeed]);
    // Checked in place: this runs for every state message, inside the control loop.
    let finite = [p.as_slice(), q.as_slice(), v.as_slice(), w.as_slice()]
        .iter()
        .all(|part| part.iter().all(|x| x.is_finite()));
    if !finite || (q.norm() - 1.0).abs() > 1e-3 {
        return None;
    }
    Some(ReportedState {
        time: o.time_usec as f64 * 1e-6,
        p: flip(&p),
        q: flip_quaternion(&q.normalize()),
        v: flip(&v),
        w: flip(&w),
    })
}

pub fn highres_imu(
    time: f64,
    specific_force_body: &Vector3<f64>,
    gyro_body: &Vector3<f64>,
) -> MavMessage {
    let a = flip(specific_force_body);
    let g = flip(gyro_body);
    MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
        time_usec: (time * 1e6).round() as u64,
        xacc: a.x as f32,
        yacc: a.y as f32,
        zacc: a.z as f32,
        xgyro: g.x as f32,
        ygyro: g.y as f32,
        zgyro: g.z as f32,
        fields_updated: HighresImuUpdatedFlags::from_bits_truncate(0b111111),
        ..Default::default()
    })
}

/// Body rates (FLU) and normalised collective thrust as SET_ATTITUDE_TARGET.
pub fn rates_setpoint(
    time: f64,
    target: (u8, u8),
    rates_flu: &Vector3<f64>,
    thrust_norm: f64,
) -> MavMessage {
    let r = flip(rates_flu);
    MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
        time_boot_ms: (time * 1e3) as u32,
        q: [1.0, 0.0, 0.0, 0.0],
        body_roll_rate: r.x as f32,
        body_pitch_rate: r.y as f32,
        body_yaw_rate: r.z as f32,
        thrust: thrust_norm as f32,
        target_system: target.0,
        target_component: target.1,
        type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
        thrust_body: [0.0; 3],
    })
}

/// Per-rotor thrust fractions as HIL_ACTUATOR_CONTROLS.
pub fn rotor_setpoint(time: f64, fractions: &[f64; 4]) -> MavMessage {
    let mut controls = [0.0f32; 16];
    for (c, f) in controls.iter_mut().zip(fractions) {
        *c = *f as f32;
    }
    MavMessage::HIL_ACTUATOR_CONTROLS(HIL_ACTUATOR_CONTROLS_DATA {
        time_usec: (time * 1e6) as u64,
        controls,
        mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
            | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        flags: HilActuatorControlsFlags::empty(),
    })
}

/// A setpoint as the flight controller understands it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Setpoint {
    /// Body rates (FLU, rad/s) and normalised collective thrust in [0, 1].
    Rates { rates: Vector3<f64>, thrust: f64 },
    /// Rotor thrust fractions in [0, 1].
    Rotors([f64; 4]),
}

impl Setpoint {
    /// The setpoint a physical command becomes on the wire (thrusts normalised by `f_max`,
    /// the collective by `4 f_max`, both clamped to [0, 1]).
    pub fn from_command(command: &crate::Command, thrust_max: f64) -> Setpoint {
        match command {
            crate::Command::RotorThrusts(f) => {
                Setpoint::Rotors(std::array::from_fn(|i| (f[i] / thrust_max).clamp(0.0, 1.0)))
            }
            crate::Command::RatesThrust { rates, collective } => Setpoint::Rates {
                rates: *rates,
                thrust: (collective / (4.0 * thrust_max)).clamp(0.0, 1.0),
            },
        }
    }

    /// The message carrying this setpoint.
    pub fn to_message(&self, time: f64, target: (u8, u8)) -> MavMessage {
        match self {
            Setpoint::Rotors(f) => rotor_setpoint(time, f),
            Setpoint::Rates { rates, thrust } => rates_setpoint(time, target, rates, *thrust),
        }
    }
}

/// Why a setpoint message was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SetpointError {
    NonFinite,
    OutOfRange,
    /// An attitude target (not rates) or another unsupported use of the message.
    Unsupported,
}

/// Interpret an incoming setpoint message; `Ok(None)` for messages that are not setpoints.
pub fn parse_setpoint(msg: &MavMessage) -> Result<Option<Setpoint>, SetpointError> {
    let in_unit = |x: f64| (0.0..=1.0).contains(&x);
    match msg {
        MavMessage::SET_ATTITUDE_TARGET(s) => {
            if !s
                .type_mask
                .contains(AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE)
                || s.type_mask
                    .contains(AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET)
            {
                return Err(SetpointError::Unsupported);
            }
            let rates = flip(&vec3([
                s.body_roll_rate,
                s.body_pitch_rate,
                s.body_yaw_rate,
            ]));
            let thrust = f64::from(s.thrust);
            if !thrust.is_finite() || rates.iter().any(|x| !x.is_finite()) {
                return Err(SetpointError::NonFinite);
            }
            if !in_unit(thrust) || rates.amax() > 100.0 {
                return Err(SetpointError::OutOfRange);
            }
            Ok(Some(Setpoint::Rates { rates, thrust }))
        }
        MavMessage::HIL_ACTUATOR_CONTROLS(h) => rotors(&h.controls[..4]),
        MavMessage::SET_ACTUATOR_CONTROL_TARGET(a) if a.group_mlx == 0 => rotors(&a.controls[..4]),
        MavMessage::SET_ACTUATOR_CONTROL_TARGET(_) => Err(SetpointError::Unsupported),
        _ => Ok(None),
    }
}

fn rotors(c: &[f32]) -> Result<Option<Setpoint>, SetpointError> {
    let f: [f64; 4] = std::array::from_fn(|i| f64::from(c[i]));
    if f.iter().any(|x| !x.is_finite()) {
        return Err(SetpointError::NonFinite);
    }
    if f.iter().any(|x| !(0.0..=1.0).contains(x)) {
        return Err(SetpointError::OutOfRange);
    }
    Ok(Some(Setpoint::Rotors(f)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn odometry_round_trips_through_ned() {
        let s = ReportedState {
            time: 12.345678,
            p: Vector3::new(1.0, 2.0, 3.0),
            q: Vector4::new(0.9, 0.1, -0.2, 0.3).normalize(),
            v: Vector3::new(-4.0, 5.0, 0.5),
            w: Vector3::new(0.1, -0.2, 0.3),
        };
        let MavMessage::ODOMETRY(o) = odometry(&s) else {
            panic!()
        };
        assert!((o.z + 3.0).abs() < 1e-6, "up is −down");
        let back = parse_odometry(&o).unwrap();
        assert!(
            (back.p - s.p).norm() < 1e-5
                && (back.q - s.q).norm() < 1e-6
                && (back.v - s.v).norm() < 1e-5
        );
        assert!((back.time - s.time).abs() < 1e-6);
        let mut bad = o;
        bad.x = f32::NAN;
        assert!(parse_odometry(&bad).is_none());
    }

    #[test]
    fn setpoints_round_trip_and_bad_values_are_refused() {
        let msg = rates_setpoint(1.0, (1, 1), &Vector3::new(1.0, -2.0, 0.5), 0.4);
        let Ok(Some(Setpoint::Rates { rates, thrust })) = parse_setpoint(&msg) else {
            panic!()
        };
        assert!(
            (rates - Vector3::new(1.0, -2.0, 0.5)).norm() < 1e-6 && (thrust - 0.4).abs() < 1e-6
        );
        assert_eq!(
            parse_setpoint(&rotor_setpoint(0.0, &[0.1, 0.2, 0.3, 0.4])).unwrap(),
            Some(Setpoint::Rotors([
                0.1f32 as f64,
                0.2f32 as f64,
                0.3f32 as f64,
                0.4f32 as f64
            ]))
        );
        assert_eq!(
            parse_setpoint(&rotor_setpoint(0.0, &[0.1, f64::NAN, 0.3, 0.4])),
            Err(SetpointError::NonFinite)
        );
        assert_eq!(
            parse_setpoint(&rotor_setpoint(0.0, &[0.1, 1.5, 0.3, 0.4])),
            Err(SetpointError::OutOfRange)
        );
        assert_eq!(
            parse_setpoint(&rates_setpoint(0.0, (1, 1), &Vector3::zeros(), 2.0)),
            Err(SetpointError::OutOfRange)
        );
        assert_eq!(
            parse_setpoint(&MavMessage::HEARTBEAT(HEARTBEAT_DATA::default())),
            Ok(None)
        );
    }

    #[test]
    fn px4_offboard_mode_number() {
        assert_eq!(px4::custom_mode(px4::MAIN_OFFBOARD, 0), 6 << 16);
        assert_eq!(
            px4::decode(px4::custom_mode(px4::MAIN_AUTO, px4::SUB_AUTO_LAND)),
            (4, 6)
        );
    }
}
