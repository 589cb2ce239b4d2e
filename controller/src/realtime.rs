//! The process side of real time on Linux: a monotonic clock with absolute-deadline sleeps
//! (`clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`, so a late wake-up does not shift
//! every later deadline), and SCHED_FIFO + mlockall when configured and permitted.
//!
//! Why it reports instead of failing: on a development machine or a VM the process usually
//! lacks CAP_SYS_NICE / RLIMIT_RTPRIO and RLIMIT_MEMLOCK. The controller must still fly (in
//! SITL), so each refusal becomes a warning naming what was refused and how to allow it
//! (the systemd unit sets the limits).

use crate::control_loop::Clock;

/// The monotonic clock, paced by absolute deadlines.
#[derive(Clone, Copy, Debug)]
pub struct MonotonicClock {
    origin: libc::timespec,
}

fn now_timespec() -> libc::timespec {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec into the pointer we own.
    unsafe {
        libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts);
    }
    ts
}

fn seconds(ts: &libc::timespec) -> f64 {
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

impl MonotonicClock {
    pub fn new() -> MonotonicClock {
        MonotonicClock {
            origin: now_timespec(),
        }
    }
}

impl Default for MonotonicClock {
    fn default() -> Self {
        MonotonicClock::new()
    }
}

impl Clock for MonotonicClock {
    fn now(&mut self) -> f64 {
        seconds(&now_timespec()) - seconds(&self.origin)
    }

    fn sleep_until(&mut self, deadline: f64) {
        if !deadline.is_finite() {
            return;
        }
        let absolute = seconds(&self.origin) + deadline;
        let sec = absolute.floor();
        let ts = libc::timespec {
            tv_sec: sec as libc::time_t,
            tv_nsec: ((absolute - sec) * 1e9) as libc::c_long,
        };
        // Interrupted sleeps (EINTR) are resumed; a deadline in the past returns at once.
        loop {
            // SAFETY: clock_nanosleep reads the timespec we own; no remainder is requested.
            let r = unsafe {
                libc::clock_nanosleep(
                    libc::CLOCK_MONOTONIC,
                    libc::TIMER_ABSTIME,
                    &ts,
                    std::ptr::null_mut(),
                )
            };
            if r != libc::EINTR {
                break;
            }
        }
    }
}

/// What [`enable`] achieved; each refusal carries the reason to print.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RealtimeReport {
    pub fifo: Result<i32, String>,
    pub memory_locked: Result<(), String>,
}

/// SCHED_FIFO at `priority` for the calling thread, then lock all current and future pages
/// (no page fault in the loop after start-up).
pub fn enable(priority: i32) -> RealtimeReport {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: sched_setscheduler reads the parameter struct we own; pid 0 is this thread.
    let fifo = if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
        Ok(priority)
    } else {
        Err(format!(
            "SCHED_FIFO priority {priority} refused ({}); grant CAP_SYS_NICE or LimitRTPRIO (the systemd unit does)",
            std::io::Error::last_os_error()
        ))
    };
    // SAFETY: mlockall takes flags only.
    let memory_locked = if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
        Ok(())
    } else {
        Err(format!(
            "mlockall refused ({}); raise RLIMIT_MEMLOCK (LimitMEMLOCK=infinity in the systemd unit)",
            std::io::Error::last_os_error()
        ))
    };
    RealtimeReport {
        fifo,
        memory_locked,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn absolute_sleeps_do_not_drift() {
        let mut c = MonotonicClock::new();
        let start = c.now();
        for k in 1..=20 {
            c.sleep_until(start + k as f64 * 0.002);
        }
        let elapsed = c.now() - start;
        // Never early; lateness is the machine's, not accumulated per sleep.
        assert!(elapsed >= 0.04, "{elapsed}");
        c.sleep_until(start);
        c.sleep_until(f64::NAN);
    }
}
