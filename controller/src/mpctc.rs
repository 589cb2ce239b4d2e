//! The MPCTC law (paper eq. 60) as a real-time iteration: each tick linearises the full
//! model about the previous plan (or the reference at start-up), builds the QP with the
//! contouring / progress weighting of the position error, solves it warm, and returns the
//! first input as rotor thrusts and as body rates + collective thrust. A standard
//! time-indexed MPC (isotropic position weight, reference at the clock time) is the switchable
//! baseline. All storage is allocated in `new`; `step` allocates nothing.

use crate::discretize::discretize;
use crate::estimator::{EstimatorSettings, ParameterEstimator};
use crate::qp::{Mpc, QpSettings, QpStatus};
use crate::reference::{ClosestPoint, closest_time, contouring_error, reference_nodes};
use model::Vehicle;
pub use model::config::TrackingWeights;
use model::dynamics::{Dynamics, Input, StateVector};
use model::state::{NU as MODEL_NU, NX as MODEL_NX, idx};
use model::trajectory::{Trajectory, TrajectorySample};
use nalgebra::{Matrix3, SMatrix, SVector, Vector3, Vector4};

pub const NX: usize = MODEL_NX;
pub const NU: usize = MODEL_NU;
/// Prediction nodes.
pub const HORIZON: usize = 20;

/// Weights and timing (eq. 60), with defaults.
#[derive(Clone, Debug)]
pub struct MpctcSettings {
    /// Node spacing of the prediction [s] (default 0.03: a 0.6 s horizon). Stage 3's nodes
    /// are at most 30 ms apart and its thrust rates switch sign from node to node on the
    /// bang-bang arcs; a prediction that holds an input for 50 ms cannot follow them (the
    /// time-optimal split_s plan hit a gate frame in-process with MPCTC and with the standard
    /// MPC at 0.05, and flies through every gate at 0.03). Stage-2 plans fly as well or better.
    pub dt: f64,
    /// Control period [s] (default 0.01).
    pub period: f64,
    /// Q_l, Q_c, Q_q, Q_v, Q_ω, Q_f, Q_u and the clock pull, from `[flightd.controller.weights]`
    /// (defaults in [`TrackingWeights`]).
    pub weights: TrackingWeights,
    /// Below this reference speed the previous tangent is kept [m/s] (default 0.5).
    pub min_speed: f64,
    /// Samples the closest-point search may move per tick (default 100).
    pub search_window: usize,
    /// Standard time-indexed MPC instead of MPCTC.
    pub baseline: bool,
    /// First-order motor time constant [s] the commands compensate (default 0: none).
    pub motor_time_constant: f64,
    /// How far ahead along the prediction the body-rate command is taken [s] (default 0.05:
    /// a PX4-like P rate loop at 60 1/s behind 20 ms motors; [`MpctcSettings::rate_lead_for`]
    /// gives it for known motors).
    pub rate_lead: f64,
    /// Estimate the thrust-to-mass ratio and the drag scale online and predict with them
    /// (default on; see [`crate::estimator`]).
    pub adapt: bool,
    pub estimator: EstimatorSettings,
    pub qp: QpSettings,
}

impl MpctcSettings {
    /// The body-rate lead for motors of time constant `tau` [s] behind the flight
    /// controller's rate loop: 20 ms for the loop plus 1.5 τ. Calibrated on split_s in the
    /// lockstep simulator (its rate loop is PX4's P loop at 60 1/s): the best leads over
    /// 5 ms steps were 20, 30, 50, 70 and ≥ 80 ms for τ = 0, 10, 20, 30 and 40 ms, and a
    /// lead 20 ms off the best doubles the contouring error or crashes (τ = 0 at 50 ms:
    /// 0.049 m mean, 0.43 m max against 0.007 / 0.033 m at 20 ms).
    pub fn rate_lead_for(tau: f64) -> f64 {
        0.02 + 1.5 * tau.max(0.0)
    }
}

