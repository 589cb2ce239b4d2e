//! The onboard visual-inertial estimate as the mission runner's state source: position and
//! velocity from the filter, attitude and body rates as the flight controller measures them
//! (its gyroscopes and gravity: the attitude a loosely coupled visual-inertial filter takes
//! as known). Every read takes the flight controller's newest state, propagates the filter by
//! the IMU readings that came with it (HIGHRES_IMU), and corrects it with the camera frames
//! the detector has published since, each at its exposure's time.

use super::filter::{Estimate, FixOutcome, ImuInput, Vio, VioSettings};
use super::history::{History, between, midway};
use super::{EstimateHealth, EstimateStatus, HealthSettings, LostReason};
use crate::control_loop::StateSource;
use hal::Hal;
use hal::messages::{ImuSample, ReportedState};
use ipc::detections::{GateDetections, MAX_CORNERS};
use model::camera::Camera;
use model::perception::localisation::{Observation, fix_from_pixels};
use model::track::Track;
use nalgebra::{Vector2, Vector3};

/// Where the camera frames come from: the detector's iceoryx2 service in the flight
/// process, the simulator itself in a lab flight.
pub trait DetectionFeed<H> {
    /// Every frame that arrived since the last call, oldest first.
    fn frames(&mut self, hal: &mut H, take: &mut dyn FnMut(&GateDetections));
    /// Frames the feed refused as malformed so far.
    fn malformed(&self) -> u64 {
        0
    }
}

/// The detector's frames over iceoryx2 (the flight process's feed).
pub struct IpcDetections {
    pub subscriber: ipc::detections::DetectionSubscriber,
    /// Frames that failed their checks, and receive errors.
    pub malformed: u64,
    pub errors: u64,
}

impl<H> DetectionFeed<H> for IpcDetections {
    fn frames(&mut self, _hal: &mut H, take: &mut dyn FnMut(&GateDetections)) {
        match ipc::detections::receive_all(&self.subscriber, take) {
            Ok(bad) => self.malformed += bad,
            Err(_) => self.errors += 1,
        }
    }

    fn malformed(&self) -> u64 {
        self.malformed
    }
}

/// The gate corners of the map, by the detector's gate and corner indices.
struct CornerMap {
    /// (gate index, inner corners) per landmark.
    gates: Vec<(usize, Vec<Vector3<f64>>)>,
}

impl CornerMap {
    fn of(track: &Track) -> CornerMap {
        CornerMap {
            gates: track
                .landmarks()
                .into_iter()
                .map(|l| (l.gate, l.corners))
                .collect(),
        }
    }

    fn corner(&self, gate: u16, corner: u8) -> Option<Vector3<f64>> {
        let (_, corners) = self.gates.iter().find(|(g, _)| *g == usize::from(gate))?;
        corners.get(usize::from(corner)).copied()
    }
}

/// A degraded estimate is good again below this share of the degraded limits.
const RECOVER: f64 = 0.7;

/// IMU readings further apart than this [s] are not integrated as one: a gap (or a bad time
/// stamp) is the health's to judge, not a step of the filter.
const MAX_IMU_GAP_S: f64 = 0.1;

/// Estimate samples kept for the post-flight comparison with the truth (10 minutes at
/// 10 Hz; later ones are not kept, so that the loop never allocates).
const TRACE_CAPACITY: usize = 6000;

/// The visual-inertial state source.
pub struct VisionSource<F> {
    feed: F,
    camera: Camera,
    map: CornerMap,
    vio: Vio,
    health_settings: HealthSettings,
    history: Option<History>,
    status: EstimateStatus,
    last_fix_time: f64,
    /// The newest IMU reading's time.
    last_imu_time: f64,
    /// Scratch space for one frame's corners and for the readings of one read.
    observations: [Observation; MAX_CORNERS],
    imu: [Option<ImuSample>; 16],
    frames: [Option<GateDetections>; 8],
    trace: Vec<(f64, Vector3<f64>, f64)>,
    /// The flight controller's previous state (time, attitude): readings between it and the
    /// newest take their attitude between the two.
    previous: Option<(f64, nalgebra::Vector4<f64>)>,
    feed_malformed: u64,
}

