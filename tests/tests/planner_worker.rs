//! The planner worker process over iceoryx2, as flightd drives it: a request in, a
//! trajectory out; a bad request answered with an error naming the problem; a worker killed
//! mid-life replaced by a new one that cleans up after it and answers.

use ipc::{
    PlanRequest, Profile, ResultSubscriber, UpdateConnections, node, request_publisher,
    result_subscriber, send_request,
};
use model::spec::{Mode, Objectives, Stage};
use std::time::{Duration, Instant};
use tests::{ChildGuard, binary};

fn spawn_worker(instance: &str) -> ChildGuard {
    ChildGuard(
        binary("planner-worker", "planner-worker")
            .args(["--config", "configs/flightd.toml", "--instance", instance])
            .spawn()
            .expect("planner-worker starts"),
    )
}

fn answer(
    requests: &ipc::RequestPublisher,
    results: &ResultSubscriber,
    id: u64,
) -> Result<model::trajectory::Trajectory, ipc::MessageError> {
    answer_with_stage(requests, results, id).map(|(traj, _)| traj)
}

/// The answer and the stage that planned it (2 polynomial, 3 full model).
fn answer_with_stage(
    requests: &ipc::RequestPublisher,
    results: &ResultSubscriber,
    id: u64,
) -> Result<(model::trajectory::Trajectory, u32), ipc::MessageError> {
    let deadline = Instant::now() + Duration::from_secs(60);
    while Instant::now() < deadline {
        requests.update_connections().unwrap();
        while let Some(sample) = results.receive().unwrap() {
            if sample.id == id {
                return sample.to_trajectory().map(|traj| (traj, sample.stage));
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    panic!("no answer to request {id}");
}

#[test]
fn worker_plans_refuses_bad_requests_and_survives_a_crashed_predecessor() {
    let instance = format!("test-worker-{}", std::process::id());
    let node = node("test-flightd").unwrap();
    let requests = request_publisher(&node, &instance).unwrap();
    let results = result_subscriber(&node, &instance).unwrap();

    let mut worker = spawn_worker(&instance);
    send_request(
        &requests,
        PlanRequest::new(1, Mode::Togt, Profile::Fast, 0.08, 0.1),
    )
    .unwrap();
    let (traj, stage) = answer_with_stage(&requests, &results, 1).expect("a trajectory");
    assert!(traj.samples.len() > 500, "{} samples", traj.samples.len());
    assert!((traj.dt - 0.01).abs() < 1e-12);
    assert_eq!(
        stage, 2,
        "a time-only request without full_model is stage 2's"
    );
    // The same with full_model: stage 3, faster than stage 2 on the same limits.
    let full = PlanRequest::new(5, Mode::Togt, Profile::Fast, 0.08, 0.1)
        .planning(Stage::Full, Objectives::NONE);
    send_request(&requests, full).unwrap();
    let (full_traj, stage) = answer_with_stage(&requests, &results, 5).expect("a trajectory");
    assert_eq!(stage, 3);
    assert!(
        full_traj.duration() < traj.duration(),
        "stage 3 {} s, stage 2 {} s",
        full_traj.duration(),
        traj.duration()
    );

    let mut bad = PlanRequest::new(2, Mode::Togt, Profile::Fast, 0.08, 0.1);
    bad.margin = f64::NAN;
    send_request(&requests, bad).unwrap();
    let err = answer(&requests, &results, 2).unwrap_err();
    assert!(err.to_string().contains("margin"), "{err}");

    // A clearance no gate can keep: the planner's error names the gate.
    send_request(
        &requests,
        PlanRequest::new(3, Mode::Togt, Profile::Fast, 0.08, 0.6),
    )
    .unwrap();
    let err = answer(&requests, &results, 3).unwrap_err();
    assert!(err.to_string().contains("gate g"), "{err}");

    // A newer request supersedes the plan in progress: the slow one is cancelled, the new
    // one answered.
    send_request(
        &requests,
        PlanRequest::new(10, Mode::Togt, Profile::Quality, 0.08, 0.1),
    )
    .unwrap();
    std::thread::sleep(Duration::from_millis(100));
    send_request(
        &requests,
        PlanRequest::new(11, Mode::Togt, Profile::Fast, 0.08, 0.1),
    )
    .unwrap();
    let superseded = answer(&requests, &results, 10).unwrap_err();
    assert!(
        superseded.to_string().contains("superseded"),
        "{superseded}"
    );
    assert!(answer(&requests, &results, 11).is_ok());

    // Killed without a chance to clean up; the next worker removes its stale resources.
    worker.0.kill().unwrap();
    worker.0.wait().unwrap();
    let _worker = spawn_worker(&instance);
    send_request(
        &requests,
        PlanRequest::new(4, Mode::Togt, Profile::Fast, 0.08, 0.1),
    )
    .unwrap();
    assert!(answer(&requests, &results, 4).is_ok());
}
