//! The simulator's service loop over its links, in real time or in lockstep.

use crate::{Outgoing, Sim};
use hal::transport::{self, Transport};
use ipc::detections::GateDetections;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// How long `until_disarmed` keeps serving after the disarm in real time.
const DISARMED_GRACE: Duration = Duration::from_millis(1500);

/// Lockstep: a client silent this long (not a setpoint, not a heartbeat) with the vehicle
/// armed is gone (killed, crashed); the world then runs on by the wall clock so that the
/// flight controller's offboard-loss failsafe lands the vehicle, as a real one would. A
/// client holding the world for a replan keeps its 1 Hz heartbeat going (our controller's
/// HAL sends one whenever it polls, as its 10 Hz status in the hold does).
const LOCKSTEP_CLIENT_SILENCE: Duration = Duration::from_secs(3);

pub struct ServeOptions {
    /// Advance only when setpoints arrive, `lockstep_step` per setpoint.
    pub lockstep: bool,
    /// Stop after this much simulated time [s].
    pub duration: Option<f64>,
    /// Stop when set (benchmarks and tests that host the loop in a thread).
    pub stop: Option<Arc<AtomicBool>>,
    /// Stop once the vehicle has been armed and is disarmed again (a flight is over).
    pub until_disarmed: bool,
}

/// What the service loop saw of its host.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ServeReport {
    /// Real time: wall-clock time the world stood still because this process woke up late
    /// (see `SimSettings::max_catch_up`), in total and how many times.
    pub clock_slip_s: f64,
    pub clock_slips: u64,
}

/// Wait up to `timeout` for any link to have input, then take in everything that is there
/// (each link's bytes tagged with its index). Links without a file descriptor (test links)
/// are waited on through the first one's `recv`.
fn receive_all(
    sim: &mut Sim,
    links: &mut [&mut dyn Transport],
    buf: &mut [u8],
    timeout: Duration,
    out: &mut Vec<Outgoing>,
) -> crate::sim::Received {
    let fds: Option<Vec<_>> = links.iter().map(|l| l.poll_fd()).collect();
    let mut first_timeout = Duration::ZERO;
    match fds {
        Some(fds) => {
            if let Err(e) = transport::wait_any(&fds, timeout) {
                tracing::warn!("waiting for the links: {e}");
            }
        }
        None => first_timeout = timeout,
    }
    let mut got = crate::sim::Received::default();
    for (i, link) in links.iter_mut().enumerate() {
        let mut wait = if i == 0 {
            first_timeout
        } else {
            Duration::ZERO
        };
        // A bounded drain: a flood on one link cannot starve the physics.
        for _ in 0..64 {
            let n = match link.recv(buf, wait) {
                Ok(n) => n,
                Err(e) => {
                    tracing::warn!("receive error on {}: {e}", link.describe());
                    std::thread::sleep(Duration::from_millis(10));
                    0
                }
            };
            wait = Duration::ZERO;
            if n == 0 {
                break;
            }
            let r = sim.receive_on(i, &buf[..n], out);
            got.setpoints += r.setpoints;
            got.commands += r.commands;
            got.from_setpoint_sender += r.from_setpoint_sender;
        }
    }
    got
}

/// Serve until the duration is reached or `stop` is set. `links[i]` is the simulator's
/// link `i` (see [`Sim::add_link`]).
pub fn run(sim: &mut Sim, links: &mut [&mut dyn Transport], opts: &ServeOptions) -> ServeReport {
    run_with_camera(sim, links, opts, &mut |_| {})
}