impl Default for MpctcSettings {
    fn default() -> Self {
        MpctcSettings {
            dt: 0.03,
            period: 0.01,
            weights: TrackingWeights::default(),
            min_speed: 0.5,
            search_window: 100,
            baseline: false,
            motor_time_constant: 0.0,
            rate_lead: 0.05,
            adapt: true,
            estimator: EstimatorSettings::default(),
            qp: QpSettings {
                max_iterations: 10,
                tolerance: 1e-6,
                ..QpSettings::default()
            },
        }
    }
}

/// What one tick produced.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Command {
    /// Rotor thrusts to command [N].
    pub rotor_thrusts: Vector4<f64>,
    /// Where the motors will be at the next tick (the thrusts to put in the next state
    /// estimate; equal to `rotor_thrusts` without a motor model).
    pub expected_thrusts: Vector4<f64>,
    pub body_rates: Vector3<f64>,
    pub collective: f64,
    pub lag_error: f64,
    pub contour_error: f64,
    pub status: QpStatus,
    pub iterations: usize,
    /// False when the input was rejected (non-finite) and the last command is held.
    pub fresh: bool,
}

pub struct Mpctc {
    pub settings: MpctcSettings,
    dynamics: Dynamics,
    vehicle: Vehicle,
    qp: Mpc<NX, NU, HORIZON>,
    closest: ClosestPoint,
    refs: [TrajectorySample; HORIZON + 1],
    /// Clock time minus the closest point's time, clamped to ±`catch_up_s` (0 for the baseline).
    behind: f64,
    tangent: Vector3<f64>,
    last: Option<Command>,
    warm: bool,
    estimator: ParameterEstimator,
    /// The previous tick's state estimate and clock time (for the estimator).
    previous: Option<(StateVector, f64)>,
}

impl Mpctc {
    pub fn new(vehicle: &Vehicle, settings: MpctcSettings) -> Mpctc {
        let dynamics = Dynamics::new(vehicle.clone());
        let mut qp = Mpc::new(settings.qp);
        let d = qp.data_mut();
        d.a_rows = crate::discretize::skyline();
        for k in 0..HORIZON {
            d.u_lo[k] = SVector::repeat(-vehicle.thrust_rate_max);
            d.u_hi[k] = SVector::repeat(vehicle.thrust_rate_max);
        }
        for k in 1..=HORIZON {
            for i in 0..4 {
                d.x_lo[k][idx::F + i] = vehicle.thrust_min;
                d.x_hi[k][idx::F + i] = vehicle.thrust_max;
            }
            for i in 0..3 {
                d.x_lo[k][idx::W + i] = -vehicle.body_rate_max[i];
                d.x_hi[k][idx::W + i] = vehicle.body_rate_max[i];
            }
        }
        let zero = TrajectorySample {
            t: 0.0,
            state: model::State::at_rest(Vector3::zeros(), Vector4::zeros()),
            input: Vector4::zeros(),
        };
        Mpctc {
            settings: settings.clone(),
            dynamics,
            vehicle: vehicle.clone(),
            qp,
            closest: ClosestPoint::new(),
            refs: [zero; HORIZON + 1],
            behind: 0.0,
            tangent: Vector3::x(),
            last: None,
            warm: false,
            estimator: ParameterEstimator::new(vehicle, settings.estimator),
            previous: None,
        }
    }

    /// Start again on a new trajectory (closest-point search from its start).
    pub fn reset(&mut self) {
        self.closest.reset(0);
        self.warm = false;
    }

    /// Fly a new trajectory that continues the current one (a replan): the closest-point
    /// search restarts at its start, the QP stays warm (its previous plan is still the best
    /// linearisation point), so the command does not jump.
    pub fn retarget(&mut self) {
        self.closest.reset(0);
    }