impl<F> VisionSource<F> {
    pub fn new(
        feed: F,
        camera: Camera,
        track: &Track,
        vio: VioSettings,
        health: HealthSettings,
        gravity: f64,
    ) -> VisionSource<F> {
        let none = Observation {
            corner: Vector3::zeros(),
            pixel: Vector2::zeros(),
        };
        VisionSource {
            feed,
            camera,
            map: CornerMap::of(track),
            vio: Vio::new(vio, gravity),
            health_settings: health,
            history: None,
            status: EstimateStatus::default(),
            last_fix_time: f64::NAN,
            last_imu_time: f64::NAN,
            observations: [none; MAX_CORNERS],
            imu: [None; 16],
            frames: [None; 8],
            trace: Vec::with_capacity(TRACE_CAPACITY),
            previous: None,
            feed_malformed: 0,
        }
    }

    /// The estimate now, once the first state has started it.
    pub fn estimate(&self) -> Option<&Estimate> {
        self.history.as_ref().map(|h| h.latest())
    }

    /// (time, estimated position, its σ) every 0.1 s of the flight controller's clock.
    pub fn trace(&self) -> &[(f64, Vector3<f64>, f64)] {
        &self.trace
    }

    pub fn status(&self) -> EstimateStatus {
        self.status
    }

    /// The status once the estimate has started.
    pub fn estimate_status(&self) -> Option<EstimateStatus> {
        self.history.as_ref().map(|_| self.status)
    }

    /// One camera frame: its corners looked up in the map, the fix solved at the exposure's
    /// attitude, the estimate corrected at the exposure's time.
    fn take_frame(&mut self, frame: &GateDetections) {
        let Some(history) = &mut self.history else {
            return;
        };
        self.status.frames += 1;
        let Ok(detections) = frame.detections() else {
            self.status.frames_malformed += 1;
            return;
        };
        let mut n = 0;
        for d in detections {
            // A corner without its gate needs data association this estimator does not do.
            let Some(corner) = d.gate.and_then(|g| self.map.corner(g, d.corner)) else {
                self.status.corners_unmatched += 1;
                continue;
            };
            self.observations[n] = Observation {
                corner,
                pixel: Vector2::new(d.pixel[0], d.pixel[1]),
            };
            n += 1;
        }
        // A frame older than the last fix taken would replay the history from before that
        // fix and erase it (a detector whose latency varies, a second publisher).
        if frame.time_s <= self.last_fix_time {
            self.status.frames_stale += 1;
            return;
        }
        let Some(q) = history.attitude_at(frame.time_s) else {
            self.status.frames_stale += 1;
            return;
        };
        let image = fix_from_pixels(&self.camera, &self.observations[..n], &q);
        self.status.corners_refused += image.outliers as u64;
        let Some(fix) = image.fix else {
            return;
        };
        match history.correct_at(&self.vio, frame.time_s, &fix.position, &fix.covariance) {
            Some(FixOutcome::Taken) => {
                self.status.fixes_taken += 1;
                self.last_fix_time = frame.time_s;
            }
            Some(FixOutcome::Rejected) => self.status.fixes_rejected += 1,
            None => self.status.frames_stale += 1,
        }
    }

