//! The simulated world: the full model of `model::dynamics` integrated with RK4 at the
//! physics rate, plus what the planner's model leaves out — first-order motor lag, thrust
//! saturation, model mismatch, wind with gusts, ground contact and solid gate frames.

use crate::settings::SimSettings;
use model::Vehicle;
use model::dynamics::{Dynamics, Input, StateVector};
use model::math::rotation;
use model::rng::Rng;
use model::solid_gate::SolidGate;
use model::state::{State, idx};
use model::track::Track;
use nalgebra::{Matrix3, Vector3, Vector4};

/// Why the flight ended.
#[derive(Clone, Debug, PartialEq)]
pub enum Crash {
    /// Touched the ground too fast or too tilted.
    Ground { speed: f64, tilt_deg: f64 },
    /// Hit the solid frame (or tunnel wall) of a gate.
    GateFrame { gate: String },
    /// The integration produced a non-finite state.
    NonFinite,
}

impl std::fmt::Display for Crash {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Crash::Ground { speed, tilt_deg } => {
                write!(f, "hit the ground at {speed:.2} m/s, tilted {tilt_deg:.0}°")
            }
            Crash::GateFrame { gate } => write!(f, "hit the frame of gate {gate}"),
            Crash::NonFinite => write!(f, "the state became non-finite"),
        }
    }
}

pub struct Physics {
    pub dynamics: Dynamics,
    x: StateVector,
    motor_cmd: Vector4<f64>,
    time: f64,
    dt: f64,
    motor_tau: f64,
    mean_wind: Vector3<f64>,
    gust: Vector3<f64>,
    gust_std: f64,
    gust_tau: f64,
    rng: Rng,
    on_ground: bool,
    crash: Option<Crash>,
    gates: Vec<SolidGate>,
    /// Gate indices of the flown sequence (laps unrolled) and how many have been passed.
    sequence: Vec<usize>,
    /// Gates passed: index into `gates` and time (reserved for the whole sequence: the
    /// world does not allocate as the vehicle flies).
    passed: Vec<(usize, f64)>,
    crash_speed: f64,
    crash_tilt: f64,
    specific_force: Vector3<f64>,
}

impl Physics {
    /// The true vehicle is `nominal` scaled by the mismatch settings; it starts at rest on the
    /// ground at `position` (z is forced to the ground).
    pub fn new(
        nominal: &Vehicle,
        track: Option<&Track>,
        position: Vector3<f64>,
        s: &SimSettings,
    ) -> Physics {
        let truth = nominal.scaled(s.mass_scale, s.inertia_scale, s.drag_scale);
        let mut start = State::at_rest(
            Vector3::new(position.x, position.y, 0.0),
            Vector4::repeat(truth.thrust_min),
        );
        start.q = Vector4::new(1.0, 0.0, 0.0, 0.0);
        let gates: Vec<SolidGate> = track
            .map(|t| t.gates.iter().map(SolidGate::new).collect())
            .unwrap_or_default();
        let sequence: Vec<usize> = track
            .map(|t| (0..t.laps).flat_map(|_| 0..t.gates.len()).collect())
            .unwrap_or_default();
        Physics {
            dynamics: Dynamics::new(truth),
            x: start.to_vector(),
            motor_cmd: Vector4::zeros(),
            time: 0.0,
            dt: 1.0 / s.physics_hz,
            motor_tau: s.motor_time_constant,
            mean_wind: Vector3::from(s.wind),
            gust: Vector3::zeros(),
            gust_std: s.gust_std,
            gust_tau: s.gust_time_constant,
            rng: Rng::new(s.seed.wrapping_add(0x5EED_0001)),
            on_ground: true,
            crash: None,
            gates,
            passed: Vec::with_capacity(sequence.len()),
            sequence,
            crash_speed: s.crash_speed,
            crash_tilt: s.crash_tilt_deg.to_radians(),
            specific_force: Vector3::new(0.0, 0.0, nominal.gravity),
        }
    }

    /// The world's gravity [m/s²].
    pub fn gravity(&self) -> f64 {
        self.dynamics.vehicle.gravity
    }

