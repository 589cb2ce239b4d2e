//! Stages 1 and 2 (paper Sec. V-A): plan with one polynomial piece per segment, then split
//! every segment into M pieces and re-optimise from there; check the result against the
//! limits at 1 ms and escalate the penalties when a limit is exceeded.

use super::flat::FlatMap;
use super::lbfgs::{LbfgsSettings, LbfgsStatus, minimize};
use super::minco::Minco;
use super::problem::{Penalties, Problem};
use super::recovery::{Attempt, Recovered, Recovery};
use super::surjection::{SetMap, duration_inverse};
use model::Vehicle;
use model::flatness::{FlatOutput, flat_to_state};
use model::track::{Mode, Track};
use model::trajectory::{Trajectory, TrajectorySample};
use nalgebra::Vector3;
use std::time::Instant;

/// Where stage 1 starts (see [`PolySettings::warm_start`]).
#[derive(Clone, Debug, PartialEq)]
pub struct PolyWarmStart {
    /// One per segment: start → each set → end [s].
    pub durations: Vec<f64>,
    /// One per traversal set, in track order.
    pub points: Vec<Vector3<f64>>,
}

/// Settings with their defaults (stage 1 and stage 2 as in TOGT-Planner's CPC configs and the
/// seed's Table II).
#[derive(Clone, Debug)]
pub struct PolySettings {
    /// Pieces per segment in stage 2 (default 5, Table II); 1 runs stage 1 alone.
    pub pieces_stage2: usize,
    /// Penalty samples per piece (defaults 16 and 8).
    pub samples_stage1: usize,
    pub samples_stage2: usize,
    /// Initial average speed for the time allocation [m/s] (default 4).
    pub speed_guess: f64,
    /// Stage 1's initial timing and traversal points, instead of distance over
    /// `speed_guess` and the sets' centres (default none; ignored unless its counts match
    /// the track's sets). A replan in flight continues the flown plan from its own.
    pub warm_start: Option<PolyWarmStart>,
    /// Weights: time 1 (per second); penalties per second of relative violation.
    pub time_weight: f64,
    pub thrust_weight: f64,
    pub rate_weight: f64,
    pub speed_weight: f64,
    pub height_weight: f64,
    /// Smoothed-ReLU width (default 0.03; TOGT-Planner's smoothingEps is 0.01). The wider
    /// ramp is less stiff for L-BFGS: with memory 64 and 6000 iterations uzh_19g reached
    /// 16.782 s against 16.849 s with 0.01, with peaks still inside the 1 ms check's 1%.
    pub smoothing: f64,
    /// Penalised limits sit this fraction inside the real ones (default 0.003).
    pub margin: f64,
    pub max_speed: f64,
    pub min_height: f64,
    /// Constant yaw of the flat output [rad] (default 0).
    pub yaw: f64,
    /// Rounds of ×10 penalty weights and ×2 margin when the 1 ms check fails (default 3).
    pub escalations: usize,
    /// The 1 ms check accepts limits exceeded by at most this fraction (default 0.01).
    pub check_tolerance: f64,
    /// Iteration cap of stage 1 (default 4500; stage 2's is `lbfgs.max_iterations`, 5500).
    /// Stage 1 only warm-starts stage 2, but a low cap can cost a lot: on the flight plan of
    /// split_s (gates as clearance slabs) a cap of 600 gave 14.1 s instead of 11.6 s.
    pub stage1_max_iterations: usize,
    /// Stage 1 also stops once its cost fell by less than `stage1_delta` (relative) over the
    /// last `stage1_window` iterations (defaults 1e-4 over 100): past that point a warm start
    /// gains nothing, while a hard low cap can leave stage 2 in a worse basin.
    pub stage1_window: usize,
    pub stage1_delta: f64,
    /// When the first attempt ends outside the limits or non-finite, try the recoveries of
    /// [`super::recovery`] before failing (default true; off for baselines).
    pub recover: bool,
    pub lbfgs: LbfgsSettings,
}

