//! A bad radio on the loopback: a UDP proxy between the controller and `sim` that drops,
//! delays (a fixed part plus uniform jitter), duplicates and so reorders datagrams, each
//! decision drawn from a seeded generator, so a run can be repeated. Loopback only and
//! bounded: at most [`MAX_IN_FLIGHT`] datagrams wait in it; what does not fit is dropped
//! and counted, as a radio's buffer would.
//!
//! `--link loss=0.05,delay_ms=20,jitter_ms=10[,duplicate=0.01][,seed=3]` (or the separate
//! `--link-loss`, `--link-delay-ms`, `--link-jitter-ms` flags of `flightd sim`).

use anyhow::{Context, Result, bail, ensure};
use model::rng::Rng;
use std::collections::BinaryHeap;
use std::net::{SocketAddr, UdpSocket};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Datagrams held at once, both directions together.
pub const MAX_IN_FLIGHT: usize = 4096;

/// What the link does to each datagram (each direction alike).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Impairment {
    /// Probability a datagram is lost, [0, 1).
    pub loss: f64,
    /// Fixed one-way delay [ms].
    pub delay_ms: f64,
    /// Uniform jitter: each datagram waits `delay ± jitter` [ms]; a later datagram that
    /// draws less overtakes an earlier one (reordering).
    pub jitter_ms: f64,
    /// Probability a datagram arrives twice.
    pub duplicate: f64,
    pub seed: u64,
}

impl Default for Impairment {
    fn default() -> Self {
        Impairment {
            loss: 0.0,
            delay_ms: 0.0,
            jitter_ms: 0.0,
            duplicate: 0.0,
            seed: 1,
        }
    }
}

impl Impairment {
    /// `key=value` pairs, comma-separated: loss, delay_ms, jitter_ms, duplicate, seed.
    pub fn parse(spec: &str) -> Result<Impairment> {
        let mut imp = Impairment::default();
        for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let Some((key, value)) = part.split_once('=') else {
                bail!(
                    "--link: `{part}` is not key=value (loss, delay_ms, jitter_ms, duplicate, seed)"
                );
            };
            let number = || -> Result<f64> {
                value
                    .trim()
                    .parse::<f64>()
                    .with_context(|| format!("--link: `{key}` takes a number, got `{value}`"))
            };
            match key.trim() {
                "loss" => imp.loss = number()?,
                "delay_ms" => imp.delay_ms = number()?,
                "jitter_ms" => imp.jitter_ms = number()?,
                "duplicate" => imp.duplicate = number()?,
                "seed" => {
                    imp.seed = value
                        .trim()
                        .parse()
                        .with_context(|| format!("--link: seed takes an integer, got `{value}`"))?
                }
                other => bail!(
                    "--link: unknown key `{other}` (loss, delay_ms, jitter_ms, duplicate, seed)"
                ),
            }
        }
        imp.check()?;
        Ok(imp)
    }

    pub fn check(&self) -> Result<()> {
        ensure!(
            (0.0..1.0).contains(&self.loss),
            "link loss must be within [0, 1), got {:?}",
            self.loss
        );
        ensure!(
            (0.0..1.0).contains(&self.duplicate),
            "link duplicate must be within [0, 1), got {:?}",
            self.duplicate
        );
        ensure!(
            (0.0..=5000.0).contains(&self.delay_ms),
            "link delay must be within [0, 5000] ms, got {:?}",
            self.delay_ms
        );
        ensure!(
            (0.0..=self.delay_ms.max(0.0)).contains(&self.jitter_ms) || self.jitter_ms == 0.0,
            "link jitter must be within [0, delay] ms (a datagram cannot arrive before it is sent), got {:?}",
            self.jitter_ms
        );
        Ok(())
    }

    pub fn is_perfect(&self) -> bool {
        self.loss == 0.0 && self.delay_ms == 0.0 && self.jitter_ms == 0.0 && self.duplicate == 0.0
    }
}

/// What the proxy did, for the report.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct LinkCounts {
    pub forwarded: u64,
    pub lost: u64,
    pub duplicated: u64,
    /// Dropped because [`MAX_IN_FLIGHT`] datagrams were already waiting.
    pub overflowed: u64,
    /// Datagrams on the client's side from anyone but the client (the first sender): not
    /// forwarded, and the client's replies not redirected to them.
    pub strangers: u64,
}

/// A running proxy; stops (and reports) when dropped or [`LinkProxy::stop`]ped.
pub struct LinkProxy {
    /// Where the controller sends (in place of the simulator's port).
    pub address: SocketAddr,
    stop: Arc<AtomicBool>,
    /// The impairment in force (changed between flights of a soak).
    setting: Arc<std::sync::Mutex<Impairment>>,
    thread: Option<std::thread::JoinHandle<LinkCounts>>,
}

