//! The ground-truth flight log: the true state and the commanded rotor thrusts at a fixed
//! period of simulated time, as CSV. It is what the flight really did, whatever the
//! controller believed; `flightd sim` plots it against the plan.

use crate::fc::FlightController;
use crate::physics::Physics;
use std::fmt::Write;

/// CSV header of [`FlightLog`] (column names are a contract for scripts that read logs).
pub const HEADER: &str = "t,px,py,pz,qw,qx,qy,qz,vx,vy,vz,wx,wy,wz,f1,f2,f3,f4,cmd1,cmd2,cmd3,cmd4,armed,setpoint_t,gates_passed";

pub struct FlightLog {
    period: f64,
    next: f64,
    csv: String,
}

impl FlightLog {
    /// A log that keeps one row per `period` seconds of simulated time (at most one per
    /// physics step).
    pub fn new(period: f64) -> FlightLog {
        FlightLog {
            period: period.max(0.0),
            next: 0.0,
            csv: format!("{HEADER}\n"),
        }
    }

    /// Record the physics if a row is due; `setpoint_t` is when the flight controller last
    /// heard a setpoint (a gap shows a stalled controller or link).
    pub fn record(&mut self, physics: &Physics, fc: &FlightController) {
        let t = physics.time();
        if t + 1e-9 < self.next {
            return;
        }
        self.next = t + self.period;
        let s = physics.state();
        let c = physics.motor_command();
        let _ = write!(self.csv, "{t:.4}");
        for x in
            s.p.iter()
                .chain(&s.q)
                .chain(&s.v)
                .chain(&s.w)
                .chain(&s.f)
                .chain(&c)
        {
            let _ = write!(self.csv, ",{x:.6}");
        }
        let _ = writeln!(
            self.csv,
            ",{},{:.4},{}",
            u8::from(fc.armed()),
            fc.last_setpoint().unwrap_or(f64::NAN),
            physics.gates_passed().len()
        );
    }

    pub fn csv(&self) -> &str {
        &self.csv
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::SimSettings;
    use model::config;
    use nalgebra::Vector3;
    use std::path::Path;

    #[test]
    fn one_row_per_period_with_every_column() {
        let v = config::load_vehicle(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml"),
        )
        .unwrap();
        let mut physics = Physics::new(&v, None, Vector3::zeros(), &SimSettings::default());
        let fc = FlightController::new(
            &v,
            0.02,
            crate::params::Params::px4_defaults(0.5, 10.0, 1),
            1.0,
            nalgebra::Vector3::zeros(),
        );
        let mut log = FlightLog::new(0.01);
        let steps = (0.1 / physics.dt()).round() as usize;
        for _ in 0..steps {
            physics.step();
            log.record(&physics, &fc);
        }
        let lines: Vec<&str> = log.csv().lines().collect();
        assert_eq!(lines[0], HEADER);
        assert!((10..=11).contains(&(lines.len() - 1)), "{}", lines.len());
        let columns = HEADER.split(',').count();
        assert!(lines[1..].iter().all(|l| l.split(',').count() == columns));
    }
}
