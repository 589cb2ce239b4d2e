//! The perception pictures: the track from above with uncertainty circles along the
//! trajectory (like the paper's Fig. 13), and the three uncertainty measures over a grid
//! around three square gates (Fig. 8).

use crate::plot::{ensure_font, gate_segments};
use anyhow::{Context, Result, bail};
use model::Camera;
use model::perception::UncertaintySettings;
use model::perception::evaluate::Evaluation;
use model::perception::heat_map::{FIG8_X_MAX, grid, three_gates};
use model::track::Track;
use model::trajectory::Trajectory;
use plotters::prelude::*;
use std::path::Path;

/// Which uncertainty of a sample or a grid cell a panel draws.
type SampleValue = fn(&model::perception::evaluate::PerceptionSample) -> f64;
type CellValue = fn(&model::perception::heat_map::Cell) -> Option<f64>;

/// A circle of radius `r` around (x, y) in data coordinates.
fn circle(x: f64, y: f64, r: f64) -> Vec<(f64, f64)> {
    (0..=24)
        .map(|k| {
            let a = k as f64 / 24.0 * std::f64::consts::TAU;
            (x + r * a.cos(), y + r * a.sin())
        })
        .collect()
}

/// Top view, two panels: the analytical uncertainty (eq. 48) and the Monte-Carlo PnP one
/// as circles every 0.2 s along the trajectory.
pub fn uncertainty_top_view(
    out: &Path,
    track: &Track,
    trajectory: &Trajectory,
    e: &Evaluation,
) -> Result<()> {
    ensure_font()?;
    if trajectory.samples.is_empty() || e.samples.is_empty() {
        bail!("nothing to draw: the trajectory has no samples");
    }
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for s in &trajectory.samples {
        x0 = x0.min(s.state.p.x);
        x1 = x1.max(s.state.p.x);
        y0 = y0.min(s.state.p.y);
        y1 = y1.max(s.state.p.y);
    }
    let span = (x1 - x0).max(y1 - y0) * 0.55 + 1.5;
    let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
    let root = BitMapBackend::new(out, (1600, 800)).into_drawing_area();
    root.fill(&WHITE)?;
    let (left, right) = root.split_horizontally(800);
    let panels: [(_, &str, f64, SampleValue, RGBColor); 2] = [
        (
            left,
            "analytical (eq. 48)",
            e.uncertainty.mean,
            |s| s.uncertainty_m,
            BLUE,
        ),
        (
            right,
            "Monte-Carlo PnP",
            e.pnp_uncertainty.mean,
            |s| s.pnp_uncertainty_m,
            RED,
        ),
    ];
    for (area, name, mean, value, colour) in panels {
        let mut chart = ChartBuilder::on(&area)
            .caption(
                format!("{}: {name} uncertainty, mean {mean:.3} m", track.name),
                ("sans-serif", 20),
            )
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(cx - span..cx + span, cy - span..cy + span)?;
        chart
            .configure_mesh()
            .x_desc("x [m]")
            .y_desc("y [m]")
            .label_style(("sans-serif", 14))
            .draw()?;
        for s in e.samples.iter().step_by(4) {
            chart.draw_series(LineSeries::new(
                circle(s.position.x, s.position.y, value(s)),
                colour.mix(0.35).stroke_width(1),
            ))?;
        }
        for (a, b) in gate_segments(track) {
            chart.draw_series(LineSeries::new([a, b], BLACK.stroke_width(5)))?;
        }
        chart.draw_series(LineSeries::new(
            trajectory
                .samples
                .iter()
                .map(|s| (s.state.p.x, s.state.p.y)),
            BLACK.stroke_width(1),
        ))?;
    }
    root.present().context("writing the PNG")?;
    Ok(())
}

/// Blue (small) to red (large) on a log scale between `lo` and `hi`.
fn heat(v: f64, lo: f64, hi: f64) -> HSLColor {
    let f = ((v.max(lo).ln() - lo.ln()) / (hi.ln() - lo.ln())).clamp(0.0, 1.0);
    HSLColor(0.66 * (1.0 - f), 0.9, 0.5)
}

/// Fig. 8: PnP, feature-FIM (eq. 40) and fast (eq. 48) uncertainty over the xy-plane, the
/// camera looking along x, with the rank correlation of each analytical measure with PnP.
pub fn uncertainty_heat_maps(out: &Path, camera: &Camera) -> Result<()> {
    ensure_font()?;
    let n = 40;
    let cells = grid(
        camera,
        &UncertaintySettings::default(),
        FIG8_X_MAX + 4.0,
        n,
        100,
        5,
    );
    // The rank correlations are taken in front of the gates (x ≤ 4.5 m), where the camera
    // looking along x can see them.
    let front: Vec<_> = cells
        .iter()
        .copied()
        .filter(|c| c.x <= FIG8_X_MAX)
        .collect();
    let (fast_r, _) = model::perception::heat_map::correlation_with_pnp(&front, |c| c.fast_m);
    let (fim_r, _) = model::perception::heat_map::correlation_with_pnp(&front, |c| c.fim_m);
    let root = BitMapBackend::new(out, (1800, 650)).into_drawing_area();
    root.fill(&WHITE)?;
    let areas = root.split_evenly((1, 3));
    let dx = (FIG8_X_MAX + 8.0) / n as f64;
    let dy = 12.0 / n as f64;
    let panels: [(String, CellValue); 3] = [
        ("(a) Monte-Carlo PnP".into(), |c| c.pnp_m),
        (
            format!("(b) feature FIM, eq. 40 (rank corr. {fim_r:.2})"),
            |c| Some(c.fim_m),
        ),
        (
            format!("(c) fast metric, eq. 48 (rank corr. {fast_r:.2})"),
            |c| Some(c.fast_m),
        ),
    ];
    for (area, (title, value)) in areas.iter().zip(panels) {
        let mut chart = ChartBuilder::on(area)
            .caption(title, ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(-4.0..FIG8_X_MAX + 4.0, -6.0..6.0)?;
        chart
            .configure_mesh()
            .x_desc("x [m] (optical axis along +x)")
            .y_desc("y [m]")
            .label_style(("sans-serif", 13))
            .draw()?;
        chart.draw_series(cells.iter().map(|c| {
            let fill = match value(c) {
                Some(v) => heat(v, 0.03, 3.0).filled(),
                None => RGBColor(200, 200, 200).filled(),
            };
            Rectangle::new(
                [
                    (c.x - dx / 2.0, c.y - dy / 2.0),
                    (c.x + dx / 2.0, c.y + dy / 2.0),
                ],
                fill,
            )
        }))?;
        for g in three_gates() {
            let (a, b) = (g.corners[0], g.corners[1]);
            chart.draw_series(LineSeries::new(
                [(a.x, a.y), (b.x, b.y)],
                BLACK.stroke_width(4),
            ))?;
        }
    }
    root.present().context("writing the PNG")?;
    Ok(())
}
