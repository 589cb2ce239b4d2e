//! What stages 1–2 do when their first attempt ends outside the limits or non-finite: a
//! diverged or stalled optimisation is restarted differently, never reported as infeasible
//! while another start finds a plan.
//!
//! The penalty method of stages 1–2 (eqs. 22–24 with the limits as penalties) trades lap
//! time against violation at a fixed weight; on a track it was not tuned for, the time
//! term can pull the iterate into a basin where a sampled penalty misses a short peak
//! between its samples, or where the piece durations collapse and the values blow up.
//! Escalating the weights from there (the first attempt's own recovery) rarely climbs out;
//! starting again from somewhere else does. The recoveries, in the order they are tried
//! (each a whole stage 1–2 run with the 1 ms check):
//!
//! 1. [`Recovery::FreshStart`]: without the warm start (only when one was given): a replan's
//!    warm start can be what diverges.
//! 2. [`Recovery::ContinuedPenalties`]: stage 2 from stage 1's solution with the penalty
//!    weights ×10 from the first iteration, each further escalation again from stage 1
//!    (continuation: the iterate never wanders off at the weak weight).
//! 3. [`Recovery::OtherProfile`]: the other profile's iteration caps (`fast` after the
//!    quality profile, and the reverse): a short run stops before the drift, a long one
//!    gets out of a bad early basin.
//! 4. [`Recovery::SlowerStart`]: stage 1 from a speed guess of a third, penalties ×10 from
//!    the start.
//! 5. [`Recovery::StageOne`]: stage 1's own plan (one piece per segment), when it is within
//!    the limits.
//!
//! Only when all fail is the first attempt's error returned, naming the gate. Replans in
//! flight do not recover (`flight::replan` turns it off): one that cannot be made from the
//! flown state must fail fast, so that the daemon asks again from a later switch time.

use super::planner::PolySettings;
use std::fmt;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Recovery {
    FreshStart,
    ContinuedPenalties,
    OtherProfile,
    SlowerStart,
    StageOne,
}

impl Recovery {
    pub const ORDER: [Recovery; 5] = [
        Recovery::FreshStart,
        Recovery::ContinuedPenalties,
        Recovery::OtherProfile,
        Recovery::SlowerStart,
        Recovery::StageOne,
    ];

    /// Whether this recovery is worth trying after a first attempt with `settings`.
    pub fn applies(self, settings: &PolySettings) -> bool {
        match self {
            Recovery::FreshStart => settings.warm_start.is_some(),
            Recovery::ContinuedPenalties | Recovery::StageOne => settings.pieces_stage2 > 1,
            Recovery::OtherProfile | Recovery::SlowerStart => true,
        }
    }

    /// The attempt's settings and how it escalates.
    pub fn attempt(self, settings: &PolySettings) -> Attempt {
        let base = PolySettings {
            recover: false,
            ..settings.clone()
        };
        match self {
            Recovery::FreshStart => Attempt {
                settings: PolySettings {
                    warm_start: None,
                    ..base
                },
                ..Attempt::first(settings)
            },
            Recovery::ContinuedPenalties => Attempt {
                first_round: 1,
                escalate_from_stage1: true,
                ..Attempt::first(&base)
            },
            Recovery::OtherProfile => {
                let fast = PolySettings::fast();
                let quality = PolySettings::default();
                let is_fast = settings.lbfgs.max_iterations <= fast.lbfgs.max_iterations;
                let other = if is_fast { quality } else { fast };
                let mut s = PolySettings {
                    stage1_max_iterations: other.stage1_max_iterations,
                    ..base
                };
                s.lbfgs.max_iterations = other.lbfgs.max_iterations;
                Attempt::first(&s)
            }
            Recovery::SlowerStart => Attempt {
                settings: PolySettings {
                    warm_start: None,
                    speed_guess: settings.speed_guess / 3.0,
                    ..base
                },
                first_round: 1,
                escalate_from_stage1: true,
            },
            Recovery::StageOne => Attempt::first(&PolySettings {
                pieces_stage2: 1,
                ..base
            }),
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Recovery::FreshStart => "fresh_start",
            Recovery::ContinuedPenalties => "continued_penalties",
            Recovery::OtherProfile => "other_profile",
            Recovery::SlowerStart => "slower_start",
            Recovery::StageOne => "stage_one",
        }
    }
}

/// One stage 1–2 run: its settings, the escalation round its penalties start at, and
/// whether each escalation restarts stage 2 from stage 1's solution (rather than from the
/// last stage-2 solution).
#[derive(Clone, Debug)]
pub struct Attempt {
    pub settings: PolySettings,
    pub first_round: usize,
    pub escalate_from_stage1: bool,
}

impl Attempt {
    /// The first attempt: the settings as given.
    pub fn first(settings: &PolySettings) -> Attempt {
        Attempt {
            settings: settings.clone(),
            first_round: 0,
            escalate_from_stage1: false,
        }
    }
}

/// A plan found by a recovery: which, and what the first attempt said.
#[derive(Clone, Debug, PartialEq)]
pub struct Recovered {
    pub recovery: Recovery,
    /// The recoveries tried before it failed too.
    pub failed_before: Vec<Recovery>,
    /// The first attempt's error.
    pub first_error: String,
}

