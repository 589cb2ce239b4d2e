//! The signing streams flightd has accepted, kept across restarts: without them a signed
//! command recorded in one run is a new stream to the next run, accepted if it is less than
//! a minute old (the spec's window), and with no saved floor at all on a companion
//! computer whose clock restarts at 1970.
//!
//! One small file per instance in the state directory, written atomically (temporary file,
//! then rename) and readable by its owner alone; only when a frame was accepted since the
//! last write, at most every [`SAVE_PERIOD`].

use anyhow::{Context, Result};
use hal::signing::Verifier;
use std::io::Write;
use std::os::unix::fs::{DirBuilderExt, OpenOptionsExt};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

pub const SAVE_PERIOD: Duration = Duration::from_secs(2);

/// systemd's `StateDirectory` (`/var/lib/flightd` in the shipped unit), else the XDG state
/// directory, else `~/.local/state/flightd`, else the temporary directory.
pub fn state_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("STATE_DIRECTORY") {
        // systemd may list several, colon-separated: the first is ours.
        let first = dir
            .to_string_lossy()
            .split(':')
            .next()
            .unwrap_or("")
            .to_string();
        if !first.is_empty() {
            return PathBuf::from(first);
        }
    }
    if let Some(dir) = std::env::var_os("XDG_STATE_HOME").filter(|d| !d.is_empty()) {
        return PathBuf::from(dir).join("flightd");
    }
    if let Some(home) = std::env::var_os("HOME").filter(|d| !d.is_empty()) {
        return PathBuf::from(home).join(".local/state/flightd");
    }
    std::env::temp_dir().join("flightd-state")
}

#[derive(Debug)]
pub struct SigningState {
    path: PathBuf,
    written: String,
    last_save: Option<Instant>,
}

impl SigningState {
    /// The instance's file in `dir`; its streams (if it exists) go into `verifiers`.
    pub fn open(dir: &Path, instance: &str, verifiers: &mut [&mut Verifier]) -> Result<Self> {
        let path = dir.join(format!("{instance}.signing"));
        let written = match std::fs::read_to_string(&path) {
            Ok(text) => {
                for v in verifiers.iter_mut() {
                    v.restore(&text).with_context(|| {
                        format!(
                            "signing state {} is corrupt (remove it to start afresh; \
                             recorded commands then stay refused for their first minute only)",
                            path.display()
                        )
                    })?;
                }
                tracing::info!(path = %path.display(), "signing streams restored");
                text
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
            Err(e) => {
                return Err(e).with_context(|| format!("cannot read {}", path.display()));
            }
        };
        std::fs::DirBuilder::new()
            .recursive(true)
            .mode(0o700)
            .create(dir)
            .with_context(|| format!("cannot create the state directory {}", dir.display()))?;
        Ok(SigningState {
            path,
            written,
            last_save: None,
        })
    }

    /// Write the streams if they changed and the last write is [`SAVE_PERIOD`] old (or
    /// `now` is set: at shutdown).
    pub fn save(&mut self, verifier: &Verifier, force: bool) -> Result<()> {
        if !force && self.last_save.is_some_and(|t| t.elapsed() < SAVE_PERIOD) {
            return Ok(());
        }
        let text = verifier.to_text();
        if text == self.written {
            return Ok(());
        }
        let tmp = self.path.with_extension("signing.tmp");
        let write = || -> std::io::Result<()> {
            let mut f = std::fs::OpenOptions::new()
                .write(true)
                .create(true)
                .truncate(true)
                .mode(0o600)
                .open(&tmp)?;
            f.write_all(text.as_bytes())?;
            f.sync_all()?;
            std::fs::rename(&tmp, &self.path)
        };
        write().with_context(|| format!("cannot save {}", self.path.display()))?;
        self.written = text;
        self.last_save = Some(Instant::now());
        Ok(())
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hal::signing::SigningKey;

    #[test]
    fn saved_streams_come_back_and_a_corrupt_file_is_named() {
        let dir =
            std::env::temp_dir().join(format!("flightd-signing-state-{}", std::process::id()));
        let key = SigningKey::from_hex(&"d4".repeat(32)).unwrap();
        let mut v = Verifier::new(key.clone());
        v.restore("7 8 9 1234\n").unwrap();
        let mut state = SigningState::open(&dir, "t", &mut [&mut v]).unwrap();
        state.save(&v, true).unwrap();
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(state.path())
            .unwrap()
            .permissions()
            .mode()
            & 0o777;
        assert_eq!(mode, 0o600);
        let mut back = Verifier::new(key.clone());
        SigningState::open(&dir, "t", &mut [&mut back]).unwrap();
        assert_eq!(back.to_text(), v.to_text());
        std::fs::write(state.path(), "garbage").unwrap();
        let err = SigningState::open(&dir, "t", &mut [&mut Verifier::new(key)]).unwrap_err();
        assert!(format!("{err:#}").contains("corrupt"), "{err:#}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
