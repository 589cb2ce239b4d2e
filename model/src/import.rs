//! Importers for the peer formats kept in `shared/reference/`: TOGT-Planner race tracks,
//! CPC tracks, and CPC / TOGT-Planner quadrotor files. Each returns our TOML as text.
//!
//! TOGT-Planner conventions (its `src/shape/*.cpp`): a gate polygon lies in the gate's local
//! x-y plane with its normal along local z, `rpy` (degrees, Z-Y-X) rotates that frame into
//! the world, local x points up for an upright gate, and a prism extends ±length/2 along
//! local z with the entry face at +length/2. Ours: the opening lies in the local y-z plane and
//! local x is the direction of passage, so `R_ours = R_peer · Ry(+90°)`, a peer vertex
//! (x, y) is our (y, z) = (y, x), and `rpy [0, −90, ψ]` becomes `[0, 0, ψ]`.
//! Sizes: rectangle `width − marginW` by `height − marginH`; triangle, pentagon (radius),
//! hexagon (side) and ball (radius) minus `margin`.

use crate::math::{rotation_from_rpy, rpy_from_rotation};
use nalgebra::Matrix3;
use std::fmt::Write;
use yaml_rust2::{Yaml, YamlLoader};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct ImportError(pub String);

fn err<T>(msg: impl Into<String>) -> Result<T, ImportError> {
    Err(ImportError(msg.into()))
}

fn num(y: &Yaml) -> Option<f64> {
    match y {
        Yaml::Real(_) => y.as_f64(),
        Yaml::Integer(i) => Some(*i as f64),
        _ => None,
    }
}

fn get_num(node: &Yaml, key: &str, ctx: &str) -> Result<f64, ImportError> {
    match &node[key] {
        Yaml::BadValue => err(format!("{ctx}: missing `{key}`")),
        v => num(v)
            .filter(|x| x.is_finite())
            .ok_or_else(|| ImportError(format!("{ctx}: `{key}` must be a number"))),
    }
}

fn get_num_or(node: &Yaml, key: &str, ctx: &str, default: f64) -> Result<f64, ImportError> {
    if node[key].is_badvalue() {
        Ok(default)
    } else {
        get_num(node, key, ctx)
    }
}

fn get_vec<const N: usize>(node: &Yaml, key: &str, ctx: &str) -> Result<[f64; N], ImportError> {
    let Some(items) = node[key].as_vec() else {
        return err(format!("{ctx}: `{key}` must be a list of {N} numbers"));
    };
    if items.len() != N {
        return err(format!(
            "{ctx}: `{key}` must have {N} numbers, has {}",
            items.len()
        ));
    }
    let mut out = [0.0; N];
    for (o, y) in out.iter_mut().zip(items) {
        *o = num(y)
            .filter(|x| x.is_finite())
            .ok_or_else(|| ImportError(format!("{ctx}: `{key}` must hold numbers")))?;
    }
    Ok(out)
}

/// The largest file an import reads: a track of a thousand gates is well under 1 MB.
const MAX_YAML_BYTES: usize = 4 << 20;

/// Refuses aliases (`*name`): the loader copies the anchored node at every alias, so a few
/// hundred bytes of nested aliases expand to gigabytes ("billion laughs"). TOGT-Planner's
/// and the CPC's files use none.
struct NoAliases {
    alias_at: Option<yaml_rust2::scanner::Marker>,
}

impl yaml_rust2::parser::MarkedEventReceiver for NoAliases {
    fn on_event(&mut self, ev: yaml_rust2::parser::Event, mark: yaml_rust2::scanner::Marker) {
        if matches!(ev, yaml_rust2::parser::Event::Alias(_)) && self.alias_at.is_none() {
            self.alias_at = Some(mark);
        }
    }
}

