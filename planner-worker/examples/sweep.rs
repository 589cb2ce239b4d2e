//! Developer tool: plan one track (CPC vehicle; TOWP if the file name contains "wp", else
//! TOGT) with several stage-1/stage-2 iteration caps and print what each reaches.
//!
//! `cargo run --release -p planner-worker --example sweep -- configs/tracks/uzh_19g.toml 4500,5000 300,200`

use model::config;
use model::track::Mode;
use planner_worker::poly::planner::{PolySettings, plan};
use std::path::Path;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        eprintln!("usage: sweep TRACK.toml STAGE1,STAGE2 [STAGE1,STAGE2 ...]");
        std::process::exit(2);
    }
    let track = config::load_track(Path::new(&args[1])).unwrap_or_else(|e| {
        eprintln!("{e}");
        std::process::exit(2)
    });
    let v = config::load_vehicle(Path::new("configs/vehicles/cpc.toml")).unwrap_or_else(|e| {
        eprintln!("{e}");
        std::process::exit(2)
    });
    for pair in &args[2..] {
        let caps = pair
            .split_once(',')
            .and_then(|(a, b)| Some((a.parse().ok()?, b.parse().ok()?)));
        let Some((a, b)) = caps else {
            eprintln!("{pair}: expected STAGE1,STAGE2 iteration caps");
            continue;
        };
        let it = pair;
        let mut s = PolySettings {
            stage1_max_iterations: a,
            ..PolySettings::default()
        };
        s.lbfgs.max_iterations = b;
        let mode = if args[1].contains("wp") {
            Mode::Towp
        } else {
            Mode::Togt
        };
        match plan(&v, &track, mode, &s) {
            Ok(p) => println!(
                "{it}: stage1 {:.3} total {:.3} compute {:.3} esc {} thrust {:.3} rate {:.3}",
                p.stage1.duration(),
                p.stage2.duration(),
                p.compute_time,
                p.escalations,
                p.peaks.thrust_frac,
                p.peaks.rate_frac
            ),
            Err(e) => println!("{it}: {e}"),
        }
    }
}
