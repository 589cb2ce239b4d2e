//! The soak as a test: a binary of its own, since it compares the machine's iceoryx2 files
//! before and after (another test's daemon running beside it would look like a leftover),
//! and cargo runs test binaries one after another.

/// A short soak of the shipped daemon in lockstep, one flight per fault in turn (none,
/// worker killed, worker stopped, controller killed, ground station gone, a late
/// duplicating link, a flood): each ends in every gate or a safe landing, nothing is left
/// running or orphaned, flightd stops cleanly and leaves no iceoryx2 files behind. (The
/// 200-flight soak and its memory and descriptor figures: docs/results.md.)
#[test]
fn a_soak_through_every_fault_ends_every_flight_safely_and_leaves_nothing_behind() {
    let r = tests::flightd_json(&[
        "bench".as_ref(),
        "soak".as_ref(),
        "--flights".as_ref(),
        "7".as_ref(),
        "--cycle".as_ref(),
        "--json".as_ref(),
    ]);
    assert_eq!(r["ok"], 7, "{r}");
    assert_eq!(r["crashes"], 0, "{r}");
    assert_eq!(r["orphaned_processes"], 0, "{r}");
    assert_eq!(r["leftover_ipc_files"], serde_json::json!([]), "{r}");
    assert_eq!(r["daemon_exit"], "exit status: 0", "{r}");
    // The controller killed in the race is the one safe landing short of the gates.
    assert!(r["safe_landings"].as_u64().unwrap() <= 1, "{r}");
}
