use model::config;
use model::track::Mode;
use planner_worker::poly::flat::FlatMap;
use planner_worker::poly::planner::{PolySettings, peaks, plan};
use std::path::Path;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let v = config::load_vehicle(&root.join(format!("configs/vehicles/{}.toml", args[2]))).unwrap();
    let t = config::load_track(&root.join(format!("configs/tracks/{}.toml", args[1]))).unwrap();
    let mode = if args[3] == "towp" {
        Mode::Towp
    } else {
        Mode::Togt
    };
    let mut s = PolySettings::default();
    for kv in &args[4..] {
        let (k, val) = kv.split_once('=').unwrap();
        let x: f64 = val.parse().unwrap();
        match k {
            "w" => {
                s.thrust_weight = x;
                s.rate_weight = x;
                s.speed_weight = x;
                s.height_weight = x;
            }
            "iters" => s.lbfgs.max_iterations = x as usize,
            "mem" => s.lbfgs.memory = x as usize,
            "speed" => s.speed_guess = x,
            "yaw" => s.yaw = x,
            "delta" => s.lbfgs.delta = x,
            "esc" => s.escalations = x as usize,
            "margin" => s.margin = x,
            "smooth" => s.smoothing = x,
            "k1" => s.samples_stage1 = x as usize,
            "k2" => s.samples_stage2 = x as usize,
            "tol" => s.check_tolerance = x,
            _ => panic!("{k}"),
        }
    }
    match plan(&v, &t, mode, &s) {
        Ok(r) => {
            println!(
                "stage1 {:.3} ({:?}, {} it)  stage2 {:.3} ({:?}, {} it)  compute {:.3}s esc {}",
                r.stage1.duration(),
                r.stage1.status,
                r.stage1.iterations,
                r.stage2.duration(),
                r.stage2.status,
                r.stage2.iterations,
                r.compute_time,
                r.escalations
            );
            println!("peaks {:?}", r.peaks);
            let map = FlatMap::new(&v, s.yaw).unwrap();
            let mut wmax = [0.0f64; 3];
            let total = r.stage2.duration();
            let mut tt = 0.0;
            while tt < total {
                let y = r.stage2.flat_output(tt, s.yaw);
                let o = map.forward(&y.v, &y.a, &y.jerk, &y.snap);
                for k in 0..3 {
                    wmax[k] = wmax[k].max(o.w[k].abs());
                }
                tt += 0.001;
            }
            println!("rate peaks per axis {:?}", wmax);
            if let Ok(w) = std::env::var("WINDOW") {
                let (a, b) = w.split_once(',').unwrap();
                let (a, b): (f64, f64) = (a.parse().unwrap(), b.parse().unwrap());
                println!("durations {:?}", &r.stage2.minco.durations()[..12]);
                let mut tt = a;
                while tt < b {
                    let y = r.stage2.flat_output(tt, s.yaw);
                    let o = map.forward(&y.v, &y.a, &y.jerk, &y.snap);
                    let (i, tl) = r.stage2.minco.locate(tt);
                    println!(
                        "t {:.3} piece {} tl {:.3} f {:.2?} w {:.2?} |a+g| {:.3} snap {:.1}",
                        tt,
                        i,
                        tl,
                        o.f.as_slice(),
                        o.w.as_slice(),
                        (y.a + nalgebra::Vector3::new(0.0, 0.0, v.gravity)).norm(),
                        y.snap.norm()
                    );
                    tt += 0.005;
                }
            }
            let p1 = peaks(&r.stage1, &v, s.yaw, 1e-3).unwrap();
            println!("stage1 peaks {:?}", p1);
        }
        Err(e) => println!("error {e}"),
    }
}
#[allow(dead_code)]
fn unused() {}
