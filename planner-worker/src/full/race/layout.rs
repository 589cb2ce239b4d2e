//! Where things sit in a stage, named once. The variables: y_k = [x̂_k (NX), η_k, û_k (NU)]
//! ([`ETA`], [`U`], [`NV`]). The inequality rows g ≤ 0 ([`StageRows`]), in the order the
//! stage's dimensions count them, its evaluation writes them and its Hessian reads their
//! multipliers. And the nodes of the race ([`node_layout`], [`node_times`]).

use model::state::{NU, NX};
use std::ops::Range;

/// Variables of a stage that has an input: the state, η, the input.
pub const NV: usize = NX + 1 + NU;
/// Where η (the step's scale) and the input sit among a stage's variables.
pub const ETA: usize = NX;
pub const U: usize = NX + 1;

/// A block of consecutive inequality rows.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Rows {
    pub start: usize,
    pub len: usize,
}

impl Rows {
    pub fn end(&self) -> usize {
        self.start + self.len
    }

    pub fn range(&self) -> Range<usize> {
        self.start..self.end()
    }
}

/// The rows of the node's state bounds (thrusts, then body rates) at every node but the
/// first.
pub const STATE_BOUND_ROWS: usize = 2 * NU + 2 * 3;

/// The inequality rows of one stage. A box bound lo ≤ v ≤ hi is two rows, v − hi ≤ 0 then
/// lo − v ≤ 0 (the interior point method takes one-sided rows, each with its slack).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StageRows {
    /// Rotor thrusts, [f_min, f_max]: 2 × NU (every node but the first, whose state is
    /// given).
    pub thrust: Rows,
    /// Body rates at the node within the limit less the margin: 2 × 3 (as the thrusts).
    pub rates: Rows,
    /// Rotor thrust rates within ±ḟ_max: 2 × NU (stages with an input).
    pub thrust_rates: Rows,
    /// η within [η_min, η_max]: 2 (stages with an input).
    pub time_step: Rows,
    /// Body rates half-way to the next node: 2 × 3 (stages with an input).
    pub mid_rates: Rows,
    /// The height floor: 1 at the nodes between the fixed ends.
    pub height: Rows,
    /// The traversal set's sides or its ball (the node that ends a segment).
    pub gate: Rows,
}

impl StageRows {
    /// The rows of a stage with or without an input, with or without bounds on its node's
    /// state, with or without the height floor, and with `gate` rows of a traversal set.
    ///
    /// Why the first node has no state bounds: its state is fixed by equality rows, so a
    /// bound on it is either slack or, when the start sits on it (a start thrust clamped to
    /// f_min), a row with no interior. The slack of such a row cannot leave zero, its
    /// multiplier grows to μ/s, and the line search crawls: mixed track 78 (TOWP) went
    /// from |z| 4e4 at iteration 6 to the 300-iteration cap.
    pub fn new(has_input: bool, state_bounds: bool, height: bool, gate: usize) -> StageRows {
        let mut next = 0;
        let mut block = |len: usize| {
            let rows = Rows { start: next, len };
            next += len;
            rows
        };
        let input = usize::from(has_input);
        let state = usize::from(state_bounds);
        StageRows {
            thrust: block(state * 2 * NU),
            rates: block(state * 2 * 3),
            thrust_rates: block(input * 2 * NU),
            time_step: block(input * 2),
            mid_rates: block(input * 2 * 3),
            height: block(usize::from(height)),
            gate: block(gate),
        }
    }

    /// All rows of the stage.
    pub fn total(&self) -> usize {
        self.gate.end()
    }

    /// The block an inequality row belongs to and its index in it (for the debug log).
    pub fn name(&self, row: usize) -> String {
        let blocks = [
            ("thrust", self.thrust),
            ("rates", self.rates),
            ("thrust_rates", self.thrust_rates),
            ("time_step", self.time_step),
            ("mid_rates", self.mid_rates),
            ("height", self.height),
            ("gate", self.gate),
        ];
        blocks
            .iter()
            .find(|(_, b)| b.range().contains(&row))
            .map_or_else(
                || format!("row {row}"),
                |(n, b)| format!("{n}[{}]", row - b.start),
            )
    }
}

/// The node layout of a race: nodes per segment (⌈T_s / dt⌉, at least one) and the nominal
/// step h̄_s = T_s / N_s of each segment.
pub fn node_layout(segment_durations: &[f64], dt: f64) -> (Vec<usize>, Vec<f64>) {
    let nodes: Vec<usize> = segment_durations
        .iter()
        .map(|t| ((t / dt).ceil() as usize).max(1))
        .collect();
    let h_ref = segment_durations
        .iter()
        .zip(&nodes)
        .map(|(t, n)| t / *n as f64)
        .collect();
    (nodes, h_ref)
}

/// The warm start's time at every node 0..=N of the layout.
pub fn node_times(segment_durations: &[f64], dt: f64) -> Vec<f64> {
    let (nodes, h_ref) = node_layout(segment_durations, dt);
    let mut times = vec![0.0];
    let mut t = 0.0;
    for (n, h) in nodes.iter().zip(&h_ref) {
        for _ in 0..*n {
            t += h;
            times.push(t);
        }
    }
    times
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_row_blocks_follow_each_other_without_gaps() {
        let r = StageRows::new(true, true, true, 4);
        let blocks = [
            r.thrust,
            r.rates,
            r.thrust_rates,
            r.time_step,
            r.mid_rates,
            r.height,
            r.gate,
        ];
        for pair in blocks.windows(2) {
            assert_eq!(pair[0].end(), pair[1].start);
        }
        // Thrust 8, rates 6, thrust rates 8, η 2: the half-way rates start at 24.
        assert_eq!(r.mid_rates.range(), 24..30);
        assert_eq!(r.total(), 8 + 6 + 8 + 2 + 6 + 1 + 4);
        // The last node: no input, no floor, no gate.
        let last = StageRows::new(false, true, false, 0);
        assert_eq!(last.total(), STATE_BOUND_ROWS);
        assert_eq!(last.mid_rates.len, 0);
        // The first node: its state is given, only its interval's rows remain.
        let first = StageRows::new(true, false, false, 0);
        assert_eq!(first.thrust.len + first.rates.len, 0);
        assert_eq!(first.total(), 8 + 2 + 6);
    }
}