impl fmt::Display for Recovered {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.recovery.as_str())?;
        if !self.failed_before.is_empty() {
            let names: Vec<_> = self.failed_before.iter().map(|r| r.as_str()).collect();
            write!(f, " (after {} failed)", names.join(", "))?;
        }
        write!(f, ", first attempt: {}", self.first_error)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::poly::planner::{PlanError, PolyWarmStart, plan};
    use model::config;
    use model::track::Mode;
    use nalgebra::Vector3;
    use std::path::Path;

    fn vehicle(name: &str) -> model::Vehicle {
        let path =
            Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../configs/vehicles/{name}.toml"));
        config::load_vehicle(&path).expect("a shipped vehicle")
    }

    #[test]
    fn a_diverging_warm_start_is_caught_and_planned_again_without_it() {
        let v = vehicle("cpc");
        let track = model::track_gen::random_track(3, 6);
        let sets = track
            .traversal_sets(Mode::Togt, v.collision_radius)
            .expect("the gates fit the vehicle");
        // Traversal points at 1e300 m (finite, so the warm start is taken): the first attempt
        // ends thousands of percent over the thrust limit.
        let bad = PolyWarmStart {
            durations: vec![0.1; sets.len() + 1],
            points: sets
                .iter()
                .enumerate()
                .map(|(i, s)| s.set.center() + Vector3::new(0.0, [1e300, -1e300][i % 2], 1e300))
                .collect(),
        };
        let settings = PolySettings {
            warm_start: Some(bad),
            ..PolySettings::default()
        };
        let unrecovered = PolySettings {
            recover: false,
            ..settings.clone()
        };
        let first =
            plan(&v, &track, Mode::Togt, &unrecovered).expect_err("the warm start diverges");
        assert!(matches!(first, PlanError::LimitsExceeded { .. }), "{first}");
        let recovered = plan(&v, &track, Mode::Togt, &settings).expect("recovered");
        let how = recovered.recovery.expect("planned by a recovery");
        assert_eq!(how.recovery, Recovery::FreshStart);
        assert_eq!(how.first_error, first.to_string());
        assert!(recovered.peaks.thrust_frac <= 1.01 && recovered.peaks.rate_frac <= 1.01);
        let fresh = plan(&v, &track, Mode::Togt, &PolySettings::default()).expect("plans");
        assert!((recovered.stage2.duration() - fresh.stage2.duration()).abs() < 1e-3);
    }

    #[test]
    fn a_vehicle_that_cannot_hover_fails_after_every_recovery_naming_the_gate() {
        let mut v = vehicle("cpc");
        // Four rotors at 95% of the weight.
        v.thrust_max = 0.95 * v.mass * 9.81 / 4.0;
        let track = model::track_gen::random_track(4, 2);
        let e = plan(&v, &track, Mode::Towp, &PolySettings::fast()).expect_err("cannot fly");
        let PlanError::LimitsExceeded {
            gate, recoveries, ..
        } = &e
        else {
            panic!("{e}");
        };
        // All but the fresh start (there is no warm start) were tried.
        assert_eq!(*recoveries, Recovery::ORDER.len() - 1, "{e}");
        assert!(
            gate == "r1" || gate == "r2" || gate == crate::poly::planner::END,
            "{e}"
        );
        assert!(e.to_string().contains("single-rotor thrust"), "{e}");
    }

    /// Mixed track 44 (15 gates, TOWP): stage 1 itself ends at 3321% of the thrust limit
    /// 1.2 s in: the path passes near zero collective thrust between two penalty samples,
    /// where the rates and torques of the flat map blow up. The attempt stops at once
    /// (diverged) instead of escalating; a continuation fails too, the fast profile's short
    /// runs stop before the drift.
    #[test]
    fn a_stage_1_that_diverges_at_a_thrust_singularity_is_recovered_on_mixed_track_44() {
        let v = vehicle("cpc");
        let track = model::track_gen::mixed_track(44);
        let unrecovered = PolySettings {
            recover: false,
            ..PolySettings::default()
        };
        match plan(&v, &track, Mode::Towp, &unrecovered) {
            Err(PlanError::LimitsExceeded {
                percent,
                escalations,
                ..
            }) => {
                assert!(percent > 300.0, "the class: diverged ({percent}%)");
                assert_eq!(escalations, 0, "a diverged attempt does not escalate");
            }
            other => panic!("the class: the first attempt diverges, got {other:?}"),
        }
        let p = plan(&v, &track, Mode::Towp, &PolySettings::default()).expect("recovered");
        assert!(p.recovery.is_some());
        assert!(
            p.peaks.thrust_frac <= 1.01 && p.peaks.rate_frac <= 1.01,
            "{:?}",
            p.peaks
        );
    }

    /// Mixed track 6 (8 gates, TOGT): the escalations from the last stage-2 solution stop
    /// at 102% of the rate limit; stage 2 again from stage 1 at the stronger weights plans it.
    #[test]
    fn escalations_stuck_just_past_a_limit_are_continued_from_stage_1_on_mixed_track_6() {
        let v = vehicle("cpc");
        let track = model::track_gen::mixed_track(6);
        let p = plan(&v, &track, Mode::Togt, &PolySettings::default()).expect("recovered");
        let how = p.recovery.expect("the class: the first attempt fails");
        assert_eq!(how.recovery, Recovery::ContinuedPenalties, "{how}");
        assert!(how.first_error.contains("body rate"), "{how}");
        assert!(
            p.peaks.thrust_frac <= 1.01 && p.peaks.rate_frac <= 1.01,
            "{:?}",
            p.peaks
        );
    }
}
