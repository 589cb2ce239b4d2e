//! systemd's notification protocol (sd_notify): datagrams like `READY=1` and `WATCHDOG=1`
//! to the socket named by `NOTIFY_SOCKET`. A few lines of ours instead of a crate: the
//! protocol is one `sendto`. Without `NOTIFY_SOCKET` (not under systemd) it does nothing.

use std::os::unix::net::UnixDatagram;
use std::time::Duration;

pub struct Notifier {
    socket: Option<(UnixDatagram, std::os::unix::net::SocketAddr)>,
    /// Half of systemd's `WatchdogSec`, if it set one for us.
    pub watchdog_interval: Option<Duration>,
}

impl Notifier {
    pub fn from_env() -> std::io::Result<Notifier> {
        let watchdog_interval = std::env::var("WATCHDOG_USEC")
            .ok()
            .and_then(|v| v.parse::<u64>().ok())
            .filter(|&us| us > 0)
            .map(|us| Duration::from_micros(us / 2));
        let Some(path) = std::env::var_os("NOTIFY_SOCKET") else {
            return Ok(Notifier {
                socket: None,
                watchdog_interval,
            });
        };
        let path = path.to_string_lossy().into_owned();
        let addr = if let Some(name) = path.strip_prefix('@') {
            use std::os::linux::net::SocketAddrExt;
            std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes())?
        } else {
            std::os::unix::net::SocketAddr::from_pathname(&path)?
        };
        Ok(Notifier {
            socket: Some((UnixDatagram::unbound()?, addr)),
            watchdog_interval,
        })
    }

    pub fn notify(&self, state: &str) {
        if let Some((socket, addr)) = &self.socket
            && let Err(e) = socket.send_to_addr(state.as_bytes(), addr)
        {
            tracing::warn!("sd_notify {state:?}: {e}");
        }
    }
}
