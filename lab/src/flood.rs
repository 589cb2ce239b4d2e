//! A flood on a ground-station port: datagrams at a steady rate from one socket, each drawn
//! by a seeded generator from what a hostile or broken ground station sends. Loopback only.
//!
//! The mix: heartbeats of an allowed ground station (routed on, until the router's rate
//! limit), heartbeats forged under the vehicle's id (refused as spoofed), commands for
//! flightd from a system it does not accept, frames with a broken checksum, and bytes that
//! are not MAVLink at all.

use anyhow::{Context, Result, ensure};
use hal::wire;
use mavlink::MavHeader;
use mavlink::dialects::common::*;
use model::rng::Rng;
use serde::Serialize;
use std::net::{SocketAddr, UdpSocket};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// What a flood sent.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct FloodCounts {
    pub sent: u64,
    pub send_errors: u64,
    /// How long it ran [s], and the rate it kept.
    pub seconds: f64,
    pub per_s: f64,
}

/// A running flood; it stops when dropped or [`Flood::stop`]ped.
pub struct Flood {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<FloodCounts>>,
}

impl Flood {
    /// `per_s` datagrams a second (one frame each) to `target`, drawn with `seed`.
    pub fn start(target: SocketAddr, per_s: f64, seed: u64) -> Result<Flood> {
        ensure!(
            target.ip().is_loopback(),
            "the flood is for the loopback only, not {target}"
        );
        ensure!(
            per_s.is_finite() && (1.0..=1e6).contains(&per_s),
            "a flood rate of 1 to 1e6 datagrams a second, not {per_s}"
        );
        let socket = UdpSocket::bind("127.0.0.1:0").context("binding the flood's socket")?;
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let thread = std::thread::Builder::new()
            .name("flood".into())
            .spawn(move || run(&socket, target, per_s, seed, &flag))
            .context("cannot start the flood")?;
        Ok(Flood {
            stop,
            thread: Some(thread),
        })
    }

    pub fn stop(mut self) -> FloodCounts {
        self.finish()
    }

    fn finish(&mut self) -> FloodCounts {
        self.stop.store(true, Ordering::Relaxed);
        self.thread
            .take()
            .and_then(|t| t.join().ok())
            .unwrap_or_default()
    }
}

impl Drop for Flood {
    fn drop(&mut self) {
        self.finish();
    }
}

/// One datagram of the mix.
fn draw(rng: &mut Rng, sequence: u8, out: &mut Vec<u8>) {
    out.clear();
    let pick = rng.uniform();
    let header = |system_id: u8, component_id: u8| MavHeader {
        system_id: system_id.into(),
        component_id,
        sequence,
    };
    let heartbeat = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        mavtype: MavType::MAV_TYPE_GCS,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        mavlink_version: 3,
        ..Default::default()
    });
    if pick < 0.4 {
        wire::encode(header(255, 190), &heartbeat, out);
    } else if pick < 0.55 {
        wire::encode(header(1, 1), &heartbeat, out);
    } else if pick < 0.7 {
        let command = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            target_system: 1,
            target_component: 191,
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            param1: 1.0,
            ..Default::default()
        });
        wire::encode(header(77, 190), &command, out);
    } else if pick < 0.85 {
        wire::encode(header(255, 190), &heartbeat, out);
        let last = out.len() - 1;
        out[last] ^= 0x5a;
    } else {
        let n = 8 + (rng.next_u64() % 100) as usize;
        out.extend((0..n).map(|_| rng.next_u64() as u8));
    }
}

fn run(
    socket: &UdpSocket,
    target: SocketAddr,
    per_s: f64,
    seed: u64,
    stop: &AtomicBool,
) -> FloodCounts {
    let mut rng = Rng::new(seed);
    let mut counts = FloodCounts::default();
    let mut bytes = Vec::with_capacity(300);
    let started = Instant::now();
    let mut attempts = 0u64;
    while !stop.load(Ordering::Relaxed) {
        // Keep to the rate by the clock; after a late wake-up, catch up by at most ten
        // milliseconds' worth (no unbounded burst).
        let due = (started.elapsed().as_secs_f64() * per_s) as u64;
        let mut batch = 0u64;
        while attempts < due && batch < (per_s / 100.0).ceil() as u64 {
            attempts += 1;
            batch += 1;
            draw(&mut rng, attempts as u8, &mut bytes);
            match socket.send_to(&bytes, target) {
                Ok(_) => counts.sent += 1,
                // A full socket buffer or nobody listening: counted, and the flood goes on.
                Err(_) => counts.send_errors += 1,
            }
        }
        // Behind by more than that: the rest is not sent (the rate kept says so).
        attempts = attempts.max(due.saturating_sub((per_s / 100.0).ceil() as u64));
        std::thread::sleep(Duration::from_micros(500));
    }
    counts.seconds = started.elapsed().as_secs_f64();
    counts.per_s = counts.sent as f64 / counts.seconds.max(1e-9);
    counts
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flood_keeps_its_rate_and_its_mix() {
        let sink = UdpSocket::bind("127.0.0.1:0").unwrap();
        sink.set_read_timeout(Some(Duration::from_millis(200)))
            .unwrap();
        let flood = Flood::start(sink.local_addr().unwrap(), 5000.0, 1).unwrap();
        let (mut stats, mut frames, mut buf) = (wire::RxStats::default(), Vec::new(), [0u8; 512]);
        let (mut datagrams, mut heartbeats, mut spoofed) = (0u64, 0u64, 0u64);
        let until = Instant::now() + Duration::from_millis(400);
        while Instant::now() < until {
            let Ok(n) = sink.recv(&mut buf) else { break };
            datagrams += 1;
            frames.clear();
            wire::decode(&buf[..n], false, &mut stats, &mut frames);
            for f in &frames {
                match (f.header.system_id, &f.message) {
                    (255, MavMessage::HEARTBEAT(_)) => heartbeats += 1,
                    (1, _) => spoofed += 1,
                    _ => {}
                }
            }
        }
        let counts = flood.stop();
        assert!(counts.per_s > 4000.0 && counts.per_s < 6000.0, "{counts:?}");
        assert!(datagrams > 1000, "{datagrams}");
        // About 40% good heartbeats, 15% forged, and checksums and garbage refused.
        let share = |n: u64| n as f64 / datagrams as f64;
        assert!(
            (0.3..0.5).contains(&share(heartbeats)),
            "{heartbeats}/{datagrams}"
        );
        assert!(
            (0.08..0.22).contains(&share(spoofed)),
            "{spoofed}/{datagrams}"
        );
        assert!(stats.bad_crc > 0, "{stats:?}");
    }

    #[test]
    fn a_flood_off_the_loopback_or_at_an_absurd_rate_is_refused() {
        let lan: SocketAddr = "192.168.1.10:14550".parse().unwrap();
        assert!(Flood::start(lan, 100.0, 1).is_err());
        let local: SocketAddr = "127.0.0.1:14550".parse().unwrap();
        assert!(Flood::start(local, f64::NAN, 1).is_err());
        assert!(Flood::start(local, 1e9, 1).is_err());
    }
}