fn load_yaml(text: &str) -> Result<Yaml, ImportError> {
    if text.len() > MAX_YAML_BYTES {
        return Err(ImportError(format!(
            "the file is {} bytes; an import reads at most {MAX_YAML_BYTES}",
            text.len()
        )));
    }
    let mut scan = NoAliases { alias_at: None };
    yaml_rust2::parser::Parser::new_from_str(text)
        .load(&mut scan, true)
        .map_err(|e| ImportError(format!("not valid YAML: {e}")))?;
    if let Some(at) = scan.alias_at {
        return Err(ImportError(format!(
            "line {}, column {}: YAML aliases (`*name`) are not supported: write the values out",
            at.line(),
            at.col() + 1
        )));
    }
    let docs =
        YamlLoader::load_from_str(text).map_err(|e| ImportError(format!("not valid YAML: {e}")))?;
    docs.into_iter()
        .next()
        .ok_or_else(|| ImportError("empty YAML document".into()))
}

/// Shortest exact decimal of a float, with `-0` cleaned and near-integers of round-off snapped.
fn fmt(x: f64) -> String {
    let snapped = if (x - x.round()).abs() < 1e-9 {
        x.round()
    } else {
        x
    };
    let v = if snapped == 0.0 { 0.0 } else { snapped };
    format!("{v:?}")
}

fn fmt3(v: [f64; 3]) -> String {
    format!("[{}, {}, {}]", fmt(v[0]), fmt(v[1]), fmt(v[2]))
}

/// Our rpy (degrees) of a gate given the peer's rpy (degrees).
fn our_rpy_deg(peer: [f64; 3]) -> [f64; 3] {
    let r_peer = rotation_from_rpy(
        peer[0].to_radians(),
        peer[1].to_radians(),
        peer[2].to_radians(),
    );
    let ry90: Matrix3<f64> = rotation_from_rpy(0.0, std::f64::consts::FRAC_PI_2, 0.0);
    let rpy = rpy_from_rotation(&(r_peer * ry90));
    [rpy.x.to_degrees(), rpy.y.to_degrees(), rpy.z.to_degrees()]
}

/// What kind of peer file a YAML text is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PeerFormat {
    TogtTrack,
    CpcTrack,
    CpcQuad,
    TogtQuad,
}

pub fn detect(text: &str) -> Result<PeerFormat, ImportError> {
    let y = load_yaml(text)?;
    if !y["orders"].is_badvalue() && !y["initState"].is_badvalue() {
        Ok(PeerFormat::TogtTrack)
    } else if !y["gates"].is_badvalue() && !y["initial"].is_badvalue() {
        Ok(PeerFormat::CpcTrack)
    } else if !y["TWR_max"].is_badvalue() {
        Ok(PeerFormat::CpcQuad)
    } else if !y["armLength"].is_badvalue() && !y["torCoeff"].is_badvalue() {
        Ok(PeerFormat::TogtQuad)
    } else {
        err(
            "not a TOGT-Planner track (orders, initState), CPC track (gates, initial), CPC quad (TWR_max) or TOGT-Planner quad (armLength, torCoeff)",
        )
    }
}

/// Import any supported track format, checked as `flightd check` would check it.
pub fn import_track(text: &str, name: &str, source: &str) -> Result<String, ImportError> {
    let toml = match detect(text)? {
        PeerFormat::TogtTrack => import_togt_track(text, name, source),
        PeerFormat::CpcTrack => import_cpc_track(text, name, source),
        _ => err("this is a vehicle file; use `flightd vehicle import`"),
    }?;
    validated(toml, "track")
}

/// What an import writes must load: a value the peer accepts but we do not (99 tunnel
/// midpoints, a zero quaternion) is an error naming the key, not a file that fails later.
fn validated(toml: String, what: &str) -> Result<String, ImportError> {
    match crate::config::parse(&crate::config::Source {
        name: "the imported file",
        text: &toml,
        dir: None,
    }) {
        Ok(_) => Ok(toml),
        Err(e) => Err(ImportError(format!(
            "the peer file converts to an invalid {what}: {e}"
        ))),
    }
}

/// A TOML string literal (quotes and control characters escaped): names come from file
/// names and the peer file's keys.
fn quoted(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
}

/// A file name for a comment line: no line breaks or other control characters.
fn commented(s: &str) -> String {
    s.chars()
        .map(|c| if c.is_control() { '?' } else { c })
        .collect()
}

