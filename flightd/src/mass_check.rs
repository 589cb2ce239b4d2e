//! Replanning for the vehicle the controller measures. A stage-3 plan rides the thrust limit
//! less the margin on its bang-bang arcs, so a vehicle heavier than its model by about the
//! margin has no thrust left to correct with (split_s, 10% heavier, 8% margin: it hits g6's
//! frame). The controller's online estimate (`controller::estimator`) has the mass within a
//! few per cent about a second into the take-off; once it has stayed over the bound for a
//! while, the race (from its start, if that is still ahead) is replanned for that mass, as
//! stage 2 (the replan of any plan), which leaves the controller more room. Asked for only
//! in the race, the replan came after the time-optimal plan's first gate (split_s, 1.1 s in).
//! The daemon and `flightd sim` share this.

/// When to replan for the measured mass.
#[derive(Clone, Copy, Debug)]
pub struct MassRule {
    /// The mass the plan was made for [kg].
    pub planned_kg: f64,
    /// The estimate must exceed it by more than this fraction ...
    pub bound: f64,
    /// ... for this long of the race [s] (the estimate wanders while the loop is loaded).
    pub persist_s: f64,
}

/// Mass replans asked for in one flight, at most this many (a replan that failed or came too
/// late to be flown is asked for again).
pub const MAX_ATTEMPTS: u32 = 3;

/// One flight's replanning for the measured mass: fed the race's statuses, the plan
/// failures and the controller's refusals, it says when to ask and for what mass.
#[derive(Clone, Debug, Default)]
pub struct MassReplans {
    /// Race time at which the estimate went over the bound (and stayed).
    over_since: Option<f64>,
    /// A mass replan asked for and not yet flown or failed: (plan id, mass).
    pending: Option<(u64, f64)>,
    /// The mass of the replan that took over.
    flown: Option<f64>,
    attempts: u32,
}

impl MassReplans {
    /// A race status with the controller's estimate at race time `t`: the mass to replan for
    /// now, if the estimate has been over the bound (and within twice the planned mass, the
    /// most a plan request takes) for `persist_s`, and no mass replan is pending or flown.
    pub fn on_race_status(&mut self, rule: &MassRule, estimate_kg: f64, t: f64) -> Option<f64> {
        let over = estimate_kg.is_finite()
            && estimate_kg > rule.planned_kg * (1.0 + rule.bound)
            && estimate_kg <= 2.0 * rule.planned_kg;
        if !over {
            self.over_since = None;
            return None;
        }
        let since = *self.over_since.get_or_insert(t);
        let due = t - since >= rule.persist_s
            && self.pending.is_none()
            && self.flown.is_none()
            && self.attempts < MAX_ATTEMPTS;
        due.then_some(estimate_kg)
    }

    /// Plan `id` was asked for `mass_kg`.
    pub fn requested(&mut self, id: u64, mass_kg: f64) {
        self.pending = Some((id, mass_kg));
        self.attempts += 1;
    }

    /// The controller flies plan `plan_id`: a pending mass replan it took over is flown.
    pub fn on_flying(&mut self, plan_id: u64) {
        if let Some((id, mass)) = self.pending
            && id == plan_id
        {
            self.flown = Some(mass);
            self.pending = None;
        }
    }

    /// Plan `id` failed: if it was the pending mass replan, it may be asked for again once the
    /// estimate has stayed over the bound once more.
    pub fn on_failed(&mut self, id: u64) {
        if self.pending.is_some_and(|(p, _)| p == id) {
            self.pending = None;
            self.over_since = None;
        }
    }

    /// The controller refused a replan as late: a pending mass replan was it (the only
    /// replan in flight while one is pending, unless the ground station asked too).
    pub fn on_refused(&mut self) {
        if self.pending.take().is_some() {
            self.over_since = None;
        }
    }

    /// The mass of the mass replan that took over, if one did.
    pub fn flown(&self) -> Option<f64> {
        self.flown
    }

