//! The perception figures of a trajectory for `flightd plan --camera` and `flightd
//! evaluate` (the JSON field names are a contract), and their pictures.

use anyhow::{Context, Result};
use model::perception::evaluate::{Evaluation, EvaluationSettings, evaluate};
use model::perception::{Scene, UncertaintySettings};
use model::trajectory::Trajectory;
use model::{Camera, Track};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Perception figures of one trajectory (paper Sec. VI-B).
#[derive(Serialize, Debug, Clone)]
pub struct PerceptionReport {
    pub mean_uncertainty_m: f64,
    pub median_uncertainty_m: f64,
    pub std_uncertainty_m: f64,
    pub mean_pnp_uncertainty_m: f64,
    pub median_pnp_uncertainty_m: f64,
    pub std_pnp_uncertainty_m: f64,
    pub median_visible_gates: f64,
    pub mean_visible_gates: f64,
    pub samples: usize,
}

impl PerceptionReport {
    pub fn of(e: &Evaluation) -> PerceptionReport {
        PerceptionReport {
            mean_uncertainty_m: e.uncertainty.mean,
            median_uncertainty_m: e.uncertainty.median,
            std_uncertainty_m: e.uncertainty.std,
            mean_pnp_uncertainty_m: e.pnp_uncertainty.mean,
            median_pnp_uncertainty_m: e.pnp_uncertainty.median,
            std_pnp_uncertainty_m: e.pnp_uncertainty.std,
            median_visible_gates: e.visible_gates.median,
            mean_visible_gates: e.visible_gates.mean,
            samples: e.samples.len(),
        }
    }
}

/// Evaluate `trajectory` on `track` seen by `camera` with the default settings.
pub fn evaluate_trajectory(trajectory: &Trajectory, track: &Track, camera: &Camera) -> Evaluation {
    evaluate_with(trajectory, track, camera, &EvaluationSettings::default())
}

/// The analytical figures only (no Monte-Carlo PnP: its fields are the lost-estimate rule's).
pub fn evaluate_analytical(trajectory: &Trajectory, track: &Track, camera: &Camera) -> Evaluation {
    let settings = EvaluationSettings {
        draws: 0,
        ..EvaluationSettings::default()
    };
    evaluate_with(trajectory, track, camera, &settings)
}

fn evaluate_with(
    trajectory: &Trajectory,
    track: &Track,
    camera: &Camera,
    settings: &EvaluationSettings,
) -> Evaluation {
    let landmarks = track.landmarks();
    let scene = Scene {
        camera,
        landmarks: &landmarks,
        settings: UncertaintySettings::default(),
    };
    evaluate(trajectory, &scene, settings)
}

#[derive(clap::Args, Debug)]
pub struct EvaluateArgs {
    /// A trajectory CSV (as written by `flightd plan --out`).
    pub trajectory: PathBuf,
    #[arg(long)]
    pub track: PathBuf,
    #[arg(long)]
    pub camera: PathBuf,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// Write the pictures (top view with uncertainty circles, heat maps) into this folder.
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

pub fn run_evaluate(args: &EvaluateArgs) -> Result<()> {
    let track = model::config::load_track(&args.track)?;
    let camera = model::config::load_camera(&args.camera)?;
    let text = std::fs::read_to_string(&args.trajectory)
        .with_context(|| format!("cannot read {}", args.trajectory.display()))?;
    let trajectory = Trajectory::from_csv(&text)
        .map_err(|e| anyhow::anyhow!("{}: {e}", args.trajectory.display()))?;
    anyhow::ensure!(
        trajectory.samples.len() >= 2,
        "{}: the trajectory has fewer than two samples",
        args.trajectory.display()
    );
    let e = evaluate_trajectory(&trajectory, &track, &camera);
    let report = PerceptionReport::of(&e);
    if let Some(dir) = &args.plot {
        write_plots(dir, &track, &camera, &trajectory, &e)?;
    }
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_text(&report);
    }
    Ok(())
}

pub fn print_text(r: &PerceptionReport) {
    println!(
        "uncertainty       mean {:.3} m, median {:.3} m, std {:.3} m (eq. 48, {} samples)",
        r.mean_uncertainty_m, r.median_uncertainty_m, r.std_uncertainty_m, r.samples
    );
    println!(
        "PnP uncertainty   mean {:.3} m, median {:.3} m, std {:.3} m (Monte Carlo)",
        r.mean_pnp_uncertainty_m, r.median_pnp_uncertainty_m, r.std_pnp_uncertainty_m
    );
    println!(
        "visible gates     median {}, mean {:.2}",
        r.median_visible_gates, r.mean_visible_gates
    );
}

/// The top view with uncertainty circles and the Fig. 8 heat maps, into `dir`.
pub fn write_plots(
    dir: &Path,
    track: &Track,
    camera: &Camera,
    trajectory: &Trajectory,
    e: &Evaluation,
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    crate::vision_plot::uncertainty_top_view(&dir.join("uncertainty.png"), track, trajectory, e)?;
    crate::vision_plot::uncertainty_heat_maps(&dir.join("heat_maps.png"), camera)?;
    Ok(())
}
