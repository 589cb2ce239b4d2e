//! PNG figures drawn with plotters. Text needs a TrueType font: the system's DejaVu (or
//! Liberation) Sans is loaded once and rendered in pure Rust (ab_glyph), so no C font
//! libraries are linked.

use anyhow::{Context, Result, bail};
use model::track::{GateShape, Track};
use model::trajectory::Trajectory;
use nalgebra::Vector3;
use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
];

/// Register a sans-serif font with plotters (once per process).
pub fn ensure_font() -> Result<()> {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        for path in FONT_PATHS {
            if let Ok(bytes) = std::fs::read(path) {
                // plotters keeps fonts for the life of the process.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return Ok(());
                }
            }
        }
        Err(format!(
            "no TrueType font for the plot's text (looked for {}); install fonts-dejavu-core",
            FONT_PATHS.join(", ")
        ))
    })
    .clone()
    .map_err(anyhow::Error::msg)
}

/// Distance from `p` to the nearest reference sample (the path, not the clock).
fn path_distance(traj: &Trajectory, p: &Vector3<f64>) -> f64 {
    traj.samples
        .iter()
        .map(|s| (s.state.p - p).norm())
        .fold(f64::INFINITY, f64::min)
}

/// Top view of each gate's opening: the segment across it at its centre's height.
pub(crate) fn gate_segments(track: &Track) -> Vec<((f64, f64), (f64, f64))> {
    track
        .gates
        .iter()
        .filter_map(|g| {
            let GateShape::Polygon { vertices, .. } = &g.shape else {
                return None;
            };
            let half = vertices.iter().map(|v| v.x.abs()).fold(0.0, f64::max);
            let y = g.rotation.column(1).into_owned();
            let (a, b) = (g.position - y * half, g.position + y * half);
            Some(((a.x, a.y), (b.x, b.y)))
        })
        .collect()
}

/// One flown path to draw: its legend and its (time, flown position, reference) samples.
pub struct FlownPath<'a> {
    pub legend: String,
    pub path: &'a [(f64, Vector3<f64>, Vector3<f64>)],
}

/// The plan and both controllers' flights, top view: the whole track on the left, and on the
/// right a 4 m window around the point where the standard MPC strays furthest from the path
/// (where it cuts the corner).
pub fn corner_cutting(
    out: &Path,
    track: &Track,
    traj: &Trajectory,
    mpctc: &FlownPath<'_>,
    mpc: &FlownPath<'_>,
) -> Result<()> {
    ensure_font()?;
    if traj.samples.is_empty() {
        bail!("the plan has no samples");
    }
    let (t_worst, worst) = mpc
        .path
        .iter()
        .map(|(t, p, _)| (path_distance(traj, p), *t, *p))
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, t, p)| (t, p))
        .unwrap_or((0.0, traj.samples[0].state.p));
    // The zoom shows a second either side of that moment (laps cross in the top view).
    let all = |_: f64| true;
    let near = |t: f64| (t - t_worst).abs() <= 1.0;

    let root = BitMapBackend::new(out, (1600, 800)).into_drawing_area();
    root.fill(&WHITE)?;
    let (left, right) = root.split_horizontally(800);
    let xs = traj.samples.iter().map(|s| s.state.p.x);
    let ys = traj.samples.iter().map(|s| s.state.p.y);
    let (x0, x1) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |a, v| {
        (a.0.min(v), a.1.max(v))
    });
    let (y0, y1) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |a, v| {
        (a.0.min(v), a.1.max(v))
    });
    let span = (x1 - x0).max(y1 - y0) * 0.55 + 1.0;
    let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
    let panels: [(_, _, _, &dyn Fn(f64) -> bool); 2] = [
        (
            left,
            (cx - span, cx + span, cy - span, cy + span),
            format!("{}: plan and flights (top view)", track.name),
            &all,
        ),
        (
            right,
            (worst.x - 2.0, worst.x + 2.0, worst.y - 2.0, worst.y + 2.0),
            format!("where the standard MPC strays furthest (t = {t_worst:.2} s ± 1 s)"),
            &near,
        ),
    ];
    for (area, (xa, xb, ya, yb), title, shown) in panels {
        let mut chart = ChartBuilder::on(&area)
            .caption(title, ("sans-serif", 20))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(xa..xb, ya..yb)?;
        chart
            .configure_mesh()
            .x_desc("x [m]")
            .y_desc("y [m]")
            .label_style(("sans-serif", 14))
            .draw()?;
        for (a, b) in gate_segments(track) {
            chart.draw_series(LineSeries::new([a, b], BLACK.stroke_width(5)))?;
        }
        chart
            .draw_series(LineSeries::new(
                traj.samples
                    .iter()
                    .filter(|s| shown(s.t))
                    .map(|s| (s.state.p.x, s.state.p.y)),
                BLACK.stroke_width(1),
            ))?
            .label("plan")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK));
        for (flight, colour) in [(mpctc, BLUE), (mpc, RED)] {
            let label = flight.legend.clone();
            chart
                .draw_series(LineSeries::new(
                    flight
                        .path
                        .iter()
                        .filter(|(t, _, _)| shown(*t))
                        .map(|(_, p, _)| (p.x, p.y)),
                    colour.stroke_width(2),
                ))?
                .label(label)
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()?;
    }
    root.present().context("writing the PNG")?;
    Ok(())
}

