//! The camera on the vehicle and the gate detector behind it, as the companion computer
//! would run them: at the camera's rate, an exposure of the true pose; the inner corners of
//! the gates in view projected through the equidistant fisheye of the camera file, with the
//! camera's pixel noise; corners hidden behind the frames of nearer gates left out
//! ([`SolidGate::hides`]); some missed; now and then a false one (a corner at a
//! random place in the image, attributed to a gate in view); and the frame released after
//! the detector's latency, stamped with the exposure's time. What comes out is the
//! [`ipc::detections::GateDetections`] a real detector node publishes.

use ipc::detections::{Detection, GateDetections};
use model::camera::Camera;
use model::perception::visibility::CameraPose;
use model::rng::Rng;
use model::solid_gate::SolidGate;
use model::track::Track;
use nalgebra::{Vector3, Vector4};
use std::collections::VecDeque;

/// The detector's rate, latency and errors.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraSettings {
    /// Frames per second (default 30).
    pub rate_hz: f64,
    /// From exposure to the detections' release [s] (default 0.02).
    pub latency_s: f64,
    /// Probability that a corner in view is not detected (default 0.05).
    pub miss_probability: f64,
    /// False detections per true one (default 0.01).
    pub false_rate: f64,
    /// Whether nearer frames hide corners (default true).
    pub occlusion: bool,
}

impl Default for CameraSettings {
    fn default() -> Self {
        CameraSettings {
            rate_hz: 30.0,
            latency_s: 0.02,
            miss_probability: 0.05,
            false_rate: 0.01,
            occlusion: true,
        }
    }
}

impl CameraSettings {
    /// Names the first setting out of range.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.rate_hz > 0.0 && self.rate_hz <= 1000.0) {
            return Err(format!(
                "camera rate {} Hz is not in (0, 1000]",
                self.rate_hz
            ));
        }
        if !(0.0..=1.0).contains(&self.latency_s) {
            return Err(format!(
                "camera latency {} s is not in [0, 1]",
                self.latency_s
            ));
        }
        for (name, p) in [
            ("miss probability", self.miss_probability),
            ("false detection rate", self.false_rate),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!("camera {name} {p} is not in [0, 1]"));
            }
        }
        Ok(())
    }
}

/// One gate corner of the map: where it is, whose it is.
#[derive(Clone, Copy, Debug)]
struct MapCorner {
    point: Vector3<f64>,
    gate: u16,
    corner: u8,
}

/// The camera and detector of one flight.
pub struct CameraSim {
    camera: Camera,
    settings: CameraSettings,
    corners: Vec<MapCorner>,
    /// The solid frames of the gates the corners belong to, with their gate index.
    frames: Vec<(usize, SolidGate)>,
    rng: Rng,
    frame: u64,
    next_exposure: f64,
    pending: VecDeque<GateDetections>,
}

impl CameraSim {
    pub fn new(camera: Camera, track: &Track, settings: CameraSettings, seed: u64) -> CameraSim {
        let mut corners = Vec::new();
        let mut frames = Vec::new();
        for landmark in track.landmarks() {
            let Ok(gate) = u16::try_from(landmark.gate) else {
                continue;
            };
            for (i, c) in landmark.corners.iter().enumerate() {
                corners.push(MapCorner {
                    point: *c,
                    gate,
                    corner: u8::try_from(i).unwrap_or(u8::MAX),
                });
            }
            frames.push((landmark.gate, SolidGate::new(&track.gates[landmark.gate])));
        }
        CameraSim {
            camera,
            settings,
            corners,
            frames,
            rng: Rng::new(seed ^ 0x0ca3_e7a5),
            frame: 0,
            next_exposure: 0.0,
            pending: VecDeque::with_capacity(16),
        }
    }

    /// At simulated time `t` with the vehicle at `p`, `q` (the truth): expose a frame if one
    /// is due, and return the frames whose latency has passed, oldest first.
    pub fn step(
        &mut self,
        t: f64,
        p: &Vector3<f64>,
        q: &Vector4<f64>,
        released: &mut Vec<GateDetections>,
    ) {
        // A microsecond's slack: exposures at multiples of the frame period land on steps.
        if t + 1e-6 >= self.next_exposure {
            let frame = self.expose(t, p, q);
            self.pending.push_back(frame);
            self.next_exposure += 1.0 / self.settings.rate_hz;
            if self.next_exposure < t {
                self.next_exposure = t + 1.0 / self.settings.rate_hz;
            }
        }
        while let Some(front) = self.pending.front() {
            if front.time_s + self.settings.latency_s > t + 1e-6 {
                break;
            }
            released.extend(self.pending.pop_front());
        }
    }

