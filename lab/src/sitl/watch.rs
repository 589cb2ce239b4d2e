//! `flightd sim` in flight: the controller's status read over shared memory for the
//! progress bar, and the replan for a vehicle measured heavier than planned, as the daemon
//! makes it, until the controller finishes.

use anyhow::{Result, bail};
use flightd::mass_check::{MassReplans, MassRule};
use ipc::{PlanRequest, UpdateConnections};
use model::trajectory::Trajectory;
use std::process::Child;
use std::time::Duration;

/// How `flightd sim` replans in flight for a vehicle heavier than planned, as the daemon
/// does (`flightd::mass_check`): the race's plan request (its mode, margin and clearance),
/// the switch lead, and the rule.
pub(super) struct MassReplan {
    /// Mode, margin and clearance of the race's plan request.
    pub(super) base: PlanRequest,
    pub(super) switch_ahead_s: f64,
    pub(super) rule: MassRule,
}

/// Wait for the controller to finish; meanwhile, with `show`, draw a progress bar from its
/// status reports (phase, mission time, contouring error). The bar goes to stderr and only
/// to a terminal. From the take-off on, a vehicle measured heavier than planned has the race
/// (or its rest) replanned for its mass.
pub(super) fn watch_flight(
    instance: &str,
    controller: &mut Child,
    worker: &mut Child,
    race: f64,
    show: bool,
    how: &MassReplan,
) -> Result<InFlight> {
    use indicatif::{ProgressBar, ProgressStyle};
    let node = ipc::node("flightd-sim")?;
    let status = ipc::status_subscriber(&node, instance)?;
    let requests = ipc::request_publisher(&node, instance)?;
    let results = ipc::result_subscriber(&node, instance)?;
    let mut mass_replans = MassReplans::default();
    // Plan 1 is the race; replans are numbered from 2.
    let mut next_id = 2;
    // Each replan received: its id, trajectory, switch time and planner stage (2 or 3).
    let mut replans: Vec<(u64, Trajectory, f64, u32)> = Vec::new();
    let (mut flying, mut refused, mut estimate) = (1, 0, f64::NAN);
    // A worker that exits in flight answers no more replans; the race flies on without them.
    let mut worker_exit: Option<String> = None;
    // Take-off and hover (3.5 s), the race, the hover at the end (2 s); landing after.
    let mission = 3.5 + race + 2.0;
    let bar = if show {
        ProgressBar::new((mission * 10.0) as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("{prefix:>8} [{bar:40}] {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_prefix("waiting");
    while controller.try_wait()?.is_none() {
        // Connects subscribers that came after the publisher (the lockstep controller's,
        // which holds the world while a replan of its plan is unanswered).
        requests.update_connections()?;
        if worker_exit.is_none()
            && let Some(status) = worker.try_wait()?
        {
            let text =
                format!("the planner worker exited ({status}) in flight: no replans from here on");
            tracing::warn!("{text}");
            if show {
                bar.println(&text);
            }
            worker_exit = Some(status.to_string());
        }
        let mut newest = None;
        while let Some(s) = status.receive()? {
            if s.plan_id != flying {
                flying = s.plan_id;
                mass_replans.on_flying(flying);
            }
            if s.refused_replans > refused {
                refused = s.refused_replans;
                mass_replans.on_refused();
            }
            newest = Some(*s);
        }
        if let Some(s) = newest {
            let phase = match s.phase() {
                Some(ipc::Phase::Takeoff) => "take-off",
                Some(ipc::Phase::Landing) => "landing",
                Some(ipc::Phase::Armed) => "armed",
                Some(ipc::Phase::Race) => "race",
                None => "unknown phase",
            };
            bar.set_prefix(phase);
            bar.set_position((s.time_s.max(0.0) * 10.0) as u64);
            if s.phase() == Some(ipc::Phase::Race) {
                estimate = s.estimated_mass_kg;
            }
            // Decided on the newest status: in lockstep an older one may be a second behind.
            // From the take-off on: the first gate may come before a replan asked for in the
            // race could take over.
            if matches!(s.phase(), Some(ipc::Phase::Takeoff | ipc::Phase::Race))
                && worker_exit.is_none()
                && let Some(mass) =
                    mass_replans.on_race_status(&how.rule, s.estimated_mass_kg, s.time_s)
            {
                let request = flightd::mass_check::replan_request(
                    next_id,
                    &s,
                    &how.base,
                    how.switch_ahead_s,
                    how.rule.planned_kg,
                    Some(mass),
                );
                ipc::send_request(&requests, request)?;
                mass_replans.requested(next_id, mass);
                next_id += 1;
                let text = flightd::mass_check::replan_text(how.rule.planned_kg, mass);
                tracing::warn!("{text}");
                if show {
                    bar.println(text);
                }
            }
            let err = if s.contour_error_m.is_finite() {
                format!(", contouring error {:.3} m", s.contour_error_m)
            } else {
                String::new()
            };
            bar.set_message(format!(
                "t {:5.1} s{err}, tick {:.2} ms, {} deadline misses",
                s.time_s, s.solve_ms, s.deadline_misses
            ));
        }
        while let Some(sample) = results.receive()? {
            if sample.status != ipc::PLAN_OK {
                mass_replans.on_failed(sample.id);
            } else if sample.replan_of != 0 {
                // Converted right away: the sample is shared memory lent by the worker.
                match sample.to_trajectory() {
                    Ok(t) => replans.push((sample.id, t, sample.switch_at_s, sample.stage)),
                    Err(e) => tracing::warn!("replan {}: {e}", sample.id),
                }
            }
        }
        // 5 ms: in lockstep the world runs about 30 times faster than real time.
        if node.wait(Duration::from_millis(5)).is_err() {
            bar.abandon();
            bail!("interrupted while flying");
        }
    }
    bar.finish_and_clear();
    Ok(InFlight {
        worker_exit,
        measured_mass: mass_replans.flown(),
        estimated_mass: estimate,
        replan: replans
            .into_iter()
            .find(|(id, ..)| *id == flying)
            .map(|(_, t, at, stage)| (t, at, stage)),
    })
}

/// What `flightd sim` saw of the flight: how the planner worker ended if it exited in
/// flight, the mass of the replan for it that was flown (if one was), the last mass
/// estimate of the race, and the replan flown at the end (its trajectory, switch time on
/// plan 1's clock and planner stage).
pub(super) struct InFlight {
    pub(super) worker_exit: Option<String>,
    pub(super) measured_mass: Option<f64>,
    pub(super) estimated_mass: f64,
    pub(super) replan: Option<(Trajectory, f64, u32)>,
}
