//! Helpers for the cross-process tests in `tests/tests/`: build a workspace binary once, run
//! it as a child that is killed when the test ends, and find configs and reference data.

pub mod hover;

use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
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

/// A command for a workspace binary, built on first use (same profile as the tests).
pub fn binary(package: &str, bin: &str) -> Command {
    let mut cmd = Command::new(binary_path(package, bin));
    cmd.current_dir(workspace());
    cmd
}

/// The path of a workspace binary. On first use in a test process every workspace binary is
/// built in one `cargo build --workspace --bins`: one feature resolution for all of them,
/// the workspace's (a build per package resolves each package's own features, and rebuilt
/// the shared crates once per package after every change); `flightd` needs `flightd-lab`
/// beside it anyway.
pub fn binary_path(package: &str, bin: &str) -> PathBuf {
    static BUILT: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    let dir = BUILT.get_or_init(|| {
        let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
        let mut build = Command::new(cargo);
        build
            .arg("build")
            .arg("--workspace")
            .arg("--bins")
            .arg("--manifest-path")
            .arg(workspace().join("Cargo.toml"));
        if !cfg!(debug_assertions) {
            build.arg("--release");
        }
        let status = build
            .status()
            .map_err(|e| format!("cannot run cargo: {e}"))?;
        if !status.success() {
            return Err(format!("cargo build --workspace --bins: {status}"));
        }
        let target = std::env::var_os("CARGO_TARGET_DIR")
            .map(PathBuf::from)
            .unwrap_or_else(|| workspace().join("target"));
        Ok(target.join(if cfg!(debug_assertions) {
            "debug"
        } else {
            "release"
        }))
    });
    let path = match dir {
        Ok(dir) => dir.join(bin),
        Err(e) => panic!("building the workspace binaries for {package}/{bin}: {e}"),
    };
    assert!(
        path.exists(),
        "{package}/{bin} was not built at {}",
        path.display()
    );
    path
}

/// Run `flightd` with `args` in the workspace, require success and exactly one line on
/// stdout, and parse it as one JSON object (what `--json` promises scripts).
pub fn flightd_json(args: &[&std::ffi::OsStr]) -> serde_json::Value {
    let out = binary("flightd", "flightd")
        .args(args)
        .output()
        .expect("flightd runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(stdout.trim().lines().count(), 1, "{stdout}");
    serde_json::from_str(stdout.trim()).expect("one JSON object")
}

/// A free UDP port on the loopback interface.
pub fn free_udp_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .unwrap_or(14540)
}

/// A child process killed when dropped.
pub struct ChildGuard(pub Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Start `sim` serving `udpin:127.0.0.1:PORT` with extra flags; logs go to the test's stderr.
pub fn spawn_sim(port: u16, extra: &[&str]) -> ChildGuard {
    let mut cmd = binary("sim", "sim");
    cmd.arg("--vehicle")
        .arg(config("vehicles/rpg.toml"))
        .arg("--mavlink")
        .arg(format!("udpin:127.0.0.1:{port}"))
        .arg("--exit-with-parent")
        .args(extra);
    cmd.env("RUST_LOG", "warn").stdout(Stdio::null());
    ChildGuard(cmd.spawn().expect("sim starts"))
}

/// Whether a client an interop test talks to (pymavlink, MAVSDK, MAVProxy) is missing:
/// `probe` fails without it. Then the test says so and checks nothing; CI installs them
/// (`.ci/run`) and fails here without one.
pub fn client_missing(what: &str, mut probe: Command, install: &str) -> bool {
    let available = probe
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !available {
        assert!(
            std::env::var("CI").is_err(),
            "{what} must be installed in CI ({install})"
        );
        eprintln!("skipped: {what} is not installed ({install})");
    }
    !available
}

/// A `python3 -c CODE` probe for [`client_missing`].
pub fn python_probe(code: &str) -> Command {
    let mut c = Command::new("python3");
    c.args(["-c", code]);
    c
}
