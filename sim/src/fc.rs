//! The simulated flight controller: arming, PX4-numbered modes (take-off, hold, land,
//! position, offboard), offboard setpoints of every kind MAVSDK sends (body rates + thrust,
//! attitude + thrust, local position / velocity / acceleration, per-rotor pass-through) flown
//! by a cascaded position → attitude → rate loop of the kind PX4 runs, the offboard-loss
//! failsafe and PX4's automatic disarms, all with PX4's parameter names ([`Params`]).
//!
//! It knows only the nominal vehicle (the configured one), not the mismatched truth, and runs
//! its loops on the true state (a perfect estimator): its job is to be a plausible autopilot,
//! not to model estimation.

use crate::params::Params;
use hal::messages::px4;
use hal::messages::{LocalTarget, Setpoint};
use mavlink::dialects::common::{MavCmd, MavResult};
use model::Vehicle;
use model::math::rotation;
use model::state::State;
use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    Manual,
    Position,
    Takeoff,
    Hold,
    Land,
    Offboard,
}

impl Mode {
    pub fn px4_custom_mode(self) -> u32 {
        match self {
            Mode::Manual => px4::custom_mode(px4::MAIN_MANUAL, 0),
            Mode::Position => px4::custom_mode(px4::MAIN_POSCTL, 0),
            Mode::Takeoff => px4::custom_mode(px4::MAIN_AUTO, px4::SUB_AUTO_TAKEOFF),
            Mode::Hold => px4::custom_mode(px4::MAIN_AUTO, px4::SUB_AUTO_LOITER),
            Mode::Land => px4::custom_mode(px4::MAIN_AUTO, px4::SUB_AUTO_LAND),
            Mode::Offboard => px4::custom_mode(px4::MAIN_OFFBOARD, 0),
        }
    }

    /// An AUTO mode (PX4 then sets AUTO | GUIDED | STABILIZE in the heartbeat's base mode).
    pub fn is_auto(self) -> bool {
        matches!(self, Mode::Takeoff | Mode::Hold | Mode::Land)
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

/// Where the position loop is told to go: a position and/or a velocity, an acceleration
/// feed-forward, a heading, and the largest horizontal and vertical speeds on the way.
#[derive(Clone, Copy, Debug)]
struct PositionGoal {
    target: LocalTarget,
    max_horizontal: f64,
    max_up: f64,
    max_down: f64,
}

pub struct FlightController {
    vehicle: Vehicle,
    inertia: Matrix3<f64>,
    alloc_inv: Matrix4<f64>,
    gains: Gains,
    /// PX4's parameters: the failsafe, disarm and take-off settings are read from here.
    pub params: Params,
    armed: bool,
    armed_at: f64,
    /// Left the ground since arming (COM_DISARM_PRFLT no longer applies).
    flown: bool,
    mode: Mode,
    setpoint: Option<Setpoint>,
    last_setpoint: Option<f64>,
    hold_target: Vector3<f64>,
    hold_yaw: f64,
    hold_since: f64,
    takeoff_altitude: f64,
    failsafe: bool,
    landed_since: Option<f64>,
    hold_before_land: f64,
    home: Vector3<f64>,
    events: Vec<String>,
}

/// The yaw of a rotation matrix (heading of body x).
fn yaw_of(r: &Matrix3<f64>) -> f64 {
    r[(1, 0)].atan2(r[(0, 0)])
}

/// PX4's ARM_DISARM "force" value (param2).
const FORCE_MAGIC: f32 = 21196.0;

impl FlightController {
    pub fn new(
        vehicle: &Vehicle,
        motor_time_constant: f64,
        params: Params,
        hold_before_land: f64,
        home: Vector3<f64>,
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
            params,
            armed: false,
            armed_at: 0.0,
            flown: false,
            mode: Mode::Hold,
            setpoint: None,
            last_setpoint: None,
            hold_target: home,
            hold_yaw: 0.0,
            hold_since: 0.0,
            takeoff_altitude: 0.0,
            failsafe: false,
            landed_since: None,
            hold_before_land,
            home,
            events: Vec::new(),
        }
    }

    pub fn armed(&self) -> bool {
        self.armed
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// In a failsafe (offboard lost): the heartbeat then says MAV_STATE_CRITICAL.
    pub fn in_failsafe(&self) -> bool {
        self.failsafe
    }

    /// Home: where the vehicle was last armed (at first, where it started).
    pub fn home(&self) -> Vector3<f64> {
        self.home
    }

    /// Events since the last call (for STATUSTEXT and the log).
    pub fn take_events(&mut self) -> Vec<String> {
        std::mem::take(&mut self.events)
    }

    fn param(&self, name: &str, fallback: f64) -> f64 {
        self.params.get(name).unwrap_or(fallback)
    }

    fn offboard_timeout(&self) -> f64 {
        self.param("COM_OF_LOSS_T", 1.0)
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
            .is_some_and(|t| now - t <= self.offboard_timeout())
    }

    /// A command (COMMAND_LONG or COMMAND_INT with its position fields as params 5–7) for
    /// the flight controller itself. NaN in a parameter means "unset", as PX4 reads it.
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
                self.arm_disarm(params, now, s, on_ground, crashed)
            }
            MavCmd::MAV_CMD_DO_SET_MODE => {
                if !params[1].is_finite() {
                    return MavResult::MAV_RESULT_DENIED;
                }
                let sub = if params[2].is_finite() {
                    params[2].round() as u8
                } else {
                    0
                };
                self.set_mode(params[1].round() as u8, sub, now, s)
            }
            MavCmd::MAV_CMD_NAV_TAKEOFF => self.takeoff(params[6], now, s),
            MavCmd::MAV_CMD_NAV_LAND => {
                if !self.armed {
                    return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
                }
                self.enter_land(s);
                MavResult::MAV_RESULT_ACCEPTED
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        }
    }

