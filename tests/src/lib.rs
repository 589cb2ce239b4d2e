//! Helpers for the cross-process tests in `tests/tests/`: build a workspace binary once and
//! find the shipped configs and the shared reference data.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// The workspace root.
pub fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_default()
}

/// A path under `configs/`.
pub fn config(rel: &str) -> PathBuf {
    workspace().join("configs").join(rel)
}

/// A path under `../shared/reference/` (beside the checkout), if present.
pub fn reference(rel: &str) -> Option<PathBuf> {
    let p = workspace().join("../shared/reference").join(rel);
    p.exists().then_some(p)
}

/// A command for a workspace binary, built on first use (debug profile, shared target dir).
pub fn binary(package: &str, bin: &str) -> Command {
    static BUILT: OnceLock<std::sync::Mutex<std::collections::HashMap<String, PathBuf>>> =
        OnceLock::new();
    let map = BUILT.get_or_init(Default::default);
    let mut guard = map.lock().unwrap_or_else(|e| e.into_inner());
    let path = guard
        .entry(format!("{package}/{bin}"))
        .or_insert_with(|| {
            escargot::CargoBuild::new()
                .manifest_path(workspace().join("Cargo.toml"))
                .package(package)
                .bin(bin)
                .run()
                .unwrap_or_else(|e| panic!("building {package}/{bin}: {e}"))
                .path()
                .to_path_buf()
        })
        .clone();
    let mut cmd = Command::new(path);
    cmd.current_dir(workspace());
    cmd
}
