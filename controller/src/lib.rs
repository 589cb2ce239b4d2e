//! Model predictive contouring tracking control (paper Sec. VI).
//!
//! - [`qp`]: the optimal-control QP solver — a Riccati recursion inside a primal-dual interior
//!   point for box constraints, all sizes fixed at compile time, workspace allocated once.
//! - [`reference`]: closest-point search, reference nodes and the contouring / progress split.
//! - [`mpctc`]: the law (eq. 60) as a real-time iteration, with [`discretize`] for the
//!   interval sensitivities and [`estimator`] for the online mass / drag estimate.
//! - [`mission`]: take-off, hover, race, hover as one reference trajectory;
//!   [`mission_runner`]: the flight around it (replans, lockstep hold, land commands, the
//!   landing hand-over, take-over) that every flight flies, the `controller` binary's and
//!   the lab tools'.
//! - [`control_loop`]: the loop around the law (timing books, held commands) over a clock trait;
//!   [`realtime`]: the Linux clock, SCHED_FIFO and mlockall for the `controller` binary.
//! - [`vio`]: the visual-inertial position and velocity estimate for gate-based localisation.

pub mod alloc_count;
pub mod control_loop;
pub mod discretize;
pub mod estimator;
pub mod mission;
pub mod mission_runner;
pub mod mpctc;
pub mod qp;
pub mod realtime;
pub mod reference;
pub mod vision;

/// Shared by the unit tests: the RPG vehicle of the shipped configs.
#[cfg(test)]
pub(crate) mod test_support {
    use model::Vehicle;
    use std::path::Path;

    pub fn rpg() -> Vehicle {
        model::config::load_vehicle(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml"),
        )
        .expect("the shipped RPG vehicle loads")
    }
}
