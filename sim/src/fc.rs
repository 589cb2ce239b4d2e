//! The simulated flight controller: arming, PX4-numbered modes, offboard setpoints with an
//! inner body-rate loop (as PX4 runs in rate mode), per-rotor pass-through, and the offboard
//! loss failsafe (hold position, then land, then disarm on the ground).
//!
//! It knows only the nominal vehicle (the configured one), not the mismatched truth, and runs
//! its loops on the true state (a perfect estimator): its job is to be a plausible autopilot,
//! not to model estimation.

use hal::messages::Setpoint;
use hal::messages::px4;
use mavlink::dialects::common::{MavCmd, MavResult};
use model::Vehicle;
use model::math::rotation;
use model::state::State;
use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    Manual,
    Hold,
    Land,
    Offboard,
}

impl Mode {
    pub fn px4_custom_mode(self) -> u32 {
        match self {
            Mode::Manual => px4::custom_mode(px4::MAIN_MANUAL, 0),
            Mode::Hold => px4::custom_mode(px4::MAIN_AUTO, px4::SUB_AUTO_LOITER),
            Mode::Land => px4::custom_mode(px4::MAIN_AUTO, px4::SUB_AUTO_LAND),
            Mode::Offboard => px4::custom_mode(px4::MAIN_OFFBOARD, 0),
        }
    }
}

/// Gains of the autopilot's own loops.
#[derive(Clone, Copy, Debug)]
struct Gains {
    rate: f64,
    attitude: f64,
    position: f64,
    velocity: f64,
}

pub struct FlightController {
    vehicle: Vehicle,
    inertia: Matrix3<f64>,
    alloc_inv: Matrix4<f64>,
    gains: Gains,
    armed: bool,
    mode: Mode,
    setpoint: Option<Setpoint>,
    last_setpoint: Option<f64>,
    hold_target: Vector3<f64>,
    hold_yaw: f64,
    hold_since: f64,
    failsafe: bool,
    landed_since: Option<f64>,
    offboard_timeout: f64,
    hold_before_land: f64,
    events: Vec<String>,
}

/// The yaw of a rotation matrix (heading of body x).
fn yaw_of(r: &Matrix3<f64>) -> f64 {
    r[(1, 0)].atan2(r[(0, 0)])
}

impl FlightController {
    pub fn new(
        vehicle: &Vehicle,
        motor_time_constant: f64,
        offboard_timeout: f64,
        hold_before_land: f64,
    ) -> FlightController {
        // Rate loop ω̇ = k (ω_sp − ω) through a first-order motor lag τ: k τ = 0.45 gives a
        // damping ratio of about 0.75; capped for instantaneous motors.
        let rate = if motor_time_constant > 0.0 {
            (0.45 / motor_time_constant).min(60.0)
        } else {
            60.0
        };
        let gains = Gains {
            rate,
            attitude: rate / 4.0,
            position: (rate / 16.0).min(2.5),
            velocity: (rate / 6.0).min(4.0),
        };
        FlightController {
            vehicle: vehicle.clone(),
            inertia: vehicle.inertia_matrix(),
            alloc_inv: vehicle.allocation_inverse().unwrap_or_else(Matrix4::zeros),
            gains,
            armed: false,
            mode: Mode::Hold,
            setpoint: None,
            last_setpoint: None,
            hold_target: Vector3::zeros(),
            hold_yaw: 0.0,
            hold_since: 0.0,
            failsafe: false,
            landed_since: None,
            offboard_timeout,
            hold_before_land,
            events: Vec::new(),
        }
    }

