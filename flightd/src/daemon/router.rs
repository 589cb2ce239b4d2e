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

use super::signing_state::SigningState;
use anyhow::{Context, Result};
use hal::router::{EndpointKind, RateLimit, Router};
use hal::signing::Verifier;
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
    /// The router's thread: it ends (saving the signing streams) once `local` is dropped.
    pub thread: std::thread::JoinHandle<()>,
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

/// Strangers' frames (system ids not allowed) passed to flightd a second, for their DENIED.
const STRANGERS_PER_S: f64 = 20.0;

/// How many frames for flightd may wait for it (a stalled daemon or a flood of commands
/// cannot grow the queue without bound; what does not fit is dropped and counted).
const LOCAL_QUEUE: usize = 256;

/// Who is who on the links, and what a ground station may send.
#[derive(Clone, Debug)]
pub struct RouterSettings {
    /// The flight controller's system id, which no ground station may claim.
    pub vehicle_system: u8,
    /// The ground stations' ids (only they become a `udpin` peer).
    pub ground_systems: Vec<u8>,
    /// The flight controller's fast streams to a ground station, per message [Hz].
    pub ground_rate_hz: f64,
    /// A ground station's frames passed on, at most, a second (`RateLimit`).
    pub ground_max_frames_per_s: f64,
}

/// Open the flight controller's and the ground station's links and a loopback port for the
/// controller, and route between them on a thread of its own until flightd's endpoint is
/// dropped. With `signing`, a ground station's frames go anywhere only signed with its key
/// (and not replayed: its streams are saved to `state` as they are accepted).
pub fn start(
    fc_address: &str,
    ground_address: &str,
    settings: &RouterSettings,
    signing: Option<(Verifier, SigningState)>,
) -> Result<RouterHandle> {
    let vehicle_system = settings.vehicle_system;
    let mut fc = transport::open(fc_address)
        .with_context(|| format!("cannot open the flight controller's link `{fc_address}`"))?;
    let mut ground = transport::open(ground_address)
        .with_context(|| format!("cannot open the ground station's link `{ground_address}`"))?;
    // A listening link answers only its own peer: the flight controller, a ground station.
    fc.allow_peers(&[vehicle_system]);
    ground.allow_peers(&settings.ground_systems);
    let controller = transport::open("udpin:127.0.0.1:0")
        .context("cannot open a loopback port for the controller")?;
    let port = controller
        .local_port()
        .context("the controller's loopback port has no port number")?;
    let (to_local, inbox) = mpsc::sync_channel(LOCAL_QUEUE);
    let (outbox, from_local) = mpsc::channel();
    let router = Router::new(
        &[
            EndpointKind::FlightController,
            EndpointKind::Companion,
            EndpointKind::GroundStation,
            EndpointKind::Local,
        ],
        vehicle_system,
        settings.ground_rate_hz,
    );
    let ground_limit = RateLimit::new(settings.ground_max_frames_per_s);
    let ground_systems = settings.ground_systems.clone();
    let (verifier, signing_state) = signing.unzip();
    let thread = std::thread::Builder::new()
        .name("mavlink-router".into())
        .spawn(move || {
            let mut state = Routing {
                router,
                links: [fc, controller, ground],
                to_local,
                verifier,
                signing_state,
                signing_save_errors: 0,
                out: Vec::new(),
                dropped_for_flightd: 0,
                unsigned_from_ground: 0,
                ground_limit,
                ground_frames: 0,
                ground_systems,
                strangers: 0,
                stranger_limit: RateLimit::new(STRANGERS_PER_S),
                started: Instant::now(),
            };
            state.run(&from_local);
        })
        .context("cannot start the router thread")?;
    Ok(RouterHandle {
        controller_address: format!("udpout:127.0.0.1:{port}"),
        local: Box::new(LocalEndpoint { inbox, outbox }),
        thread,
    })
}

/// Per-endpoint receive state: a stream link's partial frame, and what was refused.
#[derive(Default)]
struct Inbound {
    pending: Vec<u8>,
    rx: wire::RxStats,
    /// Receive errors (a closed TCP peer, an unplugged serial device), and when one was
    /// last logged.
    errors: u64,
    logged: Option<Instant>,
}

/// The router thread's state.
struct Routing {
    router: Router,
    links: [Box<dyn Transport>; 3],
    to_local: mpsc::SyncSender<Vec<u8>>,
    verifier: Option<Verifier>,
    signing_state: Option<SigningState>,
    signing_save_errors: u64,
    out: Vec<usize>,
    dropped_for_flightd: u64,
    unsigned_from_ground: u64,
    /// What a ground station may pass on (a flood's excess is refused here).
    ground_limit: RateLimit,
    /// The ground station's frames decoded, all told.
    ground_frames: u64,
    /// The ground stations' system ids: the only ones flightd hears commands from.
    ground_systems: Vec<u8>,
    strangers: u64,
    stranger_limit: RateLimit,
    started: Instant,
}