impl LinkProxy {
    /// Between a client (whoever sends to [`LinkProxy::address`] first, and only that
    /// address from then on) and `upstream`.
    pub fn start(upstream: SocketAddr, imp: Impairment) -> Result<LinkProxy> {
        imp.check()?;
        ensure!(
            upstream.ip().is_loopback(),
            "the link impairment proxy is for the loopback only, not {upstream}"
        );
        let client_side = UdpSocket::bind("127.0.0.1:0").context("binding the proxy")?;
        let upstream_side = UdpSocket::bind("127.0.0.1:0").context("binding the proxy")?;
        upstream_side
            .connect(upstream)
            .context("the proxy's upstream")?;
        for s in [&client_side, &upstream_side] {
            s.set_nonblocking(true)?;
        }
        let address = client_side.local_addr()?;
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let setting = Arc::new(std::sync::Mutex::new(imp));
        let shared = setting.clone();
        let thread = std::thread::Builder::new()
            .name("link-impairment".into())
            .spawn(move || run(client_side, upstream_side, &shared, &flag))
            .context("cannot start the link proxy")?;
        Ok(LinkProxy {
            address,
            stop,
            setting,
            thread: Some(thread),
        })
    }

    /// Impair from now on as `imp` says (its seed is not drawn again).
    pub fn set(&self, imp: Impairment) -> Result<()> {
        imp.check()?;
        *self.setting.lock().unwrap_or_else(|e| e.into_inner()) = imp;
        Ok(())
    }

    pub fn stop(mut self) -> LinkCounts {
        self.finish()
    }

    fn finish(&mut self) -> LinkCounts {
        self.stop.store(true, Ordering::Relaxed);
        self.thread
            .take()
            .and_then(|t| t.join().ok())
            .unwrap_or_default()
    }
}

impl Drop for LinkProxy {
    fn drop(&mut self) {
        self.finish();
    }
}

/// A datagram waiting for its release time (the heap's top is the earliest).
struct Pending {
    at: Instant,
    /// Tie-break: equal times leave in the order they came.
    order: u64,
    upstream: bool,
    bytes: Vec<u8>,
}

impl PartialEq for Pending {
    fn eq(&self, other: &Self) -> bool {
        (self.at, self.order) == (other.at, other.order)
    }
}
impl Eq for Pending {}
impl PartialOrd for Pending {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Pending {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        (other.at, other.order).cmp(&(self.at, self.order))
    }
}

fn run(
    client_side: UdpSocket,
    upstream_side: UdpSocket,
    setting: &std::sync::Mutex<Impairment>,
    stop: &AtomicBool,
) -> LinkCounts {
    let mut imp = *setting.lock().unwrap_or_else(|e| e.into_inner());
    let mut rng = Rng::new(imp.seed);
    let mut counts = LinkCounts::default();
    let mut queue: BinaryHeap<Pending> = BinaryHeap::new();
    let mut client: Option<SocketAddr> = None;
    let mut order = 0u64;
    let mut buf = vec![0u8; 65536];
    while !stop.load(Ordering::Relaxed) {
        imp = *setting.lock().unwrap_or_else(|e| e.into_inner());
        // Take in whatever arrived on either side.
        let mut arrived = false;
        loop {
            let (n, upstream) = match client_side.recv_from(&mut buf) {
                // The first sender is the client for good: a stray datagram (another
                // process's, to a port number it once knew) must not take the link over.
                Ok((_, from)) if client.is_some_and(|c| c != from) => {
                    counts.strangers += 1;
                    arrived = true;
                    continue;
                }
                Ok((n, from)) => {
                    client = Some(from);
                    (n, true)
                }
                Err(_) => match upstream_side.recv(&mut buf) {
                    Ok(n) => (n, false),
                    Err(_) => break,
                },
            };
            arrived = true;
            if rng.uniform() < imp.loss {
                counts.lost += 1;
                continue;
            }
            let copies = if rng.uniform() < imp.duplicate { 2 } else { 1 };
            counts.duplicated += copies - 1;
            for _ in 0..copies {
                if queue.len() >= MAX_IN_FLIGHT {
                    counts.overflowed += 1;
                    continue;
                }
                let wait_ms = imp.delay_ms + imp.jitter_ms * (2.0 * rng.uniform() - 1.0);
                order += 1;
                queue.push(Pending {
                    at: Instant::now() + Duration::from_secs_f64(wait_ms.max(0.0) / 1000.0),
                    order,
                    upstream,
                    bytes: buf[..n].to_vec(),
                });
            }
        }
        // Release what is due.
        let now = Instant::now();
        while queue.peek().is_some_and(|p| p.at <= now) {
            let Some(p) = queue.pop() else { break };
            let sent = if p.upstream {
                upstream_side.send(&p.bytes).is_ok()
            } else {
                client.is_some_and(|c| client_side.send_to(&p.bytes, c).is_ok())
            };
            counts.forwarded += u64::from(sent);
        }
        if !arrived {
            // Sleep until the next release or a short poll interval, whichever is first.
            let next = queue
                .peek()
                .map(|p| p.at.saturating_duration_since(Instant::now()))
                .unwrap_or(Duration::from_millis(1));
            let fds = [client_side.as_raw_fd_pair(), upstream_side.as_raw_fd_pair()];
            let _ = hal::transport::wait_any(&fds, next.min(Duration::from_millis(1)));
        }
    }
    counts
}

