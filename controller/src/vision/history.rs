//! The last few hundred milliseconds of the estimate, so that a camera frame, which arrives
//! after the detector's latency, corrects the estimate at the instant it was exposed: the
//! estimate is rolled back to the reading before the exposure, corrected there, and the
//! readings since are applied again. Fixed size (a ring), allocated once.

use super::filter::{Estimate, FixOutcome, ImuInput, Vio};
use model::math::quat_nlerp;
use nalgebra::{Matrix3, Vector3, Vector4};

/// Readings kept: 0.32 s at 100 Hz, well beyond a detector's latency.
pub const DEPTH: usize = 32;

/// How far past the newest reading a frame may be stamped and still be taken [s] (two
/// readings at 100 Hz).
pub const FUTURE_SLACK_S: f64 = 0.02;

#[derive(Clone, Copy, Debug)]
struct Record {
    /// The flight controller's clock [s].
    time: f64,
    estimate: Estimate,
    /// The measured attitude at `time`.
    q: Vector4<f64>,
    /// The reading that led from the record before to this one.
    input: Option<ImuInput>,
}

/// The ring of records, newest last.
pub struct History {
    records: Box<[Record; DEPTH]>,
    /// Index of the newest record and how many are valid.
    newest: usize,
    len: usize,
}

impl History {
    pub fn new(time: f64, estimate: Estimate, q: Vector4<f64>) -> History {
        let first = Record {
            time,
            estimate,
            q,
            input: None,
        };
        History {
            records: Box::new([first; DEPTH]),
            newest: 0,
            len: 1,
        }
    }

    pub fn latest(&self) -> &Estimate {
        &self.records[self.newest].estimate
    }

    pub fn latest_time(&self) -> f64 {
        self.records[self.newest].time
    }

    pub fn latest_attitude(&self) -> Vector4<f64> {
        self.records[self.newest].q
    }

    /// Propagate the newest estimate by `input` to `time`, where the attitude is `q`.
    pub fn push(&mut self, vio: &Vio, input: ImuInput, time: f64, q: Vector4<f64>) {
        let mut estimate = *self.latest();
        vio.predict(&mut estimate, &input);
        self.newest = (self.newest + 1) % DEPTH;
        self.len = (self.len + 1).min(DEPTH);
        self.records[self.newest] = Record {
            time,
            estimate,
            q,
            input: Some(input),
        };
    }

    /// The ring index `back` records before the newest.
    fn index(&self, back: usize) -> usize {
        (self.newest + DEPTH - back) % DEPTH
    }

    /// How many records back from the newest the one at or just before `t` is; `None` when
    /// `t` is older than the history, or newer than the newest by more than
    /// [`FUTURE_SLACK_S`] (a detector's clock ahead of the flight controller's: not a
    /// measurement to extrapolate the estimate to).
    fn find(&self, t: f64) -> Option<usize> {
        if t > self.latest_time() + FUTURE_SLACK_S {
            return None;
        }
        (0..self.len).find(|&back| self.records[self.index(back)].time <= t + 1e-6)
    }

    /// The attitude at `t`, between the records around it (normalised linear interpolation:
    /// a 10 ms step turns the vehicle by a tenth of a radian at race rates, and a bearing
    /// turned with an attitude that old misplaces a gate corner by as much).
    pub fn attitude_at(&self, t: f64) -> Option<Vector4<f64>> {
        let back = self.find(t)?;
        let before = &self.records[self.index(back)];
        if back == 0 {
            return Some(before.q);
        }
        let after = &self.records[self.index(back - 1)];
        Some(between((before.time, &before.q), (after.time, &after.q), t))
    }

    /// Correct the estimate at `t` with a fix and apply the readings since again; `None` when
    /// `t` is older than the history.
    pub fn correct_at(
        &mut self,
        vio: &Vio,
        t: f64,
        position: &Vector3<f64>,
        covariance: &Matrix3<f64>,
    ) -> Option<FixOutcome> {
        let back = self.find(t)?;
        let i = self.index(back);
        let ahead = t - self.records[i].time;
        let mut estimate = self.records[i].estimate;
        let outcome = vio.correct(&mut estimate, position, covariance, ahead);
        if outcome == FixOutcome::Rejected {
            return Some(outcome);
        }
        self.records[i].estimate = estimate;
        for later in (0..back).rev() {
            let j = self.index(later);
            if let Some(input) = self.records[j].input {
                vio.predict(&mut estimate, &input);
            }
            self.records[j].estimate = estimate;
        }
        Some(outcome)
    }
}

/// The attitude at `t` between the attitudes `q0` at `t0` and `q1` at `t1` (the later one
/// when they share a time).
pub fn between(
    (t0, q0): (f64, &Vector4<f64>),
    (t1, q1): (f64, &Vector4<f64>),
    t: f64,
) -> Vector4<f64> {
    let span = t1 - t0;
    let w = if span > 0.0 {
        ((t - t0) / span).clamp(0.0, 1.0)
    } else {
        1.0
    };
    quat_nlerp(q0, q1, w)
}

/// The attitude half-way between `a` and `b` (the interval's middle), as a rotation.
pub fn midway(a: &Vector4<f64>, b: &Vector4<f64>) -> Matrix3<f64> {
    model::math::rotation(&quat_nlerp(a, b, 0.5))
}