/// What the router refused, all told: the once-a-second log line reports the difference.
#[derive(Clone, Copy, Default, PartialEq)]
struct Refused {
    bad_frames: u64,
    spoofed: u64,
    unsigned_from_ground: u64,
    rate_limited: u64,
    /// Frames from system ids not in `allowed_system_ids`.
    strangers: u64,
    dropped_for_flightd: u64,
}

impl Refused {
    fn total(&self) -> u64 {
        self.bad_frames
            + self.spoofed
            + self.unsigned_from_ground
            + self.rate_limited
            + self.strangers
            + self.dropped_for_flightd
    }
}

impl Routing {
    fn run(&mut self, from_local: &mpsc::Receiver<Vec<u8>>) {
        let fds: Option<Vec<_>> = self.links.iter().map(|l| l.poll_fd()).collect();
        let mut inbound: [Inbound; 4] = Default::default();
        let (mut buf, mut frames) = (vec![0u8; 4096], Vec::new());
        let mut last_report = Instant::now();
        let (mut reported, mut reported_frames) = (Refused::default(), 0u64);
        loop {
            // flightd's own frames are polled at least every 5 ms (it is not latency-bound);
            // the flight controller's and the controller's wake this thread at once.
            let wait = Duration::from_millis(5);
            match &fds {
                Some(fds) => {
                    if let Err(e) = transport::wait_any(fds, wait) {
                        tracing::warn!("router: waiting for the links: {e}");
                        std::thread::sleep(wait);
                    }
                }
                None => std::thread::sleep(Duration::from_millis(1)),
            }
            let now = self.clock();
            let mut failing = false;
            for from in [FC, CONTROLLER, GROUND] {
                // A bounded drain: a flood on one link cannot starve the others.
                for _ in 0..64 {
                    let n = match self.links[from].recv(&mut buf, Duration::ZERO) {
                        Ok(0) => break,
                        Ok(n) => n,
                        Err(e) => {
                            failing = true;
                            let state = &mut inbound[from];
                            state.errors += 1;
                            if state
                                .logged
                                .is_none_or(|t| t.elapsed() > Duration::from_secs(1))
                            {
                                state.logged = Some(Instant::now());
                                tracing::warn!(
                                    errors = state.errors,
                                    "router: {}: {e}",
                                    self.links[from].describe()
                                );
                            }
                            break;
                        }
                    };
                    let stream = self.links[from].is_stream();
                    let state = &mut inbound[from];
                    let consumed = decode(state, &buf[..n], stream, &mut frames);
                    let source: &[u8] = if stream { &state.pending } else { &buf[..n] };
                    self.forward(from, source, &frames, now);
                    if stream {
                        keep_partial(&mut inbound[from], consumed);
                    }
                }
            }
            // A dead link (EOF, an unplugged device) reports at once on every wait: do not
            // spin a core on it.
            if failing {
                std::thread::sleep(Duration::from_millis(2));
            }
            loop {
                match from_local.try_recv() {
                    Ok(datagram) => {
                        decode(&mut inbound[LOCAL], &datagram, false, &mut frames);
                        self.forward(LOCAL, &datagram, &frames, now);
                    }
                    Err(mpsc::TryRecvError::Empty) => break,
                    // flightd's side is gone (the daemon is shutting down): stop routing.
                    Err(mpsc::TryRecvError::Disconnected) => {
                        self.save_signing(true);
                        return;
                    }
                }
            }
            self.save_signing(false);
            // A flood (or a stream of forgeries) is counted, and logged once a second while
            // it lasts: never a line per frame.
            if last_report.elapsed() >= Duration::from_secs(1) {
                let seconds = last_report.elapsed().as_secs_f64();
                last_report = Instant::now();
                let now = self.refused(&inbound);
                if now != reported {
                    let ground_frames = self.ground_frames - reported_frames;
                    tracing::warn!(
                        ground_frames_per_s = (ground_frames as f64 / seconds).round(),
                        refused_per_s = ((now.total() - reported.total()) as f64 / seconds).round(),
                        bad_frames = now.bad_frames - reported.bad_frames,
                        spoofed = now.spoofed - reported.spoofed,
                        unsigned_from_ground =
                            now.unsigned_from_ground - reported.unsigned_from_ground,
                        rate_limited = now.rate_limited - reported.rate_limited,
                        strangers = now.strangers - reported.strangers,
                        dropped_for_flightd =
                            now.dropped_for_flightd - reported.dropped_for_flightd,
                        refused_in_all = now.total(),
                        "router: input refused or dropped in the last second"
                    );
                    reported = now;
                }
                reported_frames = self.ground_frames;
            }
        }
    }