    fn arm_disarm(
        &mut self,
        params: [f32; 7],
        now: f64,
        s: &State,
        on_ground: bool,
        crashed: bool,
    ) -> MavResult {
        // param1 must round to 0 or 1 (PX4 lroundf's it; NaN is not "unset" here).
        let arm = match params[0].is_finite().then(|| params[0].round()) {
            Some(1.0) => true,
            Some(0.0) => false,
            _ => return MavResult::MAV_RESULT_DENIED,
        };
        let forced = (params[1] - FORCE_MAGIC).abs() < 0.5;
        if arm {
            if crashed {
                return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
            }
            if !self.armed {
                self.armed = true;
                self.armed_at = now;
                self.flown = !on_ground;
                self.landed_since = None;
                // PX4 sets home where it arms.
                self.home = s.p;
                self.events.push("armed".into());
                if self.mode != Mode::Offboard {
                    self.enter_hold(now, s, false);
                }
            }
            MavResult::MAV_RESULT_ACCEPTED
        } else {
            // Disarming in the air needs the force magic number, as on PX4.
            if !on_ground && !crashed && !forced {
                return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
            }
            if self.armed {
                self.armed = false;
                self.events.push("disarmed".into());
            }
            MavResult::MAV_RESULT_ACCEPTED
        }
    }

    /// NAV_TAKEOFF: climb to `altitude` (the world's z: the caller converts param7 from
    /// AMSL) or, when NaN, to MIS_TAKEOFF_ALT above where the vehicle is, then hold
    /// (AUTO_LOITER), as PX4 does.
    fn takeoff(&mut self, altitude: f32, now: f64, s: &State) -> MavResult {
        if !self.armed {
            return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
        }
        let minimum = s.p.z + self.param("MIS_TAKEOFF_ALT", 2.5);
        self.takeoff_altitude = if altitude.is_finite() {
            f64::from(altitude).max(minimum)
        } else {
            minimum
        };
        self.mode = Mode::Takeoff;
        self.hold_target = Vector3::new(s.p.x, s.p.y, self.takeoff_altitude);
        self.hold_yaw = yaw_of(&rotation(&s.q));
        self.hold_since = now;
        self.failsafe = false;
        self.events.push("takeoff".into());
        MavResult::MAV_RESULT_ACCEPTED
    }