impl Default for PolySettings {
    fn default() -> Self {
        PolySettings {
            pieces_stage2: 5,
            samples_stage1: 16,
            samples_stage2: 8,
            speed_guess: 4.0,
            warm_start: None,
            time_weight: 1.0,
            thrust_weight: 1e3,
            rate_weight: 1e3,
            speed_weight: 1e3,
            height_weight: 1e3,
            smoothing: 3e-2,
            margin: 0.003,
            max_speed: 60.0,
            min_height: 0.3,
            yaw: 0.0,
            escalations: 3,
            check_tolerance: 0.01,
            stage1_max_iterations: 4500,
            stage1_window: 100,
            stage1_delta: 1e-4,
            recover: true,
            lbfgs: LbfgsSettings {
                // Memory 64 costs 0.31 instead of 0.37 ms an iteration on uzh_19g, with
                // about the same progress per iteration as 128.
                memory: 64,
                max_iterations: 5500,
                delta: 1e-9,
                ..LbfgsSettings::default()
            },
        }
    }
}

impl PolySettings {
    /// Bounded effort for replanning in flight: 300 stage-1 and 200 stage-2 iterations
    /// (multishape_7g: 8.04 s in 0.07 s here, against 7.26 s in 0.9 s by default). The 1 ms
    /// limit check and its escalations are the same, so the result is as safe, only slower.
    pub fn fast() -> PolySettings {
        let mut s = PolySettings {
            stage1_max_iterations: 300,
            ..PolySettings::default()
        };
        s.lbfgs.max_iterations = 200;
        s
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    #[error("gate {gate}: {reason}")]
    Gate { gate: String, reason: String },
    #[error(
        "the track cannot be flown within the vehicle's limits: {quantity} reaches {percent:.0}% of its limit before {place} (after {escalations} rounds of stronger penalties and {recoveries} restarts)",
        place = place(.gate)
    )]
    LimitsExceeded {
        gate: String,
        quantity: String,
        percent: f64,
        escalations: usize,
        /// Recoveries tried after the first attempt ([`super::recovery`]), all failed.
        recoveries: usize,
    },
    #[error("the vehicle model is degenerate: {0}")]
    Vehicle(String),
    #[error("the optimiser failed numerically ({0:?}) before gate {1}")]
    Numerical(LbfgsStatus, String),
    #[error("cancelled: a newer request superseded this plan")]
    Cancelled,
    #[error("perception objectives {0} need a camera")]
    NoCamera(String),
    /// The plan met its gates at the traversal points, but its path between them would
    /// not be flown (`model::solid_gate::path_fault`).
    #[error(transparent)]
    Path(#[from] model::solid_gate::PathFault),
}

/// "gate NAME", or "the end" for the last segment.
fn place(gate: &str) -> String {
    if gate == END {
        END.to_string()
    } else {
        format!("gate {gate}")
    }
}

/// A peak load (fraction of its limit) past which an attempt counts as diverged.
const DIVERGED: f64 = 3.0;

/// The name a failure after the last gate gives as its gate.
pub const END: &str = "the end";

/// A piecewise polynomial result with its bookkeeping.
#[derive(Clone, Debug)]
pub struct PolyTrajectory {
    pub minco: Minco,
    pub pieces_per_segment: usize,
    /// Traversal points (one per set, in order).
    pub traversal_points: Vec<Vector3<f64>>,
    /// Free variables of the traversal points (for warm starts).
    traversal_xi: Vec<Vec<f64>>,
    pub status: LbfgsStatus,
    pub iterations: usize,
}

impl PolyTrajectory {
    pub fn duration(&self) -> f64 {
        self.minco.total_duration()
    }

    pub fn segment_durations(&self) -> Vec<f64> {
        self.minco
            .durations()
            .chunks(self.pieces_per_segment)
            .map(|c| c.iter().sum())
            .collect()
    }