    pub fn dt(&self) -> f64 {
        self.dt
    }

    pub fn time(&self) -> f64 {
        self.time
    }

    pub fn state(&self) -> State {
        State::from_vector(&self.x)
    }

    pub fn on_ground(&self) -> bool {
        self.on_ground
    }

    pub fn crash(&self) -> Option<&Crash> {
        self.crash.as_ref()
    }

    /// The nearest gate frame to the point `p` and the distance from `p` to it (the vehicle
    /// touches it when the distance is below its collision radius); None without frames.
    pub fn nearest_frame(&self, p: &Vector3<f64>) -> Option<(&str, f64)> {
        self.gates
            .iter()
            .map(|g| (g.name(), g.frame_distance(p)))
            .filter(|(_, d)| d.is_finite())
            .min_by(|a, b| a.1.total_cmp(&b.1))
    }

    /// When a path `(t, p)` (a planned trajectory, say) passes the gates, by the same test as
    /// the flight: the gates of the sequence in order, each passed when its exit plane is
    /// crossed inside the opening.
    pub fn gate_times_along(&self, path: &[(f64, Vector3<f64>)]) -> Vec<(String, f64)> {
        let mut passed = Vec::new();
        for w in path.windows(2) {
            if let Some(&next) = self.sequence.get(passed.len())
                && self.gates[next].passed(&w[0].1, &w[1].1)
            {
                passed.push((self.gates[next].name().to_string(), w[1].0));
            }
        }
        passed
    }