fn header(out: &mut String, name: &str, source: &str, what: &str) {
    let _ = writeln!(
        out,
        "# Imported from {} ({what}) by `flightd track import`.",
        commented(source)
    );
    let _ = writeln!(out, "[track]\nname = {}\nlaps = 1\n", quoted(name));
}

fn boundary(out: &mut String, which: &str, pos: [f64; 3], vel: [f64; 3]) {
    let _ = writeln!(out, "[track.{which}]\nposition = {}", fmt3(pos));
    if vel != [0.0; 3] {
        let _ = writeln!(out, "velocity = {}", fmt3(vel));
    }
    out.push('\n');
}

/// TOGT-Planner `race_*.yaml`: initState, endState, orders, and one entry per gate.
pub fn import_togt_track(text: &str, name: &str, source: &str) -> Result<String, ImportError> {
    let y = load_yaml(text)?;
    let init = &y["initState"];
    let end = &y["endState"];
    let orders = y["orders"]
        .as_vec()
        .ok_or_else(|| ImportError("`orders` must be a list of gate names".into()))?;
    let names: Vec<&str> = orders
        .iter()
        .map(|o| {
            o.as_str()
                .ok_or_else(|| ImportError("`orders` must hold gate names".into()))
        })
        .collect::<Result<_, _>>()?;
    if names.is_empty() {
        return err("`orders` is empty");
    }
    // A track of balls only is a waypoint track (as race_uzh_19wp); elsewhere a ball is a gate.
    let all_balls = names
        .iter()
        .all(|n| y[*n]["type"].as_str() == Some("SingleBall"));

    let mut out = String::new();
    header(&mut out, name, source, "TOGT-Planner race track");
    boundary(
        &mut out,
        "start",
        get_vec(init, "pos", "initState")?,
        if init["vel"].is_badvalue() {
            [0.0; 3]
        } else {
            get_vec(init, "vel", "initState")?
        },
    );
    boundary(
        &mut out,
        "end",
        get_vec(end, "pos", "endState")?,
        if end["vel"].is_badvalue() {
            [0.0; 3]
        } else {
            get_vec(end, "vel", "endState")?
        },
    );

    for gname in names {
        let g = &y[gname];
        if g.is_badvalue() {
            return err(format!("`orders` names `{gname}`, which is not defined"));
        }
        let ctx = gname;
        let kind = g["type"]
            .as_str()
            .ok_or_else(|| ImportError(format!("{ctx}: missing `type`")))?;
        let position = get_vec::<3>(g, "position", ctx)?;
        let _ = writeln!(out, "[[track.gate]]\nname = {}", quoted(gname));
        let positive = |v: f64, what: &str| -> Result<f64, ImportError> {
            if v > 0.0 {
                Ok(v)
            } else {
                err(format!(
                    "{ctx}: the opening's {what} is {v} after the margin; it must be positive"
                ))
            }
        };
        match kind {
            "SingleBall" => {
                let r = positive(
                    get_num(g, "radius", ctx)? - get_num_or(g, "margin", ctx, 0.0)?,
                    "radius",
                )?;
                if all_balls {
                    let _ = writeln!(out, "shape = \"waypoint\"\ntolerance = {}", fmt(r));
                } else {
                    let _ = writeln!(out, "shape = \"ball\"\nradius = {}", fmt(r));
                }
                let _ = writeln!(out, "position = {}\n", fmt3(position));
                continue;
            }
            "RectanglePrisma" => {
                let w = positive(
                    get_num(g, "width", ctx)? - get_num_or(g, "marginW", ctx, 0.0)?,
                    "width",
                )?;
                let h = positive(
                    get_num(g, "height", ctx)? - get_num_or(g, "marginH", ctx, 0.0)?,
                    "height",
                )?;
                if w == h {
                    let _ = writeln!(out, "shape = \"square\"\nside = {}", fmt(w));
                } else {
                    let _ = writeln!(
                        out,
                        "shape = \"rectangle\"\nwidth = {}\nheight = {}",
                        fmt(w),
                        fmt(h)
                    );
                }
                let margin =
                    get_num_or(g, "marginW", ctx, 0.0)?.min(get_num_or(g, "marginH", ctx, 0.0)?);
                if margin > 0.0 {
                    let _ = writeln!(out, "frame_width = {}", fmt(0.5 * margin));
                }
            }
            "TrianglePrisma" => {
                let m = get_num_or(g, "margin", ctx, 0.0)?;
                let w = positive(get_num(g, "width", ctx)? - m, "width")?;
                let h = positive(get_num(g, "height", ctx)? - m, "height")?;
                let _ = writeln!(
                    out,
                    "shape = \"triangle\"\nwidth = {}\nheight = {}",
                    fmt(w),
                    fmt(h)
                );
            }
            "PentagonPrisma" => {
                let r = positive(
                    get_num(g, "radius", ctx)? - get_num_or(g, "margin", ctx, 0.0)?,
                    "radius",
                )?;
                let _ = writeln!(out, "shape = \"pentagon\"\nradius = {}", fmt(r));
            }
            "HexagonPrisma" => {
                let s = positive(
                    get_num(g, "side", ctx)? - get_num_or(g, "margin", ctx, 0.0)?,
                    "side",
                )?;
                let _ = writeln!(out, "shape = \"hexagon\"\nside = {}", fmt(s));
            }
            other => {
                return err(format!(
                    "{ctx}: unsupported gate type `{other}` (supported: RectanglePrisma, TrianglePrisma, PentagonPrisma, HexagonPrisma, SingleBall)"
                ));
            }
        }
        let length = get_num_or(g, "length", ctx, 0.0)?;
        if length < 0.0 {
            return err(format!("{ctx}: `length` must not be negative"));
        }
        if length > 1e-3 {
            let _ = writeln!(out, "length = {}", fmt(length));
            let mid = get_num_or(g, "midpoints", ctx, 0.0)?;
            if mid < 0.0 || mid.fract() != 0.0 {
                return err(format!("{ctx}: `midpoints` must be a whole number"));
            }
            if mid > 0.0 {
                let _ = writeln!(out, "midpoints = {mid}");
            }
        }
        let rpy = our_rpy_deg(if g["rpy"].is_badvalue() {
            [0.0; 3]
        } else {
            get_vec(g, "rpy", ctx)?
        });
        let _ = writeln!(
            out,
            "position = {}\nrpy_deg = {}\n",
            fmt3(position),
            fmt3(rpy)
        );
    }
    Ok(out)
}

