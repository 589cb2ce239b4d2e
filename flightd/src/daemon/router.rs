//! flightd as the companion computer's MAVLink router: the one owner of the flight
//! controller's link, with the controller behind it on the loopback and the ground station
//! in front, so that a ground station sees the vehicle and flightd on one link, as through
//! mavlink-router (docs/ARCHITECTURE.md says why it is here). The decisions are
//! `hal::router`'s; this thread only moves datagrams.
//!
//! Endpoints: the flight controller (`[flightd.link] address`), the controller process
//! (`udpin:127.0.0.1:PORT`, the address it is started with), the ground station
//! (`[flightd.ground_station] address`) and flightd itself, whose frames come and go through
//! the [`Transport`] returned by [`start`] (the ground-station code signs and verifies them as
//! before).

use anyhow::{Context, Result};
use hal::router::{EndpointKind, Router};
use hal::transport::{self, Transport};
use hal::wire;
use mavlink::Message;
use std::io;
use std::sync::mpsc;
use std::time::{Duration, Instant};

const FC: usize = 0;
const CONTROLLER: usize = 1;
const GROUND: usize = 2;
const LOCAL: usize = 3;

/// The router once running: where the controller connects, and flightd's own endpoint.
pub struct RouterHandle {
    /// The address to start the controller with (`udpout:127.0.0.1:PORT`).
    pub controller_address: String,
    /// flightd's side of the router, for the ground-station code.
    pub local: Box<dyn Transport>,
}

/// flightd's endpoint: frames for flightd arrive one per datagram; what flightd sends goes
/// through the router (to the ground station, and to the flight controller for its other
/// links when it is a broadcast).
struct LocalEndpoint {
    inbox: mpsc::Receiver<Vec<u8>>,
    outbox: mpsc::Sender<Vec<u8>>,
}

impl Transport for LocalEndpoint {
    fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.outbox
            .send(bytes.to_vec())
            .map_err(|_| io::Error::new(io::ErrorKind::BrokenPipe, "the router thread stopped"))
    }

    fn recv(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        let got = if timeout.is_zero() {
            self.inbox.try_recv().ok()
        } else {
            self.inbox.recv_timeout(timeout).ok()
        };
        Ok(got.map_or(0, |d| {
            let n = d.len().min(buf.len());
            buf[..n].copy_from_slice(&d[..n]);
            n
        }))
    }

    fn is_stream(&self) -> bool {
        false
    }

    fn describe(&self) -> String {
        "flightd's router endpoint".into()
    }
}

/// Open the flight controller's and the ground station's links and a loopback port for the
/// controller, and route between them on a thread of its own until the process ends.
pub fn start(fc_address: &str, ground_address: &str, ground_rate_hz: f64) -> Result<RouterHandle> {
    let fc = transport::open(fc_address)
        .with_context(|| format!("cannot open the flight controller's link `{fc_address}`"))?;
    let ground = transport::open(ground_address)
        .with_context(|| format!("cannot open the ground station's link `{ground_address}`"))?;
    let controller = transport::open("udpin:127.0.0.1:0")
        .context("cannot open a loopback port for the controller")?;
    let port = controller
        .local_port()
        .context("the controller's loopback port has no port number")?;
    let (to_local, inbox) = mpsc::channel();
    let (outbox, from_local) = mpsc::channel();
    std::thread::Builder::new()
        .name("mavlink-router".into())
        .spawn(move || {
            run(
                [fc, controller, ground],
                &to_local,
                &from_local,
                ground_rate_hz,
            )
        })
        .context("cannot start the router thread")?;
    Ok(RouterHandle {
        controller_address: format!("udpout:127.0.0.1:{port}"),
        local: Box::new(LocalEndpoint { inbox, outbox }),
    })
}

/// Per-endpoint receive state: a stream link's partial frame, and what was refused.
#[derive(Default)]
struct Inbound {
    pending: Vec<u8>,
    rx: wire::RxStats,
}

