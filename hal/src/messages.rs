//! The messages the stack exchanges with a flight controller, built and read in one place so
//! the HAL and the simulated flight controller cannot disagree on fields, units or frames.
//!
//! - State (FC → us): ODOMETRY in MAV_FRAME_LOCAL_NED with the quaternion FRD→NED and body
//!   rates in FRD; the velocity in the frame `child_frame_id` names: LOCAL_NED as PX4 ≥ 1.14
//!   sends it, BODY_FRD as older PX4 and other estimators do. HIGHRES_IMU (specific force
//!   and gyro in FRD).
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
    pub const MAIN_ALTCTL: u8 = 2;
    pub const MAIN_POSCTL: u8 = 3;
    pub const MAIN_AUTO: u8 = 4;
    pub const MAIN_OFFBOARD: u8 = 6;
    pub const SUB_AUTO_TAKEOFF: u8 = 2;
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

/// One accelerometer and gyroscope reading (body FLU): the mean specific force [m/s²] and
/// body rates [rad/s] over the interval ending at `time` (the flight controller's clock).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImuSample {
    pub time: f64,
    pub specific_force: Vector3<f64>,
    pub rates: Vector3<f64>,
}

/// HIGHRES_IMU (body FRD) as FLU; `None` for a reading without both accelerometer and
/// gyroscope fields, or a non-finite one.
pub fn parse_highres_imu(m: &HIGHRES_IMU_DATA) -> Option<ImuSample> {
    let needed = HighresImuUpdatedFlags::from_bits_truncate(0b111111);
    if !m.fields_updated.contains(needed) {
        return None;
    }
    let a = Vector3::new(f64::from(m.xacc), f64::from(m.yacc), f64::from(m.zacc));
    let g = Vector3::new(f64::from(m.xgyro), f64::from(m.ygyro), f64::from(m.zgyro));
    if !a.iter().chain(g.iter()).all(|v| v.is_finite()) {
        return None;
    }
    Some(ImuSample {
        time: m.time_usec as f64 * 1e-6,
        specific_force: flip(&a),
        rates: flip(&g),
    })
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
        // PX4 ≥ 1.14 (`streams/ODOMETRY.hpp`): velocity in the local frame, the autopilot's
        // own estimator.
        frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
        child_frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
        reset_counter: 0,
        estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_AUTOPILOT,
        quality: 100,
    })
}

/// Read an ODOMETRY; `None` for non-finite values, a pose frame other than LOCAL_NED, a
/// velocity frame other than LOCAL_NED or BODY_FRD, or a degenerate quaternion.
pub fn parse_odometry(o: &ODOMETRY_DATA) -> Option<ReportedState> {
    if o.frame_id != MavFrame::MAV_FRAME_LOCAL_NED {
        return None;
    }
    let body_velocity = match o.child_frame_id {
        MavFrame::MAV_FRAME_LOCAL_NED => false,
        MavFrame::MAV_FRAME_BODY_FRD => true,
        _ => return None,
    };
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
    let q = q.normalize();
    let v = if body_velocity {
        // FRD body → NED: rotate by the attitude.
        model::math::rotation(&q) * v
    } else {
        v
    };
    Some(ReportedState {
        time: o.time_usec as f64 * 1e-6,
        p: flip(&p),
        q: flip_quaternion(&q),
        v: flip(&v),
        w: flip(&w),
    })
}

/// LOCAL_POSITION_NED of a world (z-up) position and velocity.
pub fn local_position_ned(time_boot_ms: u32, p: &Vector3<f64>, v: &Vector3<f64>) -> MavMessage {
    let (p, v) = (flip(p), flip(v));
    MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
        time_boot_ms,
        x: p.x as f32,
        y: p.y as f32,
        z: p.z as f32,
        vx: v.x as f32,
        vy: v.y as f32,
        vz: v.z as f32,
    })
}