/// CPC `track.yaml`: a list of waypoint positions, `initial` and `end`. CPC's tolerance is a
/// planner setting (0.3 m in its examples), not in the file, so it is written as 0.3 m.
pub fn import_cpc_track(text: &str, name: &str, source: &str) -> Result<String, ImportError> {
    let y = load_yaml(text)?;
    let gates = y["gates"]
        .as_vec()
        .ok_or_else(|| ImportError("`gates` must be a list of positions".into()))?;
    if gates.is_empty() {
        return err("`gates` is empty");
    }
    let mut out = String::new();
    header(
        &mut out,
        name,
        source,
        "CPC track; waypoint tolerance 0.3 m, CPC's default",
    );
    let init = &y["initial"];
    let vel = if init["velocity"].is_badvalue() {
        [0.0; 3]
    } else {
        get_vec(init, "velocity", "initial")?
    };
    boundary(
        &mut out,
        "start",
        get_vec(init, "position", "initial")?,
        vel,
    );
    if !init["attitude"].is_badvalue() {
        let q = get_vec::<4>(init, "attitude", "initial")?;
        if q != [1.0, 0.0, 0.0, 0.0] {
            // Insert the attitude into the start table written just above.
            let at = out.rfind("\n\n").unwrap_or(out.len());
            out.insert_str(
                at,
                &format!(
                    "\nattitude = [{}, {}, {}, {}]",
                    fmt(q[0]),
                    fmt(q[1]),
                    fmt(q[2]),
                    fmt(q[3])
                ),
            );
        }
    }
    boundary(
        &mut out,
        "end",
        get_vec(&y["end"], "position", "end")?,
        [0.0; 3],
    );
    for (i, g) in gates.iter().enumerate() {
        let ctx = format!("gates[{i}]");
        let p = g
            .as_vec()
            .filter(|v| v.len() == 3)
            .ok_or_else(|| ImportError(format!("{ctx}: must be [x, y, z]")))?;
        let p: Vec<f64> = p
            .iter()
            .map(|c| {
                num(c)
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| ImportError(format!("{ctx}: must hold numbers")))
            })
            .collect::<Result<_, _>>()?;
        let _ = writeln!(
            out,
            "[[track.gate]]\nname = \"wp{}\"\nshape = \"waypoint\"\ntolerance = 0.3\nposition = {}\n",
            i + 1,
            fmt3([p[0], p[1], p[2]])
        );
    }
    Ok(out)
}