/// `flightd sim`'s picture: the planned and the flown path from above (left), and height
/// over time (right). `flown` is the simulator's ground-truth log `(t, p)` from take-off to
/// landing; the plan's clock starts at the race start, `race_start` on the flown clock.
pub fn planned_vs_flown(
    out: &Path,
    track: &Track,
    traj: &Trajectory,
    flown: &[(f64, Vector3<f64>)],
    race_start: f64,
    caption: &str,
) -> Result<()> {
    ensure_font()?;
    if traj.samples.is_empty() || flown.is_empty() {
        bail!("nothing to draw: the plan or the flight log is empty");
    }
    let bounds = |it: &mut dyn Iterator<Item = f64>| {
        it.fold((f64::INFINITY, f64::NEG_INFINITY), |a, v| {
            (a.0.min(v), a.1.max(v))
        })
    };
    let points = || {
        traj.samples
            .iter()
            .map(|s| s.state.p)
            .chain(flown.iter().map(|(_, p)| *p))
    };
    let (x0, x1) = bounds(&mut points().map(|p| p.x));
    let (y0, y1) = bounds(&mut points().map(|p| p.y));
    let (_, z1) = bounds(&mut points().map(|p| p.z));
    let (t1, _) = (flown.last().map_or(1.0, |f| f.0), ());
    let span = (x1 - x0).max(y1 - y0) * 0.55 + 1.0;
    let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));

    let root = BitMapBackend::new(out, (1600, 800)).into_drawing_area();
    root.fill(&WHITE)?;
    let (left, right) = root.split_horizontally(800);
    let mut top = ChartBuilder::on(&left)
        .caption(caption, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(45)
        .build_cartesian_2d(cx - span..cx + span, cy - span..cy + span)?;
    top.configure_mesh()
        .x_desc("x [m]")
        .y_desc("y [m]")
        .label_style(("sans-serif", 14))
        .draw()?;
    for (a, b) in gate_segments(track) {
        top.draw_series(LineSeries::new([a, b], BLACK.stroke_width(5)))?;
    }
    top.draw_series(LineSeries::new(
        traj.samples.iter().map(|s| (s.state.p.x, s.state.p.y)),
        BLACK.stroke_width(1),
    ))?
    .label("plan")
    .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK));
    top.draw_series(LineSeries::new(
        flown.iter().map(|(_, p)| (p.x, p.y)),
        BLUE.stroke_width(2),
    ))?
    .label("flown (simulator truth)")
    .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLUE.stroke_width(2)));
    top.configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()?;

    let mut side = ChartBuilder::on(&right)
        .caption("height over time", ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(45)
        .build_cartesian_2d(0.0..t1, 0.0..z1 + 0.5)?;
    side.configure_mesh()
        .x_desc("flight time [s]")
        .y_desc("z [m]")
        .label_style(("sans-serif", 14))
        .draw()?;
    side.draw_series(LineSeries::new(
        traj.samples.iter().map(|s| (s.t + race_start, s.state.p.z)),
        BLACK.stroke_width(1),
    ))?;
    side.draw_series(LineSeries::new(
        flown.iter().map(|(t, p)| (*t, p.z)),
        BLUE.stroke_width(2),
    ))?;
    root.present().context("writing the PNG")?;
    Ok(())
}