    /// Mode change by PX4 main / sub mode numbers; a refused change is TEMPORARILY_REJECTED
    /// (PX4's answer), an unknown mode UNSUPPORTED.
    pub fn set_mode(&mut self, main: u8, sub: u8, now: f64, s: &State) -> MavResult {
        match (main, sub) {
            (px4::MAIN_OFFBOARD, _) => {
                // PX4 refuses offboard unless setpoints are already streaming.
                if !self.setpoint_fresh(now) {
                    return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
                }
                if self.mode != Mode::Offboard {
                    self.events.push("offboard".into());
                }
                self.mode = Mode::Offboard;
                self.failsafe = false;
                MavResult::MAV_RESULT_ACCEPTED
            }
            (px4::MAIN_AUTO, px4::SUB_AUTO_LAND) => {
                self.enter_land(s);
                MavResult::MAV_RESULT_ACCEPTED
            }
            (px4::MAIN_AUTO, px4::SUB_AUTO_TAKEOFF) => self.takeoff(f32::NAN, now, s),
            (px4::MAIN_AUTO, px4::SUB_AUTO_LOITER) => {
                self.enter_hold(now, s, false);
                MavResult::MAV_RESULT_ACCEPTED
            }
            (px4::MAIN_POSCTL, _) => {
                self.enter_hold(now, s, false);
                self.mode = Mode::Position;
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

    /// The offboard-loss failsafe: COM_OBL_RC_ACT after COM_OF_LOSS_T without setpoints.
    /// Land (4) lands at once; terminate and disarm (6, 7) cut the motors; every other
    /// action holds position (we model no RC, no return path and no manual pilot) and, after
    /// `hold_before_land` (the simulator's stand-in for the RC-loss failsafe that follows
    /// without RC), lands.
    fn offboard_lost(&mut self, now: f64, s: &State) {
        let timeout = self.offboard_timeout();
        match self.param("COM_OBL_RC_ACT", 0.0) as i64 {
            4 => {
                self.events.push(format!(
                    "offboard setpoints lost for {timeout:.1} s: landing"
                ));
                self.enter_land(s);
                self.failsafe = true;
            }
            6 | 7 => {
                self.events.push(format!(
                    "offboard setpoints lost for {timeout:.1} s: disarming"
                ));
                self.armed = false;
                self.enter_hold(now, s, true);
            }
            _ => {
                self.events.push(format!(
                    "offboard setpoints lost for {timeout:.1} s: holding position"
                ));
                self.enter_hold(now, s, true);
            }
        }
    }

    /// One control step at the physics rate: the rotor thrusts to command.
    pub fn update(&mut self, now: f64, s: &State, on_ground: bool) -> Vector4<f64> {
        let idle = Vector4::repeat(self.vehicle.thrust_min);
        if self.mode == Mode::Offboard && !self.setpoint_fresh(now) {
            self.offboard_lost(now, s);
        }
        if self.mode == Mode::Hold && self.failsafe && now - self.hold_since > self.hold_before_land
        {
            self.events.push("failsafe: landing".into());
            self.enter_land(s);
            self.failsafe = true;
        }
        if !self.armed {
            return Vector4::zeros();
        }
        self.flown |= !on_ground;
        let preflight = self.param("COM_DISARM_PRFLT", 10.0);
        if !self.flown && preflight > 0.0 && now - self.armed_at > preflight {
            self.armed = false;
            self.events.push(format!(
                "disarmed: no take-off within COM_DISARM_PRFLT ({preflight:.0} s)"
            ));
            return Vector4::zeros();
        }
        if self.mode == Mode::Takeoff && (s.p.z - self.takeoff_altitude).abs() < 0.1 {
            self.events.push("takeoff complete: holding".into());
            let hold = self.hold_target;
            self.enter_hold(now, s, false);
            self.hold_target = hold;
        }
        if on_ground
            && matches!(
                self.mode,
                Mode::Land | Mode::Hold | Mode::Position | Mode::Manual
            )
        {
            if self.mode == Mode::Land || self.flown {
                let since = *self.landed_since.get_or_insert(now);
                // A negative COM_DISARM_LAND disables the automatic disarm, as on PX4.
                let delay = self.param("COM_DISARM_LAND", 2.0);
                if delay >= 0.0 && now - since > delay {
                    self.armed = false;
                    self.failsafe = false;
                    self.events.push("landed: disarmed".into());
                }
            }
            return idle;
        }
        self.landed_since = None;
        match self.mode {
            Mode::Offboard => match self.setpoint {
                Some(Setpoint::Rates { rates, thrust }) => {
                    self.rate_loop(s, &rates, thrust * 4.0 * self.vehicle.thrust_max)
                }
                Some(Setpoint::Rotors(f)) => Vector4::from(f) * self.vehicle.thrust_max,
                Some(Setpoint::Attitude { q, thrust }) => {
                    self.attitude_loop(s, &rotation(&q), thrust * 4.0 * self.vehicle.thrust_max)
                }
                Some(Setpoint::Local(target)) => self.position_loop(
                    s,
                    &PositionGoal {
                        target,
                        max_horizontal: self.param("MPC_XY_VEL_MAX", 12.0),
                        max_up: self.param("MPC_Z_VEL_MAX_UP", 3.0),
                        max_down: self.param("MPC_Z_VEL_MAX_DN", 1.5),
                    },
                ),
                None => idle,
            },
            Mode::Hold | Mode::Manual | Mode::Position | Mode::Takeoff => {
                let max_up = if self.mode == Mode::Takeoff {
                    self.param("MPC_TKO_SPEED", 1.5)
                } else {
                    self.param("MPC_Z_VEL_MAX_UP", 3.0)
                };
                self.position_loop(
                    s,
                    &PositionGoal {
                        target: LocalTarget {
                            position: Some(self.hold_target),
                            yaw: Some(self.hold_yaw),
                            ..LocalTarget::default()
                        },
                        max_horizontal: self.param("MPC_XY_VEL_MAX", 12.0),
                        max_up,
                        max_down: 1.5,
                    },
                )
            }
            Mode::Land => {
                let down = self.param("MPC_LAND_SPEED", 0.7);
                self.position_loop(
                    s,
                    &PositionGoal {
                        target: LocalTarget {
                            velocity: Some(Vector3::new(
                                (self.hold_target.x - s.p.x) * self.gains.position,
                                (self.hold_target.y - s.p.y) * self.gains.position,
                                -down,
                            )),
                            yaw: Some(self.hold_yaw),
                            ..LocalTarget::default()
                        },
                        max_horizontal: 2.0,
                        max_up: down,
                        max_down: down,
                    },
                )
            }
        }
    }

    fn rate_loop(&self, s: &State, rates: &Vector3<f64>, collective: f64) -> Vector4<f64> {
        let w = s.w;
        let torque = self.inertia * ((rates - w) * self.gains.rate) + w.cross(&(self.inertia * w));
        let f = self.alloc_inv * Vector4::new(collective, torque.x, torque.y, torque.z);
        f.map(|x| x.clamp(self.vehicle.thrust_min, self.vehicle.thrust_max))
    }

    /// Attitude → rate loop: rates proportional to the attitude error (SO(3) vee map).
    fn attitude_loop(&self, s: &State, r_des: &Matrix3<f64>, collective: f64) -> Vector4<f64> {
        let r = rotation(&s.q);
        let e = r_des.transpose() * r - r.transpose() * r_des;
        let att_err = 0.5 * Vector3::new(e[(2, 1)], e[(0, 2)], e[(1, 0)]);
        let rates = -att_err * self.gains.attitude;
        self.rate_loop(s, &rates, collective)
    }

    /// Cascaded position → velocity → acceleration → attitude → rate control: a position
    /// target becomes a velocity (P, speed-limited), plus any velocity feed-forward; the
    /// velocity error an acceleration (P), plus any acceleration feed-forward; that sets the
    /// thrust direction and collective, and the heading the rest of the attitude.
    fn position_loop(&self, s: &State, goal: &PositionGoal) -> Vector4<f64> {
        let g = self.vehicle.gravity;
        let t = &goal.target;
        let r = rotation(&s.q);
        let mut acc = t.acceleration.unwrap_or_else(Vector3::zeros);
        if t.position.is_some() || t.velocity.is_some() {
            let mut v_cmd = t.velocity.unwrap_or_else(Vector3::zeros)
                + t.position
                    .map_or_else(Vector3::zeros, |p| (p - s.p) * self.gains.position);
            let horizontal = v_cmd.xy().norm();
            if horizontal > goal.max_horizontal {
                let k = goal.max_horizontal / horizontal;
                v_cmd.x *= k;
                v_cmd.y *= k;
            }
            v_cmd.z = v_cmd.z.clamp(-goal.max_down, goal.max_up);
            acc += (v_cmd - s.v) * self.gains.velocity;
        }
        // Altitude first, as PX4's position controller gives the vertical axis priority
        // (ControlMath): the vertical demand within ±0.8 g, then the horizontal within what
        // a 45° tilt (MPC_TILTMAX_AIR) leaves. Scaling the whole vector instead lets a
        // vehicle braking hard from racing speed sink into the ground.
        acc.z = acc.z.clamp(-0.8 * g, 0.8 * g);
        let horizontal_max = (g + acc.z).max(0.0) * 45f64.to_radians().tan();
        let horizontal = acc.xy().norm();
        if horizontal > horizontal_max {
            let k = horizontal_max / horizontal;
            acc.x *= k;
            acc.y *= k;
        }
        let thrust_vector = acc + Vector3::new(0.0, 0.0, g);
        let thrust_dir = thrust_vector.normalize();
        let collective = self.vehicle.mass * thrust_vector.dot(&r.column(2));
        // Desired attitude: z along the thrust, heading as asked (or kept).
        let yaw = t
            .yaw
            .unwrap_or_else(|| yaw_of(&r) + t.yaw_rate.unwrap_or(0.0) * 0.1);
        let x_c = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
        let y_b = thrust_dir.cross(&x_c).normalize();
        let x_b = y_b.cross(&thrust_dir);
        let r_des = Matrix3::from_columns(&[x_b, y_b, thrust_dir]);
        self.attitude_loop(s, &r_des, collective.max(0.0))
    }
}

#[cfg(test)]
mod tests;