    /// The mass later replans are for: the flown mass replan's, else the pending one's.
    pub fn mass(&self) -> Option<f64> {
        self.flown.or(self.pending.map(|(_, m)| m))
    }
}

/// What a replan's answer leaves before its switch [s], of the time until it: the solution's
/// re-integration and check, the answer over shared memory, and the controller's 50 ms.
pub const REPLAN_ANSWER_RESERVE_S: f64 = 0.5;

/// The replan `id` of the plan `s` reports flying, as the daemon and `flightd sim` ask for
/// it: `base`'s mode, margin and clearance, switching `lead` ahead ([`switch_time`]); for a
/// measured mass (kg, over the `planned_kg` of the plan), planned for it with the margin
/// widened ([`replan_margin`]); its full-model budget raised where the switch lies further
/// ahead than `lead` ([`replan_budget`]).
pub fn replan_request(
    id: u64,
    s: &ipc::ControllerStatus,
    base: &ipc::PlanRequest,
    lead: f64,
    planned_kg: f64,
    measured_kg: Option<f64>,
) -> ipc::PlanRequest {
    let margin = measured_kg.map_or(base.margin, |kg| replan_margin(base.margin, planned_kg, kg));
    let switch = switch_time(s.plan_time_s, lead);
    ipc::PlanRequest {
        mass_kg: measured_kg.unwrap_or(0.0),
        margin,
        replan_time_limit_s: replan_budget(base, switch - s.plan_time_s),
        ..base.replan_from(id, s.plan_id, switch)
    }
}

/// The full-model budget of a replan whose switch is `until_switch` seconds away: `base`'s
/// (`[flightd.planner] replan_time_limit_s`), or all but [`REPLAN_ANSWER_RESERVE_S`] of the
/// time until the switch where that is more, at most a plan's stage-3 budget. A replan asked
/// for in the take-off switches at the race's start, 2–3 s ahead. Measured (`flightd sim
/// --mismatch --perception none`, real time, seeds 1 and 2, the mass replan 2.5 s before the
/// race): with 1 s the full-model solve ran out of time and the stage-2 replan flew 14.1 s
/// from the first gate to the last; with 2 s it converged in 1.3–1.5 s (19–21 iterations) and
/// flew 10.3 s.
fn replan_budget(base: &ipc::PlanRequest, until_switch: f64) -> f64 {
    let spare = (until_switch - REPLAN_ANSWER_RESERVE_S).min(base.stage3_time_limit_s);
    base.replan_time_limit_s.max(spare)
}

/// Where on the flown plan's clock a replan asked for at plan time `now` takes over: `lead`
/// ahead in the race; before it (take-off and hover: negative plan time) at the race's
/// start, so that the replan is the whole race from rest.
fn switch_time(now: f64, lead: f64) -> f64 {
    if now < 0.0 { 0.0 } else { now + lead }
}

/// The thrust and rate margin of a mass replan: the configured one widened by how far the
/// mass was off (a vehicle that far from its model is likely off in other ways too: drag,
/// motors), at most 0.3.
fn replan_margin(margin: f64, planned_kg: f64, measured_kg: f64) -> f64 {
    (margin + (measured_kg / planned_kg - 1.0).max(0.0)).min(0.3)
}

