//! The daemon's state between events and one small handler per event: the planner worker's
//! exits and heartbeats, the controller's status, plan results, the ground station's
//! commands, and the periodic telemetry, health and watchdog duties. `super::supervise`
//! only waits for events and calls these.

use super::backoff::Backoff;
use super::commands::{self, Action, Context as CommandContext, Flight, decide};
use super::ground::GroundStation;
use super::notify::Notifier;
use super::signing_state::{self, SigningState};
use super::{RunArgs, plan_request, replan_request, router, spawn_controller, spawn_worker, stop};
use crate::mass_check::{MassReplans, MassRule};
use anyhow::{Context, Result};
use hal::signing::Verifier;
use ipc::UpdateConnections;
use mavlink::dialects::common::MavSeverity;
use model::config::DaemonConfig;
use model::perception::uncertainty::{Scene, UncertaintySettings, pum_of_vehicle, uncertainty_m};
use model::solid_gate::GateSequence;
use model::track::Landmark;
use nalgebra::{Vector3, Vector4};
use std::process::ExitStatus;
use std::time::{Duration, Instant};
use tokio::process::Child;

pub(super) struct Supervision<'a> {
    args: &'a RunArgs,
    cfg: &'a DaemonConfig,
    notifier: Notifier,
    heartbeat_timeout: Duration,
    /// A starting worker gets longer for its first beat (loading, shared-memory set-up).
    first_beat_timeout: Duration,
    backoff: Backoff,
    ground: GroundStation,
    /// The router's loopback address the controller is started on.
    controller_link: String,
    router_thread: Option<std::thread::JoinHandle<()>>,
    /// An ARM was cancelled while the controller armed: its exit is that cancel.
    arming_cancelled: bool,
    boot: Instant,
    landmarks: Vec<Landmark>,
    _node: ipc::Node,
    requests: ipc::RequestPublisher,
    commands: ipc::CommandPublisher,
    command_id: u64,
    /// The planner worker, when it was started, its last heartbeat, and whether the daemon
    /// has told systemd it is ready.
    pub worker: Child,
    worker_started: Instant,
    last_beat: Option<Instant>,
    ready: bool,
    last_watchdog: Instant,
    controller: Option<Child>,
    /// Controllers started so far (a flight each).
    flights: u64,
    /// What the daemon knows of the controller's flight, and whether the newest plan failed.
    flight: Flight,
    failed_plan: Option<u64>,
    /// The newest plan that succeeded: the one a start flies.
    ready_plan: Option<u64>,
    plan_id: u64,
    replan_sent: Option<Instant>,
    last_status: Option<ipc::ControllerStatus>,
    last_status_at: Option<Instant>,
    error_since: Option<Instant>,
    /// This flight's replanning for the mass the controller measures.
    mass_replans: MassReplans,
    mass_rule: MassRule,
    /// The gates, passed by the positions the controller reports (the simulator's test).
    gates: GateSequence,
    last_position: Option<Vector3<f64>>,
}