    /// A ground station's frame. From a system id not in `allowed_system_ids`: nothing to
    /// the flight controller (a stranger's flood cannot spend the ground station's share of
    /// its link), and to flightd only [`STRANGERS_PER_S`] a second, for their DENIED (a
    /// stranger's flood cannot fill flightd's queue). From an allowed id: beyond flightd
    /// within the rate limit (one token a frame, however many endpoints it goes to).
    /// Commands for flightd do not wait for a token; a flood under an allowed id still
    /// competes with them for flightd's bounded queue (`dropped_for_flightd`).
    fn limit_ground(&mut self, f: &wire::Frame, now: f64) {
        if !self.ground_systems.contains(&(f.header.system_id as u8)) {
            let to_flightd = self.out.contains(&LOCAL) && self.stranger_limit.take(now);
            let before = self.out.len();
            self.out.retain(|&to| to_flightd && to == LOCAL);
            if self.out.len() < before {
                self.strangers += 1;
            }
            return;
        }
        if self.out.iter().any(|&to| to != LOCAL) && !self.ground_limit.take(now) {
            self.out.retain(|&to| to == LOCAL);
        }
    }

    fn clock(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    fn refused(&self, inbound: &[Inbound; 4]) -> Refused {
        Refused {
            bad_frames: inbound.iter().map(|i| i.rx.errors()).sum(),
            spoofed: self.router.spoofed,
            unsigned_from_ground: self.unsigned_from_ground,
            rate_limited: self.ground_limit.refused,
            strangers: self.strangers,
            dropped_for_flightd: self.dropped_for_flightd,
        }
    }

    /// The accepted signing streams to disk (rate-limited unless `force`).
    fn save_signing(&mut self, force: bool) {
        if let (Some(v), Some(state)) = (&self.verifier, &mut self.signing_state)
            && let Err(e) = state.save(v, force)
        {
            // Not fatal in flight: the one-minute rule still holds without the file.
            if force || self.signing_save_errors == 0 {
                tracing::warn!("{e:#}");
            }
            self.signing_save_errors += 1;
        }
    }

    fn forward(&mut self, from: usize, source: &[u8], frames: &[wire::Frame], now: f64) {
        for f in frames {
            let raw = &source[f.span.0..f.span.0 + f.span.1];
            if from == GROUND {
                self.ground_frames += 1;
            }
            // With signing on, only a signed ground station is routed anywhere (flightd
            // checks again for its own commands).
            if from == GROUND
                && let Some(v) = &mut self.verifier
                && v.verify(f, source).is_err()
            {
                self.unsigned_from_ground += 1;
                continue;
            }
            self.out.clear();
            self.router.route(from, f, now, &mut self.out);
            if from == GROUND {
                self.limit_ground(f, now);
            }
            for &to in &self.out {
                if to == LOCAL {
                    // flightd takes only what is addressed to it (commands); the flight
                    // controller's broadcast streams would only fill its queue.
                    if f.message.target_system_id().is_some_and(|t| t != 0)
                        && self.to_local.try_send(raw.to_vec()).is_err()
                    {
                        self.dropped_for_flightd += 1;
                    }
                } else if let Err(e) = self.links[to].send(raw) {
                    // A peer that has not spoken yet (the controller between flights).
                    tracing::trace!("router: {}: {e}", self.links[to].describe());
                }
            }
        }
    }
}

/// Decode what arrived; for a stream, after what was kept from the last read. Returns where
/// the unfinished frame starts in the stream's buffer.
fn decode(state: &mut Inbound, bytes: &[u8], stream: bool, frames: &mut Vec<wire::Frame>) -> usize {
    frames.clear();
    if stream {
        state.pending.extend_from_slice(bytes);
        let mut stats = wire::RxStats::default();
        let consumed = wire::decode(&state.pending, false, &mut stats, frames);
        // A frame cut at the end of a read is completed by the next one, not an error.
        stats.truncated = 0;
        add(&mut state.rx, &stats);
        consumed
    } else {
        wire::decode(bytes, false, &mut state.rx, frames)
    }
}

/// Keep only the stream's unfinished frame (from `consumed` on) for the next read.
fn keep_partial(state: &mut Inbound, consumed: usize) {
    state.pending.drain(..consumed.min(state.pending.len()));
}

fn add(total: &mut wire::RxStats, s: &wire::RxStats) {
    total.frames_ok += s.frames_ok;
    total.bad_crc += s.bad_crc;
    total.unknown_id += s.unknown_id;
    total.unknown_flags += s.unknown_flags;
    total.bad_payload += s.bad_payload;
    total.v1_rejected += s.v1_rejected;
}
