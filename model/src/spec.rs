//! The typed specification of a plan and a flight, parsed once wherever it comes from
//! (configuration, command line, IPC): the planning [`Mode`], how far the planner goes
//! ([`Stage`]), the perception [`Objectives`], and what the controller sends the flight
//! controller ([`CommandKind`]). An unknown name or value is a [`SpecError`] naming it.

pub use crate::track::Mode;
use std::fmt;
use std::str::FromStr;

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SpecError {
    #[error("unknown {what} `{value}`; expected {}", one_of(expected))]
    Unknown {
        what: &'static str,
        value: String,
        expected: &'static [&'static str],
    },
    #[error(
        "unknown perception objective `{0}`; expected none, or la, fov, pum joined by '-' (la-fov-pum)"
    )]
    UnknownObjective(String),
    #[error("`{part}` appears twice in `{value}`")]
    Twice { part: String, value: String },
    #[error(
        "unknown {what} {value} (this build knows another set: rebuild all processes together)"
    )]
    UnknownValue { what: &'static str, value: u32 },
}

/// "`a`, `b` or `c`".
fn one_of(names: &[&str]) -> String {
    let quoted: Vec<String> = names.iter().map(|n| format!("`{n}`")).collect();
    match quoted.split_last() {
        Some((last, [])) => last.clone(),
        Some((last, rest)) => format!("{} or {last}", rest.join(", ")),
        None => String::new(),
    }
}

/// Names for the command line and configuration files, one table per enum.
macro_rules! named {
    ($ty:ident, $what:literal, $($variant:ident = $name:literal),+) => {
        impl $ty {
            /// The name in configuration files and on the command line.
            pub fn name(self) -> &'static str {
                match self { $($ty::$variant => $name),+ }
            }
        }
        impl fmt::Display for $ty {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.name())
            }
        }
        /// The command line lists the names (`--help`: possible values).
        #[cfg(feature = "clap")]
        impl clap::ValueEnum for $ty {
            fn value_variants<'a>() -> &'a [Self] {
                &[$($ty::$variant),+]
            }
            fn to_possible_value(&self) -> Option<clap::builder::PossibleValue> {
                Some(clap::builder::PossibleValue::new(self.name()))
            }
        }
        impl serde::Serialize for $ty {
            fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                s.serialize_str(self.name())
            }
        }
        impl<'de> serde::Deserialize<'de> for $ty {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<$ty, D::Error> {
                let name = String::deserialize(d)?;
                name.parse().map_err(serde::de::Error::custom)
            }
        }
        impl FromStr for $ty {
            type Err = SpecError;
            fn from_str(s: &str) -> Result<$ty, SpecError> {
                match s {
                    $($name => Ok($ty::$variant),)+
                    _ => Err(SpecError::Unknown {
                        what: $what,
                        value: s.into(),
                        expected: &[$($name),+],
                    }),
                }
            }
        }
    };
}

named!(Mode, "mode", Towp = "towp", Togt = "togt");

impl Mode {
    /// The value in IPC messages.
    pub fn to_u8(self) -> u8 {
        match self {
            Mode::Towp => 0,
            Mode::Togt => 1,
        }
    }
}

impl TryFrom<u8> for Mode {
    type Error = SpecError;
    fn try_from(v: u8) -> Result<Mode, SpecError> {
        match v {
            0 => Ok(Mode::Towp),
            1 => Ok(Mode::Togt),
            _ => Err(SpecError::UnknownValue {
                what: "mode",
                value: u32::from(v),
            }),
        }
    }
}