/// Import a CPC `quad.yaml` or TOGT-Planner `*_quad.yaml` as a vehicle file, checked as
/// `flightd check` would check it.
pub fn import_vehicle(text: &str, name: &str, source: &str) -> Result<String, ImportError> {
    validated(vehicle_toml(text, name, source)?, "vehicle")
}

fn vehicle_toml(text: &str, name: &str, source: &str) -> Result<String, ImportError> {
    let y = load_yaml(text)?;
    let format = detect(text)?;
    let (mass, inertia, arm, torque, thrust_max, rates, gravity) = match format {
        PeerFormat::CpcQuad => {
            let j = y["inertia"]
                .as_vec()
                .ok_or_else(|| ImportError("`inertia` must be a 3×3 matrix".into()))?;
            let diag: Vec<f64> = (0..3)
                .map(|i| {
                    j.get(i)
                        .and_then(|row| row.as_vec())
                        .and_then(|row| row.get(i))
                        .and_then(num)
                        .ok_or_else(|| ImportError("`inertia` must be a 3×3 matrix".into()))
                })
                .collect::<Result<_, _>>()?;
            let mass = get_num(&y, "mass", "quad")?;
            let g = 9.81;
            let twr = get_num(&y, "TWR_max", "quad")?;
            let rates = [
                get_num(&y, "omega_max_xy", "quad")?,
                get_num(&y, "omega_max_xy", "quad")?,
                get_num(&y, "omega_max_z", "quad")?,
            ];
            (
                mass,
                [diag[0], diag[1], diag[2]],
                get_num(&y, "arm_length", "quad")?,
                get_num(&y, "torque_coeff", "quad")?,
                twr * mass * g / 4.0,
                rates,
                g,
            )
        }
        PeerFormat::TogtQuad => {
            let rates = get_vec::<3>(&y, "omega_max", "quad")?;
            (
                get_num(&y, "mass", "quad")?,
                get_vec::<3>(&y, "inertia", "quad")?,
                get_num(&y, "armLength", "quad")?,
                get_num(&y, "torCoeff", "quad")?,
                get_num(&y, "thrust_max", "quad")?,
                rates,
                get_num_or(&y, "gravity", "quad", 9.81)?,
            )
        }
        _ => return err("this is a track file; use `flightd track import`"),
    };
    let thrust_min = get_num_or(&y, "thrust_min", "quad", 0.0)?;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "# Imported from {} by `flightd vehicle import`. The peer applies arm_length directly as",
        commented(source)
    );
    let _ = writeln!(
        out,
        "# the x and y torque lever (rotor 1 front-left, 2 front-right, 3 rear-right, 4 rear-left)."
    );
    let _ = writeln!(
        out,
        "# Not in the peer file: thrust_rate_max (1000 N/s, effectively unlimited), no drag, no collision radius."
    );
    let _ = writeln!(
        out,
        "[vehicle]\nname = {}\nmass = {}\ninertia = {}",
        quoted(name),
        fmt(mass),
        fmt3(inertia)
    );
    let _ = writeln!(
        out,
        "torque_coefficient = {}\ndrag = [0.0, 0.0, 0.0]\nthrust_min = {}\nthrust_max = {}",
        fmt(torque),
        fmt(thrust_min),
        fmt(thrust_max)
    );
    let _ = writeln!(
        out,
        "thrust_rate_max = 1000.0\nbody_rate_max = {}\ncollision_radius = 0.0\ngravity = {}",
        fmt3(rates),
        fmt(gravity)
    );
    for (x, yy, s) in [
        (arm, arm, 1),
        (arm, -arm, -1),
        (-arm, -arm, 1),
        (-arm, arm, -1),
    ] {
        let _ = writeln!(
            out,
            "\n[[vehicle.rotor]]\nposition = [{}, {}]\ntorque_sign = {s}",
            fmt(x),
            fmt(yy)
        );
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{self, ConfigFile, Source};
    use crate::track::Mode;
    use std::path::Path;

    fn reference(rel: &str) -> Option<String> {
        let p = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../shared/reference")
            .join(rel);
        let text = std::fs::read_to_string(&p).ok();
        if text.is_none() {
            eprintln!(
                "skipped: reference file {} is not beside this checkout",
                p.display()
            );
        }
        text
    }

    fn parse_track(text: &str) -> crate::Track {
        match config::parse(&Source {
            name: "imported.toml",
            text,
            dir: None,
        }) {
            Ok(ConfigFile::Track(t)) => t,
            Ok(_) => panic!("not a track"),
            Err(e) => panic!("{e}\n{text}"),
        }
    }

    const TOGT_SAMPLE: &str = "initState:\n  pos: [-5.0, 4.5, 1.2]\n  vel: [0, 0, 0]\nendState:\n  pos: [4.75, -0.9, 1.2]\norders: ['A', 'B']\nA:\n  type: 'TrianglePrisma'\n  position: [1, 2, 3]\n  rpy: [0.0, -90, 30.0]\n  width: 2.4\n  height: 2.0\n  margin: 0.4\n  length: 0.0\n  midpoints: 0\nB:\n  type: 'SingleBall'\n  position: [4, 5, 6]\n  radius: 0.5\n  margin: 0.1\n";

    #[test]
    fn a_yaml_alias_bomb_is_refused_before_it_expands() {
        let mut bomb = String::from("a: &a [x, x, x, x, x, x, x, x, x, x]\n");
        for (i, prev) in ('b'..='j').zip('a'..='i') {
            bomb.push_str(&format!("{i}: &{i} [*{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}]\n"));
        }
        bomb.push_str("orders: [*j]\ninitState: {pos: [0, 0, 1]}\n");
        assert!(bomb.len() < 1000);
        for import in [import_track, import_vehicle] {
            let e = import(&bomb, "bomb", "bomb.yaml").unwrap_err().to_string();
            assert!(e.contains("aliases") && e.contains("line 2"), "{e}");
        }
    }

    #[test]
    fn an_import_that_would_not_load_is_an_error_naming_the_key_and_names_are_escaped() {
        let too_many = TOGT_SAMPLE
            .replace("midpoints: 0", "midpoints: 99")
            .replace("length: 0.0", "length: 2.0");
        let e = import_track(&too_many, "sample", "sample.yaml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("midpoints"), "{e}");
        let cpc = "initial:\n  position: [0, 0, 1]\n  attitude: [0, 0, 0, 0]\nend:\n  position: [6, 0, 1]\ngates:\n  - [3, 0, 1]\n";
        let e = import_track(cpc, "cpc", "cpc.yaml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("attitude"), "{e}");
        assert!(import_track(&cpc.replace("[0, 0, 0, 0]", "[1, 0, 0, 0]"), "cpc", "c").is_ok());
        let toml = import_track(TOGT_SAMPLE, "a\"b = 1", "x\ny.yaml").unwrap();
        let track = parse_track(&toml);
        assert_eq!(track.name, "a\"b = 1");
        let e = import_track(TOGT_SAMPLE, "a\nb", "x")
            .unwrap_err()
            .to_string();
        assert!(e.contains("control characters"), "{e}");
    }

    #[test]
    fn togt_gate_becomes_an_upright_gate_facing_its_yaw() {
        let toml = import_togt_track(TOGT_SAMPLE, "sample", "sample.yaml").unwrap();
        let track = parse_track(&toml);
        let g = &track.gates[0];
        assert!(
            (g.rotation.column(0)
                - nalgebra::Vector3::new(30f64.to_radians().cos(), 30f64.to_radians().sin(), 0.0))
            .norm()
                < 1e-12
        );
        // Peer triangle: apex at local x = +hh (up) → our apex at +z.
        let crate::track::GateShape::Polygon { vertices, .. } = &g.shape else {
            panic!()
        };
        assert!(
            vertices
                .iter()
                .any(|v| (v - nalgebra::Vector2::new(0.0, 0.8)).norm() < 1e-12)
        );
        assert!(
            matches!(track.gates[1].shape, crate::track::GateShape::Ball { radius } if (radius - 0.4).abs() < 1e-12)
        );
    }

    #[test]
    fn imported_multishape_track_matches_the_shipped_toml() {
        let Some(yaml) = reference("togt_planner/race_uzh_7g_multiprisma.yaml") else {
            return;
        };
        let imported = parse_track(&import_togt_track(&yaml, "multishape_7g", "x").unwrap());
        let shipped = config::load_track(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/tracks/multishape_7g.toml"),
        )
        .unwrap();
        let a = imported.traversal_sets(Mode::Togt, 0.0).unwrap();
        let b = shipped.traversal_sets(Mode::Togt, 0.0).unwrap();
        assert_eq!(a.len(), b.len());
        for (sa, sb) in a.iter().zip(&b) {
            match (sa.set.halfspaces(), sb.set.halfspaces()) {
                (Some(ha), Some(hb)) => {
                    assert_eq!(ha.normals.len(), hb.normals.len());
                    for i in 0..ha.normals.len() {
                        assert!(
                            (ha.normals[i] - hb.normals[i]).norm() < 1e-9,
                            "{}",
                            sa.gate_name
                        );
                        assert!(
                            (ha.offsets[i] - hb.offsets[i]).abs() < 1e-9,
                            "{}",
                            sa.gate_name
                        );
                    }
                }
                (None, None) => assert_eq!(sa.set, sb.set),
                _ => panic!("set kinds differ at {}", sa.gate_name),
            }
        }
    }

    #[test]
    fn every_reference_file_imports() {
        for rel in [
            "togt_planner/race_uzh_19g.yaml",
            "togt_planner/race_uzh_19wp.yaml",
            "cpc/track.yaml",
        ] {
            let Some(yaml) = reference(rel) else { return };
            let t = parse_track(&import_track(&yaml, "t", rel).unwrap());
            assert_eq!(t.gates.len(), 19, "{rel}");
        }
        for rel in ["cpc/quad.yaml", "togt_planner/cpc_quad.yaml"] {
            let Some(yaml) = reference(rel) else { return };
            let text = import_vehicle(&yaml, "cpc", rel).unwrap();
            let ConfigFile::Vehicle(v) = config::parse(&Source {
                name: rel,
                text: &text,
                dir: None,
            })
            .unwrap() else {
                panic!()
            };
            assert!((v.mass - 0.85).abs() < 1e-12);
            assert!(
                (v.thrust_max - 6.879).abs() < 1e-3,
                "{rel}: {}",
                v.thrust_max
            );
        }
    }

    #[test]
    fn broken_peer_files_give_clear_errors() {
        let cases = [
            (
                "orders: ['A']\ninitState:\n  pos: [0, 0, 0]\nendState:\n  pos: [1, 1, 1]\n",
                "not defined",
            ),
            (
                &TOGT_SAMPLE.replace("type: 'TrianglePrisma'", "type: 'Star'"),
                "unsupported gate type",
            ),
            (
                &TOGT_SAMPLE.replace("width: 2.4", "width: 0.2"),
                "must be positive",
            ),
            (
                &TOGT_SAMPLE.replace("position: [1, 2, 3]", "position: [1, 2]"),
                "3 numbers",
            ),
            ("gates: []\ninitial:\n  position: [0, 0, 0]\n", "empty"),
            ("just: text", "not a TOGT-Planner track"),
            ("[unclosed", "not valid YAML"),
        ];
        for (text, expect) in cases {
            let e = import_track(text, "t", "x").unwrap_err();
            assert!(e.0.contains(expect), "`{}` should mention `{expect}`", e.0);
        }
    }
}