/// The raw descriptor, for [`hal::transport::wait_any`].
trait RawFdPair {
    fn as_raw_fd_pair(&self) -> std::os::fd::RawFd;
}
impl RawFdPair for UdpSocket {
    fn as_raw_fd_pair(&self) -> std::os::fd::RawFd {
        std::os::fd::AsRawFd::as_raw_fd(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn echo() -> (UdpSocket, SocketAddr) {
        let s = UdpSocket::bind("127.0.0.1:0").unwrap();
        s.set_read_timeout(Some(Duration::from_millis(300)))
            .unwrap();
        let a = s.local_addr().unwrap();
        (s, a)
    }

    #[test]
    fn a_spec_parses_and_nonsense_is_named() {
        let imp = Impairment::parse("loss=0.05, delay_ms=20,jitter_ms=10,seed=3").unwrap();
        assert_eq!(
            (imp.loss, imp.delay_ms, imp.jitter_ms, imp.seed),
            (0.05, 20.0, 10.0, 3)
        );
        for bad in [
            "loss=1.5",
            "loss",
            "drop=0.1",
            "delay_ms=x",
            "delay_ms=5,jitter_ms=9",
        ] {
            assert!(Impairment::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn datagrams_are_delayed_lost_at_the_stated_rate_and_repeatable_by_seed() {
        let run_once = || {
            let (sim, sim_addr) = echo();
            let imp = Impairment {
                loss: 0.2,
                delay_ms: 15.0,
                jitter_ms: 5.0,
                ..Default::default()
            };
            let proxy = LinkProxy::start(sim_addr, imp).unwrap();
            let (client, _) = echo();
            let started = Instant::now();
            let mut got = Vec::new();
            for i in 0..200u8 {
                client.send_to(&[i], proxy.address).unwrap();
            }
            let mut buf = [0u8; 8];
            let mut first = None;
            while let Ok(n) = sim.recv(&mut buf) {
                first.get_or_insert(started.elapsed());
                got.push(buf[..n][0]);
            }
            let counts = proxy.stop();
            (got, counts, first)
        };
        let (a, counts, first) = run_once();
        let (b, _, _) = run_once();
        // 20% of 200: 40 ± a few.
        assert!((25..=55).contains(&counts.lost), "{counts:?}");
        assert_eq!(a.len() as u64, 200 - counts.lost);
        assert!(first.unwrap() >= Duration::from_millis(10), "{first:?}");
        // The same seed loses the same datagrams (the order may differ by scheduling).
        let (mut sa, mut sb) = (a.clone(), b.clone());
        sa.sort_unstable();
        sb.sort_unstable();
        assert_eq!(sa, sb);
        assert!(LinkProxy::start("10.0.0.1:5".parse().unwrap(), Impairment::default()).is_err());
    }

    #[test]
    fn a_stranger_neither_reaches_upstream_nor_takes_the_replies_over() {
        let (sim, sim_addr) = echo();
        let proxy = LinkProxy::start(sim_addr, Impairment::default()).unwrap();
        let (client, _) = echo();
        let (stranger, _) = echo();
        let mut buf = [0u8; 8];
        client.send_to(&[1], proxy.address).unwrap();
        let (_, proxy_upstream) = sim.recv_from(&mut buf).unwrap();
        assert_eq!(buf[0], 1);
        stranger.send_to(&[2], proxy.address).unwrap();
        // The stranger's datagram is not forwarded...
        assert!(sim.recv(&mut buf).is_err(), "forwarded: {buf:?}");
        // ...and the simulator's reply still goes to the client.
        sim.send_to(&[3], proxy_upstream).unwrap();
        assert_eq!(
            client.recv(&mut buf).map(|n| buf[..n].to_vec()).unwrap(),
            [3]
        );
        assert!(stranger.recv(&mut buf).is_err());
        let counts = proxy.stop();
        assert_eq!((counts.strangers, counts.forwarded), (1, 2), "{counts:?}");
    }
}
