//! `flightd check`: validate configuration files and summarise each in one line.

use model::config::{self, ConfigFile};
use std::path::PathBuf;
use std::process::ExitCode;

/// One line describing a valid configuration.
pub fn summary(file: &ConfigFile) -> String {
    match file {
        ConfigFile::Vehicle(v) => match v.hover_thrusts() {
            Some(h) => format!(
                "vehicle \"{}\": hover thrust {:.3} N per rotor ({:.0}% of max), thrust-to-weight {:.2}",
                v.name,
                h.max(),
                100.0 * h.max() / v.thrust_max,
                v.thrust_to_weight()
            ),
            None => format!("vehicle \"{}\": degenerate rotor layout", v.name),
        },
        ConfigFile::Camera(c) => format!(
            "camera \"{}\": {}x{} px fisheye, field of view {:.1}° x {:.1}°, tilt {:.1}°, noise {} px",
            c.name,
            c.width_px,
            c.height_px,
            2.0 * c.azimuth_max.to_degrees(),
            2.0 * c.elevation_max.to_degrees(),
            c.tilt.to_degrees(),
            c.pixel_noise
        ),
        ConfigFile::Track(t) => format!(
            "track \"{}\": {} gates ({} per lap x {} laps), polyline start → gates → end {:.2} m",
            t.name,
            t.gate_count(),
            t.gates.len(),
            t.laps,
            t.polyline_length()
        ),
        ConfigFile::Daemon(d) => format!(
            "daemon: vehicle \"{}\", camera \"{}\", track \"{}\", mode {}, perception {}, flying on {}, flight controller at {}, ground station at {}",
            d.vehicle.name,
            d.camera.name,
            d.track.name,
            match d.mode {
                model::track::Mode::Towp => "towp",
                model::track::Mode::Togt => "togt",
            },
            d.perception,
            d.controller.state_source.name(),
            d.link.address,
            d.ground_station.address
        ),
    }
}

pub fn run(files: &[PathBuf]) -> ExitCode {
    let mut ok = true;
    for path in files {
        match config::load(path) {
            Ok(file) => println!("{}: {}", path.display(), summary(&file)),
            Err(e) => {
                eprintln!("error: {e}");
                ok = false;
            }
        }
    }
    if ok {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(2)
    }
}
