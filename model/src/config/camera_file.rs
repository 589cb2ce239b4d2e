//! `[camera]` files: fisheye intrinsics, field of view, mounting and image noise.

use super::span::KeyPath;
use super::{ConfigError, Source, Validator};
use crate::camera::Camera;
use serde::Deserialize;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    camera: Section,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Section {
    name: String,
    width_px: u32,
    height_px: u32,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    /// Full horizontal and vertical field of view [deg]; eq. (11) uses half of each.
    fov_horizontal_deg: f64,
    fov_vertical_deg: f64,
    depth_min: f64,
    tilt_deg: f64,
    #[serde(default, deserialize_with = "super::exact::exact")]
    position_body: [f64; 3],
    pixel_noise_px: f64,
}

pub(crate) fn parse(source: &Source) -> Result<Camera, ConfigError> {
    let file: File = source.deserialize()?;
    let s = file.camera;
    let v = Validator { source };
    let root = KeyPath::default().key("camera");
    let k = |name: &str| root.key(name);
    v.non_empty(&k("name"), &s.name)?;
    if s.width_px == 0 {
        return Err(v.fail(&k("width_px"), "must be at least 1"));
    }
    if s.height_px == 0 {
        return Err(v.fail(&k("height_px"), "must be at least 1"));
    }
    v.positive(&k("fx"), s.fx)?;
    v.positive(&k("fy"), s.fy)?;
    v.in_range(&k("cx"), s.cx, 0.0, f64::from(s.width_px))?;
    v.in_range(&k("cy"), s.cy, 0.0, f64::from(s.height_px))?;
    v.in_range(&k("fov_horizontal_deg"), s.fov_horizontal_deg, 1.0, 360.0)?;
    v.in_range(&k("fov_vertical_deg"), s.fov_vertical_deg, 1.0, 180.0)?;
    v.non_negative(&k("depth_min"), s.depth_min)?;
    v.in_range(&k("tilt_deg"), s.tilt_deg, -90.0, 90.0)?;
    let position_body = v.vec3(&k("position_body"), s.position_body)?;
    v.positive(&k("pixel_noise_px"), s.pixel_noise_px)?;
    Ok(Camera {
        name: s.name,
        width_px: s.width_px,
        height_px: s.height_px,
        fx: s.fx,
        fy: s.fy,
        cx: s.cx,
        cy: s.cy,
        azimuth_max: (s.fov_horizontal_deg / 2.0).to_radians(),
        elevation_max: (s.fov_vertical_deg / 2.0).to_radians(),
        depth_min: s.depth_min,
        tilt: s.tilt_deg.to_radians(),
        position_body,
        pixel_noise: s.pixel_noise_px,
    })
}
