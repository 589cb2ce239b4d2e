//! The flight controller's clock as seen from ours, by MAVLink TIMESYNC (PX4's
//! `mavlink_timesync`): we send `tc1 = 0, ts1 = our time`; the autopilot answers with
//! `tc1 = its time, ts1 = ours echoed`. Per answer, the round trip is `now − ts1` and the
//! offset (theirs − ours) is `tc1 − (ts1 + now)/2`, exact when both directions take as long.
//!
//! What a bad link needs from it: a state's age from its own time stamp rather than from
//! when it arrived (a late or reordered datagram is old, whenever it comes), and the one-way
//! latency a command will take, which the controller predicts over.
//!
//! The offset is taken from the answer with the shortest round trip among the recent ones
//! (the least queueing, so the least asymmetry); the latency is the median of recent half
//! round trips, which a lost or a once-late answer does not move.

use std::collections::VecDeque;

/// Answers kept for the estimates.
const WINDOW: usize = 16;

#[derive(Clone, Debug)]
pub struct TimeSync {
    /// (round trip, offset) of recent answers [s].
    answers: VecDeque<(f64, f64)>,
    /// Our send times of requests not yet answered [s] (the echo identifies the request).
    outstanding: VecDeque<i64>,
}

impl Default for TimeSync {
    fn default() -> Self {
        TimeSync {
            answers: VecDeque::with_capacity(WINDOW),
            outstanding: VecDeque::with_capacity(WINDOW),
        }
    }
}

impl TimeSync {
    /// A request's `ts1` for our time `now` [s] (nanoseconds, as TIMESYNC carries them).
    pub fn request(&mut self, now: f64) -> i64 {
        let ts1 = (now * 1e9).round() as i64;
        if self.outstanding.len() == WINDOW {
            self.outstanding.pop_front();
        }
        self.outstanding.push_back(ts1);
        ts1
    }

    /// An answer (`tc1` theirs, `ts1` ours echoed) received at our time `now` [s]. Answers to
    /// requests we did not send (another client's, a duplicate) are ignored: false.
    pub fn answer(&mut self, tc1: i64, ts1: i64, now: f64) -> bool {
        let Some(i) = self.outstanding.iter().position(|&t| t == ts1) else {
            return false;
        };
        self.outstanding.remove(i);
        let sent = ts1 as f64 * 1e-9;
        let rtt = now - sent;
        if !(0.0..10.0).contains(&rtt) {
            return false;
        }
        let offset = tc1 as f64 * 1e-9 - 0.5 * (sent + now);
        if self.answers.len() == WINDOW {
            self.answers.pop_front();
        }
        self.answers.push_back((rtt, offset));
        true
    }

    /// Their clock minus ours [s], once an answer came.
    pub fn offset(&self) -> Option<f64> {
        self.answers
            .iter()
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|&(_, offset)| offset)
    }

    /// One-way latency: the median half round trip [s].
    pub fn latency(&self) -> Option<f64> {
        if self.answers.is_empty() {
            return None;
        }
        // A fixed array: this runs every control tick, which allocates nothing.
        let mut rtts = [f64::INFINITY; WINDOW];
        for (r, a) in rtts.iter_mut().zip(&self.answers) {
            *r = a.0;
        }
        let n = self.answers.len();
        rtts[..n].sort_unstable_by(f64::total_cmp);
        Some(0.5 * rtts[n / 2])
    }

    /// Our time of an instant of theirs.
    pub fn to_local(&self, remote: f64) -> Option<f64> {
        self.offset().map(|o| remote - o)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offset_and_latency_come_from_the_round_trips_and_strangers_are_ignored() {
        let mut ts = TimeSync::default();
        assert_eq!((ts.offset(), ts.latency()), (None, None));
        // Their clock is 100 s ahead; 20 ms each way, one answer queued 60 ms longer.
        for (k, extra) in [0.0, 0.06, 0.0, 0.0, 0.0].iter().enumerate() {
            let sent = 1.0 + k as f64;
            let ts1 = ts.request(sent);
            let theirs = sent + 0.02 + 100.0;
            assert!(ts.answer((theirs * 1e9) as i64, ts1, sent + 0.04 + extra));
        }
        assert!((ts.offset().unwrap() - 100.0).abs() < 1e-6);
        assert!((ts.latency().unwrap() - 0.02).abs() < 1e-6);
        assert!((ts.to_local(105.0).unwrap() - 5.0).abs() < 1e-6);
        // An echo of nothing we sent, and the same answer twice.
        assert!(!ts.answer(5, 123, 10.0));
        let ts1 = ts.request(20.0);
        assert!(ts.answer(1, ts1, 20.04));
        assert!(!ts.answer(1, ts1, 20.05));
    }
}