/// COMMAND_ACK of `command` with `result` for the (system, component) `to` that asked.
pub fn command_ack(command: MavCmd, result: MavResult, to: (u8, u8)) -> MavMessage {
    MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
        command,
        result,
        progress: 0,
        result_param2: 0,
        target_system: to.0,
        target_component: to.1,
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
    /// An attitude (body FLU → world z-up quaternion) and normalised collective thrust in
    /// [0, 1]: SET_ATTITUDE_TARGET without ATTITUDE_IGNORE (MAVSDK's `set_attitude`).
    Attitude { q: Vector4<f64>, thrust: f64 },
    /// SET_POSITION_TARGET_LOCAL_NED: what its type mask does not ignore.
    Local(LocalTarget),
}

/// A local position / velocity / acceleration / heading target (world z-up), each part
/// present unless the type mask ignores it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LocalTarget {
    pub position: Option<Vector3<f64>>,
    pub velocity: Option<Vector3<f64>>,
    pub acceleration: Option<Vector3<f64>>,
    /// Heading of body x from world x, counter-clockwise (z up) [rad].
    pub yaw: Option<f64>,
    pub yaw_rate: Option<f64>,
}

/// Largest position, speed and acceleration a local target may ask for: beyond these it is
/// a corrupt or hostile message, not a flight.
const LOCAL_POSITION_LIMIT_M: f64 = 10_000.0;
const LOCAL_SPEED_LIMIT: f64 = 100.0;
const LOCAL_ACCELERATION_LIMIT: f64 = 100.0;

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
            Setpoint::Attitude { q, thrust } => attitude_setpoint(time, target, q, *thrust),
            Setpoint::Local(l) => local_setpoint(time, target, l),
        }
    }
}

/// An attitude (FLU → z-up) and normalised thrust as SET_ATTITUDE_TARGET, body rates ignored.
pub fn attitude_setpoint(
    time: f64,
    target: (u8, u8),
    q: &Vector4<f64>,
    thrust_norm: f64,
) -> MavMessage {
    use AttitudeTargetTypemask as M;
    MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
        time_boot_ms: (time * 1e3) as u32,
        q: to_f32(&flip_quaternion(q)),
        thrust: thrust_norm as f32,
        target_system: target.0,
        target_component: target.1,
        type_mask: M::ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
            | M::ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
            | M::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE,
        ..Default::default()
    })
}

/// A local target as SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED); absent parts are
/// ignored by the type mask and sent as NaN, as MAVSDK does.
pub fn local_setpoint(time: f64, target: (u8, u8), l: &LocalTarget) -> MavMessage {
    use PositionTargetTypemask as M;
    let mut mask = M::empty();
    let mut part = |v: Option<Vector3<f64>>, ignore: M| match v {
        Some(v) => to_f32(&flip(&v)),
        None => {
            mask |= ignore;
            [f32::NAN; 3]
        }
    };
    let p = part(
        l.position,
        M::POSITION_TARGET_TYPEMASK_X_IGNORE
            | M::POSITION_TARGET_TYPEMASK_Y_IGNORE
            | M::POSITION_TARGET_TYPEMASK_Z_IGNORE,
    );
    let v = part(
        l.velocity,
        M::POSITION_TARGET_TYPEMASK_VX_IGNORE
            | M::POSITION_TARGET_TYPEMASK_VY_IGNORE
            | M::POSITION_TARGET_TYPEMASK_VZ_IGNORE,
    );
    let a = part(
        l.acceleration,
        M::POSITION_TARGET_TYPEMASK_AX_IGNORE
            | M::POSITION_TARGET_TYPEMASK_AY_IGNORE
            | M::POSITION_TARGET_TYPEMASK_AZ_IGNORE,
    );
    if l.yaw.is_none() {
        mask |= M::POSITION_TARGET_TYPEMASK_YAW_IGNORE;
    }
    if l.yaw_rate.is_none() {
        mask |= M::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE;
    }
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms: (time * 1e3) as u32,
        x: p[0],
        y: p[1],
        z: p[2],
        vx: v[0],
        vy: v[1],
        vz: v[2],
        afx: a[0],
        afy: a[1],
        afz: a[2],
        // NED yaw is clockwise from north: the negative of ours.
        yaw: l.yaw.map_or(f32::NAN, |y| -y as f32),
        yaw_rate: l.yaw_rate.map_or(f32::NAN, |r| -r as f32),
        type_mask: mask,
        target_system: target.0,
        target_component: target.1,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
    })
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
            if s.type_mask
                .contains(AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET)
            {
                return Err(SetpointError::Unsupported);
            }
            if !s
                .type_mask
                .contains(AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE)
            {
                return attitude(s);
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
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(s) => local(s),
        MavMessage::HIL_ACTUATOR_CONTROLS(h) => rotors(&h.controls[..4]),
        MavMessage::SET_ACTUATOR_CONTROL_TARGET(a) if a.group_mlx == 0 => rotors(&a.controls[..4]),
        MavMessage::SET_ACTUATOR_CONTROL_TARGET(_) => Err(SetpointError::Unsupported),
        _ => Ok(None),
    }
}

