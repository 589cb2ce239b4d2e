//! Where a process of the stack runs: its CPUs and, for the planner worker, its niceness.
//! The controller runs SCHED_FIFO (`controller::realtime`), above every normal process; the
//! worker's niceness keeps its seconds of planning on both cores from also crowding the
//! daemon, the simulator and the logs, which share the normal scheduler with it. On a
//! companion computer with more cores, pinning gives the controller a core of its own
//! (docs/ARCHITECTURE.md, *Cores*).

use std::io;

/// The calling thread's niceness, 0 (normal) to 19 (the least CPU when contended). Threads
/// started afterwards inherit it (Linux keeps niceness per thread), so call it before the
/// process starts its workers.
pub fn set_nice(nice: i32) -> io::Result<()> {
    if !(0..=19).contains(&nice) {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("niceness must be within 0..=19, got {nice}"),
        ));
    }
    // SAFETY: setpriority takes plain integers; who = 0 is the calling thread on Linux.
    let r = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, nice) };
    if r != 0 {
        return Err(io::Error::last_os_error());
    }
    Ok(())
}

/// The calling thread's niceness.
pub fn nice() -> i32 {
    // SAFETY: getpriority takes plain integers. (-1 is also a valid niceness; the stack
    // never lowers it below 0, so no errno check is needed to tell the two apart.)
    unsafe { libc::getpriority(libc::PRIO_PROCESS, 0) }
}

/// Run the calling thread (and the threads it starts afterwards) on `cpus` only; nothing
/// to do for an empty list. Fails naming the CPUs when none of them exists or may be used.
pub fn pin_to_cpus(cpus: &[usize]) -> io::Result<()> {
    if cpus.is_empty() {
        return Ok(());
    }
    // SAFETY: cpu_set_t is plain bits; CPU_ZERO/CPU_SET write within the set we own.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    let capacity = 8 * std::mem::size_of::<libc::cpu_set_t>();
    for &cpu in cpus {
        if cpu >= capacity {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("CPU {cpu} is beyond the {capacity} this system call can name"),
            ));
        }
        unsafe { libc::CPU_SET(cpu, &mut set) };
    }
    // SAFETY: the set is initialised and its size is passed with it; pid 0 is this thread.
    let r = unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
    if r != 0 {
        let e = io::Error::last_os_error();
        return Err(io::Error::new(
            e.kind(),
            format!("cannot run on CPUs {cpus:?}: {e}"),
        ));
    }
    Ok(())
}

/// The CPUs the calling thread may run on.
pub fn cpus() -> Vec<usize> {
    // SAFETY: as in `pin_to_cpus`; the kernel fills the set we own.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
    if r != 0 {
        return Vec::new();
    }
    (0..8 * std::mem::size_of::<libc::cpu_set_t>())
        .filter(|&c| unsafe { libc::CPU_ISSET(c, &set) })
        .collect()
}

/// The process's peak resident memory so far [kB] (`VmHWM`), if the system reports it.
pub fn peak_resident_kb() -> Option<u64> {
    status_kb("self", "VmHWM")
}

/// A memory figure [kB] of /proc/`pid`/status (`pid`: a number or `self`), e.g. `VmRSS`.
pub fn status_kb(pid: &str, field: &str) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| {
        l.strip_prefix(field)
            .is_some_and(|rest| rest.starts_with(':'))
    })?;
    line.split_whitespace().nth(1)?.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_thread_made_nicer_stays_nicer_and_its_children_inherit() {
        // A thread of its own: niceness cannot be raised back without privileges.
        std::thread::spawn(|| {
            set_nice(7).unwrap();
            assert_eq!(nice(), 7);
            let child = std::thread::spawn(nice).join().unwrap();
            assert_eq!(child, 7);
            assert!(set_nice(20).is_err() && set_nice(-1).is_err());
        })
        .join()
        .unwrap();
    }

    #[test]
    fn a_thread_pinned_runs_on_its_cpus_only_and_nonsense_is_named() {
        std::thread::spawn(|| {
            let all = cpus();
            assert!(!all.is_empty());
            pin_to_cpus(&all[..1]).unwrap();
            assert_eq!(cpus(), all[..1].to_vec());
            pin_to_cpus(&[]).unwrap();
            assert_eq!(cpus(), all[..1].to_vec(), "an empty list changes nothing");
            let e = pin_to_cpus(&[100_000]).unwrap_err();
            assert!(e.to_string().contains("100000"), "{e}");
        })
        .join()
        .unwrap();
    }

    #[test]
    fn the_peak_resident_memory_grows_with_what_was_touched() {
        // From what is resident now (the mark may stand higher, from earlier tests).
        let before = status_kb("self", "VmRSS").unwrap();
        // 64 MB written page by page: the high-water mark must reach most of it above.
        let mut block = vec![0u8; 64 << 20];
        for i in (0..block.len()).step_by(4096) {
            block[i] = 1;
        }
        std::hint::black_box(&block);
        let after = peak_resident_kb().unwrap();
        assert!(after >= before + 48 * 1024, "{before} kB -> {after} kB");
    }
}