    /// Where the model (with the online estimate's mass and drag) carries `x` in `dt`
    /// seconds: the state a latency-late command will meet. The body rates and the
    /// collective thrust are held (the flight controller's rate loop holds the rates it was
    /// last sent; the law's expected rotor torques, integrated blind, would spin the
    /// prediction up). Steps of at most 10 ms; fixed-size, no allocation.
    pub fn predict(&self, x: &StateVector, dt: f64) -> StateVector {
        let steps = (dt / 0.01).ceil().clamp(1.0, 50.0) as usize;
        let h = dt / steps as f64;
        let mut y = *x;
        let f = y.fixed_rows::<4>(idx::F).into_owned();
        // Equal rotor thrusts of the same sum: the collective without torque.
        y.fixed_rows_mut::<4>(idx::F).fill(f.sum() / 4.0);
        for _ in 0..steps {
            let w = y.fixed_rows::<3>(idx::W).into_owned();
            y = self.dynamics.rk4(&y, &Input::zeros(), h);
            y.fixed_rows_mut::<3>(idx::W).copy_from(&w);
        }
        y.fixed_rows_mut::<4>(idx::F).copy_from(&f);
        y
    }

    /// The online parameter estimate: (mass the model uses [kg], drag scale).
    pub fn estimated_parameters(&self) -> (f64, f64) {
        (self.estimator.mass(), self.estimator.drag_scale())
    }

    fn hold(&self) -> Command {
        let hover = self.vehicle.hover_thrusts().unwrap_or_else(Vector4::zeros);
        let mut c = self.last.unwrap_or(Command {
            rotor_thrusts: hover,
            expected_thrusts: hover,
            body_rates: Vector3::zeros(),
            collective: hover.sum(),
            lag_error: 0.0,
            contour_error: 0.0,
            status: QpStatus::NumericalError,
            iterations: 0,
            fresh: false,
        });
        c.fresh = false;
        c
    }

