//! The main job as a user runs it: `flightd sim` in real time, 100 Hz against the wall
//! clock. A test binary of its own so that no CPU-heavy lockstep flight runs beside it on
//! this 2-core machine (cargo runs test binaries one after another).

mod common;
use common::{assert_clean_race, sitl};

#[test]
fn real_time_flight_passes_every_gate_and_lands() {
    let r = sitl(&[]);
    assert_clean_race(&r);
    assert_eq!(r["lockstep"], false);
}