    /// Gates passed so far (name, time), in flight order.
    pub fn gates_passed(&self) -> impl ExactSizeIterator<Item = (&str, f64)> + '_ {
        self.passed.iter().map(|&(i, t)| (self.gates[i].name(), t))
    }

    pub fn gates_total(&self) -> usize {
        self.sequence.len()
    }

    /// Specific force in the body frame (what an accelerometer measures).
    pub fn specific_force(&self) -> Vector3<f64> {
        self.specific_force
    }

    pub fn wind(&self) -> Vector3<f64> {
        self.mean_wind + self.gust
    }

    /// Commanded rotor thrusts [N]; saturated to the true vehicle's range.
    pub fn command_motors(&mut self, thrusts: &Vector4<f64>) {
        let v = &self.dynamics.vehicle;
        self.motor_cmd = thrusts.map(|f| {
            if f.is_finite() {
                f.clamp(v.thrust_min, v.thrust_max)
            } else {
                v.thrust_min
            }
        });
    }

    /// The rotor thrusts [N] last commanded (after saturation).
    pub fn motor_command(&self) -> Vector4<f64> {
        self.motor_cmd
    }

    /// Put the vehicle somewhere (tests and resets).
    pub fn set_state(&mut self, s: &State, on_ground: bool) {
        self.x = s.to_vector();
        self.on_ground = on_ground;
        self.crash = None;
    }

    /// One physics step.
    pub fn step(&mut self) {
        let dt = self.dt;
        if self.crash.is_some() {
            self.time += dt;
            return;
        }
        // Motor lag, discretised exactly; the thrust rate is constant over the step.
        let f = self.x.fixed_rows::<4>(idx::F).into_owned();
        let f_next = if self.motor_tau > 0.0 {
            self.motor_cmd + (f - self.motor_cmd) * (-dt / self.motor_tau).exp()
        } else {
            self.motor_cmd
        };
        let u = Input::from((f_next - f) / dt);

        // Gusts: first-order Gauss-Markov, discretised exactly.
        if self.gust_std > 0.0 {
            let a = (-dt / self.gust_tau).exp();
            let noise = self.rng.gaussian3(self.gust_std * (1.0 - a * a).sqrt());
            self.gust = self.gust * a + noise;
        }
        let wind = self.wind();
        let vehicle = &self.dynamics.vehicle;
        let (m, g) = (vehicle.mass, vehicle.gravity);

        if self.on_ground {
            let r = rotation(&self.x.fixed_rows::<4>(idx::Q).into_owned());
            let lift = f_next.sum() * r[(2, 2)] - m * g;
            if lift <= 0.0 {
                self.x.fixed_rows_mut::<4>(idx::F).copy_from(&f_next);
                self.time += dt;
                self.specific_force = r.transpose() * Vector3::new(0.0, 0.0, g);
                return;
            }
            self.on_ground = false;
        }

        let before = self.x.fixed_rows::<3>(idx::P).into_owned();
        let xdot = self.dynamics.derivative_in_wind(&self.x, &u, &wind);
        self.x = self.dynamics.rk4_in_wind(&self.x, &u, &wind, dt);
        self.time += dt;
        if self.x.iter().any(|v| !v.is_finite()) {
            self.crash = Some(Crash::NonFinite);
            return;
        }
        let q = self.x.fixed_rows::<4>(idx::Q).into_owned();
        let r = rotation(&q);
        let acc = xdot.fixed_rows::<3>(idx::V).into_owned();
        self.specific_force = r.transpose() * (acc + Vector3::new(0.0, 0.0, g));

        let p = self.x.fixed_rows::<3>(idx::P).into_owned();
        if p.z < 0.0 {
            self.touch_down(&r);
        }
        let radius = self.dynamics.vehicle.collision_radius;
        if let Some(gate) = self.gates.iter().find(|gt| gt.collides(&p, radius)) {
            self.crash = Some(Crash::GateFrame {
                gate: gate.name().to_string(),
            });
            return;
        }
        if let Some(&next) = self.sequence.get(self.passed.len())
            && self.gates[next].passed(&before, &p)
        {
            self.passed.push((next, self.time));
        }
    }

    fn touch_down(&mut self, r: &Matrix3<f64>) {
        let v = self.x.fixed_rows::<3>(idx::V).into_owned();
        let tilt = r[(2, 2)].clamp(-1.0, 1.0).acos();
        if v.norm() > self.crash_speed || tilt > self.crash_tilt {
            self.crash = Some(Crash::Ground {
                speed: v.norm(),
                tilt_deg: tilt.to_degrees(),
            });
            self.x[idx::P + 2] = 0.0;
            return;
        }
        // Settle level on the ground, keeping the heading.
        let yaw = r[(1, 0)].atan2(r[(0, 0)]);
        self.x.fixed_rows_mut::<4>(idx::Q).copy_from(&Vector4::new(
            (yaw / 2.0).cos(),
            0.0,
            0.0,
            (yaw / 2.0).sin(),
        ));
        self.x[idx::P + 2] = 0.0;
        self.x.fixed_rows_mut::<3>(idx::V).fill(0.0);
        self.x.fixed_rows_mut::<3>(idx::W).fill(0.0);
        self.on_ground = true;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::config;
    use std::path::Path;

    fn configs() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs")
    }

    fn rpg() -> Vehicle {
        config::load_vehicle(&configs().join("vehicles/rpg.toml")).unwrap()
    }

    fn settle(p: &mut Physics, seconds: f64) {
        for _ in 0..(seconds / p.dt()).round() as usize {
            p.step();
        }
    }

    #[test]
    fn sits_on_the_ground_until_thrust_lifts_it() {
        let v = rpg();
        let mut p = Physics::new(
            &v,
            None,
            Vector3::new(1.0, 2.0, 5.0),
            &SimSettings::default(),
        );
        assert_eq!(p.state().p, Vector3::new(1.0, 2.0, 0.0));
        let hover = v.mass * v.gravity / 4.0;
        p.command_motors(&Vector4::repeat(0.95 * hover));
        settle(&mut p, 1.0);
        assert!(p.on_ground() && p.state().p.z == 0.0 && p.crash().is_none());
        p.command_motors(&Vector4::repeat(1.2 * hover));
        settle(&mut p, 1.0);
        assert!(!p.on_ground() && p.state().p.z > 0.5);
    }

    #[test]
    fn motors_follow_a_first_order_lag_and_saturate() {
        let v = rpg();
        let s = SimSettings {
            motor_time_constant: 0.03,
            ..Default::default()
        };
        let mut p = Physics::new(&v, None, Vector3::zeros(), &s);
        p.command_motors(&Vector4::repeat(100.0)); // saturates at f_max
        settle(&mut p, 0.03);
        let f = p.state().f;
        let expected = v.thrust_max * (1.0 - (-1.0f64).exp());
        assert!((f[0] - expected).abs() < 1e-6, "{} vs {expected}", f[0]);
        settle(&mut p, 0.5);
        assert!((p.state().f[0] - v.thrust_max).abs() < 1e-3);
    }

    #[test]
    fn hard_landing_is_a_crash_and_soft_one_is_not() {
        let v = rpg();
        for (speed, crash) in [(0.5, false), (5.0, true)] {
            let mut p = Physics::new(&v, None, Vector3::zeros(), &SimSettings::default());
            let mut s = State::at_rest(Vector3::new(0.0, 0.0, 0.01), Vector4::zeros());
            s.v.z = -speed;
            p.set_state(&s, false);
            settle(&mut p, 0.1);
            assert_eq!(p.crash().is_some(), crash, "{speed} m/s: {:?}", p.crash());
            assert!(p.state().p.z >= 0.0);
        }
    }

    #[test]
    fn flying_through_the_opening_passes_and_into_the_frame_crashes() {
        let v = rpg();
        let track = config::load_track(&configs().join("tracks/split_s.toml")).unwrap();
        let g = &track.gates[0];
        let axis = g.rotation.column(0).into_owned();
        let up = g.rotation.column(2).into_owned();
        for (offset, expect_pass) in [(0.0, true), (0.725 + 0.1, false)] {
            let mut p = Physics::new(
                &v,
                Some(&track),
                Vector3::zeros(),
                &SimSettings {
                    motor_time_constant: 0.0,
                    ..Default::default()
                },
            );
            let mut s = State::at_rest(
                g.position - axis * 1.0 + up * offset,
                Vector4::repeat(v.mass * v.gravity / 4.0),
            );
            s.v = axis * 5.0;
            p.set_state(&s, false);
            p.command_motors(&s.f);
            settle(&mut p, 0.4);
            assert_eq!(
                p.gates_passed().len(),
                usize::from(expect_pass),
                "offset {offset}: {:?}",
                p.crash()
            );
            assert_eq!(p.crash().is_some(), !expect_pass);
            if !expect_pass {
                assert_eq!(p.crash(), Some(&Crash::GateFrame { gate: "g1".into() }));
            }
        }
    }

    #[test]
    fn wind_pushes_a_hovering_vehicle_downwind() {
        let v = rpg();
        let s = SimSettings {
            wind: [3.0, 0.0, 0.0],
            gust_std: 0.5,
            motor_time_constant: 0.0,
            ..Default::default()
        };
        let mut p = Physics::new(&v, None, Vector3::zeros(), &s);
        let mut st = State::at_rest(
            Vector3::new(0.0, 0.0, 10.0),
            Vector4::repeat(v.mass * v.gravity / 4.0),
        );
        st.f = Vector4::repeat(v.mass * v.gravity / 4.0);
        p.set_state(&st, false);
        p.command_motors(&st.f);
        settle(&mut p, 1.0);
        assert!(p.state().v.x > 0.3, "{}", p.state().v);
    }

    #[test]
    fn same_seed_gives_the_same_run() {
        let v = rpg();
        let s = SimSettings {
            gust_std: 1.0,
            wind: [1.0, -1.0, 0.0],
            ..Default::default()
        };
        let run = || {
            let mut p = Physics::new(&v, None, Vector3::zeros(), &s);
            let mut st = State::at_rest(Vector3::new(0.0, 0.0, 10.0), Vector4::repeat(1.8));
            st.w = Vector3::new(0.1, 0.0, 0.0);
            p.set_state(&st, false);
            p.command_motors(&Vector4::new(1.7, 1.8, 1.75, 1.8));
            settle(&mut p, 2.0);
            p.state().to_vector()
        };
        assert_eq!(run(), run());
    }
}