fn run(
    mut links: [Box<dyn Transport>; 3],
    to_local: &mpsc::Sender<Vec<u8>>,
    from_local: &mpsc::Receiver<Vec<u8>>,
    ground_rate_hz: f64,
) {
    let mut router = Router::new(
        &[
            EndpointKind::FlightController,
            EndpointKind::Companion,
            EndpointKind::GroundStation,
            EndpointKind::Local,
        ],
        ground_rate_hz,
    );
    let started = Instant::now();
    let fds: Option<Vec<_>> = links.iter().map(|l| l.poll_fd()).collect();
    let mut inbound: [Inbound; 4] = Default::default();
    let (mut buf, mut frames, mut out) = (vec![0u8; 4096], Vec::new(), Vec::new());
    let mut last_report = Instant::now();
    loop {
        // flightd's own frames are polled at least every 5 ms (it is not latency-bound);
        // the flight controller's and the controller's wake this thread at once.
        let wait = Duration::from_millis(5);
        match &fds {
            Some(fds) => {
                let _ = transport::wait_any(fds, wait);
            }
            None => std::thread::sleep(Duration::from_millis(1)),
        }
        let now = started.elapsed().as_secs_f64();
        for from in [FC, CONTROLLER, GROUND] {
            // A bounded drain: a flood on one link cannot starve the others.
            for _ in 0..64 {
                let n = match links[from].recv(&mut buf, Duration::ZERO) {
                    Ok(0) => break,
                    Ok(n) => n,
                    Err(e) => {
                        tracing::debug!("router: {}: {e}", links[from].describe());
                        break;
                    }
                };
                let stream = links[from].is_stream();
                let state = &mut inbound[from];
                decode(state, &buf[..n], stream, &mut frames);
                let source: &[u8] = if stream { &state.pending } else { &buf[..n] };
                forward(
                    &mut router,
                    from,
                    source,
                    &frames,
                    now,
                    &mut links,
                    to_local,
                    &mut out,
                );
                if stream {
                    keep_partial(state, &frames);
                }
            }
        }
        loop {
            match from_local.try_recv() {
                Ok(datagram) => {
                    decode(&mut inbound[LOCAL], &datagram, false, &mut frames);
                    forward(
                        &mut router,
                        LOCAL,
                        &datagram,
                        &frames,
                        now,
                        &mut links,
                        to_local,
                        &mut out,
                    );
                }
                Err(mpsc::TryRecvError::Empty) => break,
                // flightd's side is gone (the daemon is shutting down): stop routing.
                Err(mpsc::TryRecvError::Disconnected) => return,
            }
        }
        if last_report.elapsed() > Duration::from_secs(10) {
            last_report = Instant::now();
            let bad: u64 = inbound.iter().map(|i| i.rx.errors()).sum();
            if bad > 0 {
                tracing::warn!(bad_frames = bad, "router: bad MAVLink input refused");
            }
        }
    }
}

fn decode(state: &mut Inbound, bytes: &[u8], stream: bool, frames: &mut Vec<wire::Frame>) {
    frames.clear();
    if stream {
        state.pending.extend_from_slice(bytes);
        let mut stats = wire::RxStats::default();
        wire::decode(&state.pending, false, &mut stats, frames);
        // A frame cut at the end of a read is completed by the next one, not an error.
        stats.truncated = 0;
        add(&mut state.rx, &stats);
    } else {
        wire::decode(bytes, false, &mut state.rx, frames);
    }
}

/// Keep only what follows a stream link's last whole frame (the start of the next one);
/// more than a frame's worth of it is garbage.
fn keep_partial(state: &mut Inbound, frames: &[wire::Frame]) {
    const MAX_FRAME: usize = 280;
    let consumed = frames.last().map_or(0, |f| f.span.0 + f.span.1);
    state.pending.drain(..consumed);
    if state.pending.len() > MAX_FRAME {
        state.pending.clear();
    }
}

fn add(total: &mut wire::RxStats, s: &wire::RxStats) {
    total.frames_ok += s.frames_ok;
    total.bad_crc += s.bad_crc;
    total.unknown_id += s.unknown_id;
    total.bad_payload += s.bad_payload;
    total.v1_rejected += s.v1_rejected;
}

#[allow(clippy::too_many_arguments)]
fn forward(
    router: &mut Router,
    from: usize,
    source: &[u8],
    frames: &[wire::Frame],
    now: f64,
    links: &mut [Box<dyn Transport>; 3],
    to_local: &mpsc::Sender<Vec<u8>>,
    out: &mut Vec<usize>,
) {
    for f in frames {
        let raw = &source[f.span.0..f.span.0 + f.span.1];
        out.clear();
        router.route(from, f, now, out);
        for &to in out.iter() {
            if to == LOCAL {
                // flightd takes only what is addressed to it (commands); the flight
                // controller's broadcast streams would only fill its queue.
                if f.message.target_system_id().is_some_and(|t| t != 0) {
                    let _ = to_local.send(raw.to_vec());
                }
            } else if let Err(e) = links[to].send(raw) {
                // A peer that has not spoken yet (the controller between flights).
                tracing::trace!("router: {}: {e}", links[to].describe());
            }
        }
    }
}
