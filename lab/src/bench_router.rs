//! `flightd bench router`: what flightd's router adds to the command path. A controller-side
//! client sends a setpoint for the flight controller and waits for the state it answers with,
//! once straight to a stand-in flight controller on the loopback (the baseline) and once
//! through the router (`daemon::router`), as the shipped daemon runs it. Medians over runs.

use anyhow::{Context, Result};
use flightd::daemon::router;
use hal::transport::{self, Transport};
use hal::{messages, wire};
use mavlink::MavHeader;
use nalgebra::{Vector3, Vector4};
use serde::Serialize;
use std::net::UdpSocket;
use std::time::{Duration, Instant};

#[derive(clap::Args, Debug)]
pub struct BenchRouterArgs {
    /// Round trips per run.
    #[arg(long, default_value_t = 2000)]
    pub pings: usize,
    #[arg(long, default_value_t = 5)]
    pub runs: usize,
    #[arg(long)]
    pub json: bool,
}

/// The figures `flightd bench router` prints (JSON field names are a contract).
#[derive(Serialize, Debug)]
struct RouterBench {
    runs: usize,
    pings: usize,
    /// Setpoint → state round trip straight to the flight controller [µs] (baseline) ...
    direct_median_us: f64,
    direct_p99_us: f64,
    /// ... and through flightd's router.
    routed_median_us: f64,
    routed_p99_us: f64,
    /// Median over runs of each run's routed minus direct median [µs].
    added_median_us: f64,
    lost: usize,
}

fn encoded(msg: &mavlink::dialects::common::MavMessage, system: u8, component: u8) -> Vec<u8> {
    let mut out = Vec::new();
    let header = MavHeader {
        system_id: system.into(),
        component_id: component,
        sequence: 0,
    };
    wire::encode(header, msg, &mut out);
    out
}

/// A flight controller that answers every datagram with a state (ODOMETRY from (1, 1)), on a
/// thread of its own until `stop`; its address.
fn stand_in_flight_controller(stop: std::sync::Arc<std::sync::atomic::AtomicBool>) -> Result<u16> {
    let socket = UdpSocket::bind("127.0.0.1:0").context("a loopback port")?;
    socket.set_read_timeout(Some(Duration::from_millis(20)))?;
    let port = socket.local_addr()?.port();
    let state = encoded(
        &messages::odometry(&messages::ReportedState {
            time: 1.0,
            p: Vector3::zeros(),
            q: Vector4::new(1.0, 0.0, 0.0, 0.0),
            v: Vector3::zeros(),
            w: Vector3::zeros(),
        }),
        1,
        1,
    );
    std::thread::spawn(move || {
        let mut buf = [0u8; 512];
        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
            if let Ok((_, from)) = socket.recv_from(&mut buf) {
                let _ = socket.send_to(&state, from);
            }
        }
    });
    Ok(port)
}

/// `pings` round trips over `link`: their times [µs] and how many got no answer.
fn round_trips(link: &mut dyn Transport, pings: usize) -> (Vec<f64>, usize) {
    let setpoint = encoded(
        &messages::rates_setpoint(0.0, (1, 1), &Vector3::zeros(), 0.2),
        1,
        192,
    );
    let mut buf = [0u8; 2048];
    let (mut times, mut lost) = (Vec::with_capacity(pings), 0);
    for i in 0..pings + 20 {
        let t = Instant::now();
        if link.send(&setpoint).is_err() {
            lost += 1;
            continue;
        }
        let deadline = t + Duration::from_millis(50);
        let answered = loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match link.recv(&mut buf, left) {
                Ok(n) if n > 0 => break true,
                _ if left.is_zero() => break false,
                _ => {}
            }
        };
        // The first 20 warm the path (the router learns who is where).
        if i >= 20 {
            if answered {
                times.push(t.elapsed().as_secs_f64() * 1e6);
            } else {
                lost += 1;
            }
        }
    }
    (times, lost)
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * q).round() as usize]
}

pub fn run(args: &BenchRouterArgs) -> Result<()> {
    anyhow::ensure!(
        args.runs >= 1 && args.pings >= 10,
        "--runs ≥ 1 and --pings ≥ 10"
    );
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (mut direct, mut routed, mut added, mut lost) = (Vec::new(), Vec::new(), Vec::new(), 0);
    for _ in 0..args.runs {
        let fc = stand_in_flight_controller(stop.clone())?;
        let mut straight = transport::open(&format!("udpout:127.0.0.1:{fc}"))?;
        let (mut d, l) = round_trips(straight.as_mut(), args.pings);
        lost += l;
        // The ground station's address is a port nobody listens on.
        let nobody = UdpSocket::bind("127.0.0.1:0")?.local_addr()?.port();
        let handle = router::start(
            &format!("udpout:127.0.0.1:{fc}"),
            &format!("udpout:127.0.0.1:{nobody}"),
            &router::RouterSettings {
                vehicle_system: 1,
                ground_systems: vec![255],
                ground_rate_hz: 10.0,
                ground_max_frames_per_s: 500.0,
            },
            None,
        )?;
        let mut through = transport::open(&handle.controller_address)?;
        let (mut r, l) = round_trips(through.as_mut(), args.pings);
        lost += l;
        drop(handle);
        let (dm, rm) = (quantile(&mut d, 0.5), quantile(&mut r, 0.5));
        added.push(rm - dm);
        direct.extend(d);
        routed.extend(r);
    }
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let r = RouterBench {
        runs: args.runs,
        pings: args.pings,
        direct_median_us: quantile(&mut direct, 0.5),
        direct_p99_us: quantile(&mut direct, 0.99),
        routed_median_us: quantile(&mut routed, 0.5),
        routed_p99_us: quantile(&mut routed, 0.99),
        added_median_us: quantile(&mut added, 0.5),
        lost,
    };
    if args.json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        println!(
            "setpoint → state round trip on the loopback, {} runs of {} (baseline: straight to the flight controller):",
            r.runs, r.pings
        );
        println!(
            "  direct {:.1} µs median, {:.1} µs p99; through flightd's router {:.1} µs median, {:.1} µs p99",
            r.direct_median_us, r.direct_p99_us, r.routed_median_us, r.routed_p99_us
        );
        println!(
            "  the router adds {:.1} µs (median of the runs' differences; {:.2}× the direct round trip); {} lost",
            r.added_median_us,
            r.routed_median_us / r.direct_median_us,
            r.lost
        );
    }
    Ok(())
}
