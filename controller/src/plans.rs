//! The controller binary's trajectory source over shared memory: the planner worker's
//! results. The first is the race; later ones that continue the plan being flown are
//! replans, offered to the loop to take over at their switch time.

use anyhow::{Context, Result, bail};
use controller::control_loop::{TrajectorySource, TrajectorySwitch};
use controller::mission;
use model::trajectory::Trajectory;
use std::time::{Duration, Instant};

pub struct IpcPlans {
    // The node outlives the port made from it.
    results: ipc::ResultSubscriber,
    _node: ipc::Node,
    /// The plan whose replans are accepted (the newest one offered or flown).
    pub current: u64,
    /// Loop reference time of `current`'s t = 0, until a switch resets the loop's clock.
    offset: f64,
    hover_after: f64,
    /// The vehicle's hover thrusts, for the hover a replan ends in (`mission::hover_at`).
    pub hover_thrusts: Option<nalgebra::Vector4<f64>>,
    pub replans: u64,
    /// `current` and `offset` before the latest offer, restored if the loop refuses it.
    before_offer: (u64, f64),
    /// Lockstep only: the plan requests, to see a replan of the flown plan asked for ...
    requests: Option<ipc::RequestSubscriber>,
    /// ... and its id until the worker answers it (with a plan or a failure).
    awaited: Option<u64>,
    /// Lockstep only: the planner worker's heartbeats, so that a hold for a replan ends
    /// when the worker has crashed or stopped.
    beats: Option<WorkerBeats>,
}

/// The planner worker's heartbeats as the lockstep controller watches them.
struct WorkerBeats {
    subscriber: ipc::HeartbeatSubscriber,
    /// When the last beat was received (or the watch began).
    last: Instant,
    /// The silence after which the worker counts as gone.
    timeout: Duration,
}

/// No plan came while the controller waited for its first.
#[derive(Debug, thiserror::Error)]
#[error("no trajectory from the planner worker of instance `{instance}` within {timeout} s")]
pub struct NoPlan {
    pub instance: String,
    pub timeout: f64,
}

impl IpcPlans {
    /// Wait for the first plan (a plan from the track's start, not a replan).
    pub fn first(instance: &str, timeout: f64) -> Result<(IpcPlans, Trajectory)> {
        let node = ipc::node("controller")?;
        let results = ipc::result_subscriber(&node, instance)?;
        let deadline = Instant::now() + Duration::from_secs_f64(timeout.max(0.0));
        loop {
            let mut newest = None;
            while let Some(sample) = results.receive().context("receiving plan results")? {
                if sample.replan_of == 0 && sample.status != ipc::PLAN_OK {
                    // A failed or superseded plan: the worker publishes the plan to fly
                    // after it (a newer one, or the last good one again).
                    tracing::info!(id = sample.id, "not a plan to fly: waiting for the next");
                } else if sample.replan_of == 0 {
                    // Converted right away: the sample is shared memory lent by the worker.
                    newest = Some((sample.id, sample.to_trajectory()));
                }
            }
            if let Some((id, t)) = newest {
                let t = t.context("the planner worker's trajectory")?;
                let plans = IpcPlans {
                    results,
                    _node: node,
                    current: id,
                    offset: 0.0,
                    hover_after: mission::MissionSettings::default().hover_after,
                    hover_thrusts: None,
                    replans: 0,
                    before_offer: (id, 0.0),
                    requests: None,
                    awaited: None,
                    beats: None,
                };
                return Ok((plans, t));
            }
            if Instant::now() > deadline {
                return Err(NoPlan {
                    instance: instance.to_string(),
                    timeout,
                }
                .into());
            }
            if node.wait(Duration::from_millis(20)).is_err() {
                bail!("interrupted while waiting for a trajectory");
            }
        }
    }

    /// Lockstep: watch the plan requests, so that the loop can hold the simulated world while
    /// a replan of the flown plan is being made (`Self::awaiting_replan`). In real time the
    /// switch lead covers the planning; in lockstep the world runs about 30 times faster
    /// than real time and any replan would arrive after its switch time.
    /// `worker_timeout`: the heartbeat silence after which the worker counts as gone (the
    /// supervisor's `heartbeat_timeout_s`).
    pub fn watch_requests(&mut self, instance: &str, worker_timeout: Duration) -> Result<()> {
        self.requests = Some(ipc::request_subscriber(&self._node, instance)?);
        self.beats = Some(WorkerBeats {
            subscriber: ipc::heartbeat_subscriber(&self._node, instance)?,
            last: Instant::now(),
            timeout: worker_timeout,
        });
        Ok(())
    }
}

impl TrajectorySource for IpcPlans {
    fn poll(&mut self) -> Option<TrajectorySwitch> {
        while let Some(requests) = &self.requests {
            match requests.receive() {
                Ok(Some(r)) if r.replan_of == self.current && r.replan_of != 0 => {
                    self.awaited = Some(r.id);
                }
                Ok(Some(_)) => {}
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!("plan requests: {e:?}");
                    break;
                }
            }
        }
        let mut offer = None;
        loop {
            let sample = match self.results.receive() {
                Ok(Some(s)) => s,
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!("plan results: {e:?}");
                    break;
                }
            };
            if self.awaited == Some(sample.id) {
                self.awaited = None;
            }
            if sample.replan_of != self.current || sample.replan_of == 0 {
                continue;
            }
            match sample.to_trajectory() {
                Ok(t) => {
                    let at = self.offset + sample.switch_at_s;
                    tracing::info!(id = sample.id, at, "replan received");
                    self.before_offer = (self.current, self.offset);
                    self.current = sample.id;
                    // The new trajectory's t = 0 becomes the loop's zero when it takes over.
                    self.offset = 0.0;
                    self.replans += 1;
                    offer = Some(TrajectorySwitch {
                        trajectory: mission::with_hover(&t, self.hover_after, self.hover_thrusts),
                        at,
                    });
                }
                Err(e) => tracing::warn!(id = sample.id, "replan refused: {e}"),
            }
        }
        offer
    }

    /// The loop flies on with the plan before the refused replan: its replans are the ones to
    /// take, timed on its clock.
    fn refused(&mut self) {
        (self.current, self.offset) = self.before_offer;
        self.replans = self.replans.saturating_sub(1);
    }

    /// Lockstep: the planner worker has been without a heartbeat for longer than its
    /// timeout (since the watch began, if none came): how long. A crashed worker answers
    /// no replan. `None` while it beats, and when not watching.
    fn gone(&mut self) -> Option<Duration> {
        let beats = self.beats.as_mut()?;
        loop {
            match beats.subscriber.receive() {
                Ok(Some(b)) if b.process == ipc::PROCESS_PLANNER_WORKER => {
                    beats.last = Instant::now();
                }
                Ok(Some(_)) => {}
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!("heartbeats: {e:?}");
                    break;
                }
            }
        }
        Some(beats.last.elapsed()).filter(|silence| *silence > beats.timeout)
    }

    /// A replan of the flown plan was asked for and has no answer yet.
    fn awaiting(&self) -> bool {
        self.awaited.is_some()
    }

    /// Stop waiting for the awaited replan (the loop waited long enough); a late answer is
    /// then offered like any other, and refused if it is late.
    fn give_up(&mut self) {
        self.awaited = None;
    }

    /// Where the race sits in the mission: replans of the first plan are timed on its clock.
    fn starts_at(&mut self, t: f64) {
        self.offset = t;
    }

    fn current_plan(&self) -> u64 {
        self.current
    }
}
