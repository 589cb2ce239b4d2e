//! `[track]` files: start and end state, laps, and the ordered `[[track.gate]]` list.
//!
//! Gate frame: local x is the direction of passage, y to the left, z up; `rpy_deg` (roll,
//! pitch, yaw; Z-Y-X) or `quaternion` rotates it into the world, so `rpy_deg = [0, 0, ψ]`
//! is an upright gate flown through heading ψ. Openings are given by their inner size.

use super::span::KeyPath;
use super::{ConfigError, Source, Validator};
use crate::geometry::{GeometryError, convex_polygon, regular_polygon};
use crate::math::rotation_from_rpy;
use crate::track::{Gate, GateShape, Track, TrackState};
use nalgebra::{Matrix3, Vector2, Vector4};
use serde::Deserialize;

/// Default solid border around a polygon opening [m], when a gate does not give one.
pub const DEFAULT_FRAME_WIDTH: f64 = 0.2;
/// Default frame thickness along the passage [m].
pub const DEFAULT_FRAME_DEPTH: f64 = 0.05;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    track: Section,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Section {
    name: String,
    #[serde(default = "one")]
    laps: usize,
    #[serde(default = "default_tolerance")]
    waypoint_tolerance: f64,
    start: BoundarySection,
    end: BoundarySection,
    gate: Vec<GateSection>,
}

fn one() -> usize {
    1
}