/// SET_ATTITUDE_TARGET with an attitude: a unit quaternion and a thrust in [0, 1].
fn attitude(s: &SET_ATTITUDE_TARGET_DATA) -> Result<Option<Setpoint>, SetpointError> {
    let q = Vector4::from(s.q.map(f64::from));
    let thrust = f64::from(s.thrust);
    if !thrust.is_finite() || q.iter().any(|x| !x.is_finite()) {
        return Err(SetpointError::NonFinite);
    }
    if !(0.0..=1.0).contains(&thrust) || (q.norm() - 1.0).abs() > 1e-2 {
        return Err(SetpointError::OutOfRange);
    }
    Ok(Some(Setpoint::Attitude {
        q: flip_quaternion(&q.normalize()),
        thrust,
    }))
}

/// SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED. NaN is read as "unset" only where
/// the type mask ignores the field (there PX4 never looks); a used field must be finite.
fn local(s: &SET_POSITION_TARGET_LOCAL_NED_DATA) -> Result<Option<Setpoint>, SetpointError> {
    use PositionTargetTypemask as M;
    if s.coordinate_frame != MavFrame::MAV_FRAME_LOCAL_NED {
        return Err(SetpointError::Unsupported);
    }
    let part = |v: [f32; 3], ignore: M, limit: f64| -> Result<_, SetpointError> {
        if s.type_mask.contains(ignore) {
            return Ok(None);
        }
        // PX4 reads each axis on its own; we take a vector whole or not at all, and refuse
        // a mask that keeps some of its axes rather than fly the others to zero.
        if s.type_mask.intersects(ignore) {
            return Err(SetpointError::Unsupported);
        }
        let v = vec3(v);
        if v.iter().any(|x| !x.is_finite()) {
            return Err(SetpointError::NonFinite);
        }
        if v.amax() > limit {
            return Err(SetpointError::OutOfRange);
        }
        Ok(Some(flip(&v)))
    };
    let angle = |v: f32, ignore: M| -> Result<_, SetpointError> {
        if s.type_mask.contains(ignore) {
            return Ok(None);
        }
        if !v.is_finite() {
            return Err(SetpointError::NonFinite);
        }
        if v.abs() > 100.0 {
            return Err(SetpointError::OutOfRange);
        }
        Ok(Some(-f64::from(v)))
    };
    let target = LocalTarget {
        position: part(
            [s.x, s.y, s.z],
            M::POSITION_TARGET_TYPEMASK_X_IGNORE
                | M::POSITION_TARGET_TYPEMASK_Y_IGNORE
                | M::POSITION_TARGET_TYPEMASK_Z_IGNORE,
            LOCAL_POSITION_LIMIT_M,
        )?,
        velocity: part(
            [s.vx, s.vy, s.vz],
            M::POSITION_TARGET_TYPEMASK_VX_IGNORE
                | M::POSITION_TARGET_TYPEMASK_VY_IGNORE
                | M::POSITION_TARGET_TYPEMASK_VZ_IGNORE,
            LOCAL_SPEED_LIMIT,
        )?,
        acceleration: part(
            [s.afx, s.afy, s.afz],
            M::POSITION_TARGET_TYPEMASK_AX_IGNORE
                | M::POSITION_TARGET_TYPEMASK_AY_IGNORE
                | M::POSITION_TARGET_TYPEMASK_AZ_IGNORE,
            LOCAL_ACCELERATION_LIMIT,
        )?,
        yaw: angle(s.yaw, M::POSITION_TARGET_TYPEMASK_YAW_IGNORE)?,
        yaw_rate: angle(s.yaw_rate, M::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)?,
    };
    Ok(Some(Setpoint::Local(target)))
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
        let mut bad = o.clone();
        bad.x = f32::NAN;
        assert!(parse_odometry(&bad).is_none());
        let mut other = o;
        other.child_frame_id = MavFrame::MAV_FRAME_LOCAL_FLU;
        assert!(
            parse_odometry(&other).is_none(),
            "a velocity frame we cannot read"
        );
    }

    #[test]
    fn body_frd_and_local_ned_odometry_give_the_same_velocity() {
        let s = ReportedState {
            time: 1.0,
            p: Vector3::new(1.0, 2.0, 3.0),
            q: Vector4::new(0.8, 0.3, -0.2, 0.4).normalize(),
            v: Vector3::new(-4.0, 5.0, 0.5),
            w: Vector3::new(0.1, -0.2, 0.3),
        };
        let MavMessage::ODOMETRY(ned) = odometry(&s) else {
            panic!()
        };
        assert_eq!(ned.child_frame_id, MavFrame::MAV_FRAME_LOCAL_NED);
        // The same velocity as an older PX4 sends it: in the FRD body.
        let q_ned = flip_quaternion(&s.q);
        let v_frd = model::math::rotation(&q_ned).transpose() * flip(&s.v);
        let mut frd = ned.clone();
        frd.child_frame_id = MavFrame::MAV_FRAME_BODY_FRD;
        frd.vx = v_frd.x as f32;
        frd.vy = v_frd.y as f32;
        frd.vz = v_frd.z as f32;
        let (a, b) = (parse_odometry(&ned).unwrap(), parse_odometry(&frd).unwrap());
        assert!(
            (a.v - s.v).norm() < 1e-5 && (b.v - s.v).norm() < 1e-5,
            "{} {}",
            a.v,
            b.v
        );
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
    fn attitude_and_local_targets_round_trip_with_ignored_parts_as_nan() {
        let q = Vector4::new(0.9, 0.1, -0.2, 0.3).normalize();
        let msg = attitude_setpoint(0.0, (1, 1), &q, 0.6);
        let Ok(Some(Setpoint::Attitude { q: back, thrust })) = parse_setpoint(&msg) else {
            panic!("{msg:?}")
        };
        assert!((back - q).norm() < 1e-6 && (thrust - 0.6).abs() < 1e-6);
        let target = LocalTarget {
            position: Some(Vector3::new(1.0, 2.0, 3.0)),
            yaw: Some(0.5),
            ..LocalTarget::default()
        };
        let msg = local_setpoint(0.0, (1, 1), &target);
        let MavMessage::SET_POSITION_TARGET_LOCAL_NED(raw) = &msg else {
            panic!()
        };
        assert!(
            raw.vx.is_nan() && (raw.z + 3.0).abs() < 1e-6,
            "NED, NaN where ignored"
        );
        let Ok(Some(Setpoint::Local(back))) = parse_setpoint(&msg) else {
            panic!()
        };
        assert!((back.position.unwrap() - Vector3::new(1.0, 2.0, 3.0)).norm() < 1e-6);
        assert!((back.yaw.unwrap() - 0.5).abs() < 1e-6 && back.velocity.is_none());
        // A NaN in a field the mask uses is refused, as is a target 20 km away.
        let mut used_nan = raw.clone();
        used_nan.x = f32::NAN;
        let mut far = raw.clone();
        far.x = 2e4;
        let mut body = raw.clone();
        body.coordinate_frame = MavFrame::MAV_FRAME_BODY_FRD;
        for (m, e) in [
            (used_nan, SetpointError::NonFinite),
            (far, SetpointError::OutOfRange),
            (body, SetpointError::Unsupported),
        ] {
            assert_eq!(
                parse_setpoint(&MavMessage::SET_POSITION_TARGET_LOCAL_NED(m)),
                Err(e)
            );
        }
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
