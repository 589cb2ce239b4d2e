//! `[vehicle]` files: mass, inertia, rotor layout, limits.

use super::span::KeyPath;
use super::{ConfigError, Source, Validator};
use crate::vehicle::{Rotor, Vehicle};
use nalgebra::{Vector2, Vector3};
use serde::Deserialize;

/// Standard gravity [m/s²], the default of `gravity`.
pub const STANDARD_GRAVITY: f64 = 9.80665;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    vehicle: Section,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Section {
    name: String,
    mass: f64,
    #[serde(deserialize_with = "super::exact::exact")]
    inertia: [f64; 3],
    torque_coefficient: f64,
    #[serde(default, deserialize_with = "super::exact::exact")]
    drag: [f64; 3],
    thrust_min: f64,
    thrust_max: f64,
    thrust_rate_max: f64,
    #[serde(deserialize_with = "super::exact::exact")]
    body_rate_max: [f64; 3],
    #[serde(default)]
    collision_radius: f64,
    #[serde(default = "default_gravity")]
    gravity: f64,
    rotor: Vec<RotorSection>,
}

fn default_gravity() -> f64 {
    STANDARD_GRAVITY
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RotorSection {
    #[serde(deserialize_with = "super::exact::exact")]
    position: [f64; 2],
    torque_sign: i8,
}

pub(crate) fn parse(source: &Source) -> Result<Vehicle, ConfigError> {
    let file: File = source.deserialize()?;
    let s = file.vehicle;
    let v = Validator { source };
    let root = KeyPath::default().key("vehicle");
    let k = |name: &str| root.key(name);

    v.non_empty(&k("name"), &s.name)?;
    // Plausible ranges span a 20 g micro quadrotor to a 1000 kg cargo one.
    v.plausible(&k("mass"), s.mass, 1e-3, 1e3, "kg")?;
    for (i, j) in s.inertia.iter().enumerate() {
        v.plausible(&k("inertia").index(i), *j, 1e-8, 1e3, "kg m²")?;
    }
    let inertia = Vector3::from(s.inertia);
    v.positive_up_to(&k("torque_coefficient"), s.torque_coefficient, 1.0, "m")?;
    for (i, d) in s.drag.iter().enumerate() {
        v.plausible(&k("drag").index(i), *d, 0.0, 100.0, "1/s")?;
    }
    v.plausible(&k("thrust_min"), s.thrust_min, 0.0, 1e4, "N")?;
    v.positive_up_to(&k("thrust_max"), s.thrust_max, 1e4, "N")?;
    if s.thrust_min >= s.thrust_max {
        return Err(v.fail(
            &k("thrust_max"),
            format!(
                "must exceed thrust_min ({:?} N), got {:?} N",
                s.thrust_min, s.thrust_max
            ),
        ));
    }
    v.positive_up_to(&k("thrust_rate_max"), s.thrust_rate_max, 1e6, "N/s")?;
    for (i, w) in s.body_rate_max.iter().enumerate() {
        v.positive_up_to(&k("body_rate_max").index(i), *w, 100.0, "rad/s")?;
    }
    let body_rate_max = Vector3::from(s.body_rate_max);
    v.plausible(&k("collision_radius"), s.collision_radius, 0.0, 10.0, "m")?;
    v.plausible(&k("gravity"), s.gravity, 0.1, 100.0, "m/s²")?;

    if s.rotor.len() != 4 {
        return Err(v.fail(
            &k("rotor"),
            format!(
                "a quadrotor needs exactly 4 [[vehicle.rotor]] entries, got {}",
                s.rotor.len()
            ),
        ));
    }
    let mut rotors = [Rotor {
        position: Vector2::zeros(),
        torque_sign: 1.0,
    }; 4];
    for (i, r) in s.rotor.iter().enumerate() {
        let p = k("rotor").index(i);
        v.plausible(&p.key("position").index(0), r.position[0], -10.0, 10.0, "m")?;
        v.plausible(&p.key("position").index(1), r.position[1], -10.0, 10.0, "m")?;
        if r.torque_sign != 1 && r.torque_sign != -1 {
            return Err(v.fail(
                &p.key("torque_sign"),
                format!("must be 1 or -1, got {}", r.torque_sign),
            ));
        }
        rotors[i] = Rotor {
            position: Vector2::from(r.position),
            torque_sign: f64::from(r.torque_sign),
        };
    }

    let vehicle = Vehicle {
        name: s.name,
        mass: s.mass,
        inertia,
        rotors,
        torque_coefficient: s.torque_coefficient,
        drag: Vector3::from(s.drag),
        thrust_min: s.thrust_min,
        thrust_max: s.thrust_max,
        thrust_rate_max: s.thrust_rate_max,
        body_rate_max,
        collision_radius: s.collision_radius,
        gravity: s.gravity,
    };
    let Some(hover) = vehicle.hover_thrusts() else {
        return Err(v.fail(&k("rotor"), "the rotor layout cannot produce independent thrust and torques (singular allocation): check positions and torque signs"));
    };
    if let Some(i) =
        (0..4).find(|&i| hover[i] > vehicle.thrust_max || hover[i] < vehicle.thrust_min)
    {
        return Err(v.fail(
            &k("thrust_max"),
            format!(
                "the vehicle cannot hover: rotor {} needs {:.3} N, outside [{:?}, {:?}] N",
                i + 1,
                hover[i],
                vehicle.thrust_min,
                vehicle.thrust_max
            ),
        ));
    }
    Ok(vehicle)
}
