//! The figures of one flight, as the `controller` binary prints them (`--json`: the field
//! names are a contract) and the lab tools report them.

use super::{Ending, MissionRunner, Outcome};
use crate::control_loop::Clock;
use serde::Serialize;

#[derive(Serialize, Debug, Default, Clone, PartialEq)]
pub struct FlightSummary {
    pub ticks: u64,
    pub deadline_misses: u64,
    /// Ticks whose computation exceeded the control period.
    pub compute_overruns: u64,
    pub held_commands: u64,
    /// Replans that took over, and replans refused for arriving after their switch time.
    pub replans_flown: u64,
    pub refused_replans: u64,
    pub qp_not_converged: u64,
    pub tick_compute_median_ms: f64,
    pub tick_compute_p99_ms: f64,
    pub tick_compute_max_ms: f64,
    pub max_lateness_ms: f64,
    /// Real time: how long the mission clock waited for the vehicle's (a stalled simulator).
    pub vehicle_clock_waits_s: f64,
    pub mean_contour_err_m: f64,
    pub max_contour_err_m: f64,
    pub race_time_s: f64,
    pub flight_time_s: f64,
    pub landed: bool,
    /// The race was ended early by a land command (from the ground station via flightd).
    pub landed_on_command: bool,
    /// Heap allocations per tick on the control loop's thread (law, link, status hand-over;
    /// the status is published from a thread of its own): 0 once running.
    pub loop_allocations_per_tick: f64,
    /// Allocations of taking over replans (their trajectories), not in the ticks above.
    pub replan_allocations: u64,
    /// What the process got of SCHED_FIFO and mlockall (the binary fills it in).
    pub realtime: String,
    /// With `--wait-for-start`: disarmed on the ground instead of racing, and why.
    pub disarmed_before_start: Option<String>,
    /// The flight controller left offboard mode in flight (a pilot's take-over or a
    /// failsafe) and the mode it went to: the controller stopped commanding there.
    pub taken_over: Option<String>,
    /// What the controller flew on: `odometry` or `vision`.
    pub state_source: String,
    /// Vision: the estimate was lost in flight, and why (the race ended there and the flight
    /// controller landed).
    pub estimate_lost: Option<String>,
    /// The race was ended because the link to the flight controller stayed degraded, and
    /// how (the flight controller landed).
    pub link_degraded: Option<String>,
    /// TIMESYNC's one-way latency at the end [ms], and the flight controller's frames lost
    /// in the last second.
    pub link_latency_ms: Option<f64>,
    pub link_loss: Option<f64>,
    /// Vision: the estimate's books over the flight (the binary fills them in).
    pub estimate: Option<EstimateSummary>,
}

/// The vision estimate's books of one flight (JSON field names are a contract).
#[derive(Serialize, Debug, Default, Clone, PartialEq)]
pub struct EstimateSummary {
    pub camera_frames: u64,
    pub fixes_taken: u64,
    /// Fixes the filter's outlier gate refused.
    pub fixes_rejected: u64,
    /// Corners the fixes refused as false detections.
    pub corners_refused: u64,
    /// The longest stretch without a fix taken [s], and the largest position σ [m].
    pub longest_blind_s: f64,
    pub max_sigma_m: f64,
    /// The learnt scale error of the thrust axis at the end (E_zz).
    pub learnt_scale_z: f64,
    /// Frames older than the estimate's history, or malformed.
    pub frames_stale: u64,
    pub frames_malformed: u64,
    /// IMU readings refused (a gap, a time stamp ahead of the state), and readings and
    /// frames beyond what one tick takes.
    pub imu_rejected: u64,
    pub imu_dropped: u64,
    pub frames_dropped: u64,
}

impl EstimateSummary {
    pub fn of(s: &crate::vision::EstimateStatus) -> EstimateSummary {
        EstimateSummary {
            camera_frames: s.frames,
            fixes_taken: s.fixes_taken,
            fixes_rejected: s.fixes_rejected,
            corners_refused: s.corners_refused,
            longest_blind_s: s.longest_blind_s,
            max_sigma_m: s.max_sigma_m,
            learnt_scale_z: s.scale_z,
            frames_stale: s.frames_stale,
            frames_malformed: s.frames_malformed,
            imu_rejected: s.imu_rejected,
            imu_dropped: s.imu_dropped,
            frames_dropped: s.frames_dropped,
        }
    }
}

impl FlightSummary {
    /// The summary of `runner`'s flight that ended with `outcome`.
    pub fn of<C: Clock>(runner: &MissionRunner<C>, outcome: &Outcome) -> FlightSummary {
        let control = &runner.control;
        let s = &control.stats;
        let m = &runner.mission;
        FlightSummary {
            ticks: s.ticks,
            deadline_misses: s.deadline_misses,
            compute_overruns: s.compute_overruns,
            held_commands: s.held_commands,
            replans_flown: control.switches,
            refused_replans: control.late_switches,
            qp_not_converged: s.qp_not_converged,
            tick_compute_median_ms: s.compute_quantile(0.5) * 1e3,
            tick_compute_p99_ms: s.compute_quantile(0.99) * 1e3,
            tick_compute_max_ms: s.max_compute_s * 1e3,
            max_lateness_ms: s.max_lateness_s * 1e3,
            vehicle_clock_waits_s: control.vehicle_clock_waits_s,
            mean_contour_err_m: control.mean_contour_error(),
            max_contour_err_m: s.contour_max,
            race_time_s: m.race_end - m.race_start,
            flight_time_s: outcome.flight_time_s,
            landed: outcome.landed,
            landed_on_command: outcome.ending == Ending::LandCommand,
            // Counted after the first tick.
            loop_allocations_per_tick: outcome.loop_allocations as f64
                / outcome.ticks_in_flight.saturating_sub(1).max(1) as f64,
            replan_allocations: outcome.replan_allocations,
            realtime: String::new(),
            disarmed_before_start: None,
            taken_over: match &outcome.ending {
                Ending::TakenOver(mode) => Some(format!("{mode:?}")),
                _ => None,
            },
            state_source: "odometry".into(),
            estimate_lost: match &outcome.ending {
                Ending::EstimateLost(reason) => Some(reason.describe().into()),
                _ => None,
            },
            link_degraded: match &outcome.ending {
                Ending::LinkDegraded { loss, latency_s } => Some(format!(
                    "{:.0}% of the flight controller's frames lost, {:.0} ms one way",
                    loss * 100.0,
                    latency_s * 1e3
                )),
                _ => None,
            },
            link_latency_ms: outcome.link.latency.map(|l| l.as_secs_f64() * 1e3),
            link_loss: outcome.link.loss,
            estimate: None,
        }
    }
}