    /// One tick: state estimate `x` (its thrusts are the last commanded ones), the reference,
    /// and the clock time on the reference (used by the baseline and for the first search).
    pub fn step(&mut self, x: &StateVector, traj: &Trajectory, t_now: f64) -> Command {
        if !x.iter().all(|v| v.is_finite()) || traj.samples.len() < 2 {
            return self.hold();
        }
        let s = self.settings.clone();
        if s.adapt {
            if let Some((previous, t_previous)) = self.previous
                && self.estimator.update(&previous, x, t_now - t_previous)
            {
                self.dynamics
                    .set_mass_and_drag(self.estimator.mass(), self.estimator.drag());
            }
            self.previous = Some((*x, t_now));
        }
        let p = x.fixed_rows::<3>(idx::P).into_owned();
        let t0 = if s.baseline {
            t_now
        } else {
            let i = self.closest.update(&traj.samples, &p, s.search_window);
            let t = closest_time(&traj.samples, i, &p);
            // Where the reference stands still (hover before a race, a pause) every sample is
            // equally close and the search cannot advance: follow the clock there, so the
            // reference moves on when the trajectory does.
            if traj.samples[i].state.v.norm() < s.min_speed && t_now > t {
                let t = t_now.min(traj.duration());
                self.closest
                    .reset(((t / traj.dt) as usize).min(traj.samples.len() - 1));
                t
            } else {
                t
            }
        };
        self.behind = if s.baseline {
            0.0
        } else {
            // Up to `catch_up_s` behind (or ahead of) the clock, the progress target of every node
            // moves along the path by the reference speed times the lag, so that Q_l pulls the
            // vehicle back onto the schedule along the path, not across it. The paper's pure
            // MPCTC (0) re-anchors at the closest point and never makes up a delay: under the
            // controller issue's mismatch it fell 0.02–0.04 s behind, a time-indexed error of
            // 0.415 m mean and 0.81 m max at split_s speeds, while contouring 0.018 m.
            // (`max(0)` also turns a NaN setting into 0: `clamp` panics on a NaN bound.)
            let c = s.weights.catch_up_s.max(0.0);
            let lag = (t_now.min(traj.duration()) - t0).clamp(-c, c);
            if lag.is_finite() { lag } else { 0.0 }
        };
        reference_nodes(traj, t0, s.dt, &mut self.refs);
        let err = contouring_error(
            &p,
            &self.refs[0].state.p,
            &self.refs[0].state.v,
            s.min_speed,
            &mut self.tangent,
        );

        let mut xbar = *x;
        let h = s.dt;
        for k in 0..HORIZON {
            // Linearise about the previous plan (not shifted: a tick is a fifth of a node), or
            // the reference inputs at start-up.
            let ubar: Input = if self.warm {
                self.qp.u()[k]
            } else {
                Input::from(self.refs[k].input)
            };
            let (a, _) = self.dynamics.jacobians(&xbar, &ubar);
            // Sensitivities by the exponential's series (see `discretize`); the nominal
            // prediction is the exact RK4 step.
            let (ad, bd) = discretize(&a, h);
            let next = self.dynamics.rk4(&xbar, &ubar, h);
            let d = self.qp.data_mut();
            d.a[k] = ad;
            d.b[k] = bd;
            d.c[k] = next - ad * xbar - bd * ubar;
            // Keep the linearisation point physical: an open-loop rollout of planned inputs may
            // leave the thrust and rate limits (or diverge) far from where the QP will end up.
            xbar = if next.iter().all(|v| v.is_finite()) {
                next
            } else {
                self.refs[k + 1].state.to_vector()
            };
            for i in 0..4 {
                xbar[idx::F + i] =
                    xbar[idx::F + i].clamp(self.vehicle.thrust_min, self.vehicle.thrust_max);
            }
            for i in 0..3 {
                xbar[idx::W + i] = xbar[idx::W + i].clamp(
                    -self.vehicle.body_rate_max[i],
                    self.vehicle.body_rate_max[i],
                );
            }
        }
        // x0 first: the cost picks the reference quaternion's sign nearest to it.
        self.qp.data_mut().x0 = *x;
        self.build_cost();
        if self.qp.check().is_err() {
            return self.hold();
        }
        let status = if self.warm {
            self.qp.solve_warm()
        } else {
            self.qp.solve()
        };
        if status == QpStatus::NumericalError {
            self.warm = false;
            return self.hold();
        }
        self.warm = true;
        let u0 = self.qp.u()[0];
        let f = x.fixed_rows::<4>(idx::F).into_owned();
        let period = s.period.min(s.dt);
        let wanted = f + u0 * period;
        // With first-order motors, command the thrust that brings the (lagging) motors to the
        // wanted thrust within one period, and predict where they will be.
        let (thrusts, expected) = if s.motor_time_constant > 0.0 {
            let reach = 1.0 - (-period / s.motor_time_constant).exp();
            let command = (f + (wanted - f) / reach)
                .map(|v| v.clamp(self.vehicle.thrust_min, self.vehicle.thrust_max));
            (command, f + (command - f) * reach)
        } else {
            let command = wanted.map(|v| v.clamp(self.vehicle.thrust_min, self.vehicle.thrust_max));
            (command, command)
        };
        // The body rates the plan reaches `rate_lead` ahead (node 0 is the measured state): a
        // flight controller's rate loop and motors lag its setpoint, so it must lead.
        let lead = (s.rate_lead / s.dt).clamp(0.0, HORIZON as f64);
        let i = (lead.floor() as usize).min(HORIZON - 1);
        let wa = self.qp.x()[i].fixed_rows::<3>(idx::W).into_owned();
        let wb = self.qp.x()[i + 1].fixed_rows::<3>(idx::W).into_owned();
        let rates = wa + (wb - wa) * (lead - i as f64);
        let cmd = Command {
            rotor_thrusts: thrusts,
            expected_thrusts: expected,
            body_rates: rates,
            collective: expected.sum(),
            lag_error: err.lag.norm(),
            contour_error: err.contour.norm(),
            status,
            iterations: self.qp.iterations(),
            fresh: true,
        };
        self.last = Some(cmd);
        cmd
    }

