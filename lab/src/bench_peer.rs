//! `flightd bench plan --stage full --peer ipopt`: the peer baseline of stage 3, the same
//! discretised race (`planner_worker::full::peer`) in CasADi, solved by IPOPT with MUMPS
//! (`lab/peer/ipopt_stage3.py`), from the same warm start, in the same run as ours.

use anyhow::{Context, Result, bail};
use planner_worker::full::peer::PeerProblem;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::process::Command;

/// The peer solvers `--peer` knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Peer {
    /// CasADi + IPOPT (PyPI `casadi`).
    Ipopt,
}

/// One solve, as the script prints it.
#[derive(Clone, Debug, Deserialize)]
struct PeerRun {
    solver: String,
    solved: bool,
    status: Option<String>,
    iterations: Option<u64>,
    lap_s: f64,
    build_s: f64,
    solve_s: f64,
}

/// The peer's figures of one case (medians of the runs).
#[derive(Clone, Debug, Serialize)]
pub struct PeerRow {
    pub solver: String,
    pub solved: bool,
    pub status: Option<String>,
    pub iterations: Option<u64>,
    pub lap_s: f64,
    /// Seconds IPOPT solved (median), and CasADi took to build the problem (median).
    pub solve_median_s: f64,
    pub build_median_s: f64,
    /// The peer's solve against our stage 3 alone, and against our stages 1-3.
    pub ratio_to_stage3: f64,
    pub ratio_to_stages_1_3: f64,
}

/// The script, next to this crate's sources (or under the working directory's `lab/`).
fn script() -> Result<PathBuf> {
    let built = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("peer/ipopt_stage3.py");
    let here = PathBuf::from("lab/peer/ipopt_stage3.py");
    [built, here]
        .into_iter()
        .find(|p| p.exists())
        .context("lab/peer/ipopt_stage3.py is missing")
}

/// Solve `problem` `runs` times with the peer; `stage3_s` and `stages_1_3_s` are our
/// medians of the same case for the ratios.
pub fn solve(
    problem: &PeerProblem,
    runs: usize,
    (stage3_s, stages_1_3_s): (f64, f64),
) -> Result<PeerRow> {
    let script = script()?;
    let file = std::env::temp_dir().join(format!("peer-problem-{}.json", std::process::id()));
    std::fs::write(&file, serde_json::to_string(problem)?)
        .with_context(|| format!("cannot write {}", file.display()))?;
    let mut done: Vec<PeerRun> = Vec::new();
    for _ in 0..runs.max(1) {
        let out = Command::new("python3")
            .arg(&script)
            .arg(&file)
            .output()
            .context("cannot run python3 for the IPOPT baseline")?;
        let stdout = String::from_utf8_lossy(&out.stdout);
        if !out.status.success() {
            bail!(
                "the IPOPT baseline failed ({}): {}{}",
                out.status,
                stdout.trim(),
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        // IPOPT may print its banner first: the answer is the last line.
        let answer = stdout
            .lines()
            .rev()
            .find(|l| !l.trim().is_empty())
            .unwrap_or("");
        done.push(
            serde_json::from_str(answer)
                .with_context(|| format!("the IPOPT baseline printed `{}`", stdout.trim()))?,
        );
    }
    let _ = std::fs::remove_file(&file);
    let median = |f: fn(&PeerRun) -> f64| crate::bench::median(done.iter().map(f).collect());
    let solve = median(|r| r.solve_s);
    let last = done.last().context("no peer run")?;
    Ok(PeerRow {
        solver: last.solver.clone(),
        solved: done.iter().all(|r| r.solved),
        status: last.status.clone(),
        iterations: last.iterations,
        lap_s: last.lap_s,
        solve_median_s: solve,
        build_median_s: median(|r| r.build_s),
        ratio_to_stage3: solve / stage3_s,
        ratio_to_stages_1_3: solve / stages_1_3_s,
    })
}
