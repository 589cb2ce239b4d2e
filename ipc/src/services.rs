//! The iceoryx2 services, opened the same way by every process (an opener asking for other
//! settings than the creator's would be refused).
//!
//! Names are `flightd/<instance>/<service>`: one instance per flight stack, so tests and a
//! second stack on the same machine do not see each other.

use crate::messages::{
    ControllerCommand, ControllerStatus, GroundCommand, Heartbeat, PlanRequest, PlanResult,
};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
pub use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;

#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("iceoryx2 {what}: {detail}")]
    Iceoryx { what: &'static str, detail: String },
    #[error("`{0}` is not a valid instance name (letters, digits, '-', '_')")]
    Instance(String),
}

pub(crate) fn err<E: core::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> IpcError {
    move |e| IpcError::Iceoryx {
        what,
        detail: format!("{e:?}"),
    }
}

pub type Node = iceoryx2::node::Node<ipc::Service>;
pub type RequestPublisher = Publisher<ipc::Service, PlanRequest, ()>;
pub type RequestSubscriber = Subscriber<ipc::Service, PlanRequest, ()>;
pub type ResultPublisher = Publisher<ipc::Service, PlanResult, ()>;
pub type ResultSubscriber = Subscriber<ipc::Service, PlanResult, ()>;
pub type HeartbeatPublisher = Publisher<ipc::Service, Heartbeat, ()>;
pub type HeartbeatSubscriber = Subscriber<ipc::Service, Heartbeat, ()>;

/// Heartbeats of all supervised processes on one service (the payload says who).
fn heartbeats(
    node: &Node,
    instance: &str,
) -> Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, Heartbeat, ()>,
    IpcError,
> {
    node.service_builder(&service_name(instance, "heartbeat")?)
        .publish_subscribe::<Heartbeat>()
        .history_size(0)
        .subscriber_max_buffer_size(64)
        .max_publishers(8)
        .max_subscribers(4)
        .open_or_create()
        .map_err(err("heartbeat service"))
}

pub fn heartbeat_publisher(node: &Node, instance: &str) -> Result<HeartbeatPublisher, IpcError> {
    heartbeats(node, instance)?
        .publisher_builder()
        .create()
        .map_err(err("heartbeat publisher"))
}

pub fn heartbeat_subscriber(node: &Node, instance: &str) -> Result<HeartbeatSubscriber, IpcError> {
    heartbeats(node, instance)?
        .subscriber_builder()
        .create()
        .map_err(err("heartbeat subscriber"))
}

pub type StatusPublisher = Publisher<ipc::Service, ControllerStatus, ()>;
pub type StatusSubscriber = Subscriber<ipc::Service, ControllerStatus, ()>;

fn controller_status(
    node: &Node,
    instance: &str,
) -> Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        ipc::Service,
        ControllerStatus,
        (),
    >,
    IpcError,
> {
    node.service_builder(&service_name(instance, "controller_status")?)
        .publish_subscribe::<ControllerStatus>()
        .history_size(1)
        .subscriber_max_buffer_size(16)
        .max_publishers(2)
        .max_subscribers(4)
        .open_or_create()
        .map_err(err("controller status service"))
}

pub fn status_publisher(node: &Node, instance: &str) -> Result<StatusPublisher, IpcError> {
    controller_status(node, instance)?
        .publisher_builder()
        .create()
        .map_err(err("controller status publisher"))
}

pub fn status_subscriber(node: &Node, instance: &str) -> Result<StatusSubscriber, IpcError> {
    controller_status(node, instance)?
        .subscriber_builder()
        .create()
        .map_err(err("controller status subscriber"))
}

pub fn send_status(publisher: &StatusPublisher, status: ControllerStatus) -> Result<(), IpcError> {
    publisher.send_copy(status).map_err(err("send"))?;
    Ok(())
}

pub type CommandPublisher = Publisher<ipc::Service, ControllerCommand, ()>;
pub type CommandSubscriber = Subscriber<ipc::Service, ControllerCommand, ()>;

/// Daemon → controller commands: no history (a command is for the flight that is running).
fn controller_commands(
    node: &Node,
    instance: &str,
) -> Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        ipc::Service,
        ControllerCommand,
        (),
    >,
    IpcError,
> {
    node.service_builder(&service_name(instance, "controller_command")?)
        .publish_subscribe::<ControllerCommand>()
        .history_size(0)
        .subscriber_max_buffer_size(4)
        .max_publishers(2)
        .max_subscribers(2)
        .open_or_create()
        .map_err(err("controller command service"))
}

pub fn command_publisher(node: &Node, instance: &str) -> Result<CommandPublisher, IpcError> {
    controller_commands(node, instance)?
        .publisher_builder()
        .create()
        .map_err(err("controller command publisher"))
}

pub fn command_subscriber(node: &Node, instance: &str) -> Result<CommandSubscriber, IpcError> {
    controller_commands(node, instance)?
        .subscriber_builder()
        .create()
        .map_err(err("controller command subscriber"))
}

