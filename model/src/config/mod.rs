//! Configuration files (TOML): vehicle, camera, track and daemon, each recognised by its one
//! top-level table (`[vehicle]`, `[camera]`, `[track]`, `[flightd]`).
//!
//! Loading is two passes. Serde rejects unknown keys and wrong types; then every value is
//! validated (finite, in range, geometrically sound). Either way the error names the file,
//! the key path, its line and column, and what is wrong. No input makes loading panic.

mod camera_file;
mod daemon_file;
mod exact;
#[cfg(test)]
mod reference;
pub mod span;
mod track_file;
mod validate;
mod vehicle_file;

pub use daemon_file::{
    ControllerSettings, DaemonConfig, GroundStationSettings, LinkSettings, PlannerSettings,
    SupervisorSettings, TrackingWeights, VisionHealth,
};
use span::{KeyPath, line_col, locate, path_at};
pub use track_file::shape_vertices;
use validate::Validator;

use crate::{Camera, Track, Vehicle};
use serde::de::DeserializeOwned;
use std::path::{Path, PathBuf};

/// A configuration problem, located in its file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("{file}:{line}:{column}: `{key}`: {message}")]
    Invalid {
        file: String,
        key: String,
        line: usize,
        column: usize,
        message: String,
    },
    #[error("{file}: cannot read: {message}")]
    Io { file: String, message: String },
    #[error("{file}: {message}")]
    Kind { file: String, message: String },
}

impl ConfigError {
    /// The key path the error is about, if any.
    pub fn key(&self) -> Option<&str> {
        match self {
            ConfigError::Invalid { key, .. } => Some(key),
            _ => None,
        }
    }
}

/// Which kind of file a configuration is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConfigKind {
    Vehicle,
    Camera,
    Track,
    Daemon,
}

impl ConfigKind {
    const ALL: [(ConfigKind, &'static str); 4] = [
        (ConfigKind::Vehicle, "vehicle"),
        (ConfigKind::Camera, "camera"),
        (ConfigKind::Track, "track"),
        (ConfigKind::Daemon, "flightd"),
    ];

    pub fn table(self) -> &'static str {
        Self::ALL
            .iter()
            .find(|(k, _)| *k == self)
            .map(|(_, t)| *t)
            .unwrap_or("?")
    }
}

/// A loaded and validated configuration file.
#[derive(Clone, Debug)]
pub enum ConfigFile {
    Vehicle(Vehicle),
    Camera(Camera),
    Track(Track),
    Daemon(Box<DaemonConfig>),
}

/// Where a document came from, for messages and for resolving relative paths.
pub struct Source<'a> {
    pub name: &'a str,
    pub text: &'a str,
    pub dir: Option<&'a Path>,
}

impl Source<'_> {
    /// An error at `path`, located in the text (or at 1:1 if the key is absent altogether).
    pub(crate) fn error(&self, path: &KeyPath, message: impl Into<String>) -> ConfigError {
        let (line, column) =
            locate(self.text, path).map_or((1, 1), |s| line_col(self.text, s.start));
        ConfigError::Invalid {
            file: self.name.to_string(),
            key: path.to_string(),
            line,
            column,
            message: message.into(),
        }
    }

    fn parse_error(&self, e: toml::de::Error) -> ConfigError {
        let span = e.span().unwrap_or(0..0);
        let (line, column) = line_col(self.text, span.start);
        let mut key = path_at(self.text, &span).to_string();
        // "unknown field `x`" and "missing field `x`": name the field itself.
        let msg = e.message().trim().to_string();
        if let Some(field) = msg.split('`').nth(1)
            && (msg.starts_with("unknown field") || msg.starts_with("missing field"))
        {
            let parent = key.clone();
            let ends_with_field = parent.rsplit(['.', ']']).next() == Some(field);
            if !ends_with_field {
                key = if parent.is_empty() {
                    field.to_string()
                } else {
                    format!("{parent}.{field}")
                };
            }
        }
        if key.is_empty() {
            key = "(document)".into();
        }
        ConfigError::Invalid {
            file: self.name.to_string(),
            key,
            line,
            column,
            message: msg,
        }
    }

    /// Deserialize with serde, turning its error into a located one.
    pub(crate) fn deserialize<T: DeserializeOwned>(&self) -> Result<T, ConfigError> {
        toml::from_str(self.text).map_err(|e| self.parse_error(e))
    }

    /// Detect the kind from the single top-level table.
    pub fn kind(&self) -> Result<ConfigKind, ConfigError> {
        let table: toml::Table = self.deserialize()?;
        let found: Vec<ConfigKind> = ConfigKind::ALL
            .iter()
            .filter(|(_, name)| table.contains_key(*name))
            .map(|(k, _)| *k)
            .collect();
        match found.as_slice() {
            [k] => Ok(*k),
            [] => Err(ConfigError::Kind {
                file: self.name.into(),
                message: "not a known configuration: expected one top-level table of [vehicle], [camera], [track] or [flightd]".into(),
            }),
            _ => Err(ConfigError::Kind {
                file: self.name.into(),
                message: "more than one of [vehicle], [camera], [track], [flightd] in one file; keep one kind per file".into(),
            }),
        }
    }
}

