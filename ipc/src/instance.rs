//! One daemon per instance: the iceoryx2 services of an instance are found by name, so a
//! second `flightd` on the same `--instance` would silently join the first's services
//! (its worker taking the other's requests). The lock is an advisory `flock` on a file
//! named for the instance; the kernel drops it when the holder exits, however it exits,
//! so a crashed daemon never leaves the instance locked.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::fd::AsRawFd;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum InstanceError {
    #[error(
        "instance `{instance}` is in use by another flightd (pid {holder}, lock {path}): \
         stop it or choose another --instance"
    )]
    InUse {
        instance: String,
        holder: String,
        path: PathBuf,
    },
    #[error("cannot open the instance lock {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Name(#[from] crate::IpcError),
}

/// Held for as long as this process runs the instance.
#[derive(Debug)]
pub struct InstanceLock {
    _file: File,
    pub path: PathBuf,
}

/// Where instance locks live: the temporary directory, for every user and every way of
/// starting flightd alike, as iceoryx2's services (under /tmp/iceoryx2 and /dev/shm) are
/// (a per-user or per-unit directory would let a second daemon lock a file of its own).
pub fn lock_dir() -> PathBuf {
    std::env::temp_dir()
}

impl InstanceLock {
    /// Take `instance` (in [`lock_dir`]), or say who holds it.
    pub fn acquire(instance: &str) -> Result<InstanceLock, InstanceError> {
        InstanceLock::acquire_in(&lock_dir(), instance)
    }

    pub fn acquire_in(dir: &Path, instance: &str) -> Result<InstanceLock, InstanceError> {
        // The same rule as the service names: no path separators can reach the file name.
        crate::services::service_name(instance, "lock")?;
        let path = dir.join(format!("flightd-{instance}.lock"));
        let io = |source| InstanceError::Io {
            path: path.clone(),
            source,
        };
        // No following a link planted in a shared directory.
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .custom_flags(libc::O_NOFOLLOW)
            .mode(0o644)
            .open(&path)
            .map_err(io)?;
        // SAFETY: flock on a descriptor we own; it has no memory effects.
        if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            let e = std::io::Error::last_os_error();
            if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                let holder = holder.trim().chars().take(20).collect::<String>();
                return Err(InstanceError::InUse {
                    instance: instance.to_string(),
                    holder: if holder.is_empty() {
                        "unknown".into()
                    } else {
                        holder
                    },
                    path,
                });
            }
            return Err(io(e));
        }
        // Ours now: say who holds it, for the next one's error.
        file.set_len(0).map_err(io)?;
        file.rewind().map_err(io)?;
        writeln!(file, "{}", std::process::id()).map_err(io)?;
        Ok(InstanceLock { _file: file, path })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_on_an_instance_is_refused_naming_the_holder_until_the_first_is_dropped() {
        let dir = std::env::temp_dir();
        let instance = format!("lock-test-{}", std::process::id());
        let first = InstanceLock::acquire_in(&dir, &instance).expect("first");
        let second = InstanceLock::acquire_in(&dir, &instance).unwrap_err();
        let text = second.to_string();
        assert!(text.contains(&instance), "{text}");
        assert!(
            text.contains(&std::process::id().to_string()),
            "names the holder: {text}"
        );
        drop(first);
        let again = InstanceLock::acquire_in(&dir, &instance).expect("free again");
        let _ = std::fs::remove_file(&again.path);
        assert!(InstanceLock::acquire_in(&dir, "../etc").is_err());
    }
}