    /// Eq. (60): quadratic tracking costs around the reference nodes.
    #[allow(clippy::needless_range_loop)] // k indexes the references and three QP arrays alike
    fn build_cost(&mut self) {
        // Disjoint borrows: no per-tick copies of the settings or the reference nodes.
        let Mpctc {
            settings: s,
            refs,
            behind,
            tangent,
            qp,
            ..
        } = self;
        let tangent = *tangent;
        let d = qp.data_mut();
        for k in 0..=HORIZON {
            let r = &refs[k].state;
            // Position: progress along the tangent, contouring across it (the baseline weighs
            // both alike). The progress target sits `behind` seconds further along the path.
            let (w_pos, ahead): (Matrix3<f64>, Vector3<f64>) = if s.baseline {
                (Matrix3::identity() * s.weights.q_contour, Vector3::zeros())
            } else {
                let t = if r.v.norm() > s.min_speed {
                    r.v.normalize()
                } else {
                    tangent
                };
                (
                    t * t.transpose() * s.weights.q_lag
                        + (Matrix3::identity() - t * t.transpose()) * s.weights.q_contour,
                    r.v * *behind,
                )
            };
            // Written in place: the QP's 17 × 17 blocks are too big to build and copy per node.
            let q = &mut d.q[k];
            q.fill(0.0);
            q.fixed_view_mut::<3, 3>(idx::P, idx::P).copy_from(&w_pos);
            for i in 0..4 {
                q[(idx::Q + i, idx::Q + i)] = s.weights.q_attitude;
                q[(idx::F + i, idx::F + i)] = s.weights.q_thrust;
            }
            for i in 0..3 {
                q[(idx::V + i, idx::V + i)] = s.weights.q_velocity;
                q[(idx::W + i, idx::W + i)] = s.weights.q_rate;
            }
            let mut xr = r.to_vector();
            for i in 0..3 {
                xr[idx::P + i] += ahead[i];
            }
            // q and −q are the same attitude: track the sign nearest to the prediction.
            let qk: SVector<f64, 4> = if k == 0 {
                d.x0.fixed_rows::<4>(idx::Q).into_owned()
            } else {
                xr.fixed_rows::<4>(idx::Q).into_owned()
            };
            if qk.dot(&xr.fixed_rows::<4>(idx::Q)) < 0.0 {
                let neg = -xr.fixed_rows::<4>(idx::Q).into_owned();
                xr.fixed_rows_mut::<4>(idx::Q).copy_from(&neg);
            }
            d.qv[k] = -(d.q[k] * xr);
            if k < HORIZON {
                d.r[k] = SMatrix::identity() * s.weights.q_input;
                d.rv[k] = -(refs[k].input * s.weights.q_input);
                d.s[k] = SMatrix::zeros();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::state::State;
    use model::trajectory::Trajectory;

    use crate::test_support::rpg;

    fn hover_reference(v: &Vehicle, p: Vector3<f64>, seconds: f64) -> Trajectory {
        let hover = v.hover_thrusts().unwrap();
        let samples = (0..=(seconds / 0.01) as usize)
            .map(|k| TrajectorySample {
                t: k as f64 * 0.01,
                state: State::at_rest(p, hover),
                input: Vector4::zeros(),
            })
            .collect();
        Trajectory::from_samples(samples, 0.01)
    }

    #[test]
    fn prediction_keeps_a_hover_in_place_and_carries_a_turning_vehicle_on_its_rates() {
        let v = rpg();
        let law = Mpctc::new(&v, MpctcSettings::default());
        let p = Vector3::new(1.0, -2.0, 3.0);
        let hover = State::at_rest(p, v.hover_thrusts().unwrap()).to_vector();
        let ahead = law.predict(&hover, 0.04);
        assert!((ahead - hover).norm() < 1e-9, "hover is an equilibrium");
        // At 10 m/s, yawing at 2 rad/s, with the rotors' torques unbalanced: the position
        // moves on by v·dt, the rates are held (not spun up by the torques), the thrusts
        // come back as they were, the quaternion stays unit.
        let mut x = hover;
        x.fixed_rows_mut::<3>(idx::V)
            .copy_from(&Vector3::new(10.0, 0.0, 0.0));
        x.fixed_rows_mut::<3>(idx::W)
            .copy_from(&Vector3::new(0.0, 0.0, 2.0));
        x[idx::F] += 0.5;
        let y = law.predict(&x, 0.05);
        assert!((y[idx::P] - (p.x + 0.5)).abs() < 0.01, "{}", y[idx::P]);
        assert_eq!(y.fixed_rows::<3>(idx::W), x.fixed_rows::<3>(idx::W));
        assert_eq!(y.fixed_rows::<4>(idx::F), x.fixed_rows::<4>(idx::F));
        assert!((y.fixed_rows::<4>(idx::Q).norm() - 1.0).abs() < 1e-9);
        let yaw = 2.0 * y[idx::Q + 3].atan2(y[idx::Q]);
        assert!((yaw - 0.1).abs() < 1e-6, "{yaw}");
    }

    #[test]
    fn hover_gives_zero_error_hover_thrust_and_no_drift() {
        let v = rpg();
        let p = Vector3::new(1.0, -2.0, 3.0);
        let traj = hover_reference(&v, p, 5.0);
        let dyn_ = Dynamics::new(v.clone());
        let mut law = Mpctc::new(&v, MpctcSettings::default());
        let mut x = State::at_rest(p, v.hover_thrusts().unwrap()).to_vector();
        for tick in 0..200 {
            let cmd = law.step(&x, &traj, tick as f64 * 0.01);
            assert!(cmd.fresh && cmd.status != QpStatus::NumericalError);
            // Thrust rates that reach the commanded thrusts over the period.
            let f = x.fixed_rows::<4>(idx::F).into_owned();
            let u = (cmd.rotor_thrusts - f) / 0.01;
            for _ in 0..10 {
                x = dyn_.rk4(&x, &u, 0.001);
            }
            assert!(
                (cmd.rotor_thrusts - v.hover_thrusts().unwrap()).amax() < 1e-3,
                "tick {tick}: {}",
                cmd.rotor_thrusts
            );
        }
        let drift = (x.fixed_rows::<3>(idx::P).into_owned() - p).norm();
        assert!(drift < 1e-4, "drift {drift}");
    }

    #[test]
    fn recovers_from_an_offset_towards_the_reference() {
        let v = rpg();
        let p = Vector3::new(0.0, 0.0, 2.0);
        let traj = hover_reference(&v, p, 10.0);
        let dyn_ = Dynamics::new(v.clone());
        let mut law = Mpctc::new(&v, MpctcSettings::default());
        let mut x = State::at_rest(p + Vector3::new(0.5, -0.3, 0.2), v.hover_thrusts().unwrap())
            .to_vector();
        for tick in 0..300 {
            let cmd = law.step(&x, &traj, tick as f64 * 0.01);
            let f = x.fixed_rows::<4>(idx::F).into_owned();
            let u = (cmd.rotor_thrusts - f) / 0.01;
            for _ in 0..10 {
                x = dyn_.rk4(&x, &u, 0.001);
            }
        }
        let err = (x.fixed_rows::<3>(idx::P).into_owned() - p).norm();
        assert!(err < 0.05, "error after 3 s: {err}");
    }

    /// A vehicle on the path but `delay` behind the clock, flown for 4 s along a 1 m/s line:
    /// the distance to the clock's reference point at the end.
    fn error_to_the_clock_after_a_delay(catch_up: f64, delay: f64) -> f64 {
        let v = rpg();
        let hover = v.hover_thrusts().unwrap();
        let line = |t: f64| Vector3::new(t, 0.0, 2.0);
        let samples = (0..=1000)
            .map(|k| {
                let t = k as f64 * 0.01;
                let mut state = State::at_rest(line(t), hover);
                state.v = Vector3::x();
                TrajectorySample {
                    t,
                    state,
                    input: Vector4::zeros(),
                }
            })
            .collect();
        let traj = Trajectory::from_samples(samples, 0.01);
        let dyn_ = Dynamics::new(v.clone());
        let settings = MpctcSettings {
            weights: TrackingWeights {
                catch_up_s: catch_up,
                ..TrackingWeights::default()
            },
            ..MpctcSettings::default()
        };
        let mut law = Mpctc::new(&v, settings);
        let mut x = State::at_rest(line(0.0), hover).to_vector();
        x[idx::V] = 1.0;
        let ticks = 400;
        for tick in 0..ticks {
            let cmd = law.step(&x, &traj, delay + tick as f64 * 0.01);
            let f = x.fixed_rows::<4>(idx::F).into_owned();
            let u = (cmd.rotor_thrusts - f) / 0.01;
            for _ in 0..10 {
                x = dyn_.rk4(&x, &u, 0.001);
            }
        }
        (x.fixed_rows::<3>(idx::P).into_owned() - line(delay + ticks as f64 * 0.01)).norm()
    }

    #[test]
    fn catches_up_with_the_clock_along_the_path_when_behind() {
        // The paper's pure MPCTC re-anchors at the closest point and keeps the delay.
        let pure = error_to_the_clock_after_a_delay(0.0, 0.3);
        assert!(pure > 0.25, "pure MPCTC made up the delay: {pure} m");
        let pulled = error_to_the_clock_after_a_delay(0.1, 0.3);
        assert!(pulled < 0.05, "still {pulled} m from the clock's reference");
    }

    #[test]
    fn non_finite_state_holds_the_last_command() {
        let v = rpg();
        let traj = hover_reference(&v, Vector3::new(0.0, 0.0, 1.0), 2.0);
        let mut law = Mpctc::new(&v, MpctcSettings::default());
        let x = State::at_rest(Vector3::new(0.0, 0.0, 1.0), v.hover_thrusts().unwrap()).to_vector();
        let good = law.step(&x, &traj, 0.0);
        let mut bad = x;
        bad[3] = f64::NAN;
        let held = law.step(&bad, &traj, 0.01);
        assert!(!held.fresh);
        assert_eq!(held.rotor_thrusts, good.rotor_thrusts);
    }
}

#[cfg(test)]
mod prediction {
    use super::*;
    use model::config;
    use model::state::State;
    use std::path::Path;

    #[test]
    fn qp_prediction_stays_close_to_the_nonlinear_model() {
        let v = config::load_vehicle(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml"),
        )
        .unwrap();
        let p = Vector3::new(0.0, 0.0, 2.0);
        let hover = v.hover_thrusts().unwrap();
        let samples = (0..=500)
            .map(|k| TrajectorySample {
                t: k as f64 * 0.01,
                state: State::at_rest(p, hover),
                input: Vector4::zeros(),
            })
            .collect();
        let traj = Trajectory::from_samples(samples, 0.01);
        let mut law = Mpctc::new(&v, MpctcSettings::default());
        let x0 = State::at_rest(p + Vector3::new(0.5, -0.3, 0.2), hover).to_vector();
        let _ = law.step(&x0, &traj, 0.0);
        let dyn_ = Dynamics::new(v.clone());
        let mut x = x0;
        for k in 0..HORIZON {
            x = dyn_.rk4(&x, &law.qp.u()[k], law.settings.dt);
            let pred = law.qp.x()[k + 1];
            let gap = (pred.fixed_rows::<3>(idx::P) - x.fixed_rows::<3>(idx::P)).norm();
            // The QP's linear model drifts from the nonlinear one only slowly over the horizon.
            assert!(
                gap < 0.02 * (k + 1) as f64,
                "node {k}: predicted position off by {gap} m"
            );
        }
    }
}
