//! Restart policy of the supervisor: exponential backoff between restarts of a process
//! that keeps failing, reset once it has stayed healthy for a while.

use std::time::Duration;

#[derive(Clone, Debug, PartialEq)]
pub struct Backoff {
    initial: Duration,
    max: Duration,
    next: Duration,
    /// Consecutive failures since the last healthy stretch.
    pub failures: u32,
}

/// A process that ran this long counts as healthy again: its next failure restarts fast.
pub const HEALTHY_AFTER: Duration = Duration::from_secs(10);

impl Backoff {
    pub fn new(initial: Duration, max: Duration) -> Backoff {
        Backoff {
            initial,
            max: max.max(initial),
            next: initial,
            failures: 0,
        }
    }

    /// The delay before the restart after a failure of a process that ran for `ran`.
    pub fn on_failure(&mut self, ran: Duration) -> Duration {
        if ran >= HEALTHY_AFTER {
            self.next = self.initial;
            self.failures = 0;
        }
        self.failures += 1;
        let delay = self.next;
        self.next = (self.next * 2).min(self.max);
        delay
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delays_double_to_the_cap_and_reset_after_a_healthy_run() {
        let mut b = Backoff::new(Duration::from_millis(200), Duration::from_secs(1));
        let quick = Duration::from_millis(50);
        let delays: Vec<_> = (0..5).map(|_| b.on_failure(quick).as_millis()).collect();
        assert_eq!(delays, [200, 400, 800, 1000, 1000]);
        assert_eq!(b.failures, 5);
        assert_eq!(b.on_failure(HEALTHY_AFTER), Duration::from_millis(200));
        assert_eq!(b.failures, 1);
    }
}