/// Default thrust and rate reserve of a flight plan (fraction of the limits): the standard
/// MPC still gets round split_s with it, MPCTC has room to correct.
pub const DEFAULT_MARGIN: f64 = 0.08;
/// Default clearance from gate frames beyond the collision radius [m].
pub const DEFAULT_GATE_CLEARANCE: f64 = 0.1;
/// Default wall-clock budget of stage 3 in a time-only plan [s]: the issue-22 bound on its
/// computation; past it the verified stage-2 plan is returned, with status `time_limit`.
pub const DEFAULT_STAGE3_TIME_LIMIT_S: f64 = 8.0;
/// A flight's default budget of a time-only stage 3 [s] (`[flightd.planner]`,
/// `FlightPlanSettings`, `PlanRequest`): a flight is planned on the companion computer,
/// slower than the bench machine or busy, and the shipped split_s flight plan's stage 3
/// took 5–6 s here alone and more than 8 s under the test suite's load.
pub const DEFAULT_FLIGHT_STAGE3_TIME_LIMIT_S: f64 = 30.0;
/// ... and in a perception plan [s] (they took 2.7-10.9 s on split_s, and up to 3.5x the
/// time-only plan of the same track).
pub const DEFAULT_PERCEPTION_TIME_LIMIT_S: f64 = 60.0;
/// A flight's default budget of a full-model (warm stage-3) replan in flight [s]: the
/// daemon's replan switches 1.2 s ahead, and the stage-2 replan planned beside it is flown
/// past it. Alone here, a replan of split_s took 0.2-0.4 s from the same vehicle and 0.4 s
/// for one 9% heavier; the mass replan of `flightd sim --lockstep --mismatch` (9% heavier,
/// the margin widened: the old solution outside the new limits) took 15 iterations, 0.87 s,
/// for an 11.73 s race where the stage-2 replan flies 15.59 s.
pub const DEFAULT_REPLAN_TIME_LIMIT_S: f64 = 1.0;

/// How far the planner goes for a time-only race flown from the track's start (perception
/// objectives always plan with stage 3; a replan in flight of a time-only stage-3 plan is
/// warm stage 3 with stage 2 as its fallback, of any other plan stage 2).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// Stages 1–2, the polynomial planner: seconds, on the vehicle's limits less the margin
    /// at the sampled points. Its plans leave the controller more than the margin (they
    /// touch the limits at a few points only): the choice for a vehicle known less well
    /// than its model (docs/results.md, "Plan stage of a flight").
    Poly,
    /// Stages 1–3, multiple shooting on the full model: time-optimal on the limits less the
    /// margin, which is then all the controller has left; stage 2's plan, with a warning,
    /// when stage 3 does not converge in time to a verified plan faster than stage 2's.
    Full,
}

named!(Stage, "stage", Poly = "poly", Full = "full");

impl Stage {
    /// The stage a plan with `objectives` gets: perception objectives need stage 3.
    pub fn for_objectives(self, objectives: Objectives) -> Stage {
        if objectives.any() { Stage::Full } else { self }
    }
}

/// What the controller sends the flight controller.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CommandKind {
    /// Body rates + collective thrust (PX4's rate setpoint; the default).
    Rates,
    /// Four rotor thrusts (flight controllers that take them).
    RotorThrusts,
}

named!(
    CommandKind,
    "command",
    Rates = "rates",
    RotorThrusts = "rotor_thrusts"
);

/// What the controller flies on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StateSourceKind {
    /// The flight controller's own estimate (ODOMETRY; the default).
    Odometry,
    /// The onboard visual-inertial estimate from the flight controller's IMU stream
    /// (HIGHRES_IMU) and the gate detector's frames.
    Vision,
}

named!(
    StateSourceKind,
    "state source",
    Odometry = "odometry",
    Vision = "vision"
);

/// Which perception objectives a plan carries (any combination; none is time-only).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Objectives {
    pub la: bool,
    pub fov: bool,
    pub pum: bool,
}

impl Objectives {
    pub const NONE: Objectives = Objectives {
        la: false,
        fov: false,
        pum: false,
    };

    pub fn any(&self) -> bool {
        self.la || self.fov || self.pum
    }