/// [`run`], handing every camera frame the simulator releases to `publish` before the
/// state of the same step goes out (a lockstep client that has the state has its frames).
pub fn run_with_camera(
    sim: &mut Sim,
    links: &mut [&mut dyn Transport],
    opts: &ServeOptions,
    publish: &mut dyn FnMut(&GateDetections),
) -> ServeReport {
    let mut frames: Vec<GateDetections> = Vec::new();
    let mut buf = vec![0u8; 4096];
    let mut out: Vec<Outgoing> = Vec::new();
    let mut report = ServeReport::default();
    // Simulated time = wall-clock time since `started` minus the total slip.
    let started = Instant::now();
    let mut last_log = 0.0;
    let mut last_announce = Instant::now();
    let step = sim.settings.lockstep_step;
    let mut was_armed = false;
    let mut disarmed_at: Option<Instant> = None;
    // Lockstep: when the client last spoke, and since when the world has run on without it.
    let mut client_heard = Instant::now();
    let mut running_on: Option<Instant> = None;
    loop {
        was_armed |= sim.fc.armed();
        if !sim.fc.armed() {
            if was_armed {
                disarmed_at.get_or_insert_with(Instant::now);
            }
        } else {
            disarmed_at = None;
        }
        // In real time the heartbeats go on for a moment after the disarm, as PX4's do: a
        // lossy link may drop the first that shows it, and the controller waits for one.
        let after_disarm = if opts.lockstep {
            Duration::ZERO
        } else {
            DISARMED_GRACE
        };
        if opts.duration.is_some_and(|d| sim.time() >= d)
            || (opts.until_disarmed
                && (disarmed_at.is_some_and(|t| t.elapsed() >= after_disarm)
                    || sim.physics.crash().is_some()))
            || opts
                .stop
                .as_ref()
                .is_some_and(|s| s.load(Ordering::Relaxed))
        {
            break;
        }
        let timeout = if opts.lockstep && running_on.is_some() {
            Duration::from_millis(5)
        } else if opts.lockstep {
            Duration::from_millis(100)
        } else {
            // Sleep in the socket until the next physics step is due.
            let due = sim.time() + sim.physics.dt();
            let now = started.elapsed().as_secs_f64() - report.clock_slip_s;
            Duration::from_secs_f64((due - now).max(0.0))
        };
        let had_client = sim.has_client();
        let got = receive_all(sim, links, &mut buf, timeout, &mut out);
        if opts.lockstep {
            // The client's frames (a ground station's commands are not the client's); a
            // client just made known by its first command counts as heard now.
            if got.setpoints + got.from_setpoint_sender > 0 || (!had_client && sim.has_client()) {
                client_heard = Instant::now();
            }
            if got.setpoints > 0 && running_on.take().is_some() {
                tracing::warn!(
                    time = sim.time(),
                    "lockstep: the client is back; stepping by its setpoints again"
                );
            }
            if running_on.is_none()
                && sim.has_client()
                && sim.fc.armed()
                && client_heard.elapsed() > LOCKSTEP_CLIENT_SILENCE
            {
                tracing::warn!(
                    time = sim.time(),
                    "lockstep: the client has been silent for {LOCKSTEP_CLIENT_SILENCE:?} with the vehicle armed; the world runs on by the wall clock (the flight controller's failsafe has it)"
                );
                running_on = Some(Instant::now());
            }
            if let Some(since) = &mut running_on {
                // Whole steps of the wall clock since the last pass; after a stall of this
                // process the world pauses for the gap rather than racing through it.
                let mut due = since.elapsed().as_secs_f64();
                if due > 0.1 {
                    *since = Instant::now() - Duration::from_secs_f64(0.1);
                    due = 0.1;
                }
                let steps = (due / step).floor();
                if steps >= 1.0 {
                    *since += Duration::from_secs_f64(steps * step);
                    for _ in 0..steps as usize {
                        sim.advance(step);
                        sim.take_detections(&mut frames);
                        frames.drain(..).for_each(|f| publish(&f));
                    }
                    sim.telemetry(&mut out, true);
                }
            } else if got.setpoints > 0 {
                // One step and one measurement per setpoint, however many arrived together
                // (the noise drawn per step keeps a run independent of the host's timing).
                for _ in 0..got.setpoints {
                    sim.advance(step);
                    sim.take_detections(&mut frames);
                    frames.drain(..).for_each(|f| publish(&f));
                    sim.telemetry(&mut out, true);
                }
            } else if last_announce.elapsed() > Duration::from_millis(200) {
                // Time stands still; keep telling clients we are here.
                last_announce = Instant::now();
                sim.announce(&mut out);
            }
        } else {
            let mut wall = started.elapsed().as_secs_f64() - report.clock_slip_s;
            let behind = wall - sim.time();
            if behind > sim.settings.max_catch_up {
                let slip = behind - sim.settings.max_catch_up;
                report.clock_slip_s += slip;
                report.clock_slips += 1;
                wall -= slip;
                tracing::warn!(
                    time = sim.time(),
                    behind_ms = behind * 1e3,
                    "the simulator woke up late; the world paused for the gap"
                );
            }
            let mut stepped = false;
            while sim.time() + sim.physics.dt() <= wall {
                sim.step();
                stepped = true;
            }
            if stepped {
                sim.sample_report();
            }
            sim.take_detections(&mut frames);
            frames.drain(..).for_each(|f| publish(&f));
            sim.telemetry(&mut out, false);
        }
        for o in out.drain(..) {
            // Before any client has spoken there is nobody to send to: not an error.
            if let Some(link) = links.get_mut(o.link) {
                let _ = link.send(&o.bytes);
            }
        }
        if sim.time() - last_log >= 1.0 {
            last_log = sim.time();
            let s = sim.physics.state();
            tracing::info!(
                time = format!("{:.1}", sim.time()),
                position = format!("[{:.2}, {:.2}, {:.2}]", s.p.x, s.p.y, s.p.z),
                speed = format!("{:.2}", s.v.norm()),
                armed = sim.fc.armed(),
                mode = ?sim.fc.mode(),
                rx_errors = sim.rx.errors(),
                "state"
            );
        }
    }
    report
}
