//! What a gate detector on the companion computer publishes per camera frame: the frame's
//! time stamp and the image coordinates of the gate corners it found, each with the gate
//! and corner it belongs to. `sim` will publish it for its simulated camera (issue 21), and
//! a real detector node publishes the same message unchanged; the visual-inertial estimator
//! subscribes. Fixed size, versioned, valid when all-zero, like every payload here.

use crate::messages::{MessageError, PROTOCOL_VERSION};
use crate::services::{IpcError, Node, err, service_name};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;

/// Corners one frame can carry (sixteen four-cornered gates in view).
pub const MAX_CORNERS: usize = 64;
/// The gate index of a detection whose gate is not known (a detector that finds corners
/// without telling the gates apart).
pub const UNKNOWN_GATE: u16 = u16::MAX;

/// One camera frame's detections.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("flightd::GateDetections")]
#[repr(C)]
pub struct GateDetections {
    /// Increasing per frame.
    pub frame: u64,
    /// The exposure's time on the vehicle's clock (the flight controller's) [s].
    pub time_s: f64,
    /// Image coordinates (u right, v down) [px] of the first `count` corners.
    pub pixels: [[f64; 2]; MAX_CORNERS],
    /// The gate of each corner (its index in the track's gate list; [`UNKNOWN_GATE`]) and
    /// the corner's index in that gate's opening.
    pub gate: [u16; MAX_CORNERS],
    pub corner: [u8; MAX_CORNERS],
    pub version: u32,
    pub count: u32,
}

/// One detected corner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    pub gate: Option<u16>,
    pub corner: u8,
    pub pixel: [f64; 2],
}

impl GateDetections {
    /// An empty frame.
    pub fn new(frame: u64, time_s: f64) -> GateDetections {
        GateDetections {
            frame,
            time_s,
            pixels: [[0.0; 2]; MAX_CORNERS],
            gate: [0; MAX_CORNERS],
            corner: [0; MAX_CORNERS],
            version: PROTOCOL_VERSION,
            count: 0,
        }
    }

    /// Add a corner; false (and nothing added) when the frame is full.
    pub fn push(&mut self, d: Detection) -> bool {
        let i = self.count as usize;
        if i >= MAX_CORNERS {
            return false;
        }
        self.pixels[i] = d.pixel;
        self.gate[i] = d.gate.unwrap_or(UNKNOWN_GATE);
        self.corner[i] = d.corner;
        self.count += 1;
        true
    }

    /// The detections, once the message is checked: this protocol's version, a count that
    /// fits, finite pixels and time.
    pub fn detections(&self) -> Result<impl Iterator<Item = Detection> + '_, MessageError> {
        if self.version != PROTOCOL_VERSION {
            return Err(MessageError::Version { got: self.version });
        }
        let n = self.count as usize;
        if n > MAX_CORNERS {
            return Err(MessageError::Malformed("more corners than a frame holds"));
        }
        if !self.time_s.is_finite() || self.pixels[..n].iter().flatten().any(|v| !v.is_finite()) {
            return Err(MessageError::Malformed("a non-finite time or pixel"));
        }
        Ok((0..n).map(|i| Detection {
            gate: (self.gate[i] != UNKNOWN_GATE).then_some(self.gate[i]),
            corner: self.corner[i],
            pixel: self.pixels[i],
        }))
    }
}

pub type DetectionPublisher = Publisher<ipc::Service, GateDetections, ()>;
pub type DetectionSubscriber = Subscriber<ipc::Service, GateDetections, ()>;

/// Detections: the camera's node publishes, the estimator subscribes; no history (a frame
/// is for the moment it was taken), a small buffer (the estimator takes every frame).
fn detections(
    node: &Node,
    instance: &str,
) -> Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        ipc::Service,
        GateDetections,
        (),
    >,
    IpcError,
> {
    node.service_builder(&service_name(instance, "gate_detections")?)
        .publish_subscribe::<GateDetections>()
        .history_size(0)
        .subscriber_max_buffer_size(8)
        .max_publishers(2)
        .max_subscribers(4)
        .open_or_create()
        .map_err(err("gate detection service"))
}

pub fn detection_publisher(node: &Node, instance: &str) -> Result<DetectionPublisher, IpcError> {
    detections(node, instance)?
        .publisher_builder()
        .create()
        .map_err(err("gate detection publisher"))
}

pub fn detection_subscriber(node: &Node, instance: &str) -> Result<DetectionSubscriber, IpcError> {
    detections(node, instance)?
        .subscriber_builder()
        .create()
        .map_err(err("gate detection subscriber"))
}

/// Publish one frame, zero-copy into the loaned sample (subscribers that connected since the
/// last frame are taken in first: a frame is for those listening when it is taken).
pub fn publish(publisher: &DetectionPublisher, frame: &GateDetections) -> Result<(), IpcError> {
    publisher
        .update_connections()
        .map_err(err("detection connections"))?;
    let sample = publisher.loan_uninit().map_err(err("loan"))?;
    sample.write_payload(*frame).send().map_err(err("send"))?;
    Ok(())
}

/// Every frame waiting, oldest first, to `take` (a frame that fails its checks is counted
/// and skipped); how many were skipped.
pub fn receive_all(
    subscriber: &DetectionSubscriber,
    take: &mut dyn FnMut(&GateDetections),
) -> Result<u64, IpcError> {
    let mut malformed = 0;
    while let Some(sample) = subscriber.receive().map_err(err("receive detections"))? {
        if sample.detections().is_ok() {
            take(&sample);
        } else {
            malformed += 1;
        }
    }
    Ok(malformed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_of_detections_crosses_shared_memory_and_bad_ones_are_named() {
        let instance = format!("test-detections-{}", std::process::id());
        let a = crate::node("test-detection-publisher").unwrap();
        let b = crate::node("test-detection-subscriber").unwrap();
        let publisher = detection_publisher(&a, &instance).unwrap();
        let subscriber = detection_subscriber(&b, &instance).unwrap();
        let mut frame = GateDetections::new(7, 1.25);
        let seen = Detection {
            gate: Some(3),
            corner: 2,
            pixel: [320.5, 240.25],
        };
        assert!(frame.push(seen));
        assert!(frame.push(Detection { gate: None, ..seen }));
        publisher.send_copy(frame).unwrap();
        let got = subscriber.receive().unwrap().expect("the frame");
        let list: Vec<Detection> = got.detections().unwrap().collect();
        assert_eq!(list, [seen, Detection { gate: None, ..seen }]);
        assert_eq!((got.frame, got.time_s), (7, 1.25));

        let mut full = GateDetections::new(8, 1.3);
        assert!((0..MAX_CORNERS).all(|_| full.push(seen)));
        assert!(!full.push(seen), "a full frame takes no more");
        let mut bad = full;
        bad.count = MAX_CORNERS as u32 + 1;
        assert!(bad.detections().is_err());
        let mut bad = frame;
        bad.pixels[0][1] = f64::NAN;
        assert!(bad.detections().is_err());
        let mut bad = frame;
        bad.version = 0;
        assert!(matches!(
            bad.detections(),
            Err(MessageError::Version { got: 0 })
        ));
    }
}
