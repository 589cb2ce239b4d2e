//! The telemetry PX4 streams, built from one snapshot of the simulated vehicle. Field by
//! field as PX4 1.14 fills them (`src/modules/mavlink/streams/*.hpp`): NED local frame,
//! FRD body, geodetic position from a fixed origin on a flat earth, home where the vehicle
//! last armed, heading in centidegrees clockwise from north.

use crate::fc::Mode;
use crate::link::id;
use hal::frames::{flip, flip_quaternion};
use hal::messages::{self, ReportedState};
use mavlink::dialects::common::*;
use nalgebra::Vector3;

/// Mean earth radius [m] for the flat-earth geodetic conversion (good to centimetres over a
/// race track).
const EARTH_RADIUS_M: f64 = 6_371_000.0;

/// The geodetic position of the world's origin (world x north, y west, z up).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Geodetic {
    pub lat_deg: f64,
    pub lon_deg: f64,
    /// Above mean sea level [m].
    pub alt_m: f64,
}

impl Geodetic {
    /// Latitude and longitude [deg] and altitude AMSL [m] of a world point.
    pub fn of(&self, p: &Vector3<f64>) -> (f64, f64, f64) {
        let (north, east) = (p.x, -p.y);
        let lat = self.lat_deg + (north / EARTH_RADIUS_M).to_degrees();
        let lon =
            self.lon_deg + (east / (EARTH_RADIUS_M * self.lat_deg.to_radians().cos())).to_degrees();
        (lat, lon, self.alt_m + p.z)
    }
}

/// What the telemetry is built from at one instant.
#[derive(Clone, Copy, Debug)]
pub struct Snapshot {
    /// The state as the flight controller's estimator reports it (noise included).
    pub state: ReportedState,
    pub specific_force: Vector3<f64>,
    pub armed: bool,
    pub mode: Mode,
    pub failsafe: bool,
    pub crashed: bool,
    pub on_ground: bool,
    pub home: Vector3<f64>,
    pub origin: Geodetic,
    pub rx_errors: u16,
    /// Battery charge left [0, 1].
    pub battery: f64,
}

/// Sensors and controllers PX4 reports present, enabled and healthy in SYS_STATUS. MAVSDK's
/// health reads gyro, accelerometer, magnetometer and GPS from here (global and local
/// position ok), and `is_armable` from the pre-arm bit of the health mask.
fn sensors() -> MavSysStatusSensor {
    use MavSysStatusSensor as S;
    S::MAV_SYS_STATUS_SENSOR_3D_GYRO
        | S::MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | S::MAV_SYS_STATUS_SENSOR_3D_MAG
        | S::MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        | S::MAV_SYS_STATUS_SENSOR_GPS
        | S::MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
        | S::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
        | S::MAV_SYS_STATUS_SENSOR_YAW_POSITION
        | S::MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
        | S::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
        | S::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        | S::MAV_SYS_STATUS_AHRS
        | S::MAV_SYS_STATUS_SENSOR_BATTERY
}

/// Cells of the simulated battery (4S LiPo) and their voltage when full and when empty.
const CELLS: usize = 4;
const CELL_FULL_V: f64 = 4.2;
const CELL_EMPTY_V: f64 = 3.5;

impl Snapshot {
    fn time_boot_ms(&self) -> u32 {
        (self.state.time * 1e3) as u32
    }

    fn time_usec(&self) -> u64 {
        (self.state.time * 1e6).round() as u64
    }

    /// Roll, pitch, yaw of the FRD body in NED (ZYX Euler angles).
    fn euler_ned(&self) -> (f64, f64, f64) {
        let q = flip_quaternion(&self.state.q);
        let (w, x, y, z) = (q[0], q[1], q[2], q[3]);
        let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
        let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
        let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
        (roll, pitch, yaw)
    }

    fn cell_volts(&self) -> f64 {
        CELL_EMPTY_V + (CELL_FULL_V - CELL_EMPTY_V) * self.battery.clamp(0.0, 1.0)
    }

