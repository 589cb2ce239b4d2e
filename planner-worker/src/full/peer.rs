//! Stage 3's discretised race as plain data, for a peer solver to solve the same problem:
//! `bench/ipopt_stage3.py` builds it in CasADi and solves it with IPOPT (the baseline of
//! `flightd bench plan --stage full --peer ipopt`). Physical units throughout (the peer
//! does its own scaling); the rows are those of [`super::race`]:
//!
//! - nodes k = 0..N, the state x_k (17: p, q, v, ω, f); intervals k < N, the thrust rates
//!   u_k (4) and the step h_k = h̄_s η_s, one η per segment s;
//! - x_{k+1} = RK4(x_k, u_k, h_k) with `substeps` steps, q renormalised after them;
//! - x_0 = `start`; at N: p, v as `end_*`, ω = 0;
//! - at the node ending segment s: gate s's planes (a·p = b) and sides (a·p ≤ b), or its
//!   ball (‖p − c‖ ≤ r);
//! - every node after the first: f in [f_min, f_max], |ω| ≤ ω_max (1 − rate_margin); every interval:
//!   |u| ≤ ḟ_max, η in [η_min, η_max], |ω| ≤ ω_max (1 − rate_margin) after one RK4 step of
//!   h/2 from the node; nodes strictly between the ends: p_z ≥ `min_height`;
//! - cost Σ_k h_k (1 + w ‖u_k / ḟ_max‖²).

use super::ocp::StagedNlp;
use super::race::{GateRows, RaceProblem};
use model::state::NX;
use serde::Serialize;

/// A traversal set's rows at the node that ends its segment.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct PeerGate {
    /// `[a_x, a_y, a_z, b]`: a·p = b.
    pub planes: Vec<[f64; 4]>,
    /// `[a_x, a_y, a_z, b]`: a·p ≤ b.
    pub sides: Vec<[f64; 4]>,
    /// `[c_x, c_y, c_z, r]`: ‖p − c‖ ≤ r (TOWP).
    pub ball: Option<[f64; 4]>,
}

/// The vehicle as the dynamics use it (eq. 3).
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct PeerVehicle {
    pub mass: f64,
    pub gravity: f64,
    /// Diagonal inertia [kg m²] and body-frame linear drag coefficients.
    pub inertia: [f64; 3],
    pub drag: [f64; 3],
    /// τ = A f: 3 rows of 4 (the rotors' torques).
    pub torque_allocation: [[f64; 4]; 3],
    pub thrust_min: f64,
    pub thrust_max: f64,
    pub thrust_rate_max: f64,
    pub body_rate_max: [f64; 3],
}

/// The whole discretised problem and the warm start stage 3 starts from.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct PeerProblem {
    pub vehicle: PeerVehicle,
    /// Intervals per segment and each segment's nominal step h̄_s [s].
    pub nodes: Vec<usize>,
    pub h_ref: Vec<f64>,
    pub substeps: usize,
    pub rate_margin: f64,
    pub input_weight: f64,
    pub eta_min: f64,
    pub eta_max: f64,
    pub min_height: f64,
    pub start: Vec<f64>,
    pub end_position: [f64; 3],
    pub end_velocity: [f64; 3],
    pub gates: Vec<PeerGate>,
    /// The warm start: x_k for k = 0..=N, u_k for k < N (η = 1).
    pub initial_states: Vec<Vec<f64>>,
    pub initial_inputs: Vec<[f64; 4]>,
}

fn row(a: &nalgebra::Vector3<f64>, b: f64) -> [f64; 4] {
    [a.x, a.y, a.z, b]
}