    /// Flat output at absolute time t.
    pub fn flat_output(&self, t: f64, yaw: f64) -> FlatOutput {
        let (i, tl) = self.minco.locate(t);
        let d = |o| self.minco.eval(i, tl, o);
        FlatOutput {
            p: d(0),
            v: d(1),
            a: d(2),
            jerk: d(3),
            snap: d(4),
            crackle: d(5),
            yaw: [yaw, 0.0, 0.0, 0.0],
        }
    }

    /// Sample the full state and input every `dt` seconds (the end included).
    pub fn sample(&self, vehicle: &Vehicle, yaw: f64, dt: f64) -> Trajectory {
        let total = self.duration();
        let n = (total / dt).ceil() as usize;
        let mut samples = Vec::with_capacity(n + 1);
        let mut last_q: Option<nalgebra::Vector4<f64>> = None;
        for k in 0..=n {
            // Evenly spaced (a `Trajectory`'s contract): the last sample, up to dt past the
            // end, holds the final state (the tracks end at rest).
            let t = k as f64 * dt;
            let Ok(fs) = flat_to_state(vehicle, &self.flat_output(t.min(total), yaw)) else {
                continue;
            };
            let mut state = fs.state;
            // Keep the quaternion's sign continuous (q and −q are the same attitude).
            if let Some(prev) = last_q
                && prev.dot(&state.q) < 0.0
            {
                state.q = -state.q;
            }
            last_q = Some(state.q);
            samples.push(TrajectorySample {
                t,
                state,
                input: fs.thrust_rates,
            });
        }
        Trajectory {
            samples,
            dt,
            segment_durations: self.segment_durations(),
            traversal_points: self.traversal_points.clone(),
        }
    }
}

/// Peak loads of a polynomial trajectory, checked on a fine grid.
#[derive(Clone, Copy, Debug, Default)]
pub struct Peaks {
    /// max f_i / f_max and its time; min f_i (to check f_min).
    pub thrust_frac: f64,
    pub thrust_time: f64,
    pub thrust_min: f64,
    pub thrust_min_time: f64,
    /// max |ω_k| / ω_max,k and its time.
    pub rate_frac: f64,
    pub rate_time: f64,
    pub speed: f64,
}

pub fn peaks(traj: &PolyTrajectory, vehicle: &Vehicle, yaw: f64, dt: f64) -> Option<Peaks> {
    let map = FlatMap::new(vehicle, yaw)?;
    let mut p = Peaks {
        thrust_min: f64::INFINITY,
        ..Default::default()
    };
    let total = traj.duration();
    let n = (total / dt).ceil() as usize;
    for k in 0..=n {
        let t = (k as f64 * dt).min(total);
        let y = traj.flat_output(t, yaw);
        let s = map.forward(&y.v, &y.a, &y.jerk, &y.snap);
        let fmax = s.f.max() / vehicle.thrust_max;
        if fmax > p.thrust_frac {
            p.thrust_frac = fmax;
            p.thrust_time = t;
        }
        if s.f.min() < p.thrust_min {
            p.thrust_min = s.f.min();
            p.thrust_min_time = t;
        }
        let r = (0..3)
            .map(|i| s.w[i].abs() / vehicle.body_rate_max[i])
            .fold(0.0, f64::max);
        if r > p.rate_frac {
            p.rate_frac = r;
            p.rate_time = t;
        }
        p.speed = p.speed.max(y.v.norm());
    }
    Some(p)
}

/// Both stages' results.
#[derive(Clone, Debug)]
pub struct PolyPlan {
    pub stage1: PolyTrajectory,
    pub stage2: PolyTrajectory,
    pub peaks: Peaks,
    pub compute_time: f64,
    pub escalations: usize,
    /// The gate names of the traversal sets, in order.
    pub gate_names: Vec<String>,
    pub yaw: f64,
    /// When the first attempt failed: the recovery that found this plan.
    pub recovery: Option<Recovered>,
}

struct Setup {
    head: [Vector3<f64>; 4],
    tail: [Vector3<f64>; 4],
    sets: Vec<SetMap>,
    guesses: Vec<Vector3<f64>>,
    names: Vec<String>,
}

