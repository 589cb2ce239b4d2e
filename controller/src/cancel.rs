//! SIGTERM while the controller arms: flightd cancels an ARM by it. Before the flight
//! controller answers nothing is armed and the default (terminate at once) is right; from
//! the handshake (which arms it) until the race starts, the signal is only noted, and the
//! controller disarms the flight controller before it stops.

use anyhow::Result;
use hal::{FlightController, MavlinkHal};
use std::sync::atomic::{AtomicBool, Ordering};

static SEEN: AtomicBool = AtomicBool::new(false);

extern "C" fn note(_: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    SEEN.store(true, Ordering::SeqCst);
}

/// While held, SIGTERM is noted instead of ending the process.
pub struct SigtermNoted;

pub fn catch_sigterm() -> SigtermNoted {
    // SAFETY: installs a handler that only stores to an atomic.
    unsafe { libc::signal(libc::SIGTERM, note as *const () as libc::sighandler_t) };
    SigtermNoted
}

impl SigtermNoted {
    pub fn seen(&self) -> bool {
        SEEN.load(Ordering::SeqCst)
    }

    /// Back to the default (terminate); whether one came meanwhile.
    pub fn release(self) -> bool {
        // SAFETY: restores the default disposition.
        unsafe { libc::signal(libc::SIGTERM, libc::SIG_DFL) };
        SEEN.load(Ordering::SeqCst)
    }
}

/// Arming was cancelled after the flight controller armed: disarm it, then stop.
pub fn disarm_and_stop(hal: &mut MavlinkHal) -> Result<()> {
    tracing::warn!("arming cancelled (SIGTERM): disarming the flight controller");
    hal.disarm()?;
    Ok(())
}