pub fn send_command(
    publisher: &CommandPublisher,
    command: ControllerCommand,
) -> Result<(), IpcError> {
    publisher.send_copy(command).map_err(err("send"))?;
    Ok(())
}

/// The command to act on among those waiting, if any: a LAND among them, else the newest
/// valid one (the others are dropped: each supersedes the last, but a land is never lost to a
/// command that came after it).
pub fn latest_command(subscriber: &CommandSubscriber) -> Option<GroundCommand> {
    let mut latest = None;
    while let Ok(Some(sample)) = subscriber.receive() {
        if latest != Some(GroundCommand::Land) {
            latest = sample.kind().or(latest);
        }
    }
    latest
}

pub fn send_heartbeat(publisher: &HeartbeatPublisher, beat: Heartbeat) -> Result<(), IpcError> {
    publisher.send_copy(beat).map_err(err("send"))?;
    Ok(())
}

/// A node for this process, after removing what crashed processes left behind. Its
/// `wait` returns an error on SIGINT / SIGTERM (iceoryx2 handles them): the clean
/// shutdown of the worker, the controller and the simulator.
pub fn node(process: &str) -> Result<Node, IpcError> {
    node_with(process, SignalHandlingMode::HandleTerminationRequests)
}

/// A node for a process that handles its signals itself (flightd: tokio). iceoryx2 then
/// registers no handler of its own, which would take SIGTERM from the daemon's, and its
/// `wait` reports only interruptions (`NodeWaitFailure::Interrupt`, e.g. a child's
/// SIGCHLD), which the caller takes as an early wake-up.
pub fn node_without_signal_handling(process: &str) -> Result<Node, IpcError> {
    node_with(process, SignalHandlingMode::Disabled)
}

fn node_with(process: &str, signals: SignalHandlingMode) -> Result<Node, IpcError> {
    // iceoryx2 logs to the console; only its errors belong in a flight process's log
    // (IOX2_LOG_LEVEL overrides).
    set_log_level_from_env_or(LogLevel::Error);
    let name: NodeName = process.try_into().map_err(err("node name"))?;
    let node = NodeBuilder::new()
        .name(&name)
        .signal_handling_mode(signals)
        .create::<ipc::Service>()
        .map_err(err("node"))?;
    // Stale ports and segments of dead nodes would otherwise count against the limits.
    let _ = node.try_cleanup_dead_nodes();
    Ok(node)
}

pub(crate) fn service_name(instance: &str, service: &str) -> Result<ServiceName, IpcError> {
    if instance.is_empty()
        || !instance
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    {
        return Err(IpcError::Instance(instance.to_string()));
    }
    format!("flightd/{instance}/{service}")
        .as_str()
        .try_into()
        .map_err(err("service name"))
}

/// Plan requests: flightd (and tests) publish, the planner worker subscribes. The last
/// request is kept for a late subscriber.
pub fn plan_requests(
    node: &Node,
    instance: &str,
) -> Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, PlanRequest, ()>,
    IpcError,
> {
    node.service_builder(&service_name(instance, "plan_request")?)
        .publish_subscribe::<PlanRequest>()
        .history_size(1)
        .subscriber_max_buffer_size(4)
        .max_publishers(4)
        .max_subscribers(4)
        .open_or_create()
        .map_err(err("plan request service"))
}

/// Plan results: the planner worker publishes, the controller and flightd subscribe. The
/// last result is kept for a late subscriber (the controller may start after the plan); it
/// is delivered when the publisher next calls `update_connections`, so publishers do that
/// every cycle.
pub fn plan_results(
    node: &Node,
    instance: &str,
) -> Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, PlanResult, ()>,
    IpcError,
> {
    node.service_builder(&service_name(instance, "plan_result")?)
        .publish_subscribe::<PlanResult>()
        .history_size(1)
        .subscriber_max_buffer_size(2)
        .max_publishers(2)
        .max_subscribers(4)
        .open_or_create()
        .map_err(err("plan result service"))
}

pub fn request_publisher(node: &Node, instance: &str) -> Result<RequestPublisher, IpcError> {
    plan_requests(node, instance)?
        .publisher_builder()
        .create()
        .map_err(err("plan request publisher"))
}

pub fn request_subscriber(node: &Node, instance: &str) -> Result<RequestSubscriber, IpcError> {
    plan_requests(node, instance)?
        .subscriber_builder()
        .create()
        .map_err(err("plan request subscriber"))
}

pub fn result_publisher(node: &Node, instance: &str) -> Result<ResultPublisher, IpcError> {
    plan_results(node, instance)?
        .publisher_builder()
        .create()
        .map_err(err("plan result publisher"))
}

pub fn result_subscriber(node: &Node, instance: &str) -> Result<ResultSubscriber, IpcError> {
    plan_results(node, instance)?
        .subscriber_builder()
        .create()
        .map_err(err("plan result subscriber"))
}