    pub fn heartbeat(&self) -> MavMessage {
        use MavModeFlag as F;
        let mut base = F::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if self.armed {
            base |= F::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        if self.mode != Mode::Manual {
            base |= F::MAV_MODE_FLAG_STABILIZE_ENABLED;
        }
        if self.mode.is_auto() {
            base |= F::MAV_MODE_FLAG_AUTO_ENABLED | F::MAV_MODE_FLAG_GUIDED_ENABLED;
        }
        if matches!(self.mode, Mode::Manual | Mode::Position) {
            base |= F::MAV_MODE_FLAG_MANUAL_INPUT_ENABLED;
        }
        let system_status = if self.crashed || (self.armed && self.failsafe) {
            MavState::MAV_STATE_CRITICAL
        } else if self.armed {
            MavState::MAV_STATE_ACTIVE
        } else {
            MavState::MAV_STATE_STANDBY
        };
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: self.mode.px4_custom_mode(),
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: base,
            system_status,
            mavlink_version: 3,
        })
    }

    pub fn sys_status(&self) -> MavMessage {
        let mut health = sensors();
        // Pre-arm checks pass unless the vehicle has crashed (it then cannot be armed).
        if !self.crashed {
            health |= MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK;
        }
        MavMessage::SYS_STATUS(SYS_STATUS_DATA {
            onboard_control_sensors_present: sensors(),
            onboard_control_sensors_enabled: sensors(),
            onboard_control_sensors_health: health,
            load: 300,
            voltage_battery: (self.cell_volts() * CELLS as f64 * 1e3) as u16,
            current_battery: -1,
            drop_rate_comm: 0,
            errors_comm: self.rx_errors,
            battery_remaining: (self.battery * 100.0).round() as i8,
            ..Default::default()
        })
    }

    pub fn extended_sys_state(&self) -> MavMessage {
        let landed_state = if self.on_ground {
            MavLandedState::MAV_LANDED_STATE_ON_GROUND
        } else {
            match self.mode {
                Mode::Takeoff => MavLandedState::MAV_LANDED_STATE_TAKEOFF,
                Mode::Land => MavLandedState::MAV_LANDED_STATE_LANDING,
                _ => MavLandedState::MAV_LANDED_STATE_IN_AIR,
            }
        };
        MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
            landed_state,
        })
    }

    pub fn attitude(&self) -> MavMessage {
        let (roll, pitch, yaw) = self.euler_ned();
        let w = flip(&self.state.w);
        MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: self.time_boot_ms(),
            roll: roll as f32,
            pitch: pitch as f32,
            yaw: yaw as f32,
            rollspeed: w.x as f32,
            pitchspeed: w.y as f32,
            yawspeed: w.z as f32,
        })
    }

    pub fn attitude_quaternion(&self) -> MavMessage {
        let q = flip_quaternion(&self.state.q);
        let w = flip(&self.state.w);
        MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            time_boot_ms: self.time_boot_ms(),
            q1: q[0] as f32,
            q2: q[1] as f32,
            q3: q[2] as f32,
            q4: q[3] as f32,
            rollspeed: w.x as f32,
            pitchspeed: w.y as f32,
            yawspeed: w.z as f32,
            repr_offset_q: [0.0; 4],
        })
    }

    pub fn local_position_ned(&self) -> MavMessage {
        messages::local_position_ned(self.time_boot_ms(), &self.state.p, &self.state.v)
    }

    fn heading_cdeg(&self) -> u16 {
        let (_, _, yaw) = self.euler_ned();
        (yaw.to_degrees().rem_euclid(360.0) * 100.0).round() as u16 % 36000
    }

    pub fn global_position_int(&self) -> MavMessage {
        let (lat, lon, alt) = self.origin.of(&self.state.p);
        let v = flip(&self.state.v);
        let cm_s = |x: f64| (x * 100.0).round().clamp(-32768.0, 32767.0) as i16;
        MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
            time_boot_ms: self.time_boot_ms(),
            lat: (lat * 1e7).round() as i32,
            lon: (lon * 1e7).round() as i32,
            alt: (alt * 1e3).round() as i32,
            relative_alt: ((self.state.p.z - self.home.z) * 1e3).round() as i32,
            vx: cm_s(v.x),
            vy: cm_s(v.y),
            vz: cm_s(v.z),
            hdg: self.heading_cdeg(),
        })
    }

    pub fn gps_raw_int(&self) -> MavMessage {
        let (lat, lon, alt) = self.origin.of(&self.state.p);
        let v = flip(&self.state.v);
        let ground_speed = v.xy().norm();
        let cog = (v.y.atan2(v.x).to_degrees().rem_euclid(360.0) * 100.0).round() as u16 % 36000;
        MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
            time_usec: self.time_usec(),
            fix_type: GpsFixType::GPS_FIX_TYPE_3D_FIX,
            lat: (lat * 1e7).round() as i32,
            lon: (lon * 1e7).round() as i32,
            alt: (alt * 1e3).round() as i32,
            eph: 70,
            epv: 100,
            vel: (ground_speed * 100.0).round().min(65534.0) as u16,
            cog,
            satellites_visible: 14,
            alt_ellipsoid: (alt * 1e3).round() as i32,
            h_acc: 300,
            v_acc: 500,
            vel_acc: 100,
            hdg_acc: 0,
            yaw: 0,
        })
    }

    pub fn home_position(&self) -> MavMessage {
        let (lat, lon, alt) = self.origin.of(&self.home);
        let h = flip(&self.home);
        MavMessage::HOME_POSITION(HOME_POSITION_DATA {
            latitude: (lat * 1e7).round() as i32,
            longitude: (lon * 1e7).round() as i32,
            altitude: (alt * 1e3).round() as i32,
            x: h.x as f32,
            y: h.y as f32,
            z: h.z as f32,
            q: [1.0, 0.0, 0.0, 0.0],
            approach_x: 0.0,
            approach_y: 0.0,
            approach_z: 0.0,
            time_usec: self.time_usec(),
        })
    }

    pub fn battery_status(&self) -> MavMessage {
        let mut voltages = [u16::MAX; 10];
        for v in voltages.iter_mut().take(CELLS) {
            *v = (self.cell_volts() * 1e3) as u16;
        }
        MavMessage::BATTERY_STATUS(BATTERY_STATUS_DATA {
            current_consumed: -1,
            energy_consumed: -1,
            temperature: i16::MAX,
            voltages,
            current_battery: -1,
            id: 0,
            battery_function: MavBatteryFunction::MAV_BATTERY_FUNCTION_ALL,
            mavtype: MavBatteryType::MAV_BATTERY_TYPE_LIPO,
            battery_remaining: (self.battery * 100.0).round() as i8,
            time_remaining: 0,
            charge_state: MavBatteryChargeState::MAV_BATTERY_CHARGE_STATE_OK,
            ..Default::default()
        })
    }

    /// The message `id` streams, if it is one the simulator streams.
    pub fn message(&self, message: u32) -> Option<MavMessage> {
        Some(match message {
            id::HEARTBEAT => self.heartbeat(),
            id::SYS_STATUS => self.sys_status(),
            id::GPS_RAW_INT => self.gps_raw_int(),
            id::ATTITUDE => self.attitude(),
            id::ATTITUDE_QUATERNION => self.attitude_quaternion(),
            id::LOCAL_POSITION_NED => self.local_position_ned(),
            id::GLOBAL_POSITION_INT => self.global_position_int(),
            id::HIGHRES_IMU => {
                messages::highres_imu(self.state.time, &self.specific_force, &self.state.w)
            }
            id::BATTERY_STATUS => self.battery_status(),
            id::HOME_POSITION => self.home_position(),
            id::EXTENDED_SYS_STATE => self.extended_sys_state(),
            id::ODOMETRY => messages::odometry(&self.state),
            id::AUTOPILOT_VERSION => autopilot_version(),
            id::PROTOCOL_VERSION => protocol_version(),
            _ => return None,
        })
    }
}

