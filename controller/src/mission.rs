//! The flight a race needs around the planned trajectory: a take-off from where the vehicle
//! stands to the race's first state, a pause in hover, the race, and a hover at its end
//! (the flight controller lands afterwards). All of it is one reference trajectory, so one
//! MPCTC instance flies it without switching laws.
//!
//! The take-off is a flat output with a seventh-order rest-to-rest profile
//! s(τ) = 35τ⁴ − 84τ⁵ + 70τ⁶ − 20τ⁷, whose velocity, acceleration and jerk vanish at both
//! ends, mapped to full states and rotor thrust rates by the differential flatness of the
//! model (a thrust-rate-input model needs the jerk continuous).

use model::Vehicle;
use model::flatness::{FlatOutput, FlatnessError, flat_to_state};
use model::math::rotation;
use model::trajectory::{Trajectory, TrajectorySample};
use nalgebra::Vector3;

/// Timing of the phases around the race, with defaults.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MissionSettings {
    /// Take-off climb speed used to size its duration [m/s] (default 0.8).
    pub climb_speed: f64,
    /// Shortest take-off [s] (default 2.5).
    pub min_takeoff: f64,
    /// Hover before the race starts [s] (default 1).
    pub hover_before: f64,
    /// Hover at the end before landing [s] (default 2).
    pub hover_after: f64,
}

impl Default for MissionSettings {
    fn default() -> Self {
        MissionSettings {
            climb_speed: 0.8,
            min_takeoff: 2.5,
            hover_before: 1.0,
            hover_after: 2.0,
        }
    }
}