fn setup(vehicle: &Vehicle, track: &Track, mode: Mode) -> Result<Setup, PlanError> {
    let sets = track
        .traversal_sets(mode, vehicle.collision_radius)
        .map_err(|(gate, e)| PlanError::Gate {
            gate,
            reason: format!(
                "{e} (vehicle collision radius {} m)",
                vehicle.collision_radius
            ),
        })?;
    let z = Vector3::zeros();
    let head = [
        track.start.position,
        track.start.velocity,
        track.start.acceleration,
        track.start.jerk,
    ];
    let tail = [track.end.position, track.end.velocity, z, z];
    let mut guesses = Vec::new();
    for g in track.sequence() {
        match mode {
            Mode::Togt => guesses.extend(g.traversal_guesses()),
            Mode::Towp => guesses.extend(g.traversal_sets().iter().map(|s| s.center())),
        }
    }
    let names = sets.iter().map(|s| s.gate_name.clone()).collect();
    let sets = sets.iter().map(|s| SetMap::from_set(&s.set)).collect();
    Ok(Setup {
        head,
        tail,
        sets,
        guesses,
        names,
    })
}

fn penalties(s: &PolySettings, round: usize) -> Penalties {
    let boost = 10f64.powi(round as i32);
    Penalties {
        time_weight: s.time_weight,
        thrust_weight: s.thrust_weight * boost,
        rate_weight: s.rate_weight * boost,
        speed_weight: s.speed_weight * boost,
        height_weight: s.height_weight * boost,
        smoothing: s.smoothing,
        margin: s.margin * 2f64.powi(round as i32),
        max_speed: s.max_speed,
        min_height: s.min_height,
    }
}

/// Run one stage from an initial variable vector.
fn run_stage(
    vehicle: &Vehicle,
    su: &Setup,
    settings: &PolySettings,
    pieces: usize,
    samples: usize,
    round: usize,
    x: &mut [f64],
) -> Result<PolyTrajectory, PlanError> {
    let map = FlatMap::new(vehicle, settings.yaw)
        .ok_or_else(|| PlanError::Vehicle("singular rotor allocation".into()))?;
    let mut prob = Problem::new(
        vehicle,
        Minco::new(su.head, su.tail),
        map,
        su.sets.clone(),
        pieces,
        samples,
        penalties(settings, round),
    );
    let warm_start_only = pieces == 1 && settings.pieces_stage2 > 1;
    let lbfgs = if warm_start_only {
        LbfgsSettings {
            max_iterations: settings.stage1_max_iterations,
            past: settings.stage1_window,
            delta: settings.stage1_delta,
            ..settings.lbfgs.clone()
        }
    } else {
        settings.lbfgs.clone()
    };
    let result = minimize(x, |x, g| prob.evaluate(x, g), &lbfgs);
    if result.status == LbfgsStatus::Cancelled {
        return Err(PlanError::Cancelled);
    }
    if result.status == LbfgsStatus::NonFinite {
        return Err(PlanError::Numerical(
            result.status,
            su.names.first().cloned().unwrap_or_default(),
        ));
    }
    let mut scratch = vec![0.0; x.len()];
    prob.evaluate(x, &mut scratch);
    let n = prob.pieces();
    let mut off = n;
    let mut xi = Vec::new();
    for s in &prob.sets {
        xi.push(x[off..off + s.dim()].to_vec());
        off += s.dim();
    }
    let points = prob.points().to_vec();
    let traversal_points = (0..su.sets.len())
        .map(|s| points[s * pieces + pieces - 1])
        .collect();
    Ok(PolyTrajectory {
        minco: prob.minco,
        pieces_per_segment: pieces,
        traversal_points,
        traversal_xi: xi,
        status: result.status,
        iterations: result.iterations,
    })
}