impl<'a> Supervision<'a> {
    /// Open the links (the router in front of the flight controller, the ground station,
    /// shared memory) and start the planner worker.
    pub fn start(args: &'a RunArgs, cfg: &'a DaemonConfig) -> Result<Supervision<'a>> {
        let notifier = Notifier::from_env().context("NOTIFY_SOCKET")?;
        let sup = &cfg.supervisor;
        let heartbeat_timeout = Duration::from_secs_f64(sup.heartbeat_timeout_s);
        let gs = &cfg.ground_station;
        let gs_address = args.ground_station.clone().unwrap_or(gs.address.clone());
        let fc_address = args.mavlink.clone().unwrap_or(cfg.link.address.clone());
        // flightd routes: the flight controller's link, the controller behind it on the
        // loopback, the ground station in front (docs/ARCHITECTURE.md, "One link").
        // With signing, both the router (all ground-station traffic) and flightd's own
        // command handler check signatures; both start from the streams saved last run.
        let mut signing = None;
        if !gs.signing_key_hex.trim().is_empty() {
            let key = hal::signing::SigningKey::from_hex(&gs.signing_key_hex)?;
            let (mut routed, mut ours) = (Verifier::new(key.clone()), Verifier::new(key.clone()));
            let state = SigningState::open(
                &signing_state::state_dir(),
                &args.instance,
                &mut [&mut routed, &mut ours],
            )?;
            signing = Some((key, routed, ours, state));
        }
        let (router_signing, ground_signing) = match signing {
            Some((key, routed, ours, state)) => (Some((routed, state)), Some((key, ours))),
            None => (None, None),
        };
        let router = router::start(
            &fc_address,
            &gs_address,
            &router::RouterSettings {
                vehicle_system: cfg.link.target_system_id,
                ground_systems: gs.allowed_system_ids.clone(),
                ground_rate_hz: gs.telemetry_hz,
                ground_max_frames_per_s: gs.max_frames_per_s,
            },
            router_signing,
        )?;
        let ground = GroundStation::with_transport(
            router.local,
            cfg.link.system_id,
            gs.component_id,
            ground_signing,
        )
        .with_context(|| format!("ground station link `{gs_address}`"))?;
        let node = ipc::node_without_signal_handling("flightd")?;
        let requests = ipc::request_publisher(&node, &args.instance)?;
        let commands = ipc::command_publisher(&node, &args.instance)?;
        let worker = spawn_worker(args)?;
        tracing::info!(instance = args.instance, "supervising the planner worker");
        Ok(Supervision {
            args,
            cfg,
            notifier,
            heartbeat_timeout,
            first_beat_timeout: heartbeat_timeout * 5,
            backoff: Backoff::new(
                Duration::from_secs_f64(sup.restart_backoff_initial_s),
                Duration::from_secs_f64(sup.restart_backoff_max_s),
            ),
            ground,
            controller_link: router.controller_address,
            router_thread: Some(router.thread),
            arming_cancelled: false,
            flights: 0,
            boot: Instant::now(),
            landmarks: cfg.track.landmarks(),
            _node: node,
            requests,
            commands,
            command_id: 0,
            worker,
            worker_started: Instant::now(),
            last_beat: None,
            ready: false,
            last_watchdog: Instant::now(),
            controller: None,
            flight: Flight::IDLE,
            failed_plan: None,
            ready_plan: None,
            plan_id: 0,
            replan_sent: None,
            last_status: None,
            last_status_at: None,
            error_since: None,
            mass_replans: MassReplans::default(),
            mass_rule: MassRule {
                planned_kg: cfg.vehicle.mass,
                bound: sup.replan_mass_error,
                persist_s: sup.replan_mass_duration_s,
            },
            gates: GateSequence::new(&cfg.track),
            last_position: None,
        })
    }

    /// The worker exited: restart it after the backoff.
    pub async fn on_worker_exit(&mut self, status: std::io::Result<ExitStatus>) -> Result<()> {
        let ran = self.worker_started.elapsed();
        let delay = self.backoff.on_failure(ran);
        self.ground.text(
            MavSeverity::MAV_SEVERITY_WARNING,
            "planner worker exited: restarting",
        );
        tracing::warn!(
            "the planner worker exited ({}) after {:.1} s; restart {} in {:.1} s",
            status
                .map(|s| s.to_string())
                .unwrap_or_else(|e| e.to_string()),
            ran.as_secs_f64(),
            self.backoff.failures,
            delay.as_secs_f64()
        );
        tokio::time::sleep(delay).await;
        self.worker = spawn_worker(self.args)?;
        self.worker_started = Instant::now();
        self.last_beat = None;
        Ok(())
    }

    /// The vehicle's state to the ground station, with the camera's view of the gates from
    /// where it is (eq. 48).
    pub fn on_telemetry(&mut self) {
        let Some(s) = &self.last_status else { return };
        let scene = Scene {
            camera: &self.cfg.camera,
            landmarks: &self.landmarks,
            settings: UncertaintySettings::default(),
        };
        let uncertainty = uncertainty_m(pum_of_vehicle(
            &scene,
            &Vector3::from(s.position),
            &Vector4::from(s.attitude),
        ));
        self.ground
            .state(s, self.boot.elapsed().as_millis() as u32, uncertainty);
    }

    /// HEARTBEAT and SYS_STATUS to the ground station.
    pub fn on_second(&mut self) {
        let healthy = self
            .last_beat
            .is_some_and(|t| t.elapsed() <= self.heartbeat_timeout);
        self.ground.heartbeat(self.controller.is_some());
        let load = self.last_status.map_or(0.0, |s| s.solve_ms / 10.0 * 1000.0);
        self.ground
            .sys_status(healthy, load.clamp(0.0, 1000.0) as u16);
    }

    /// A plan result: said on the ground station; a failed plan on the ground blocks a start
    /// unless an earlier plan succeeded (the worker then publishes that one again).
    pub fn on_plan(&mut self, id: u64, outcome: Result<(f64, u32), String>) {
        match outcome {
            Ok((total, stage)) => {
                self.failed_plan = None;
                let text = if self.ready_plan == Some(id) {
                    format!("plan {id} stays the plan to fly: {total:.2} s (stage {stage})")
                } else {
                    format!("plan {id} ready: {total:.2} s (stage {stage})")
                };
                // A replan in the air continues the flown plan; a start flies a fresh one.
                if !self.flight.in_air() {
                    self.ready_plan = Some(id);
                }
                self.ground.text(MavSeverity::MAV_SEVERITY_INFO, &text);
            }
            // Superseded by a newer request of ours (cancelled in progress or before it
            // ran): not a failure of anything the vehicle could fly.
            Err(why) if id < self.plan_id => {
                tracing::info!(id, newest = self.plan_id, "plan superseded: {why}");
                self.mass_replans.on_failed(id);
            }
            Err(why) => {
                tracing::warn!(id, "plan failed: {why}");
                self.mass_replans.on_failed(id);
                // A failed replan in the air leaves the flown plan; on the ground (a `--fly`
                // controller still waiting for its first plan too) there is nothing to start
                // with until a plan succeeds.
                let flying = if self.flight.left_ground {
                    "; flying on"
                } else {
                    self.failed_plan = Some(id);
                    ""
                };
                self.ground.text(
                    MavSeverity::MAV_SEVERITY_ERROR,
                    &format!("plan {id} failed{flying}: {why}"),
                );
            }
        }
    }

    /// The controller's status: the flight's phase, gates passed, plan switches and refused
    /// replans, and the automatic replans (tracking error, measured mass).
    pub fn on_status(&mut self, s: ipc::ControllerStatus) -> Result<()> {
        // A finished controller's last statuses may still be queued behind its exit: they
        // are not the next flight's (taken for it, the next controller would be "silent" a
        // second later and stopped).
        if self.controller.as_ref().and_then(Child::id) != Some(s.pid) {
            tracing::debug!(
                pid = s.pid,
                "the status of a controller that has finished: ignored"
            );
            return Ok(());
        }
        self.last_status_at = Some(Instant::now());
        self.flight.on_status(s.phase());
        self.count_gates(&s);
        // Changes are this controller's (its flight's), not against the flight before.
        let previous = self.last_status.filter(|l| l.pid == s.pid);
        let before = previous.map_or(super::estimate_health::NONE, |l| l.estimate_health);
        let health_changed = super::estimate_health::change_text(before, &s);
        if let Some((severity, text)) = super::link_health::change_text(previous.as_ref(), &s) {
            self.ground.text(severity, &text);
        }
        if self
            .last_status
            .is_some_and(|l| l.refused_replans < s.refused_replans)
        {
            // The replan came after its switch time: the controller flies on with the plan
            // it has, and a new replan may be asked for at once.
            self.ground.text(
                MavSeverity::MAV_SEVERITY_WARNING,
                // One STATUSTEXT holds 50 characters.
                &format!("replan refused, late; flying plan {} on", s.plan_id),
            );
            self.replan_sent = None;
            self.mass_replans.on_refused();
        }
        if self.last_status.is_some_and(|l| l.plan_id != s.plan_id) && s.plan_id > 0 {
            self.ground.text(
                MavSeverity::MAV_SEVERITY_INFO,
                &format!("flying plan {}", s.plan_id),
            );
            self.replan_sent = None;
            self.mass_replans.on_flying(s.plan_id);
        }
        self.replan_on_error(&s)?;
        self.replan_for_mass(&s)?;
        self.last_status = Some(s);
        // A change of the estimate's health goes out at once, text and values, not at the
        // next telemetry tick (a lost estimate's landing may be over by then in lockstep).
        if let Some((severity, text)) = health_changed {
            self.ground.text(severity, &text);
            self.on_telemetry();
        }
        Ok(())
    }

    fn count_gates(&mut self, s: &ipc::ControllerStatus) {
        let p = Vector3::from(s.position);
        let total = self.gates.total();
        if s.phase() != Some(ipc::Phase::Armed)
            && let Some(from) = self.last_position
            && let Some((name, n)) = self.gates.advance(&from, &p)
        {
            self.ground.text(
                MavSeverity::MAV_SEVERITY_INFO,
                &format!("gate {name} passed ({n}/{total})"),
            );
        }
        self.last_position = Some(p);
    }

    /// Replan when the tracking error stays above the bound.
    fn replan_on_error(&mut self, s: &ipc::ControllerStatus) -> Result<()> {
        let sup = &self.cfg.supervisor;
        let above =
            s.phase() == Some(ipc::Phase::Race) && s.contour_error_m > sup.replan_error_bound_m;
        if !above {
            self.error_since = None;
            return Ok(());
        }
        let persisted = self
            .error_since
            .get_or_insert_with(Instant::now)
            .elapsed()
            .as_secs_f64()
            >= sup.replan_error_duration_s;
        if persisted
            && self
                .replan_sent
                .is_none_or(|t| t.elapsed() > Duration::from_secs(3))
        {
            self.plan_id += 1;
            let mass = self.mass_replans.mass();
            let request = replan_request(self.cfg, self.plan_id, s, mass);
            ipc::send_request(&self.requests, request)?;
            self.replan_sent = Some(Instant::now());
            self.error_since = None;
            self.ground.text(
                MavSeverity::MAV_SEVERITY_WARNING,
                &format!("tracking error {:.2} m: replanning", s.contour_error_m),
            );
        }
        Ok(())
    }

    /// A vehicle heavier than planned: the rest of the race for its mass.
    fn replan_for_mass(&mut self, s: &ipc::ControllerStatus) -> Result<()> {
        if matches!(s.phase(), Some(ipc::Phase::Takeoff | ipc::Phase::Race))
            && s.plan_id > 0
            && let Some(mass) =
                self.mass_replans
                    .on_race_status(&self.mass_rule, s.estimated_mass_kg, s.time_s)
        {
            self.plan_id += 1;
            self.mass_replans.requested(self.plan_id, mass);
            let request = replan_request(self.cfg, self.plan_id, s, Some(mass));
            ipc::send_request(&self.requests, request)?;
            self.replan_sent = Some(Instant::now());
            self.ground.text(
                MavSeverity::MAV_SEVERITY_WARNING,
                &crate::mass_check::replan_text(self.cfg.vehicle.mass, mass),
            );
        }
        Ok(())
    }

    /// A heartbeat: the worker's first makes the daemon ready (and with `--fly` starts the
    /// flight).
    pub fn on_beat(&mut self, beat: ipc::Heartbeat) -> Result<()> {
        if beat.process != ipc::PROCESS_PLANNER_WORKER || Some(beat.pid) != self.worker.id() {
            return Ok(());
        }
        self.last_beat = Some(Instant::now());
        if self.ready {
            return Ok(());
        }
        self.ready = true;
        self.notifier.notify("READY=1");
        self.ground.text(
            MavSeverity::MAV_SEVERITY_INFO,
            "flightd ready: planner worker up",
        );
        tracing::info!(pid = beat.pid, "planner worker up; ready");
        // The plan is made as soon as the worker is up; the controller takes the kept result
        // whenever the race starts.
        self.plan_id += 1;
        ipc::send_request(&self.requests, plan_request(self.cfg, self.plan_id))?;
        if self.args.fly {
            self.start_flight(false)?;
            self.flight = Flight::started(false);
        }
        Ok(())
    }

    /// A new flight: its controller, the gates counted from the first again, and the
    /// vehicle's mass not yet measured.
    fn start_flight(&mut self, wait_for_start: bool) -> Result<()> {
        self.gates.reset();
        self.last_position = None;
        self.mass_replans = MassReplans::default();
        self.flights += 1;
        self.controller = Some(spawn_controller(
            self.args,
            &self.controller_link,
            wait_for_start,
            self.flights,
        )?);
        Ok(())
    }

    /// The ground station's commands, each decided by `commands::decide` and acknowledged.
    pub fn on_ground_commands(&mut self) -> Result<()> {
        self.requests.update_connections()?;
        let allowed = self.cfg.ground_station.allowed_system_ids.clone();
        for cmd in self.ground.poll_commands(&allowed) {
            let context = CommandContext {
                ready: self.ready,
                failed_plan: self.failed_plan,
                ready_plan: self.ready_plan,
            };
            let decision = decide(cmd.command, cmd.param1, cmd.param2, &self.flight, &context);
            if let Some(action) = &decision.action {
                self.act(action)?;
                self.flight = commands::after(&self.flight, action);
            }
            if let Some((severity, text)) = &decision.text {
                self.ground.text(*severity, text);
            }
            let result = decision.result;
            tracing::info!(command = ?cmd.command, from = cmd.from.0, ?result, "ground station command");
            self.ground.ack(cmd.from, cmd.command, result);
        }
        Ok(())
    }

    fn act(&mut self, action: &Action) -> Result<()> {
        match action {
            Action::StartController { wait_for_start } => self.start_flight(*wait_for_start)?,
            // Still waiting for a plan or the flight controller's heartbeat, the controller
            // ends on SIGTERM; from the handshake on it disarms first (controller/src/
            // cancel.rs), and armed on the ground it obeys the DISARM sent with it.
            Action::CancelArming => {
                self.command_id += 1;
                let disarm =
                    ipc::ControllerCommand::new(self.command_id, ipc::GroundCommand::Disarm);
                ipc::send_command(&self.commands, disarm)?;
                if let Some(pid) = self.controller.as_ref().and_then(|c| c.id()) {
                    tracing::info!("arming cancelled: stopping the controller");
                    crate::children::request_stop(pid);
                }
                self.arming_cancelled = true;
            }
            Action::Send(kind) => {
                self.command_id += 1;
                let command = ipc::ControllerCommand::new(self.command_id, *kind);
                ipc::send_command(&self.commands, command)?;
            }
            // In the air: the rest of the flown plan from the state predicted
            // `replan_switch_ahead_s` ahead; on the ground, a fresh plan.
            Action::Plan { in_air, overrides } => {
                self.plan_id += 1;
                let mut request = match &self.last_status {
                    Some(s) if *in_air && s.plan_id > 0 => {
                        self.replan_sent = Some(Instant::now());
                        replan_request(self.cfg, self.plan_id, s, self.mass_replans.mass())
                    }
                    _ => plan_request(self.cfg, self.plan_id),
                };
                overrides.apply(&mut request);
                ipc::send_request(&self.requests, request)?;
            }
        }
        Ok(())
    }

    /// A worker without heartbeats is killed (and restarted when it exits); the watchdog
    /// is petted only while it beats.
    pub fn watch_worker(&mut self) {
        let silent = match self.last_beat {
            Some(t) => t.elapsed() > self.heartbeat_timeout,
            None => self.worker_started.elapsed() > self.first_beat_timeout,
        };
        if silent {
            tracing::warn!("no heartbeat from the planner worker: restarting it");
            let _ = self.worker.start_kill();
        }
        if let Some(interval) = self.notifier.watchdog_interval
            && !silent
            && self.last_watchdog.elapsed() >= interval
        {
            self.notifier.notify("WATCHDOG=1");
            self.last_watchdog = Instant::now();
        }
    }

    /// A controller whose status stops while it runs is hung: its setpoints have stopped
    /// too and the flight controller's failsafe has the vehicle. Stop it (it is not
    /// restarted) and say so; say how a finished controller's flight ended.
    pub fn watch_controller(&mut self) {
        if let (Some(c), Some(at)) = (&mut self.controller, self.last_status_at)
            && at.elapsed() > self.heartbeat_timeout
            && matches!(c.try_wait(), Ok(None))
        {
            tracing::error!("the controller is silent: stopping it");
            self.ground.text(
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "controller silent: stopped; flight controller failsafe",
            );
            let _ = c.start_kill();
            self.last_status_at = None;
        }
        let Some(c) = &mut self.controller else {
            return;
        };
        let Ok(Some(status)) = c.try_wait() else {
            return;
        };
        // Not restarted: a controller that stopped mid-flight must not take off again on
        // its own; the flight controller's failsafe has the vehicle.
        tracing::info!("the controller finished ({status})");
        let cancelled = std::mem::take(&mut self.arming_cancelled);
        let (severity, text) = match (status.success(), self.flight.left_ground) {
            (true, false) => (MavSeverity::MAV_SEVERITY_INFO, "disarmed on the ground"),
            (true, true) => (MavSeverity::MAV_SEVERITY_INFO, "flight finished: landed"),
            (false, false) if cancelled => (
                MavSeverity::MAV_SEVERITY_INFO,
                "arming cancelled: disarmed on the ground",
            ),
            (false, false) if status.code() == Some(ipc::EXIT_NO_FLIGHT_CONTROLLER) => (
                MavSeverity::MAV_SEVERITY_ERROR,
                "not armed: no heartbeat from the flight controller (connected? address?)",
            ),
            (false, false) if status.code() == Some(ipc::EXIT_NO_PLAN) => (
                MavSeverity::MAV_SEVERITY_ERROR,
                "not armed: the controller got no plan from the planner",
            ),
            (false, false) => (
                MavSeverity::MAV_SEVERITY_ERROR,
                "controller stopped on the ground: see its log",
            ),
            (false, true) => (
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "controller stopped: flight controller failsafe",
            ),
        };
        self.ground.text(severity, text);
        self.controller = None;
        self.flight = Flight::IDLE;
        self.last_status_at = None;
    }

    /// SIGTERM or Ctrl-C: tell systemd, stop the children cleanly.
    pub async fn shutdown(mut self) {
        tracing::info!("stopping");
        self.notifier.notify("STOPPING=1");
        if let Some(c) = &mut self.controller {
            stop(c).await;
        }
        stop(&mut self.worker).await;
        // The router ends when flightd's endpoint (in `ground`) goes, saving the signing
        // streams on its way out.
        drop(self.ground);
        if let Some(t) = self.router_thread.take() {
            let _ = tokio::task::spawn_blocking(move || t.join()).await;
        }
    }
}