    /// The books and the health after a read at `time`.
    fn assess(&mut self, time: f64) {
        let Some(history) = &self.history else {
            return;
        };
        let est = history.latest();
        let s = &self.health_settings;
        let sigma = est.position_sigma();
        let blind = time - self.last_fix_time;
        self.status.position_sigma_m = sigma;
        self.status.blind_s = if blind.is_finite() { blind } else { time };
        self.status.scale_z = est.scale_error()[(2, 2)];
        self.status.longest_blind_s = self.status.longest_blind_s.max(self.status.blind_s);
        self.status.max_sigma_m = self.status.max_sigma_m.max(sigma);
        let imu_silent = (time - self.last_imu_time).partial_cmp(&s.imu_timeout_s)
            != Some(std::cmp::Ordering::Less);
        self.status.frames_malformed = self.feed_malformed;
        let lost = if !est.is_finite() {
            Some(LostReason::NonFinite)
        } else if imu_silent {
            Some(LostReason::NoImu)
        } else if sigma > s.lost_sigma_m {
            Some(LostReason::Uncertain)
        } else {
            None
        };
        // Lost stays lost: a fix after the estimate has run away would be refused by the
        // outlier gate or, worse, taken against a wrong prior.
        self.status.health = match (self.status.health, lost) {
            (EstimateHealth::Lost(r), _) => EstimateHealth::Lost(r),
            (_, Some(r)) => EstimateHealth::Lost(r),
            _ if sigma > s.degraded_sigma_m || self.status.blind_s > s.degraded_blind_s => {
                EstimateHealth::Degraded
            }
            // Back to good only well inside the limits: no flapping (and no STATUSTEXT per
            // fix) about the threshold.
            (EstimateHealth::Degraded, None)
                if sigma > RECOVER * s.degraded_sigma_m
                    || self.status.blind_s > RECOVER * s.degraded_blind_s =>
            {
                EstimateHealth::Degraded
            }
            _ => EstimateHealth::Good,
        };
        let due = self
            .trace
            .last()
            .is_none_or(|(t, _, _)| time - t >= 0.1 - 1e-6);
        if due && self.trace.len() < TRACE_CAPACITY {
            self.trace.push((time, est.position(), sigma));
        }
    }
}

impl<H: Hal, F: DetectionFeed<H>> StateSource<H> for VisionSource<F> {
    fn read(&mut self, hal: &mut H) -> Option<ReportedState> {
        let measured = hal.state()?;
        if self.history.is_none() {
            // Start where the flight controller says the vehicle is, before it flies: the
            // surveyed start.
            let start = Estimate::new(&self.vio.settings, measured.p, measured.v);
            self.history = Some(History::new(measured.time, start, measured.q));
            self.last_imu_time = measured.time;
            self.last_fix_time = measured.time;
        }
        let mut n = 0;
        let mut dropped = 0;
        let slots = &mut self.imu;
        hal.imu_samples(&mut |s| {
            if n < slots.len() {
                slots[n] = Some(s);
                n += 1;
            } else {
                dropped += 1;
            }
        });
        self.status.imu_dropped += dropped;
        let (t0, q0) = self.previous.unwrap_or((measured.time, measured.q));
        if let Some(history) = &mut self.history {
            for sample in self.imu[..n].iter_mut().filter_map(Option::take) {
                let dt = sample.time - self.last_imu_time;
                if dt.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
                    continue;
                }
                if dt > MAX_IMU_GAP_S || sample.time > measured.time + MAX_IMU_GAP_S {
                    self.status.imu_rejected += 1;
                    continue;
                }
                // The attitude at the reading's time, between the last two states (the
                // flight controller streams HIGHRES_IMU and ODOMETRY apart).
                let q = between((t0, &q0), (measured.time, &measured.q), sample.time);
                let input = ImuInput {
                    accel: sample.specific_force,
                    r_wb: midway(&history.latest_attitude(), &q),
                    dt,
                };
                history.push(&self.vio, input, sample.time, q);
                self.last_imu_time = sample.time;
            }
        }
        self.previous = Some((measured.time, measured.q));
        let mut m = 0;
        let mut frames_dropped = 0;
        let frames = &mut self.frames;
        self.feed.frames(hal, &mut |f| {
            if m < frames.len() {
                frames[m] = Some(*f);
                m += 1;
            } else {
                frames_dropped += 1;
            }
        });
        self.status.frames_dropped += frames_dropped;
        self.feed_malformed = self.feed.malformed();
        for i in 0..m {
            if let Some(frame) = self.frames[i].take() {
                self.take_frame(&frame);
            }
        }
        self.assess(measured.time);
        // A lost estimate is not flown on: no state, and the loop holds its last command
        // for the tick in which the runner ends the race.
        if matches!(self.status.health, EstimateHealth::Lost(_)) {
            return None;
        }
        let history = self.history.as_ref()?;
        let est = history.latest();
        // The estimate is at the newest reading; the state may be a little newer.
        let ahead = (measured.time - history.latest_time()).clamp(0.0, MAX_IMU_GAP_S);
        Some(ReportedState {
            p: est.position() + est.velocity() * ahead,
            v: est.velocity(),
            ..measured
        })
    }

    fn estimate(&self) -> Option<EstimateStatus> {
        self.estimate_status()
    }
}
