//! HAL → sim → HAL round trip over loopback UDP, with a raw UDP echo as the baseline
//! measured in the same run. `cargo bench -p sim --bench roundtrip`
//!
//! - lockstep: a setpoint goes out, the sim advances one 10 ms control period, and the state
//!   it produced comes back (encode, UDP, decode, 10 physics steps, encode, UDP, decode);
//! - real time: from sending a setpoint to the first state stamped after it arrived;
//! - baseline: a 64-byte datagram echoed by a thread.

use hal::transport;
use hal::{Command, Hal, HalSettings, MavlinkHal};
use model::config;
use nalgebra::Vector3;
use sim::serve::{ServeOptions, run};
use sim::{Sim, SimSettings};
use std::net::UdpSocket;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn report(name: &str, samples: &mut [f64], baseline: f64) -> f64 {
    let median = percentile(samples, 0.5);
    let p99 = percentile(samples, 0.99);
    println!(
        "{name:<34} median {:>8.1} µs   p99 {:>8.1} µs   median / baseline {:>6.1}",
        median * 1e6,
        p99 * 1e6,
        median / baseline
    );
    median
}

fn udp_echo(n: usize) -> Vec<f64> {
    let server = UdpSocket::bind("127.0.0.1:0").unwrap();
    let addr = server.local_addr().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let s2 = stop.clone();
    server
        .set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let echo = std::thread::spawn(move || {
        let mut buf = [0u8; 256];
        while !s2.load(Ordering::Relaxed) {
            if let Ok((k, from)) = server.recv_from(&mut buf) {
                let _ = server.send_to(&buf[..k], from);
            }
        }
    });
    let client = UdpSocket::bind("127.0.0.1:0").unwrap();
    client
        .set_read_timeout(Some(Duration::from_secs(1)))
        .unwrap();
    let mut buf = [0u8; 256];
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let t = Instant::now();
        client.send_to(&[7u8; 64], addr).unwrap();
        client.recv_from(&mut buf).unwrap();
        out.push(t.elapsed().as_secs_f64());
    }
    stop.store(true, Ordering::Relaxed);
    let _ = echo.join();
    out
}

fn with_sim(lockstep: bool, body: impl FnOnce(&mut MavlinkHal)) {
    let vehicle = config::load_vehicle(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/vehicles/rpg.toml"),
    )
    .unwrap();
    let port = UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut link = transport::open(&format!("udpin:127.0.0.1:{port}")).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let opts = ServeOptions {
        until_disarmed: false,
        lockstep,
        duration: None,
        stop: Some(stop.clone()),
    };
    let v2 = vehicle.clone();
    let server = std::thread::spawn(move || {
        let mut sim = Sim::new(&v2, None, SimSettings::default());
        run(&mut sim, &mut [link.as_mut()], &opts);
    });
    let mut hal = MavlinkHal::open(
        &format!("udpout:127.0.0.1:{port}"),
        HalSettings::default(),
        &vehicle,
    )
    .unwrap();
    hal.handshake(
        &Command::RatesThrust {
            rates: Vector3::zeros(),
            collective: 0.0,
        },
        Duration::from_secs(10),
    )
    .unwrap();
    body(&mut hal);
    stop.store(true, Ordering::Relaxed);
    let _ = server.join();
}

fn main() {
    let runs = 5;
    let n = 2000;
    let cmd = Command::RatesThrust {
        rates: Vector3::zeros(),
        collective: 1.0,
    };
    println!(
        "round trips over loopback UDP: {runs} runs of {n}; figures are the median of the run medians"
    );
    let (mut base, mut lock, mut real) = (Vec::new(), Vec::new(), Vec::new());
    for run in 0..runs {
        let mut echo = udp_echo(n);
        let b = percentile(&mut echo, 0.5);
        base.push(b);
        let mut lockstep = Vec::with_capacity(n);
        with_sim(true, |hal| {
            let mut last = hal
                .wait_state(-1.0, Duration::from_secs(2))
                .map(|s| s.time)
                .unwrap_or(0.0);
            for _ in 0..n {
                let t = Instant::now();
                hal.send(&cmd).unwrap();
                let s = hal
                    .wait_state(last, Duration::from_secs(2))
                    .expect("lockstep state");
                last = s.time;
                lockstep.push(t.elapsed().as_secs_f64());
            }
        });
        let mut realtime = Vec::with_capacity(n / 4);
        with_sim(false, |hal| {
            // Sim clock offset: the smallest (local receive − sim stamp) seen over a second.
            let t0 = Instant::now();
            let mut offset = f64::INFINITY;
            while t0.elapsed() < Duration::from_secs(1) {
                if let Some(s) = hal.wait_state(-1.0, Duration::from_millis(50)) {
                    offset = offset.min(t0.elapsed().as_secs_f64() - s.time);
                }
                let _ = hal.poll(Duration::from_millis(5));
            }
            for _ in 0..n / 4 {
                let sent = Instant::now();
                let sent_sim = sent.duration_since(t0).as_secs_f64() - offset;
                hal.send(&cmd).unwrap();
                if hal.wait_state(sent_sim, Duration::from_secs(1)).is_some() {
                    realtime.push(sent.elapsed().as_secs_f64());
                }
                std::thread::sleep(Duration::from_millis(3));
            }
        });
        println!("run {}:", run + 1);
        lock.push(report("  HAL→sim→HAL, lockstep", &mut lockstep, b));
        real.push(report("  HAL→sim→HAL, real time", &mut realtime, b));
        report("  baseline: UDP echo", &mut echo, b);
    }
    let b = percentile(&mut base, 0.5);
    println!("summary (median of {runs} runs):");
    println!("  UDP echo baseline        {:>8.1} µs", b * 1e6);
    println!(
        "  HAL→sim→HAL lockstep     {:>8.1} µs   ({:.1}x baseline)",
        percentile(&mut lock, 0.5) * 1e6,
        percentile(&mut lock, 0.5) / b
    );
    println!(
        "  HAL→sim→HAL real time    {:>8.1} µs   ({:.1}x baseline)",
        percentile(&mut real, 0.5) * 1e6,
        percentile(&mut real, 0.5) / b
    );
}
