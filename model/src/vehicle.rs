//! Vehicle parameters in their validated, ready-to-use form, and the rotor allocation of eq. (2).
//!
//! # Rotor geometry and allocation (paper eq. 2)
//! Each rotor `i` sits at `(x_i, y_i)` in the body frame (FLU) and produces thrust `f_i` along
//! body +z plus a reaction (drag) torque `s_i c f_i` about body z, where `c` is the rotor
//! torque constant and `s_i = ±1` its torque sign (+1: the rotor spins clockwise seen from
//! above, so its drag turns the body counter-clockwise, i.e. about +z). Then
//!
//! ```text
//! f_T = Σ f_i,   τ_x = Σ y_i f_i,   τ_y = −Σ x_i f_i,   τ_z = c Σ s_i f_i.
//! ```
//!
//! The seed paper numbers an X frame as rotor 1 front-left, 2 rear-left, 3 rear-right,
//! 4 front-right, each at `l/√2` on both axes, signs `+, −, +, −`, which gives its eq. (2):
//! `τ = [l/√2 (f1+f2−f3−f4), l/√2 (−f1+f2+f3−f4), c (f1−f2+f3−f4)]`.
//! CPC (and TOGT-Planner's `T_bm`) number rotor 1 front-left, 2 front-right, 3 rear-right,
//! 4 rear-left and use the arm length itself as the x and y lever (no 1/√2); the vehicle
//! files write each rotor position out, so both conventions are explicit data.

use nalgebra::{Matrix3, Matrix4, Vector2, Vector3, Vector4};

/// One rotor: position in the body x-y plane and the sign of its reaction torque.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rotor {
    pub position: Vector2<f64>,
    pub torque_sign: f64,
}

/// Physical and operational parameters of a quadrotor (validated; see `config::vehicle`).
#[derive(Clone, Debug, PartialEq)]
pub struct Vehicle {
    pub name: String,
    /// Mass m [kg].
    pub mass: f64,
    /// Diagonal inertia J [kg m²].
    pub inertia: Vector3<f64>,
    /// Rotor geometry in the order of the thrust vector `f = [f1, f2, f3, f4]`.
    pub rotors: [Rotor; 4],
    /// Rotor torque constant c [m]: reaction torque per newton of thrust.
    pub torque_coefficient: f64,
    /// Linear drag coefficients D = diag(dx, dy, dz) [1/s] in the body frame.
    pub drag: Vector3<f64>,
    /// Single-rotor thrust bounds [N].
    pub thrust_min: f64,
    pub thrust_max: f64,
    /// Single-rotor thrust-rate bound |ḟ_i| ≤ ḟ_max [N/s].
    pub thrust_rate_max: f64,
    /// Body-rate bounds |ω_j| ≤ ω_max,j [rad/s].
    pub body_rate_max: Vector3<f64>,
    /// Radius of the ball that contains the vehicle [m]; gates are shrunk by it.
    pub collision_radius: f64,
    /// Gravitational acceleration g [m/s²].
    pub gravity: f64,
}

impl Vehicle {
    /// Allocation matrix `[f_T, τ_x, τ_y, τ_z]ᵀ = A f` of eq. (2).
    pub fn allocation(&self) -> Matrix4<f64> {
        let mut a = Matrix4::zeros();
        for (i, r) in self.rotors.iter().enumerate() {
            a[(0, i)] = 1.0;
            a[(1, i)] = r.position.y;
            a[(2, i)] = -r.position.x;
            a[(3, i)] = self.torque_coefficient * r.torque_sign;
        }
        a
    }

    /// The 3×4 torque rows of the allocation matrix.
    pub fn torque_allocation(&self) -> nalgebra::Matrix3x4<f64> {
        self.allocation().fixed_view::<3, 4>(1, 0).into_owned()
    }

    /// Inverse allocation `f = A⁻¹ [f_T, τ]`; `None` when the rotor layout is degenerate.
    pub fn allocation_inverse(&self) -> Option<Matrix4<f64>> {
        self.allocation().try_inverse()
    }

    /// Rotor thrusts that hold the vehicle in hover (zero torque, collective = m g).
    pub fn hover_thrusts(&self) -> Option<Vector4<f64>> {
        Some(self.allocation_inverse()? * Vector4::new(self.mass * self.gravity, 0.0, 0.0, 0.0))
    }

    /// Maximum thrust-to-weight ratio `4 f_max / (m g)`.
    pub fn thrust_to_weight(&self) -> f64 {
        4.0 * self.thrust_max / (self.mass * self.gravity)
    }

    pub fn inertia_matrix(&self) -> Matrix3<f64> {
        Matrix3::from_diagonal(&self.inertia)
    }

    /// The same vehicle with mass, inertia and drag scaled (model mismatch in simulation).
    pub fn scaled(&self, mass: f64, inertia: f64, drag: f64) -> Vehicle {
        Vehicle {
            mass: self.mass * mass,
            inertia: self.inertia * inertia,
            drag: self.drag * drag,
            ..self.clone()
        }
    }
}

#[cfg(test)]
pub(crate) mod fixtures {
    use super::*;

    /// The seed paper's RPG vehicle (Table I) with the paper's rotor numbering and a drag guess.
    pub fn rpg() -> Vehicle {
        let a = 0.125 / 2f64.sqrt();
        let rotor = |x: f64, y: f64, s: f64| Rotor {
            position: Vector2::new(x, y),
            torque_sign: s,
        };
        Vehicle {
            name: "rpg".into(),
            mass: 0.7,
            inertia: Vector3::new(2.4e-3, 1.8e-3, 3.7e-3),
            rotors: [
                rotor(a, a, 1.0),
                rotor(-a, a, -1.0),
                rotor(-a, -a, 1.0),
                rotor(a, -a, -1.0),
            ],
            torque_coefficient: 0.033,
            drag: Vector3::new(0.3, 0.3, 0.15),
            thrust_min: 0.0,
            thrust_max: 8.5,
            thrust_rate_max: 250.0,
            body_rate_max: Vector3::new(10.0, 10.0, 6.0),
            collision_radius: 0.2,
            gravity: 9.80665,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_x_layout_reproduces_eq2() {
        let v = fixtures::rpg();
        let f = Vector4::new(1.0, 2.0, 3.0, 4.5);
        let w = v.allocation() * f;
        let l = 0.125 / 2f64.sqrt();
        assert!((w[0] - 10.5).abs() < 1e-12);
        assert!((w[1] - l * (1.0 + 2.0 - 3.0 - 4.5)).abs() < 1e-12);
        assert!((w[2] - l * (-1.0 + 2.0 + 3.0 - 4.5)).abs() < 1e-12);
        assert!((w[3] - 0.033 * (1.0 - 2.0 + 3.0 - 4.5)).abs() < 1e-12);
    }

    #[test]
    fn symmetric_frame_hovers_on_equal_thrusts() {
        let v = fixtures::rpg();
        let h = v.hover_thrusts().unwrap();
        for i in 0..4 {
            assert!((h[i] - v.mass * v.gravity / 4.0).abs() < 1e-12);
        }
    }
}