    /// The detections of one exposure at `t` of the vehicle at `p`, `q`.
    pub fn expose(&mut self, t: f64, p: &Vector3<f64>, q: &Vector4<f64>) -> GateDetections {
        self.frame += 1;
        let mut out = GateDetections::new(self.frame, t);
        let pose = CameraPose::of_vehicle(&self.camera, [p.x, p.y, p.z], [q[0], q[1], q[2], q[3]]);
        let eye = Vector3::from(pose.position);
        let (w, h) = (
            f64::from(self.camera.width_px),
            f64::from(self.camera.height_px),
        );
        let mut seen_gate = None;
        let mut true_ones = 0usize;
        for c in &self.corners {
            let pc = Vector3::from(pose.to_camera([c.point.x, c.point.y, c.point.z]));
            if !self.camera.is_visible(&pc) {
                continue;
            }
            let Some(px) = self.camera.project(&pc) else {
                continue;
            };
            if !(0.0..=w).contains(&px.x) || !(0.0..=h).contains(&px.y) {
                continue;
            }
            if self.settings.occlusion && self.hidden(c.gate, &eye, &c.point) {
                continue;
            }
            // Draws in a fixed order whatever is missed: a seed's run stays one run.
            let noise = (self.rng.gaussian(), self.rng.gaussian());
            if self.rng.uniform() < self.settings.miss_probability {
                continue;
            }
            let pixel = [
                px.x + noise.0 * self.camera.pixel_noise,
                px.y + noise.1 * self.camera.pixel_noise,
            ];
            seen_gate.get_or_insert(c.gate);
            true_ones += 1;
            out.push(Detection {
                gate: Some(c.gate),
                corner: c.corner,
                pixel,
            });
        }
        for _ in 0..true_ones {
            if self.rng.uniform() >= self.settings.false_rate {
                continue;
            }
            let pixel = [self.rng.uniform() * w, self.rng.uniform() * h];
            let corner = (self.rng.uniform() * 4.0) as u8;
            out.push(Detection {
                gate: seen_gate,
                corner: corner.min(3),
                pixel,
            });
        }
        out
    }

    /// Whether another gate's frame stands between the eye and the corner of `gate`.
    fn hidden(&self, gate: u16, eye: &Vector3<f64>, point: &Vector3<f64>) -> bool {
        let own = self
            .frames
            .iter()
            .position(|(g, _)| *g == usize::from(gate));
        self.frames
            .iter()
            .enumerate()
            .any(|(i, (_, solid))| Some(i) != own && solid.hides(eye, point))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> Camera {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/cameras/rpg.toml");
        model::config::load_camera(&path).expect("the RPG camera")
    }

    /// g2 stands behind g1's frame, seen from the origin: the left corners of g2 line up
    /// with g1's right-hand frame bar.
    fn two_gates() -> Track {
        let text = r#"
[track]
name = "behind"
[track.start]
position = [0.0, 0.0, 0.5]
[track.end]
position = [12.0, 0.0, 1.0]
[[track.gate]]
name = "g1"
shape = "square"
side = 1.0
position = [3.0, 0.0, 2.2]
rpy_deg = [0.0, 0.0, 0.0]
frame_width = 0.5
[[track.gate]]
name = "g2"
shape = "square"
side = 1.0
position = [8.0, 2.5, 5.03]
rpy_deg = [0.0, 0.0, 0.0]
frame_width = 0.3
"#;
        let source = model::config::Source {
            name: "behind.toml",
            text,
            dir: None,
        };
        match model::config::parse(&source) {
            Ok(model::config::ConfigFile::Track(t)) => t,
            other => panic!("not a track: {other:?}"),
        }
    }

    fn exact(occlusion: bool) -> CameraSettings {
        CameraSettings {
            miss_probability: 0.0,
            false_rate: 0.0,
            occlusion,
            ..CameraSettings::default()
        }
    }

    fn seen_of(frame: &GateDetections, gate: u16) -> usize {
        frame
            .detections()
            .expect("a valid frame")
            .filter(|d| d.gate == Some(gate))
            .count()
    }

    #[test]
    fn a_corner_behind_a_nearer_frame_is_not_reported() {
        let track = two_gates();
        let (p, q) = (
            Vector3::new(0.0, 0.0, 0.5),
            Vector4::new(1.0, 0.0, 0.0, 0.0),
        );
        let mut open = CameraSim::new(camera(), &track, exact(false), 1);
        let mut solid = CameraSim::new(camera(), &track, exact(true), 1);
        let (all, occluded) = (open.expose(0.0, &p, &q), solid.expose(0.0, &p, &q));
        assert_eq!(seen_of(&all, 0), 4, "g1 in full view");
        assert_eq!(seen_of(&all, 1), 4, "g2 in view without occlusion");
        assert_eq!(seen_of(&occluded, 0), 4);
        let hidden = 4 - seen_of(&occluded, 1);
        assert!((1..4).contains(&hidden), "{hidden} of g2's corners hidden");
        // Exactly the corners whose line of sight crosses g1's frame are missing.
        let g1 = SolidGate::new(&track.gates[0]);
        let pose = CameraPose::of_vehicle(&camera(), [p.x, p.y, p.z], [1.0, 0.0, 0.0, 0.0]);
        let eye = Vector3::from(pose.position);
        let landmark = &track.landmarks()[1];
        let behind = landmark
            .corners
            .iter()
            .filter(|c| g1.hides(&eye, c))
            .count();
        assert_eq!(hidden, behind);
    }

    #[test]
    fn false_detections_come_at_their_rate_and_frames_after_their_latency() {
        let track = two_gates();
        let settings = CameraSettings {
            false_rate: 0.1,
            miss_probability: 0.0,
            occlusion: false,
            ..CameraSettings::default()
        };
        let mut cam = CameraSim::new(camera(), &track, settings, 3);
        let (p, q) = (
            Vector3::new(0.0, 0.0, 0.5),
            Vector4::new(1.0, 0.0, 0.0, 0.0),
        );
        let mut released = Vec::new();
        for k in 0..=3000 {
            cam.step(f64::from(k) * 0.001, &p, &q, &mut released);
        }
        // 3 s at 30 Hz, the last 20 ms of frames still in the detector.
        assert!((89..=91).contains(&released.len()), "{}", released.len());
        assert!(released.windows(2).all(|w| w[1].time_s > w[0].time_s));
        let corners: usize = released.iter().map(|f| f.count as usize).sum();
        let extra = corners - 8 * released.len();
        // 8 true corners a frame, one false per ten: 72 expected.
        assert!((45..=100).contains(&extra), "{extra} false detections");
    }
}