    pub fn armed(&self) -> bool {
        self.armed
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Events since the last call (for STATUSTEXT and the log).
    pub fn take_events(&mut self) -> Vec<String> {
        std::mem::take(&mut self.events)
    }

    fn enter_hold(&mut self, now: f64, s: &State, failsafe: bool) {
        self.mode = Mode::Hold;
        self.hold_target = s.p;
        self.hold_yaw = yaw_of(&rotation(&s.q));
        self.hold_since = now;
        self.failsafe = failsafe;
    }

    fn enter_land(&mut self, s: &State) {
        self.mode = Mode::Land;
        self.hold_target = s.p;
        self.hold_yaw = yaw_of(&rotation(&s.q));
        self.landed_since = None;
    }

    /// When the last setpoint arrived (simulated time), if one has.
    pub fn last_setpoint(&self) -> Option<f64> {
        self.last_setpoint
    }

    fn setpoint_fresh(&self, now: f64) -> bool {
        self.last_setpoint
            .is_some_and(|t| now - t <= self.offboard_timeout)
    }

    /// COMMAND_LONG handling (arm/disarm, set mode, land).
    pub fn command(
        &mut self,
        cmd: MavCmd,
        params: [f32; 7],
        now: f64,
        s: &State,
        on_ground: bool,
        crashed: bool,
    ) -> MavResult {
        match cmd {
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                if params[0] > 0.5 {
                    if crashed {
                        return MavResult::MAV_RESULT_DENIED;
                    }
                    if !self.armed {
                        self.armed = true;
                        self.events.push("armed".into());
                        if self.mode != Mode::Offboard {
                            self.enter_hold(now, s, false);
                        }
                    }
                    MavResult::MAV_RESULT_ACCEPTED
                } else {
                    // Disarming in the air needs the force magic number, as on PX4.
                    if !on_ground && !crashed && (params[1] - 21196.0).abs() > 0.5 {
                        return MavResult::MAV_RESULT_DENIED;
                    }
                    self.armed = false;
                    self.events.push("disarmed".into());
                    MavResult::MAV_RESULT_ACCEPTED
                }
            }
            MavCmd::MAV_CMD_DO_SET_MODE => {
                self.set_mode(params[1].round() as u8, params[2].round() as u8, now, s)
            }
            MavCmd::MAV_CMD_NAV_LAND => {
                self.enter_land(s);
                MavResult::MAV_RESULT_ACCEPTED
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        }
    }

    /// Mode change by PX4 main / sub mode numbers.
    pub fn set_mode(&mut self, main: u8, sub: u8, now: f64, s: &State) -> MavResult {
        match (main, sub) {
            (px4::MAIN_OFFBOARD, _) => {
                // PX4 refuses offboard unless setpoints are already streaming.
                if !self.setpoint_fresh(now) {
                    return MavResult::MAV_RESULT_DENIED;
                }
                self.mode = Mode::Offboard;
                self.failsafe = false;
                self.events.push("offboard".into());
                MavResult::MAV_RESULT_ACCEPTED
            }
            (px4::MAIN_AUTO, px4::SUB_AUTO_LAND) => {
                self.enter_land(s);
                MavResult::MAV_RESULT_ACCEPTED
            }
            (px4::MAIN_AUTO, px4::SUB_AUTO_LOITER) | (px4::MAIN_POSCTL, _) => {
                self.enter_hold(now, s, false);
                MavResult::MAV_RESULT_ACCEPTED
            }
            (px4::MAIN_MANUAL, _) => {
                self.mode = Mode::Manual;
                MavResult::MAV_RESULT_ACCEPTED
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        }
    }

    pub fn on_setpoint(&mut self, sp: Setpoint, now: f64) {
        self.setpoint = Some(sp);
        self.last_setpoint = Some(now);
    }

    /// One control step at the physics rate: the rotor thrusts to command.
    pub fn update(&mut self, now: f64, s: &State, on_ground: bool) -> Vector4<f64> {
        let idle = Vector4::repeat(self.vehicle.thrust_min);
        if self.mode == Mode::Offboard && !self.setpoint_fresh(now) {
            self.events.push(format!(
                "offboard setpoints lost for {:.1} s: holding position",
                self.offboard_timeout
            ));
            self.enter_hold(now, s, true);
        }
        if self.mode == Mode::Hold && self.failsafe && now - self.hold_since > self.hold_before_land
        {
            self.events.push("failsafe: landing".into());
            self.enter_land(s);
        }
        if !self.armed {
            return Vector4::zeros();
        }
        if on_ground && self.mode != Mode::Offboard {
            if self.mode == Mode::Land {
                let since = *self.landed_since.get_or_insert(now);
                if now - since > 0.5 {
                    self.armed = false;
                    self.events.push("landed: disarmed".into());
                }
            }
            return idle;
        }
        match self.mode {
            Mode::Offboard => match self.setpoint {
                Some(Setpoint::Rates { rates, thrust }) => {
                    self.rate_loop(s, &rates, thrust * 4.0 * self.vehicle.thrust_max)
                }
                Some(Setpoint::Rotors(f)) => Vector4::from(f) * self.vehicle.thrust_max,
                None => idle,
            },
            Mode::Hold | Mode::Manual => {
                self.position_loop(s, &self.hold_target.clone(), &Vector3::zeros())
            }
            Mode::Land => {
                let target = Vector3::new(self.hold_target.x, self.hold_target.y, s.p.z - 0.5);
                self.position_loop(s, &target, &Vector3::new(0.0, 0.0, -0.7))
            }
        }
    }

    fn rate_loop(&self, s: &State, rates: &Vector3<f64>, collective: f64) -> Vector4<f64> {
        let w = s.w;
        let torque = self.inertia * ((rates - w) * self.gains.rate) + w.cross(&(self.inertia * w));
        let f = self.alloc_inv * Vector4::new(collective, torque.x, torque.y, torque.z);
        f.map(|x| x.clamp(self.vehicle.thrust_min, self.vehicle.thrust_max))
    }

    /// Cascaded position → attitude → rate control for hold and landing.
    fn position_loop(
        &self,
        s: &State,
        target: &Vector3<f64>,
        v_target: &Vector3<f64>,
    ) -> Vector4<f64> {
        let g = self.vehicle.gravity;
        let mut acc = (target - s.p) * self.gains.position * self.gains.velocity
            + (v_target - s.v) * self.gains.velocity;
        let lim = 0.8 * g;
        if acc.norm() > lim {
            acc *= lim / acc.norm();
        }
        let thrust_dir = (acc + Vector3::new(0.0, 0.0, g)).normalize();
        let r = rotation(&s.q);
        let collective = self.vehicle.mass * (acc + Vector3::new(0.0, 0.0, g)).dot(&r.column(2));
        // Desired attitude: z along the thrust, heading kept.
        let x_c = Vector3::new(self.hold_yaw.cos(), self.hold_yaw.sin(), 0.0);
        let y_b = thrust_dir.cross(&x_c).normalize();
        let x_b = y_b.cross(&thrust_dir);
        let r_des = Matrix3::from_columns(&[x_b, y_b, thrust_dir]);
        let e = r_des.transpose() * r - r.transpose() * r_des;
        let att_err = 0.5 * Vector3::new(e[(2, 1)], e[(0, 2)], e[(1, 0)]);
        let rates = -att_err * self.gains.attitude;
        self.rate_loop(s, &rates, collective.max(0.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::Physics;
    use crate::settings::SimSettings;
    use model::config;
    use std::path::Path;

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
        let mut fc = FlightController::new(&v, 0.02, 0.5, 3.0);
        let s = State::at_rest(Vector3::zeros(), Vector4::zeros());
        assert_eq!(
            fc.set_mode(px4::MAIN_OFFBOARD, 0, 0.0, &s),
            MavResult::MAV_RESULT_DENIED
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
        let mut fc = FlightController::new(&v, settings.motor_time_constant, 0.5, 3.0);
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
        let mut fc = FlightController::new(&v, settings.motor_time_constant, 0.5, 2.0);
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
        let mut fc = FlightController::new(&v, 0.02, 0.5, 3.0);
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
            MavResult::MAV_RESULT_DENIED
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
}