impl PeerProblem {
    pub fn of(p: &RaceProblem<'_>) -> PeerProblem {
        let v = &p.dynamics.vehicle;
        let alloc = v.torque_allocation();
        let gates = p
            .spec
            .gates
            .iter()
            .map(|g| match g {
                GateRows::Halfspaces { planes, sides } => PeerGate {
                    planes: planes.iter().map(|(a, b)| row(a, *b)).collect(),
                    sides: sides.iter().map(|(a, b)| row(a, *b)).collect(),
                    ball: None,
                },
                GateRows::Ball { center, radius } => PeerGate {
                    planes: Vec::new(),
                    sides: Vec::new(),
                    ball: Some(row(center, *radius)),
                },
            })
            .collect();
        let n = p.intervals();
        let mut initial_states = Vec::with_capacity(n + 1);
        let mut initial_inputs = Vec::with_capacity(n);
        let mut y = [0.0; super::race::NV];
        for k in 0..=n {
            let nv = p.dims(k).nv;
            p.initial(k, &mut y[..nv]);
            let (x, _, u) = p.unscale(k, &y[..nv]);
            initial_states.push(x.as_slice().to_vec());
            if k < n {
                initial_inputs.push([u[0], u[1], u[2], u[3]]);
            }
        }
        let s = &p.settings;
        PeerProblem {
            vehicle: PeerVehicle {
                mass: v.mass,
                gravity: v.gravity,
                inertia: [v.inertia.x, v.inertia.y, v.inertia.z],
                drag: [v.drag.x, v.drag.y, v.drag.z],
                torque_allocation: [0, 1, 2]
                    .map(|r| [alloc[(r, 0)], alloc[(r, 1)], alloc[(r, 2)], alloc[(r, 3)]]),
                thrust_min: v.thrust_min,
                thrust_max: v.thrust_max,
                thrust_rate_max: v.thrust_rate_max,
                body_rate_max: [v.body_rate_max.x, v.body_rate_max.y, v.body_rate_max.z],
            },
            nodes: p.nodes.clone(),
            h_ref: p.h_ref.clone(),
            substeps: s.substeps,
            rate_margin: s.rate_margin,
            input_weight: s.input_weight,
            eta_min: s.eta_min,
            eta_max: s.eta_max,
            min_height: p.height_floor(),
            start: p.spec.start.as_slice()[..NX].to_vec(),
            end_position: p.spec.end_position.into(),
            end_velocity: p.spec.end_velocity.into(),
            gates,
            initial_states,
            initial_inputs,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::state::idx;

    #[test]
    fn the_peer_problem_has_the_race_s_nodes_rows_and_warm_start() {
        let problem = crate::full::race::tests::small_problem(Vec::new());
        let peer = PeerProblem::of(&problem);
        let n = problem.intervals();
        assert_eq!(peer.nodes.iter().sum::<usize>(), n);
        assert_eq!(
            (peer.initial_states.len(), peer.initial_inputs.len()),
            (n + 1, n)
        );
        assert_eq!(peer.gates.len() + 1, peer.nodes.len());
        // The warm start begins at the race's start; the rest is the guess, unscaled.
        assert_eq!(peer.initial_states[0], peer.start);
        assert_eq!(peer.initial_states[3][idx::V], 5.0);
        assert_eq!(peer.initial_inputs[3], [20.0, -10.0, 5.0, 0.0]);
        // A planar square (one plane, four sides), then a ball.
        assert_eq!(
            (peer.gates[0].planes.len(), peer.gates[0].sides.len()),
            (1, 4)
        );
        assert_eq!(peer.gates[1].ball, Some([2.0, 0.5, 1.2, 0.3]));
        let lap: f64 = peer
            .nodes
            .iter()
            .zip(&peer.h_ref)
            .map(|(n, h)| *n as f64 * h)
            .sum();
        assert!((lap - 0.6).abs() < 1e-12, "{lap}");
        // The exported plane is the row the race evaluates at its gate node.
        let k = (0..=n).find(|&k| problem.gate_at(k) == Some(0)).unwrap();
        let [ax, ay, az, b] = peer.gates[0].planes[0];
        let mut out = crate::full::ocp::StageEval::new(problem.dims(k), problem.dims(k + 1).nv);
        let mut y = vec![0.0; problem.dims(k).nv];
        problem.initial(k, &mut y);
        let mut next = vec![0.0; problem.dims(k + 1).nv];
        problem.initial(k + 1, &mut next);
        problem.eval(k, &y, Some(&next), &mut out, false);
        let p = &peer.initial_states[k][idx::P..idx::P + 3];
        assert!((out.local[0] - (ax * p[0] + ay * p[1] + az * p[2] - b)).abs() < 1e-12);
    }
}
