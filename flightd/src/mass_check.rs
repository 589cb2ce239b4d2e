//! Replanning for the vehicle the controller measures. A stage-3 plan rides the thrust limit
//! less the margin on its bang-bang arcs, so a vehicle heavier than its model by about the
//! margin has no thrust left to correct with (split_s, 10% heavier, 8% margin: it hits g6's
//! frame). The controller's online estimate (`controller::estimator`) has the mass within a
//! few grams by the race (take-off and hover: 3.5 s); the rest of the race is then replanned
//! for that mass, as stage 2 (the replan of any plan), which leaves the controller more room.

/// The mass to replan for [kg]: the controller's estimate, when it exceeds the planned mass
/// by more than `bound` (a fraction of it). None for an estimate within the bound, a lighter
/// vehicle (it has thrust to spare), or an estimate that is not a number yet.
pub fn mass_to_replan_for(planned_kg: f64, estimated_kg: f64, bound: f64) -> Option<f64> {
    (estimated_kg.is_finite() && estimated_kg > planned_kg * (1.0 + bound)).then_some(estimated_kg)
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

    #[test]
    fn only_a_vehicle_heavier_than_the_bound_is_replanned_for() {
        assert_eq!(mass_to_replan_for(0.7, 0.77, 0.04), Some(0.77));
        assert_eq!(mass_to_replan_for(0.7, 0.72, 0.04), None, "within 4%");
        assert_eq!(mass_to_replan_for(0.7, 0.6, 0.04), None, "lighter");
        assert_eq!(
            mass_to_replan_for(0.7, f64::NAN, 0.04),
            None,
            "no estimate yet"
        );
    }

    #[test]
    fn the_text_fits_one_statustext() {
        let text = replan_text(0.7, 0.77);
        assert_eq!(text, "mass 0.770 kg, 10% over plan: replanning");
        assert!(replan_text(0.7, 1.4).len() <= 50);
    }
}
