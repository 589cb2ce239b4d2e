//! The controller's link to the flight controller, for the ground station: the text when it
//! ends the race, and the telemetry values.

use mavlink::dialects::common::MavSeverity;

/// The STATUSTEXT (at most 50 characters) when the link has just ended the race.
pub fn change_text(
    before: Option<&ipc::ControllerStatus>,
    now: &ipc::ControllerStatus,
) -> Option<(MavSeverity, String)> {
    let newly = now.link_degraded == 1 && before.is_none_or(|b| b.link_degraded == 0);
    newly.then(|| {
        (
            MavSeverity::MAV_SEVERITY_CRITICAL,
            format!(
                "FC link degraded: {:.0}% lost, {:.0} ms; landing",
                now.link_loss * 100.0,
                now.link_latency_ms
            ),
        )
    })
}

/// The NAMED_VALUE_FLOATs of the link (name, value), those measured.
pub fn values(s: &ipc::ControllerStatus) -> impl Iterator<Item = (&'static str, f64)> {
    [("fc_loss", s.link_loss), ("fc_lat_ms", s.link_latency_ms)]
        .into_iter()
        .filter(|(_, v)| v.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status(degraded: u32, loss: f64, latency_ms: f64) -> ipc::ControllerStatus {
        ipc::ControllerStatus {
            link_degraded: degraded,
            link_loss: loss,
            link_latency_ms: latency_ms,
            ..Default::default()
        }
    }

    #[test]
    fn a_link_that_ends_the_race_is_said_once_and_fits_a_statustext() {
        let (good, bad) = (status(0, 0.02, 21.0), status(1, 0.183, 24.6));
        assert!(change_text(Some(&good), &good).is_none());
        let (severity, text) = change_text(Some(&good), &bad).unwrap();
        assert_eq!(severity, MavSeverity::MAV_SEVERITY_CRITICAL);
        assert_eq!(text, "FC link degraded: 18% lost, 25 ms; landing");
        assert!(text.len() <= 50);
        assert!(change_text(Some(&bad), &bad).is_none());
        assert!(change_text(None, &bad).is_some());
    }

    #[test]
    fn only_measured_link_values_are_sent() {
        assert_eq!(values(&status(0, f64::NAN, f64::NAN)).count(), 0);
        let v: Vec<_> = values(&status(0, 0.05, f64::NAN)).collect();
        assert_eq!(v, [("fc_loss", 0.05)]);
    }
}