/// The PX4 release this simulator stands in for, as AUTOPILOT_VERSION encodes it
/// (0xMMmmPPTT, type 255 = release).
pub const PX4_VERSION: u32 = 0x010E_00FF;

/// AUTOPILOT_VERSION with the capabilities PX4 1.14 announces that we implement (no FTP,
/// no fence or rally missions, no flight termination). PARAM_FLOAT is deprecated in the
/// dialect but PX4 1.14 still sets it.
#[allow(deprecated)]
pub fn autopilot_version() -> MavMessage {
    use MavProtocolCapability as C;
    MavMessage::AUTOPILOT_VERSION(AUTOPILOT_VERSION_DATA {
        capabilities: C::MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
            | C::MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | C::MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | C::MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | C::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            | C::MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            | C::MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | C::MAV_PROTOCOL_CAPABILITY_MAVLINK2,
        uid: 1,
        flight_sw_version: PX4_VERSION,
        middleware_sw_version: PX4_VERSION,
        ..Default::default()
    })
}

/// PROTOCOL_VERSION: deprecated in the 2025 dialect, still answered by PX4 1.14–1.16.
#[allow(deprecated)]
pub fn protocol_version() -> MavMessage {
    MavMessage::PROTOCOL_VERSION(PROTOCOL_VERSION_DATA {
        version: 200,
        min_version: 100,
        max_version: 200,
        spec_version_hash: [0; 8],
        library_version_hash: [0; 8],
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector4;

    fn snapshot(p: Vector3<f64>, yaw: f64) -> Snapshot {
        Snapshot {
            state: ReportedState {
                time: 2.5,
                p,
                q: Vector4::new((yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()),
                v: Vector3::new(1.0, 2.0, 0.5),
                w: Vector3::zeros(),
            },
            specific_force: Vector3::new(0.0, 0.0, 9.81),
            armed: true,
            mode: Mode::Hold,
            failsafe: false,
            crashed: false,
            on_ground: false,
            home: Vector3::zeros(),
            origin: Geodetic {
                lat_deg: 47.397742,
                lon_deg: 8.545594,
                alt_m: 488.0,
            },
            rx_errors: 0,
            battery: 1.0,
        }
    }

    #[test]
    fn ned_local_and_global_positions_agree_with_the_world_frame() {
        // 111.2 m north, 10 m west, 5 m up.
        let s = snapshot(Vector3::new(111.2, 10.0, 5.0), 0.0);
        let MavMessage::LOCAL_POSITION_NED(l) = s.local_position_ned() else {
            panic!()
        };
        assert!(
            (l.x - 111.2).abs() < 1e-4 && (l.y + 10.0).abs() < 1e-4 && (l.z + 5.0).abs() < 1e-4
        );
        assert!((l.vy + 2.0).abs() < 1e-6 && (l.vz + 0.5).abs() < 1e-6);
        let MavMessage::GLOBAL_POSITION_INT(g) = s.global_position_int() else {
            panic!()
        };
        // 111.2 m is about 0.001° of latitude; west is a smaller longitude.
        assert!(
            (f64::from(g.lat) * 1e-7 - 47.398742).abs() < 2e-6,
            "{}",
            g.lat
        );
        assert!(f64::from(g.lon) * 1e-7 < 8.545594);
        assert_eq!(g.relative_alt, 5000);
        assert_eq!(g.alt, 493_000);
    }

    #[test]
    fn heading_is_clockwise_from_north() {
        // Our yaw +90° turns body x from north towards west: NED heading 270°.
        let s = snapshot(Vector3::zeros(), std::f64::consts::FRAC_PI_2);
        let MavMessage::GLOBAL_POSITION_INT(g) = s.global_position_int() else {
            panic!()
        };
        assert_eq!(g.hdg, 27000);
        let MavMessage::ATTITUDE(a) = s.attitude() else {
            panic!()
        };
        assert!((f64::from(a.yaw) + std::f64::consts::FRAC_PI_2).abs() < 1e-6);
    }

    #[test]
    fn landed_state_and_health_follow_the_vehicle() {
        let mut s = snapshot(Vector3::zeros(), 0.0);
        s.on_ground = true;
        let MavMessage::EXTENDED_SYS_STATE(e) = s.extended_sys_state() else {
            panic!()
        };
        assert_eq!(e.landed_state, MavLandedState::MAV_LANDED_STATE_ON_GROUND);
        s.on_ground = false;
        s.mode = Mode::Takeoff;
        let MavMessage::EXTENDED_SYS_STATE(e) = s.extended_sys_state() else {
            panic!()
        };
        assert_eq!(e.landed_state, MavLandedState::MAV_LANDED_STATE_TAKEOFF);
        let MavMessage::SYS_STATUS(st) = s.sys_status() else {
            panic!()
        };
        assert!(
            st.onboard_control_sensors_health
                .contains(MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK)
        );
        s.crashed = true;
        let MavMessage::SYS_STATUS(st) = s.sys_status() else {
            panic!()
        };
        assert!(
            !st.onboard_control_sensors_health
                .contains(MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK)
        );
    }
}
