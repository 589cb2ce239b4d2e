//! Simulator settings: model mismatch, motors, wind, noise, failsafe and timing. Read from
//! an optional `[sim]` TOML file; every field has a documented default and flags override.

use serde::Deserialize;

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimSettings {
    /// Seed of every random process (wind gusts, measurement noise).
    pub seed: u64,
    /// Physics rate [Hz] (default 1000).
    pub physics_hz: f64,
    /// True vehicle = configured vehicle with these scales (model mismatch; default 1).
    pub mass_scale: f64,
    pub inertia_scale: f64,
    pub drag_scale: f64,
    /// First-order motor time constant [s] (default 0.02; 0 = instantaneous).
    pub motor_time_constant: f64,
    /// Mean wind (world, m/s) and gusts: a first-order Gauss-Markov process per axis with
    /// this standard deviation [m/s] and correlation time [s].
    pub wind: [f64; 3],
    pub gust_std: f64,
    pub gust_time_constant: f64,
    /// Standard deviations of the reported state (position m, velocity m/s, attitude rad,
    /// body rates rad/s); the flight controller's own loops use the true state.
    pub position_noise: f64,
    pub velocity_noise: f64,
    pub attitude_noise: f64,
    pub rate_noise: f64,
    /// Offboard loss: no setpoint for this long [s] starts the failsafe (PX4's COM_OF_LOSS_T,
    /// default 1.0; a parameter the flight controller serves and a client may set) ...
    pub offboard_timeout: f64,
    /// ... which holds position and, after holding this long [s], lands (our stand-in for
    /// PX4's RC-loss failsafe that follows without RC; default 3).
    pub hold_before_land: f64,
    /// PX4's COM_DISARM_PRFLT: an armed vehicle that has not taken off after this long [s]
    /// disarms (default 10; 0 or less: never).
    pub disarm_preflight: f64,
    /// Geodetic position of the world's origin: latitude [deg], longitude [deg], altitude
    /// above mean sea level [m] (default PX4 SITL's, 47.397742, 8.545594, 488).
    pub origin: [f64; 3],
    /// Lockstep: simulated time per received setpoint [s] (default 0.01, a 100 Hz client).
    pub lockstep_step: f64,
    /// Real time: a wake-up later than this [s] behind the wall clock pauses the world for
    /// the rest (the simulator's clock slips) instead of flying the last command blind
    /// through the gap. The host stalling this process is not a flight event; without the
    /// slip, a 200 ms stall of the simulator (seen on these VMs) flies the vehicle 3 m on a
    /// stale command. Default 0.02 (two control periods).
    pub max_catch_up: f64,
    /// Touchdown faster than this [m/s] or more tilted than `crash_tilt_deg` is a crash.
    pub crash_speed: f64,
    pub crash_tilt_deg: f64,
    /// Our MAVLink system id (default 1).
    pub system_id: u8,
    /// Accept commands and setpoints only from these system ids (empty: from anyone).
    pub allowed_system_ids: Vec<u8>,
}

impl Default for SimSettings {
    fn default() -> Self {
        SimSettings {
            seed: 1,
            physics_hz: 1000.0,
            mass_scale: 1.0,
            inertia_scale: 1.0,
            drag_scale: 1.0,
            motor_time_constant: 0.02,
            wind: [0.0; 3],
            gust_std: 0.0,
            gust_time_constant: 2.0,
            position_noise: 0.0,
            velocity_noise: 0.0,
            attitude_noise: 0.0,
            rate_noise: 0.0,
            offboard_timeout: 1.0,
            hold_before_land: 3.0,
            disarm_preflight: 10.0,
            origin: [47.397742, 8.545594, 488.0],
            lockstep_step: 0.01,
            max_catch_up: 0.02,
            crash_speed: 2.0,
            crash_tilt_deg: 45.0,
            system_id: 1,
            allowed_system_ids: Vec::new(),
        }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    sim: SimSettings,
}

impl SimSettings {
    /// Parse a `[sim]` file.
    pub fn from_toml(text: &str) -> Result<SimSettings, String> {
        let f: File = toml::from_str(text).map_err(|e| e.to_string())?;
        f.sim.validate()?;
        Ok(f.sim)
    }

    /// Check every value; the message names the key.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("physics_hz", self.physics_hz),
            ("mass_scale", self.mass_scale),
            ("inertia_scale", self.inertia_scale),
            ("gust_time_constant", self.gust_time_constant),
            ("offboard_timeout", self.offboard_timeout),
            ("lockstep_step", self.lockstep_step),
            ("max_catch_up", self.max_catch_up),
            ("crash_speed", self.crash_speed),
            ("crash_tilt_deg", self.crash_tilt_deg),
        ];
        for (k, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("sim.{k} must be a positive number, got {v}"));
            }
        }
        let non_negative = [
            ("drag_scale", self.drag_scale),
            ("motor_time_constant", self.motor_time_constant),
            ("gust_std", self.gust_std),
            ("position_noise", self.position_noise),
            ("velocity_noise", self.velocity_noise),
            ("attitude_noise", self.attitude_noise),
            ("rate_noise", self.rate_noise),
            ("hold_before_land", self.hold_before_land),
        ];
        for (k, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("sim.{k} must be a non-negative number, got {v}"));
            }
        }
        if !self.disarm_preflight.is_finite() {
            return Err("sim.disarm_preflight must be a number".into());
        }
        let [lat, lon, alt] = self.origin;
        if !((-89.0..=89.0).contains(&lat)
            && (-180.0..=180.0).contains(&lon)
            && (-500.0..=9000.0).contains(&alt))
        {
            return Err(format!(
                "sim.origin must be [latitude within ±89°, longitude within ±180°, altitude -500..9000 m], got {:?}",
                self.origin
            ));
        }
        if self.wind.iter().any(|w| !w.is_finite()) {
            return Err("sim.wind must hold finite numbers".into());
        }
        if self.physics_hz < 100.0 || self.physics_hz > 20_000.0 {
            return Err(format!(
                "sim.physics_hz must be within [100, 20000], got {}",
                self.physics_hz
            ));
        }
        if self.lockstep_step * self.physics_hz < 1.0 - 1e-9 {
            return Err("sim.lockstep_step must be at least one physics step".into());
        }
        Ok(())
    }
}