/// The whole flight and where the race sits in it.
#[derive(Clone, Debug)]
pub struct Mission {
    pub trajectory: Trajectory,
    /// Reference time at which the race starts and ends [s].
    pub race_start: f64,
    pub race_end: f64,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MissionError {
    #[error("the race trajectory is empty or its sample spacing is not positive")]
    EmptyRace,
    #[error("the race does not start at rest (speed {0:.2} m/s): take-off cannot join it")]
    RaceNotFromRest(f64),
    #[error("take-off: {0}")]
    Flatness(#[from] FlatnessError),
}

/// Rest-to-rest profile and its derivatives up to the fifth, for τ ∈ [0, 1].
fn profile(tau: f64) -> [f64; 6] {
    let t = tau.clamp(0.0, 1.0);
    let p = |c: [f64; 8]| -> f64 { c.iter().rev().fold(0.0, |acc, k| acc * t + k) };
    [
        p([0.0, 0.0, 0.0, 0.0, 35.0, -84.0, 70.0, -20.0]),
        p([0.0, 0.0, 0.0, 140.0, -420.0, 420.0, -140.0, 0.0]),
        p([0.0, 0.0, 420.0, -1680.0, 2100.0, -840.0, 0.0, 0.0]),
        p([0.0, 840.0, -5040.0, 8400.0, -4200.0, 0.0, 0.0, 0.0]),
        p([840.0, -10080.0, 25200.0, -16800.0, 0.0, 0.0, 0.0, 0.0]),
        p([-10080.0, 50400.0, -50400.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
    ]
}

/// Heading of an attitude `[w, x, y, z]`: the angle of the body x axis in the world x-y plane.
pub fn yaw_of(q: &nalgebra::Vector4<f64>) -> f64 {
    let r = rotation(q);
    r[(1, 0)].atan2(r[(0, 0)])
}

/// Rest-to-rest flight from `from` (position, yaw) to `to`, sampled every `dt`.
pub fn transfer(
    vehicle: &Vehicle,
    from: (Vector3<f64>, f64),
    to: (Vector3<f64>, f64),
    duration: f64,
    dt: f64,
) -> Result<Vec<TrajectorySample>, MissionError> {
    let n = (duration / dt).ceil().max(1.0) as usize;
    let duration = n as f64 * dt;
    let dp = to.0 - from.0;
    // The shorter way round.
    let dyaw = (to.1 - from.1 + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
        - std::f64::consts::PI;
    (0..=n)
        .map(|k| {
            let t = k as f64 * dt;
            let s = profile(t / duration);
            let d = |i: usize| s[i] / duration.powi(i as i32);
            let y = FlatOutput {
                p: from.0 + dp * d(0),
                v: dp * d(1),
                a: dp * d(2),
                jerk: dp * d(3),
                snap: dp * d(4),
                crackle: dp * d(5),
                yaw: [from.1 + dyaw * d(0), dyaw * d(1), dyaw * d(2), dyaw * d(3)],
            };
            let fs = flat_to_state(vehicle, &y)?;
            Ok(TrajectorySample {
                t,
                state: fs.state,
                input: fs.thrust_rates,
            })
        })
        .collect()
}

/// A hover where `at` is: still, level with `at`'s heading, on `hover` rotor thrusts (or
/// `at`'s when not known). A race ends at its last gate at racing speed and attitude; a
/// hover reference that kept that attitude and those thrusts asked for a tilted vehicle at
/// rest, which no vehicle can hold, and with 20 ms of link latency the controller's fight
/// between the two swung the vehicle by 60° until it hit the ground (docs/results.md).
pub fn hover_at(at: &TrajectorySample, hover: Option<nalgebra::Vector4<f64>>) -> TrajectorySample {
    let mut s = *at;
    let half_yaw = 0.5 * yaw_of(&at.state.q);
    s.state.q = nalgebra::Vector4::new(half_yaw.cos(), 0.0, 0.0, half_yaw.sin());
    s.state.v = Vector3::zeros();
    s.state.w = Vector3::zeros();
    s.state.f = hover.unwrap_or(at.state.f);
    s.input = nalgebra::Vector4::zeros();
    s
}

/// `traj` followed by `seconds` of hover at its last position (a replan ends like the
/// race), on `hover` rotor thrusts.
pub fn with_hover(
    traj: &Trajectory,
    seconds: f64,
    hover: Option<nalgebra::Vector4<f64>>,
) -> Trajectory {
    let mut out = traj.clone();
    if let (Some(last), true) = (traj.samples.last(), traj.dt > 0.0) {
        hold(&mut out.samples, last, seconds, traj.dt, hover);
    }
    out
}

/// Append `seconds` of [`hover_at`] `at` to `samples`, every `dt` after the last.
fn hold(
    samples: &mut Vec<TrajectorySample>,
    at: &TrajectorySample,
    seconds: f64,
    dt: f64,
    hover: Option<nalgebra::Vector4<f64>>,
) {
    let t0 = samples.last().map_or(0.0, |s| s.t);
    let s = hover_at(at, hover);
    for k in 1..=(seconds / dt).round() as usize {
        samples.push(TrajectorySample {
            t: t0 + k as f64 * dt,
            ..s
        });
    }
}

/// Take-off from `ground` (the vehicle standing level with yaw `ground_yaw`), hover, the
/// race, hover at its end.
pub fn mission(
    vehicle: &Vehicle,
    ground: Vector3<f64>,
    ground_yaw: f64,
    race: &Trajectory,
    settings: &MissionSettings,
) -> Result<Mission, MissionError> {
    let (Some(first), Some(last)) = (race.samples.first(), race.samples.last()) else {
        return Err(MissionError::EmptyRace);
    };
    if race.dt <= 0.0 {
        return Err(MissionError::EmptyRace);
    }
    let speed = first.state.v.norm();
    if speed > 0.05 {
        return Err(MissionError::RaceNotFromRest(speed));
    }
    let dt = race.dt;
    let distance = (first.state.p - ground).norm();
    let climb = (distance / settings.climb_speed).max(settings.min_takeoff);
    let mut samples = transfer(
        vehicle,
        (ground, ground_yaw),
        (first.state.p, yaw_of(&first.state.q)),
        climb,
        dt,
    )?;
    let hover = vehicle.hover_thrusts();
    let takeoff_end = *samples.last().ok_or(MissionError::EmptyRace)?;
    hold(&mut samples, &takeoff_end, settings.hover_before, dt, hover);
    let race_start = samples.last().map_or(0.0, |s| s.t) + dt;
    samples.extend(race.samples.iter().map(|s| TrajectorySample {
        t: race_start + s.t,
        ..*s
    }));
    let race_end = race_start + last.t;
    let end = *last;
    hold(&mut samples, &end, settings.hover_after, dt, hover);
    Ok(Mission {
        trajectory: Trajectory {
            samples,
            dt,
            segment_durations: race.segment_durations.clone(),
            traversal_points: race.traversal_points.clone(),
        },
        race_start,
        race_end,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::dynamics::Dynamics;
    use model::state::State;

    use crate::test_support::rpg;

    #[test]
    fn profile_derivatives_match_finite_differences_and_vanish_at_the_ends() {
        let h = 1e-6;
        for tau in [0.1, 0.37, 0.8] {
            let (a, b) = (profile(tau - h), profile(tau + h));
            let s = profile(tau);
            for i in 0..5 {
                let fd = (b[i] - a[i]) / (2.0 * h);
                assert!((fd - s[i + 1]).abs() < 1e-4 * (1.0 + fd.abs()), "order {i}");
            }
        }
        assert_eq!(profile(0.0)[0], 0.0);
        assert!((profile(1.0)[0] - 1.0).abs() < 1e-12);
        for i in 1..4 {
            assert!(profile(0.0)[i].abs() < 1e-12 && profile(1.0)[i].abs() < 1e-9);
        }
    }

    #[test]
    fn takeoff_is_dynamically_consistent_and_joins_the_race_at_rest() {
        let v = rpg();
        let samples = transfer(
            &v,
            (Vector3::new(1.0, 2.0, 0.0), 0.0),
            (Vector3::new(1.5, 2.0, 1.2), 0.6),
            3.0,
            0.01,
        )
        .unwrap();
        let last = samples.last().unwrap();
        assert!((last.state.p - Vector3::new(1.5, 2.0, 1.2)).norm() < 1e-9);
        assert!(last.state.v.norm() < 1e-9);
        assert!((yaw_of(&last.state.q) - 0.6).abs() < 1e-9);
        // From any sample, the model driven by the sampled thrust rates follows the samples
        // over the next 0.1 s (open loop it is unstable, so longer spans say little).
        let d = Dynamics::new(v.clone());
        for start in (0..samples.len() - 10).step_by(7) {
            let mut x = samples[start].state.to_vector();
            for w in samples[start..=start + 10].windows(2) {
                for _ in 0..10 {
                    x = d.rk4(&x, &w[0].input, 0.001);
                }
            }
            let drift = (x.fixed_rows::<3>(0) - samples[start + 10].state.p).norm();
            assert!(drift < 0.01, "from sample {start}: drift {drift}");
        }
        for s in &samples {
            assert!(s.state.f.iter().all(|f| *f <= v.thrust_max && *f >= 0.0));
        }
    }

    /// A 1 s "race" hovering 1 m up on `hover` thrusts.
    fn hovering_race(hover: nalgebra::Vector4<f64>) -> Trajectory {
        Trajectory {
            samples: (0..=100)
                .map(|k| TrajectorySample {
                    t: k as f64 * 0.01,
                    state: State::at_rest(Vector3::new(0.0, 0.0, 1.0), hover),
                    input: nalgebra::Vector4::zeros(),
                })
                .collect(),
            dt: 0.01,
            ..Trajectory::default()
        }
    }

    #[test]
    fn mission_places_the_race_after_takeoff_and_hover() {
        let v = rpg();
        let hover = v.hover_thrusts().unwrap();
        let race = hovering_race(hover);
        let m = mission(
            &v,
            Vector3::zeros(),
            0.0,
            &race,
            &MissionSettings::default(),
        )
        .unwrap();
        assert!(
            (m.race_start - (2.5 + 1.0 + 0.01)).abs() < 1e-9,
            "{}",
            m.race_start
        );
        assert!((m.race_end - m.race_start - 1.0).abs() < 1e-9);
        let t = &m.trajectory;
        assert!((t.duration() - (m.race_end + 2.0)).abs() < 1e-9);
        for w in t.samples.windows(2) {
            assert!((w[1].t - w[0].t - 0.01).abs() < 1e-9, "evenly spaced");
        }
        let mut moving = race.clone();
        moving.samples[0].state.v = Vector3::new(3.0, 0.0, 0.0);
        assert!(matches!(
            mission(
                &v,
                Vector3::zeros(),
                0.0,
                &moving,
                &MissionSettings::default()
            ),
            Err(MissionError::RaceNotFromRest(_))
        ));
    }

    #[test]
    fn a_race_ending_tilted_at_speed_ends_in_a_level_still_hover_on_hover_thrusts() {
        let v = rpg();
        let hover = v.hover_thrusts().unwrap();
        let mut race = hovering_race(hover);
        // The last gate passed at 15 m/s, pitched 40° and rolled, heading 90°, at full thrust.
        let last = race.samples.last_mut().unwrap();
        let (pitch, yaw) = (40f64.to_radians(), 90f64.to_radians());
        let q = nalgebra::UnitQuaternion::from_euler_angles(0.3, pitch, yaw);
        last.state.q = nalgebra::Vector4::new(q.w, q.i, q.j, q.k);
        last.state.v = Vector3::new(0.0, 15.0, -2.0);
        last.state.f = nalgebra::Vector4::repeat(v.thrust_max);
        let m = mission(
            &v,
            Vector3::zeros(),
            0.0,
            &race,
            &MissionSettings::default(),
        )
        .unwrap();
        let end = m.trajectory.samples.last().unwrap();
        assert_eq!(end.state.v, Vector3::zeros());
        assert_eq!(end.state.f, hover);
        // Level (body z up), the race's heading kept.
        let r = rotation(&end.state.q);
        assert!((r[(2, 2)] - 1.0).abs() < 1e-12, "{r}");
        assert!((yaw_of(&end.state.q) - yaw).abs() < 1e-9);
        // A replan ends the same way.
        let replanned = with_hover(&race, 1.0, Some(hover));
        assert_eq!(replanned.samples.last().unwrap().state.q, end.state.q);
    }
}
