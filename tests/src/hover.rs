//! A simple position-hold law for SITL tests: PD on position to a thrust vector, P on the
//! attitude error to body rates, and (for rotor commands) P on the rate error to torques.

use hal::Command;
use hal::messages::ReportedState;
use model::Vehicle;
use model::math::rotation;
use nalgebra::{Matrix3, Vector3, Vector4};

pub struct HoverLaw {
    pub target: Vector3<f64>,
    vehicle: Vehicle,
}

impl HoverLaw {
    pub fn new(vehicle: &Vehicle, target: Vector3<f64>) -> HoverLaw {
        HoverLaw {
            target,
            vehicle: vehicle.clone(),
        }
    }

    /// Body rates (FLU) and collective thrust [N].
    pub fn rates(&self, s: &ReportedState) -> (Vector3<f64>, f64) {
        let g = self.vehicle.gravity;
        let mut acc = (self.target - s.p) * 4.0 - s.v * 3.0;
        if acc.norm() > 5.0 {
            acc *= 5.0 / acc.norm();
        }
        let thrust = (acc + Vector3::new(0.0, 0.0, g)) * self.vehicle.mass;
        let z_des = thrust.normalize();
        let x_c = Vector3::x();
        let y_des = z_des.cross(&x_c).normalize();
        let r_des = Matrix3::from_columns(&[y_des.cross(&z_des), y_des, z_des]);
        let r = rotation(&s.q);
        let e = r_des.transpose() * r - r.transpose() * r_des;
        let att = 0.5 * Vector3::new(e[(2, 1)], e[(0, 2)], e[(1, 0)]);
        (-att * 8.0, thrust.dot(&r.column(2)).max(0.0))
    }

    pub fn rates_command(&self, s: &ReportedState) -> Command {
        let (rates, collective) = self.rates(s);
        Command::RatesThrust { rates, collective }
    }

    /// Rotor thrusts with our own rate loop at the command rate.
    pub fn rotor_command(&self, s: &ReportedState) -> Command {
        let (rates, collective) = self.rates(s);
        let j = self.vehicle.inertia_matrix();
        let torque = j * ((rates - s.w) * 12.0) + s.w.cross(&(j * s.w));
        let inv = self
            .vehicle
            .allocation_inverse()
            .unwrap_or_else(nalgebra::Matrix4::zeros);
        let f = inv * Vector4::new(collective, torque.x, torque.y, torque.z);
        Command::RotorThrusts(f.map(|x| x.clamp(self.vehicle.thrust_min, self.vehicle.thrust_max)))
    }
}