    /// All eight combinations, time-only first, in the paper's order.
    pub fn all() -> [Objectives; 8] {
        let o = |la, fov, pum| Objectives { la, fov, pum };
        [
            o(false, false, false),
            o(true, false, false),
            o(false, true, false),
            o(false, false, true),
            o(false, true, true),
            o(true, true, false),
            o(true, false, true),
            o(true, true, true),
        ]
    }

    /// Bit field for the IPC messages (LA 1, FOV 2, PUM 4).
    pub fn bits(&self) -> u32 {
        u32::from(self.la) | u32::from(self.fov) << 1 | u32::from(self.pum) << 2
    }

    /// The objectives of IPC bits; bits beyond the three are an error.
    pub fn try_from_bits(bits: u32) -> Result<Objectives, SpecError> {
        if bits & !7 != 0 {
            return Err(SpecError::UnknownValue {
                what: "perception objective bits",
                value: bits,
            });
        }
        Ok(Objectives::from_bits(bits))
    }

    pub fn from_bits(bits: u32) -> Objectives {
        Objectives {
            la: bits & 1 != 0,
            fov: bits & 2 != 0,
            pum: bits & 4 != 0,
        }
    }
}

impl fmt::Display for Objectives {
    /// `none`, `la`, `fov`, `pum`, `fov-pum`, `la-fov`, `la-pum`, `la-fov-pum`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let names: Vec<&str> = [(self.la, "la"), (self.fov, "fov"), (self.pum, "pum")]
            .iter()
            .filter(|(on, _)| *on)
            .map(|(_, n)| *n)
            .collect();
        if names.is_empty() {
            write!(f, "none")
        } else {
            write!(f, "{}", names.join("-"))
        }
    }
}

impl FromStr for Objectives {
    type Err = SpecError;
    fn from_str(s: &str) -> Result<Self, SpecError> {
        let mut o = Objectives::NONE;
        if s == "none" {
            return Ok(o);
        }
        for part in s.split('-') {
            let flag = match part {
                "la" => &mut o.la,
                "fov" => &mut o.fov,
                "pum" => &mut o.pum,
                _ => {
                    return Err(SpecError::UnknownObjective(part.into()));
                }
            };
            if *flag {
                return Err(SpecError::Twice {
                    part: part.into(),
                    value: s.into(),
                });
            }
            *flag = true;
        }
        Ok(o)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn objectives_parse_every_combination_and_name_it_back() {
        for o in Objectives::all() {
            assert_eq!(o.to_string().parse::<Objectives>().unwrap(), o);
            assert_eq!(Objectives::try_from_bits(o.bits()), Ok(o));
        }
        assert_eq!(
            "pum-la".parse::<Objectives>().unwrap().to_string(),
            "la-pum"
        );
        assert!("la-la".parse::<Objectives>().is_err());
        let e = "fov-sum".parse::<Objectives>().unwrap_err().to_string();
        assert!(e.contains("`sum`"), "{e}");
        assert!(Objectives::try_from_bits(8).is_err());
    }

    #[test]
    fn names_and_wire_values_round_trip_and_unknown_ones_are_named() {
        for m in [Mode::Towp, Mode::Togt] {
            assert_eq!(m.name().parse::<Mode>(), Ok(m));
            assert_eq!(Mode::try_from(m.to_u8()), Ok(m));
        }
        for s in [Stage::Poly, Stage::Full] {
            assert_eq!(s.to_string().parse::<Stage>(), Ok(s));
        }
        for c in [CommandKind::Rates, CommandKind::RotorThrusts] {
            assert_eq!(c.name().parse::<CommandKind>(), Ok(c));
        }
        let e = "three".parse::<Stage>().unwrap_err().to_string();
        assert!(e.contains("`three`") && e.contains("`poly`"), "{e}");
        assert!(
            Mode::try_from(7)
                .unwrap_err()
                .to_string()
                .contains("mode 7")
        );
        assert_eq!(
            Stage::Poly.for_objectives("la".parse().unwrap()),
            Stage::Full
        );
    }
}