/// Stage-1 initial variables: traversal points at their guesses, durations from distance;
/// or the warm start's, when it fits the sets. With the speed guess, a replan of a vehicle
/// arriving at 17 m/s 3.4 m before a gate got 0.85 s for it, and the optimum found from
/// there looped back through the gate's frame. (A first segment at the start's speed
/// instead made other replans of the same flight infeasible.)
fn initial_stage1(su: &Setup, settings: &PolySettings) -> Vec<f64> {
    let warm = settings.warm_start.as_ref().filter(|w| {
        w.points.len() == su.guesses.len()
            && w.durations.len() == su.guesses.len() + 1
            && w.durations.iter().all(|d| d.is_finite() && *d > 0.0)
            && w.points.iter().all(|p| p.iter().all(|c| c.is_finite()))
    });
    let guesses = warm.map_or(&su.guesses, |w| &w.points);
    let mut pts = vec![su.head[0]];
    pts.extend(guesses);
    pts.push(su.tail[0]);
    let mut x: Vec<f64> = pts
        .windows(2)
        .enumerate()
        .map(|(i, w)| {
            let guess = warm.map_or((w[1] - w[0]).norm() / settings.speed_guess, |warm| {
                warm.durations[i]
            });
            duration_inverse(guess.max(0.1))
        })
        .collect();
    for (s, g) in su.sets.iter().zip(guesses) {
        x.extend(s.inverse(g));
    }
    x
}

/// Stage-2 initial variables from a stage-1 (or any) result: each segment split evenly in time.
fn initial_split(su: &Setup, prev: &PolyTrajectory, m: usize) -> Vec<f64> {
    let seg = prev.segment_durations();
    let mut x: Vec<f64> = seg
        .iter()
        .flat_map(|t| std::iter::repeat_n(duration_inverse(t / m as f64), m))
        .collect();
    for xi in &prev.traversal_xi {
        x.extend(xi);
    }
    let mut start = 0.0;
    for t in &seg {
        for k in 1..m {
            let (i, tl) = prev.minco.locate(start + t * k as f64 / m as f64);
            x.extend(prev.minco.eval(i, tl, 0).iter());
        }
        start += t;
    }
    let _ = su;
    x
}

/// Plan stages 1 and 2; when the first attempt fails within the limits' check or
/// numerically, the recoveries of [`super::recovery`] in turn, and the first attempt's error
/// only when all of them fail.
pub fn plan(
    vehicle: &Vehicle,
    track: &Track,
    mode: Mode,
    settings: &PolySettings,
) -> Result<PolyPlan, PlanError> {
    let started = Instant::now();
    let su = setup(vehicle, track, mode)?;
    let finish = |mut plan: PolyPlan, recovery| {
        plan.compute_time = started.elapsed().as_secs_f64();
        plan.recovery = recovery;
        plan
    };
    let first_error = match attempt(vehicle, &su, &Attempt::first(settings)) {
        Ok(plan) => return Ok(finish(plan, None)),
        Err(e) => e,
    };
    let recoverable = matches!(
        first_error,
        PlanError::LimitsExceeded { .. } | PlanError::Numerical(..)
    );
    if !settings.recover || !recoverable {
        return Err(first_error);
    }
    let mut failed_before = Vec::new();
    for recovery in Recovery::ORDER {
        if !recovery.applies(settings) {
            continue;
        }
        match attempt(vehicle, &su, &recovery.attempt(settings)) {
            Ok(plan) => {
                let recovered = Recovered {
                    recovery,
                    failed_before,
                    first_error: first_error.to_string(),
                };
                return Ok(finish(plan, Some(recovered)));
            }
            Err(PlanError::Cancelled) => return Err(PlanError::Cancelled),
            Err(_) => failed_before.push(recovery),
        }
    }
    Err(match first_error {
        PlanError::LimitsExceeded {
            gate,
            quantity,
            percent,
            escalations,
            ..
        } => PlanError::LimitsExceeded {
            gate,
            quantity,
            percent,
            escalations,
            recoveries: failed_before.len(),
        },
        other => other,
    })
}