fn default_tolerance() -> f64 {
    0.3
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct BoundarySection {
    #[serde(deserialize_with = "super::exact::exact")]
    position: [f64; 3],
    #[serde(default, deserialize_with = "super::exact::exact")]
    velocity: [f64; 3],
    #[serde(default, deserialize_with = "super::exact::exact_opt")]
    attitude: Option<[f64; 4]>,
    #[serde(default, deserialize_with = "super::exact::exact")]
    body_rates: [f64; 3],
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct GateSection {
    name: Option<String>,
    shape: String,
    #[serde(deserialize_with = "super::exact::exact")]
    position: [f64; 3],
    #[serde(default, deserialize_with = "super::exact::exact_opt")]
    rpy_deg: Option<[f64; 3]>,
    #[serde(default, deserialize_with = "super::exact::exact_opt")]
    quaternion: Option<[f64; 4]>,
    width: Option<f64>,
    height: Option<f64>,
    side: Option<f64>,
    radius: Option<f64>,
    tolerance: Option<f64>,
    #[serde(default, deserialize_with = "super::exact::exact_list")]
    vertices: Option<Vec<[f64; 2]>>,
    length: Option<f64>,
    midpoints: Option<usize>,
    frame_width: Option<f64>,
    frame_depth: Option<f64>,
}

/// The shape names and the size keys each one takes.
const SHAPES: [(&str, &[&str]); 8] = [
    ("square", &["side"]),
    ("rectangle", &["width", "height"]),
    ("triangle", &["width", "height"]),
    ("pentagon", &["radius"]),
    ("hexagon", &["side"]),
    ("polygon", &["vertices"]),
    ("ball", &["radius"]),
    ("waypoint", &["tolerance"]),
];

/// Opening vertices (local y, z; counter-clockwise) of the named regular shapes, following
/// TOGT-Planner's shape definitions (apex or flat side up as there).
pub fn shape_vertices(
    shape: &str,
    width: f64,
    height: f64,
    side: f64,
    radius: f64,
) -> Option<Vec<Vector2<f64>>> {
    let (hw, hh) = (0.5 * width, 0.5 * height);
    Some(match shape {
        "square" => {
            let h = 0.5 * side;
            vec![
                Vector2::new(-h, -h),
                Vector2::new(h, -h),
                Vector2::new(h, h),
                Vector2::new(-h, h),
            ]
        }
        "rectangle" => vec![
            Vector2::new(-hw, -hh),
            Vector2::new(hw, -hh),
            Vector2::new(hw, hh),
            Vector2::new(-hw, hh),
        ],
        "triangle" => vec![
            Vector2::new(-hw, -hh),
            Vector2::new(hw, -hh),
            Vector2::new(0.0, hh),
        ],
        "pentagon" => regular_polygon(5, radius, std::f64::consts::FRAC_PI_2),
        "hexagon" => regular_polygon(6, side, 0.0),
        _ => return None,
    })
}

/// How far from the origin a track may reach [m]: ten kilometres.
const MAX_DISTANCE_M: f64 = 1e4;
/// The largest gate, tunnel or tolerance [m].
const MAX_SIZE_M: f64 = 100.0;
/// The most midpoints a tunnel may have (`flightd track import` writes what it reads).
pub const MAX_TUNNEL_MIDPOINTS: usize = 14;

/// Heights are above the ground plane z = 0 (z up, as the simulator's ground).
fn above_ground(v: &Validator, path: &KeyPath, z: f64) -> Result<(), ConfigError> {
    if z < 0.0 {
        return Err(v.fail(
            &path.index(2),
            format!("is {z:?} m: below the ground (z = 0, z points up)"),
        ));
    }
    Ok(())
}

fn boundary(v: &Validator, path: &KeyPath, b: &BoundarySection) -> Result<TrackState, ConfigError> {
    let attitude = match b.attitude {
        Some(q) => v.unit_quaternion(&path.key("attitude"), q)?,
        None => Vector4::new(1.0, 0.0, 0.0, 0.0),
    };
    let position = v.vec3_up_to(&path.key("position"), b.position, MAX_DISTANCE_M, "m")?;
    above_ground(v, &path.key("position"), position.z)?;
    Ok(TrackState {
        position,
        velocity: v.vec3_up_to(&path.key("velocity"), b.velocity, 100.0, "m/s")?,
        attitude,
        body_rates: v.vec3_up_to(&path.key("body_rates"), b.body_rates, 100.0, "rad/s")?,
        acceleration: nalgebra::Vector3::zeros(),
        jerk: nalgebra::Vector3::zeros(),
    })
}

fn gate(v: &Validator, path: &KeyPath, index: usize, g: &GateSection) -> Result<Gate, ConfigError> {
    let Some((_, size_keys)) = SHAPES.iter().find(|(name, _)| *name == g.shape) else {
        let names: Vec<&str> = SHAPES.iter().map(|(n, _)| *n).collect();
        return Err(v.fail(
            &path.key("shape"),
            format!(
                "unknown shape `{}`; expected one of {}",
                g.shape,
                names.join(", ")
            ),
        ));
    };
    // Size keys that do not belong to the shape are mistakes, not silently ignored.
    let given: [(&str, bool); 6] = [
        ("width", g.width.is_some()),
        ("height", g.height.is_some()),
        ("side", g.side.is_some()),
        ("radius", g.radius.is_some()),
        ("tolerance", g.tolerance.is_some()),
        ("vertices", g.vertices.is_some()),
    ];
    for (key, present) in given {
        if present && !size_keys.contains(&key) {
            return Err(v.fail(
                &path.key(key),
                format!(
                    "not used by shape `{}` (it takes {})",
                    g.shape,
                    size_keys.join(", ")
                ),
            ));
        }
    }
    for key in size_keys.iter() {
        if !given.iter().any(|(k, p)| k == key && *p) {
            return Err(v.fail(
                &path.key("shape"),
                format!("shape `{}` needs `{key}`", g.shape),
            ));
        }
    }
    let round = matches!(g.shape.as_str(), "ball" | "waypoint");
    for (key, present) in [
        ("length", g.length.is_some()),
        ("midpoints", g.midpoints.is_some()),
        ("frame_width", g.frame_width.is_some()),
        ("frame_depth", g.frame_depth.is_some()),
    ] {
        if present && round {
            return Err(v.fail(&path.key(key), format!("not used by shape `{}`", g.shape)));
        }
    }

    let rotation = match (g.rpy_deg, g.quaternion) {
        (Some(_), Some(_)) => {
            return Err(v.fail(
                &path.key("quaternion"),
                "give either rpy_deg or quaternion, not both",
            ));
        }
        (Some(rpy), None) => {
            let r = v.vec3_up_to(&path.key("rpy_deg"), rpy, 360.0, "deg")?;
            rotation_from_rpy(r.x.to_radians(), r.y.to_radians(), r.z.to_radians())
        }
        (None, Some(q)) => {
            let q = v.unit_quaternion(&path.key("quaternion"), q)?;
            crate::math::rotation(&q)
        }
        (None, None) => Matrix3::identity(),
    };
    let position = v.vec3_up_to(&path.key("position"), g.position, MAX_DISTANCE_M, "m")?;
    above_ground(v, &path.key("position"), position.z)?;
    let name = match &g.name {
        Some(n) => {
            v.non_empty(&path.key("name"), n)?;
            n.clone()
        }
        None => format!("gate{}", index + 1),
    };

    let shape = match g.shape.as_str() {
        "ball" => GateShape::Ball {
            radius: v.positive_up_to(
                &path.key("radius"),
                g.radius.unwrap_or(0.0),
                MAX_SIZE_M,
                "m",
            )?,
        },
        "waypoint" => GateShape::Waypoint {
            tolerance: v.positive_up_to(
                &path.key("tolerance"),
                g.tolerance.unwrap_or(0.0),
                MAX_SIZE_M,
                "m",
            )?,
        },
        shape => {
            let raw = if shape == "polygon" {
                let pts = g.vertices.clone().unwrap_or_default();
                for (i, p) in pts.iter().enumerate() {
                    for (j, x) in p.iter().enumerate() {
                        let at = path.key("vertices").index(i).index(j);
                        v.plausible(&at, *x, -MAX_SIZE_M, MAX_SIZE_M, "m")?;
                    }
                }
                pts.iter().map(|p| Vector2::new(p[0], p[1])).collect()
            } else {
                let mut dims = [0.0; 4];
                for (slot, (key, val)) in dims.iter_mut().zip([
                    ("width", g.width),
                    ("height", g.height),
                    ("side", g.side),
                    ("radius", g.radius),
                ]) {
                    if let Some(x) = val {
                        *slot = v.positive_up_to(&path.key(key), x, MAX_SIZE_M, "m")?;
                    }
                }
                shape_vertices(shape, dims[0], dims[1], dims[2], dims[3]).unwrap_or_default()
            };
            let vertices = convex_polygon(raw).map_err(|e| {
                let key = if shape == "polygon" {
                    "vertices"
                } else {
                    "shape"
                };
                let msg = match e {
                    GeometryError::NotConvex(i) => {
                        format!("the opening is not convex at vertex {i}")
                    }
                    other => other.to_string(),
                };
                v.fail(&path.key(key), msg)
            })?;
            GateShape::Polygon {
                vertices,
                length: v.plausible(
                    &path.key("length"),
                    g.length.unwrap_or(0.0),
                    0.0,
                    MAX_SIZE_M,
                    "m",
                )?,
                midpoints: g.midpoints.unwrap_or(0),
            }
        }
    };
    if let GateShape::Polygon {
        length, midpoints, ..
    } = &shape
    {
        if *midpoints > 0 && *length <= 1e-3 {
            return Err(v.fail(
                &path.key("midpoints"),
                "midpoints need a tunnel: set `length` > 0",
            ));
        }
        // 15 and 16 passed this check but never planned (stage 2 stalls with a
        // single-rotor thrust far past its limit): the bound is where planning works.
        if *midpoints > MAX_TUNNEL_MIDPOINTS {
            return Err(v.fail(
                &path.key("midpoints"),
                format!(
                    "at most {MAX_TUNNEL_MIDPOINTS} midpoints per tunnel (more do not plan), got {midpoints}"
                ),
            ));
        }
    }
    Ok(Gate {
        name,
        position,
        rotation,
        shape,
        frame_width: v.plausible(
            &path.key("frame_width"),
            g.frame_width.unwrap_or(DEFAULT_FRAME_WIDTH),
            0.0,
            10.0,
            "m",
        )?,
        frame_depth: v.plausible(
            &path.key("frame_depth"),
            g.frame_depth.unwrap_or(DEFAULT_FRAME_DEPTH),
            0.0,
            10.0,
            "m",
        )?,
    })
}

pub(crate) fn parse(source: &Source) -> Result<Track, ConfigError> {
    let file: File = source.deserialize()?;
    let s = file.track;
    let v = Validator { source };
    let root = KeyPath::default().key("track");
    v.non_empty(&root.key("name"), &s.name)?;
    if s.laps == 0 || s.laps > 100 {
        return Err(v.fail(
            &root.key("laps"),
            format!("must be between 1 and 100, got {}", s.laps),
        ));
    }
    v.positive_up_to(
        &root.key("waypoint_tolerance"),
        s.waypoint_tolerance,
        MAX_SIZE_M,
        "m",
    )?;
    if s.gate.is_empty() {
        return Err(v.fail(&root, "a track needs at least one [[track.gate]]"));
    }
    let start = boundary(&v, &root.key("start"), &s.start)?;
    let end = boundary(&v, &root.key("end"), &s.end)?;
    if s.end.attitude.is_some() {
        return Err(v.fail(
            &root.key("end").key("attitude"),
            "the end attitude is not constrained; remove it",
        ));
    }
    let mut gates = Vec::with_capacity(s.gate.len());
    for (i, g) in s.gate.iter().enumerate() {
        gates.push(gate(&v, &root.key("gate").index(i), i, g)?);
    }
    Ok(Track {
        name: s.name,
        start,
        end,
        gates,
        laps: s.laps,
        waypoint_tolerance: s.waypoint_tolerance,
    })
}
