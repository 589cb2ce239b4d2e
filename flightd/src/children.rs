//! The processes flightd starts (`sim`, `controller`, `planner-worker`): where their
//! binaries are and how they are asked to stop.

use anyhow::{Context, Result};
use std::path::PathBuf;
use std::time::Duration;

/// How long a child asked to stop (SIGTERM) gets before it is killed.
pub const STOP_GRACE: Duration = Duration::from_secs(1);

/// A sibling binary of this one (cargo puts all of a workspace's binaries side by side).
pub fn sibling(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe().context("cannot find this executable")?;
    let path = exe.with_file_name(name);
    anyhow::ensure!(
        path.exists(),
        "{name} is missing next to {}: build the workspace (`cargo build --release`)",
        exe.display()
    );
    Ok(path)
}

/// Ask a child to stop cleanly (iceoryx2 removes its ports on SIGTERM).
pub fn request_stop(pid: u32) {
    if let Ok(pid) = i32::try_from(pid) {
        // SAFETY: kill sends a signal to our own child; no memory is involved.
        unsafe {
            libc::kill(pid, libc::SIGTERM);
        }
    }
}
