//! What the ground station is told about the controller's vision estimate: its σ, blind
//! time and health as NAMED_VALUE_FLOAT with every state, and a STATUSTEXT when the health
//! changes (degraded: a warning; lost: critical, the race ends and the vehicle lands).

use mavlink::dialects::common::MavSeverity;

pub use ipc::estimate_health::{DEGRADED, GOOD, LOST, NONE};

/// The STATUSTEXT for a change of health from `before` to the status `s`'s (one STATUSTEXT:
/// at most 50 characters); `None` when nothing changed or there is no estimate.
pub fn change_text(before: u32, s: &ipc::ControllerStatus) -> Option<(MavSeverity, String)> {
    let now = s.estimate_health;
    if now == before || now == NONE {
        return None;
    }
    let sigma = s.estimate_sigma_m;
    Some(match now {
        GOOD => (
            MavSeverity::MAV_SEVERITY_INFO,
            format!("vision estimate good: sigma {sigma:.2} m"),
        ),
        DEGRADED => (
            MavSeverity::MAV_SEVERITY_WARNING,
            format!(
                "vision degraded: sigma {sigma:.2} m, blind {:.1} s",
                s.estimate_blind_s.min(999.0)
            ),
        ),
        LOST => (
            MavSeverity::MAV_SEVERITY_CRITICAL,
            format!("vision LOST (sigma {sigma:.2} m): landing"),
        ),
        _ => (
            MavSeverity::MAV_SEVERITY_WARNING,
            format!("vision estimate health {now} unknown"),
        ),
    })
}

/// The NAMED_VALUE_FLOATs of the estimate (name, value); none without one.
pub fn values(s: &ipc::ControllerStatus) -> [(&'static str, f64); 3] {
    [
        ("est_sig_m", s.estimate_sigma_m),
        ("est_blind", s.estimate_blind_s),
        ("est_health", f64::from(s.estimate_health)),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status(health: u32, sigma: f64, blind: f64) -> ipc::ControllerStatus {
        ipc::ControllerStatus {
            estimate_health: health,
            estimate_sigma_m: sigma,
            estimate_blind_s: blind,
            ..Default::default()
        }
    }

    #[test]
    fn the_ground_station_hears_each_change_of_health_once_and_in_one_text() {
        assert_eq!(change_text(NONE, &status(NONE, f64::NAN, f64::NAN)), None);
        assert_eq!(change_text(GOOD, &status(GOOD, 0.05, 0.1)), None);
        let (sev, text) = change_text(GOOD, &status(DEGRADED, 0.21, 1.25)).expect("a text");
        assert_eq!(sev, MavSeverity::MAV_SEVERITY_WARNING);
        assert!(text.contains("0.21") && text.contains("1.2"), "{text}");
        let (sev, text) = change_text(DEGRADED, &status(LOST, 0.4, 2.0)).expect("a text");
        assert_eq!(sev, MavSeverity::MAV_SEVERITY_CRITICAL);
        assert!(text.contains("LOST") && text.contains("landing"), "{text}");
        for h in [GOOD, DEGRADED, LOST] {
            let (_, text) = change_text(NONE, &status(h, 12.345, 1e9)).expect("a text");
            assert!(text.len() <= 50, "{text}: {} characters", text.len());
        }
    }
}