fn read(path: &Path) -> Result<String, ConfigError> {
    std::fs::read_to_string(path).map_err(|e| ConfigError::Io {
        file: path.display().to_string(),
        message: e.to_string(),
    })
}

/// Load any configuration from text, detecting its kind.
pub fn parse(source: &Source) -> Result<ConfigFile, ConfigError> {
    Ok(match source.kind()? {
        ConfigKind::Vehicle => ConfigFile::Vehicle(vehicle_file::parse(source)?),
        ConfigKind::Camera => ConfigFile::Camera(camera_file::parse(source)?),
        ConfigKind::Track => ConfigFile::Track(track_file::parse(source)?),
        ConfigKind::Daemon => ConfigFile::Daemon(Box::new(daemon_file::parse(source)?)),
    })
}

/// Load any configuration file, detecting its kind.
pub fn load(path: &Path) -> Result<ConfigFile, ConfigError> {
    let text = read(path)?;
    let name = path.display().to_string();
    parse(&Source {
        name: &name,
        text: &text,
        dir: path.parent(),
    })
}

fn load_kind(path: &Path, want: ConfigKind) -> Result<ConfigFile, ConfigError> {
    let text = read(path)?;
    let name = path.display().to_string();
    let source = Source {
        name: &name,
        text: &text,
        dir: path.parent(),
    };
    let kind = source.kind()?;
    if kind != want {
        return Err(ConfigError::Kind {
            file: name,
            message: format!(
                "expected a {} file ([{}]), found [{}]",
                want.table(),
                want.table(),
                kind.table()
            ),
        });
    }
    parse(&source)
}

pub fn load_vehicle(path: &Path) -> Result<Vehicle, ConfigError> {
    match load_kind(path, ConfigKind::Vehicle)? {
        ConfigFile::Vehicle(v) => Ok(v),
        _ => unreachable!("load_kind checked the kind"),
    }
}

pub fn load_camera(path: &Path) -> Result<Camera, ConfigError> {
    match load_kind(path, ConfigKind::Camera)? {
        ConfigFile::Camera(c) => Ok(c),
        _ => unreachable!("load_kind checked the kind"),
    }
}

pub fn load_track(path: &Path) -> Result<Track, ConfigError> {
    match load_kind(path, ConfigKind::Track)? {
        ConfigFile::Track(t) => Ok(t),
        _ => unreachable!("load_kind checked the kind"),
    }
}

pub fn load_daemon(path: &Path) -> Result<DaemonConfig, ConfigError> {
    match load_kind(path, ConfigKind::Daemon)? {
        ConfigFile::Daemon(d) => Ok(*d),
        _ => unreachable!("load_kind checked the kind"),
    }
}

/// Resolve a path written in a config file relative to that file's directory.
pub(crate) fn resolve(dir: Option<&Path>, p: &str) -> PathBuf {
    let path = Path::new(p);
    match dir {
        Some(d) if path.is_relative() => d.join(path),
        _ => path.to_path_buf(),
    }
}

#[cfg(test)]
mod tests;
