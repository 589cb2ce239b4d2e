//! The signing streams flightd has accepted, kept across restarts: without them a signed
//! command recorded in one run is a new stream to the next run, accepted if it is less than
//! a minute old (the spec's window), and with no saved floor at all on a companion
//! computer whose clock restarts at 1970.
//!
//! One small file per instance in the state directory, written atomically (temporary file,
//! then rename) and readable by its owner alone; only when a frame was accepted since the
//! last write, at most every [`SAVE_PERIOD`]. Restored streams have their floor raised by
//! `hal::signing::RESTORE_MARGIN`, which covers what was accepted after the last write.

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
    /// The verifier's accepted count at the last write.
    saved_accepted: u64,
    last_save: Option<Instant>,
    writing: Option<std::thread::JoinHandle<Result<()>>>,
}

impl SigningState {
    /// The instance's file in `dir`; its streams (if it exists) go into `verifiers`.
    pub fn open(dir: &Path, instance: &str, verifiers: &mut [&mut Verifier]) -> Result<Self> {
        let path = dir.join(format!("{instance}.signing"));
        match std::fs::read_to_string(&path) {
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
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                return Err(e).with_context(|| format!("cannot read {}", path.display()));
            }
        }
        std::fs::DirBuilder::new()
            .recursive(true)
            .mode(0o700)
            .create(dir)
            .with_context(|| format!("cannot create the state directory {}", dir.display()))?;
        Ok(SigningState {
            path,
            saved_accepted: 0,
            last_save: None,
            writing: None,
        })
    }

    /// Write the streams if a frame was accepted since the last write and that write is
    /// [`SAVE_PERIOD`] old (or `force`: at shutdown). The write (with its `fsync`, which
    /// can take long on an SD card) runs on a thread of its own: the caller is the router,
    /// which carries every setpoint and state. With `force` it is waited for.
    pub fn save(&mut self, verifier: &Verifier, force: bool) -> Result<()> {
        if verifier.accepted() == self.saved_accepted
            || (!force && self.last_save.is_some_and(|t| t.elapsed() < SAVE_PERIOD))
        {
            return Ok(());
        }
        // A write still running: the next call writes the newer streams.
        if self.writing.as_ref().is_some_and(|w| !w.is_finished()) && !force {
            return Ok(());
        }
        if let Some(w) = self.writing.take() {
            w.join()
                .unwrap_or_else(|_| Err(anyhow::anyhow!("the writer panicked")))?;
        }
        let text = verifier.to_text();
        self.saved_accepted = verifier.accepted();
        self.last_save = Some(Instant::now());
        let path = self.path.clone();
        let write = move || -> Result<()> {
            let tmp = path.with_extension("signing.tmp");
            let mut f = std::fs::OpenOptions::new()
                .write(true)
                .create(true)
                .truncate(true)
                .mode(0o600)
                .open(&tmp)
                .with_context(|| format!("cannot save {}", tmp.display()))?;
            f.write_all(text.as_bytes())?;
            f.sync_all()?;
            std::fs::rename(&tmp, &path)
                .with_context(|| format!("cannot save {}", path.display()))?;
            Ok(())
        };
        if force {
            return write();
        }
        self.writing = Some(
            std::thread::Builder::new()
                .name("signing-state".into())
                .spawn(write)
                .context("cannot start the signing state's writer")?,
        );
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
        // A frame accepted (what makes a save write), from stream (255, 190, 0).
        let mut v = Verifier::new(key.clone());
        let mut state = SigningState::open(&dir, "t", &mut [&mut v]).unwrap();
        let mut bytes = Vec::new();
        hal::wire::encode(
            mavlink::MavHeader {
                system_id: 255,
                component_id: 190,
                sequence: 0,
            },
            &mavlink::dialects::common::MavMessage::HEARTBEAT(Default::default()),
            &mut bytes,
        );
        hal::signing::Signer::new(key.clone(), 0).sign(&mut bytes);
        let mut frames = Vec::new();
        hal::wire::decode(
            &bytes,
            false,
            &mut hal::wire::RxStats::default(),
            &mut frames,
        );
        v.verify(&frames[0], &bytes).unwrap();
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
        // The same frame once more, after the "restart": refused.
        assert!(back.verify(&frames[0], &bytes).is_err());
        assert!(
            back.to_text().contains("\n255 190 0 "),
            "{}",
            back.to_text()
        );
        std::fs::write(state.path(), "garbage").unwrap();
        let err = SigningState::open(&dir, "t", &mut [&mut Verifier::new(key)]).unwrap_err();
        assert!(format!("{err:#}").contains("corrupt"), "{err:#}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