/// The ground station's word for it (one STATUSTEXT: 50 characters at most).
pub fn replan_text(planned_kg: f64, measured_kg: f64) -> String {
    format!(
        "mass {measured_kg:.3} kg, {:.0}% over plan: replanning",
        100.0 * (measured_kg / planned_kg - 1.0)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    const RULE: MassRule = MassRule {
        planned_kg: 0.7,
        bound: 0.06,
        persist_s: 0.5,
    };

    #[test]
    fn a_heavier_vehicle_is_replanned_for_once_its_estimate_has_stayed_over_the_bound() {
        let mut m = MassReplans::default();
        assert_eq!(m.on_race_status(&RULE, 0.77, 0.0), None, "not yet for long");
        assert_eq!(m.on_race_status(&RULE, 0.77, 0.3), None);
        assert_eq!(m.on_race_status(&RULE, 0.77, 0.5), Some(0.77));
        m.requested(2, 0.77);
        assert_eq!(m.on_race_status(&RULE, 0.77, 0.6), None, "pending");
        assert_eq!(m.mass(), Some(0.77));
        m.on_flying(2);
        assert_eq!(m.on_race_status(&RULE, 0.78, 3.0), None, "flown: once");
        assert_eq!(m.mass(), Some(0.77));
    }

    #[test]
    fn a_wandering_estimate_within_the_bound_or_out_of_range_is_not_replanned_for() {
        let mut m = MassReplans::default();
        // Over the bound for 0.4 s, back under, over again: the clock starts over.
        assert_eq!(m.on_race_status(&RULE, 0.75, 0.0), None);
        assert_eq!(m.on_race_status(&RULE, 0.75, 0.4), None);
        assert_eq!(
            m.on_race_status(&RULE, 0.73, 0.5),
            None,
            "6% bound: 0.742 kg"
        );
        assert_eq!(m.on_race_status(&RULE, 0.75, 0.6), None);
        assert_eq!(m.on_race_status(&RULE, 0.75, 1.0), None);
        assert_eq!(m.on_race_status(&RULE, 0.75, 1.1), Some(0.75));
        let mut lighter = MassReplans::default();
        for (t, kg) in [
            (0.0, 0.6),
            (1.0, 0.6),
            (2.0, f64::NAN),
            (3.0, 1.5),
            (4.0, 1.5),
        ] {
            assert_eq!(lighter.on_race_status(&RULE, kg, t), None, "{kg} kg");
        }
    }

    #[test]
    fn a_failed_or_refused_mass_replan_is_asked_for_again_at_most_three_times() {
        let mut m = MassReplans::default();
        let mut t = 0.0;
        for id in [2, 3, 4] {
            let mut due = None;
            while due.is_none() {
                due = m.on_race_status(&RULE, 0.77, t);
                t += 0.1;
            }
            m.requested(id, 0.77);
            if id == 3 {
                m.on_refused();
            } else {
                m.on_failed(id);
            }
            assert_eq!(m.mass(), None);
        }
        for _ in 0..20 {
            assert_eq!(m.on_race_status(&RULE, 0.77, t), None, "three tries");
            t += 0.1;
        }
        // Another plan's failure leaves a pending mass replan alone.
        let mut m = MassReplans::default();
        m.requested(5, 0.77);
        m.on_failed(4);
        assert_eq!(m.mass(), Some(0.77));
    }

    #[test]
    fn a_replan_before_the_race_takes_over_at_its_start() {
        assert_eq!(switch_time(-1.0, 1.2), 0.0);
        assert_eq!(switch_time(2.0, 1.2), 3.2);
    }

    #[test]
    fn a_replan_asked_for_in_the_take_off_may_solve_until_shortly_before_the_race_starts() {
        let base =
            ipc::PlanRequest::new(1, model::spec::Mode::Togt, ipc::Profile::Quality, 0.08, 0.1)
                .with_time_limits(8.0, 20.0, 1.0);
        // In the race the switch is the lead ahead: the configured budget.
        assert_eq!(replan_budget(&base, 1.2), 1.0);
        // 2.5 s before the race's start: all but the answer's reserve.
        assert!((replan_budget(&base, 2.5) - 2.0).abs() < 1e-12);
        // Never more than a plan's stage-3 budget.
        assert_eq!(replan_budget(&base, 60.0), 8.0);
    }

    #[test]
    fn a_mass_replan_keeps_a_margin_widened_by_the_mass_error() {
        assert!((replan_margin(0.08, 0.7, 0.77) - 0.18).abs() < 1e-9);
        assert_eq!(replan_margin(0.08, 0.7, 1.4), 0.3);
    }

    #[test]
    fn the_text_fits_one_statustext() {
        let text = replan_text(0.7, 0.77);
        assert_eq!(text, "mass 0.770 kg, 10% over plan: replanning");
        assert!(replan_text(0.7, 1.4).len() <= 50);
    }
}