/// Publish one request.
pub fn send_request(publisher: &RequestPublisher, request: PlanRequest) -> Result<(), IpcError> {
    let sample = publisher.loan_uninit().map_err(err("loan"))?;
    sample.write_payload(request).send().map_err(err("send"))?;
    Ok(())
}

/// Publish a result written in place into the loaned shared memory (about a megabyte:
/// never built on the stack). `continues`: for a replan, the plan it continues and the
/// switch time on that plan's clock.
pub fn send_result(
    publisher: &ResultPublisher,
    id: u64,
    continues: Option<(u64, f64)>,
    stage: u32,
    outcome: Result<(&model::trajectory::Trajectory, f64, f64), &str>,
) -> Result<(), IpcError> {
    let outcome_is_ok = outcome.is_ok();
    let mut sample = publisher.loan_uninit().map_err(err("loan"))?;
    let out = sample.payload_mut().as_mut_ptr();
    // SAFETY: the loaned payload is valid, aligned memory for one PlanResult.
    let written = unsafe { PlanResult::write_into(out, id, outcome) };
    if written.is_ok() && outcome_is_ok {
        // SAFETY: initialised by write_into just above.
        unsafe { (*out).stage = stage };
    }
    if let Some((of, at)) = continues {
        // SAFETY: initialised by write_into just above.
        unsafe {
            (*out).replan_of = of;
            (*out).switch_at_s = at;
        }
    }
    // SAFETY: write_into initialised every byte (it zeroes first), also on its error path.
    let sample = unsafe { sample.assume_init() };
    sample.send().map_err(err("send"))?;
    written.map_err(|e| IpcError::Iceoryx {
        what: "plan result",
        detail: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::*;
    use model::state::State;
    use model::trajectory::{Trajectory, TrajectorySample};
    use nalgebra::{Vector3, Vector4};

    #[test]
    fn a_request_and_a_result_cross_shared_memory_between_nodes() {
        let instance = format!("test-{}", std::process::id());
        let a = node("test-publisher").unwrap();
        let b = node("test-subscriber").unwrap();
        let req_pub = request_publisher(&a, &instance).unwrap();
        let req_sub = request_subscriber(&b, &instance).unwrap();
        send_request(
            &req_pub,
            PlanRequest::new(3, model::spec::Mode::Togt, crate::Profile::Fast, 0.08, 0.1),
        )
        .unwrap();
        let got = req_sub.receive().unwrap().expect("a request");
        assert_eq!(got.id, 3);
        assert!(got.check().is_ok());

        let res_pub = result_publisher(&b, &instance).unwrap();
        let traj = Trajectory {
            samples: (0..500)
                .map(|k| TrajectorySample {
                    t: k as f64 * 0.01,
                    state: State::at_rest(Vector3::new(0.0, 0.0, 1.0), Vector4::repeat(1.7)),
                    input: Vector4::zeros(),
                })
                .collect(),
            dt: 0.01,
            ..Trajectory::default()
        };
        send_result(&res_pub, 3, None, 3, Ok((&traj, 5.0, 0.2))).unwrap();
        // A subscriber that arrives after the result still gets it (history 1).
        let res_sub = result_subscriber(&a, &instance).unwrap();
        // iceoryx2 hands the history to new subscribers when the publisher next updates its
        // connections (the planner worker does so every cycle).
        res_pub.update_connections().unwrap();
        let msg = res_sub.receive().unwrap().expect("the kept result");
        assert_eq!(msg.id, 3);
        assert_eq!(msg.stage, 3);
        assert_eq!(msg.to_trajectory().unwrap().samples, traj.samples);
        assert!(matches!(
            service_name("bad/name", "x"),
            Err(IpcError::Instance(_))
        ));
    }

    #[test]
    fn the_newest_valid_command_wins_a_land_is_never_lost_and_foreign_versions_are_ignored() {
        let instance = format!("test-commands-{}", std::process::id());
        let a = node("test-command-publisher").unwrap();
        let b = node("test-command-subscriber").unwrap();
        let publisher = command_publisher(&a, &instance).unwrap();
        let subscriber = command_subscriber(&b, &instance).unwrap();
        assert_eq!(latest_command(&subscriber), None);
        send_command(&publisher, ControllerCommand::start(1)).unwrap();
        send_command(&publisher, ControllerCommand::disarm(2)).unwrap();
        let foreign = ControllerCommand {
            version: PROTOCOL_VERSION + 1,
            ..ControllerCommand::land(3)
        };
        send_command(&publisher, foreign).unwrap();
        send_command(
            &publisher,
            ControllerCommand {
                command: 99,
                ..ControllerCommand::land(4)
            },
        )
        .unwrap();
        assert_eq!(latest_command(&subscriber), Some(GroundCommand::Disarm));
        assert_eq!(latest_command(&subscriber), None, "taken");
        // A land wins over what came after it.
        send_command(&publisher, ControllerCommand::land(5)).unwrap();
        send_command(&publisher, ControllerCommand::start(6)).unwrap();
        assert_eq!(latest_command(&subscriber), Some(GroundCommand::Land));
    }
}