/// One run of stages 1 and 2 with the 1 ms check and its escalations.
fn attempt(vehicle: &Vehicle, su: &Setup, attempt: &Attempt) -> Result<PolyPlan, PlanError> {
    let settings = &attempt.settings;
    let mut x1 = initial_stage1(su, settings);
    let stage1 = run_stage(
        vehicle,
        su,
        settings,
        1,
        settings.samples_stage1,
        attempt.first_round,
        &mut x1,
    )?;
    let split = |stage1: &PolyTrajectory| {
        if settings.pieces_stage2 > 1 {
            initial_split(su, stage1, settings.pieces_stage2)
        } else {
            x1.clone()
        }
    };
    let mut x2 = split(&stage1);
    let mut round = attempt.first_round;
    loop {
        // Escalations continue from the previous stage-2 solution with stronger penalties
        // (or, in a continuation, from stage 1's).
        let stage2 = if settings.pieces_stage2 > 1 || round > 0 {
            run_stage(
                vehicle,
                su,
                settings,
                settings.pieces_stage2,
                settings.samples_stage2,
                round,
                &mut x2,
            )?
        } else {
            stage1.clone()
        };
        let pk = peaks(&stage2, vehicle, settings.yaw, 1e-3)
            .ok_or_else(|| PlanError::Vehicle("singular rotor allocation".into()))?;
        let tol = settings.check_tolerance;
        let thrust_ok = pk.thrust_frac <= 1.0 + tol
            && pk.thrust_min >= vehicle.thrust_min - tol * vehicle.thrust_max;
        let rate_ok = pk.rate_frac <= 1.0 + tol;
        tracing::debug!(
            "stages 1-2, round {round}: stage 1 {:.3} s ({} it., {:?}), stage 2 {:.3} s ({} it., {:?}), peak thrust {:.3}, min thrust {:.3} N, peak rate {:.3}",
            stage1.duration(),
            stage1.iterations,
            stage1.status,
            stage2.duration(),
            stage2.iterations,
            stage2.status,
            pk.thrust_frac,
            pk.thrust_min,
            pk.rate_frac
        );
        // Diverged: far outside the limits (or non-finite), stronger weights from here do
        // not bring it back, and each round costs a whole run; leave it to the recoveries.
        let diverged = !(pk.thrust_frac <= DIVERGED && pk.rate_frac <= DIVERGED);
        if thrust_ok && rate_ok {
            return Ok(PolyPlan {
                stage1,
                stage2,
                peaks: pk,
                compute_time: 0.0,
                escalations: round,
                gate_names: su.names.clone(),
                yaw: settings.yaw,
                recovery: None,
            });
        }
        if diverged || round >= attempt.first_round + settings.escalations {
            let (quantity, percent, t) = if !thrust_ok {
                if pk.thrust_frac.is_nan() || pk.thrust_frac > 1.0 + tol {
                    (
                        "single-rotor thrust".to_string(),
                        100.0 * pk.thrust_frac,
                        pk.thrust_time,
                    )
                } else {
                    (
                        "single-rotor thrust (below its minimum)".to_string(),
                        100.0 * pk.thrust_min / vehicle.thrust_max,
                        pk.thrust_min_time,
                    )
                }
            } else {
                ("body rate".to_string(), 100.0 * pk.rate_frac, pk.rate_time)
            };
            let seg = segment_at(&stage2, t);
            let gate = su.names.get(seg).cloned().unwrap_or_else(|| END.into());
            return Err(PlanError::LimitsExceeded {
                gate,
                quantity,
                percent,
                escalations: round - attempt.first_round,
                recoveries: 0,
            });
        }
        round += 1;
        if attempt.escalate_from_stage1 {
            x2 = split(&stage1);
        }
    }
}

/// Index of the segment containing absolute time t.
pub fn segment_at(traj: &PolyTrajectory, t: f64) -> usize {
    let mut acc = 0.0;
    for (s, d) in traj.segment_durations().iter().enumerate() {
        acc += d;
        if t <= acc {
            return s;
        }
    }
    traj.segment_durations().len().saturating_sub(1)
}
