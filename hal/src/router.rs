//! A MAVLink router's decisions, as mavlink-router and PX4's forwarding make them: which
//! endpoints a frame that arrived on one endpoint goes out on. Pure: the caller owns the
//! sockets (flightd's router thread).
//!
//! - Every sender's (system, component) is learnt on the endpoint it was heard on, except
//!   that a ground station cannot claim an id first heard on the flight controller's, the
//!   controller's or flightd's endpoint, nor the vehicle's system id at all: such frames
//!   are forged, dropped and counted (`spoofed`). Otherwise one frame with the header (1, 1)
//!   from the ground link would pull the autopilot's route to it.
//! - A frame with a target goes where that target was heard: (system, component), or any
//!   component of the system for component 0. An unknown target reaches nobody but the
//!   flight controller's endpoint (a component behind the autopilot we have not heard yet).
//! - A frame without a target (or for system 0) goes to every other endpoint.
//! - A ground station's frames never reach a companion (our controller hears the vehicle,
//!   not the ground: a ground station's flood never reaches the control loop), and the
//!   router thread passes at most [`RateLimit`]'s share of them on at all.
//! - Never back where it came from; never to an endpoint that does not take it: a ground
//!   station gets the flight controller's high-rate streams (state at hundreds of Hz for the
//!   controller) thinned to `ground_rate_hz` per message, so a telemetry radio is not
//!   flooded, and everything else (commands, acks, parameters, texts) in full.

use crate::wire::Frame;
use mavlink::Message;

/// What an endpoint is, for the rules above.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EndpointKind {
    /// The flight controller's link.
    FlightController,
    /// A companion process (our controller) on the loopback.
    Companion,
    /// A ground station (QGroundControl, MAVProxy).
    GroundStation,
    /// The router's own process (flightd's component).
    Local,
}

/// Messages a flight controller streams fast that a ground station needs only a few times a
/// second.
const THINNED: [u32; 7] = [
    30,  // ATTITUDE
    31,  // ATTITUDE_QUATERNION
    32,  // LOCAL_POSITION_NED
    33,  // GLOBAL_POSITION_INT
    105, // HIGHRES_IMU
    331, // ODOMETRY
    24,  // GPS_RAW_INT
];

/// At most this many (system, component) pairs are learnt (a flood of forged senders cannot
/// grow the table without bound): the least recently heard ground-station entry is
/// forgotten first, and an entry of the vehicle's own endpoints never.
const MAX_ROUTES: usize = 64;

#[derive(Clone, Debug)]
pub struct Router {
    kinds: Vec<EndpointKind>,
    /// (system, component) → the endpoint it was last heard on.
    routes: Vec<((u8, u8), usize)>,
    /// Ground-station thinning: (endpoint, message id) → when it last went out [s].
    last_sent: Vec<((usize, u32), f64)>,
    ground_period: f64,
    vehicle_system: u8,
    /// Frames from a ground station under an id of the vehicle's: dropped.
    pub spoofed: u64,
}

impl Router {
    /// A router over endpoints of these kinds (indices are the caller's) for the vehicle
    /// `vehicle_system`, thinning the flight controller's fast streams to a ground station to
    /// `ground_rate_hz`.
    pub fn new(kinds: &[EndpointKind], vehicle_system: u8, ground_rate_hz: f64) -> Router {
        Router {
            vehicle_system,
            spoofed: 0,
            kinds: kinds.to_vec(),
            routes: Vec::new(),
            last_sent: Vec::new(),
            ground_period: if ground_rate_hz > 0.0 {
                1.0 / ground_rate_hz
            } else {
                0.0
            },
        }
    }

    fn is_ground(&self, endpoint: usize) -> bool {
        self.kinds.get(endpoint) == Some(&EndpointKind::GroundStation)
    }

    /// Learn where `sender` is; false when the frame is forged (a ground station under the
    /// vehicle's system id, or under an id the vehicle's endpoints hold).
    fn learn(&mut self, sender: (u8, u8), endpoint: usize) -> bool {
        let ground = self.is_ground(endpoint);
        if ground && sender.0 == self.vehicle_system {
            return false;
        }
        if let Some(i) = self.routes.iter().position(|(id, _)| *id == sender) {
            let held = self.routes[i].1;
            if ground && !self.is_ground(held) {
                return false;
            }
            // Most recently heard last.
            self.routes.remove(i);
        } else if self.routes.len() == MAX_ROUTES {
            let oldest = self
                .routes
                .iter()
                .position(|(_, e)| self.is_ground(*e))
                .unwrap_or(0);
            self.routes.remove(oldest);
        }
        self.routes.push((sender, endpoint));
        true
    }

    /// Where the endpoint hearing `(system, component)` is, if known.
    pub fn endpoint_of(&self, system: u8, component: u8) -> Option<usize> {
        self.routes
            .iter()
            .find(|(id, _)| *id == (system, component))
            .map(|(_, e)| *e)
    }

    /// The endpoints `frame`, received on `from` at time `now` [s], goes out on (appended to
    /// `out`, each at most once).
    pub fn route(&mut self, from: usize, frame: &Frame, now: f64, out: &mut Vec<usize>) {
        let sender = (frame.header.system_id as u8, frame.header.component_id);
        if !self.learn(sender, from) {
            self.spoofed += 1;
            return;
        }
        let target_system = frame.message.target_system_id().unwrap_or(0);
        let target_component = frame.message.target_component_id().unwrap_or(0);
        let start = out.len();
        let from_ground = self.is_ground(from);
        let takes = |e: usize| !(from_ground && self.kinds[e] == EndpointKind::Companion);
        if target_system == 0 {
            out.extend((0..self.kinds.len()).filter(|&e| e != from && takes(e)));
        } else {
            for &((system, component), e) in &self.routes {
                if system == target_system
                    && (target_component == 0 || component == target_component)
                    && e != from
                    && takes(e)
                    && !out[start..].contains(&e)
                {
                    out.push(e);
                }
            }
            if out.len() == start
                && let Some(fc) = self
                    .kinds
                    .iter()
                    .position(|k| *k == EndpointKind::FlightController)
                && fc != from
            {
                out.push(fc);
            }
        }
        // The companion (the controller) hears every frame of the flight controller, whoever
        // it is for: it counts them by sequence number to measure the link's loss.
        if self.kinds.get(from) == Some(&EndpointKind::FlightController) {
            for (e, kind) in self.kinds.iter().enumerate() {
                if *kind == EndpointKind::Companion && e != from && !out[start..].contains(&e) {
                    out.push(e);
                }
            }
        }
        // Thin the flight controller's fast streams to ground stations.
        if self.kinds.get(from) == Some(&EndpointKind::FlightController)
            && THINNED.contains(&frame.message.message_id())
        {
            let id = frame.message.message_id();
            let period = self.ground_period;
            let kinds = &self.kinds;
            let last_sent = &mut self.last_sent;
            let mut i = start;
            while i < out.len() {
                let e = out[i];
                if kinds[e] == EndpointKind::GroundStation {
                    let slot = match last_sent.iter().position(|(k, _)| *k == (e, id)) {
                        Some(p) => p,
                        None => {
                            last_sent.push(((e, id), f64::NEG_INFINITY));
                            last_sent.len() - 1
                        }
                    };
                    if now - last_sent[slot].1 < period {
                        out.remove(i);
                        continue;
                    }
                    last_sent[slot].1 = now;
                }
                i += 1;
            }
        }
    }
}

/// A token bucket over frames: at most `per_s` a second on average, in bursts of up to one
/// second's worth. What a ground station may pass on (QGroundControl's heaviest traffic, a
/// parameter download or MAVFTP, is a few hundred frames a second; a joystick 50).
#[derive(Clone, Debug)]
pub struct RateLimit {
    per_s: f64,
    tokens: f64,
    last: f64,
    /// Frames refused for want of a token.
    pub refused: u64,
}

impl RateLimit {
    pub fn new(per_s: f64) -> RateLimit {
        RateLimit {
            per_s,
            tokens: per_s,
            last: 0.0,
            refused: 0,
        }
    }

    /// One frame at time `now` [s]: true when it may pass.
    pub fn take(&mut self, now: f64) -> bool {
        let elapsed = (now - self.last).max(0.0);
        self.last = now;
        self.tokens = (self.tokens + elapsed * self.per_s).min(self.per_s);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            self.refused += 1;
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire;
    use mavlink::MavHeader;
    use mavlink::dialects::common::*;

    const FC: usize = 0;
    const CONTROLLER: usize = 1;
    const GCS: usize = 2;
    const LOCAL: usize = 3;

    fn router() -> Router {
        Router::new(
            &[
                EndpointKind::FlightController,
                EndpointKind::Companion,
                EndpointKind::GroundStation,
                EndpointKind::Local,
            ],
            1,
            10.0,
        )
    }

    fn frame(sys: u8, comp: u8, msg: MavMessage) -> Frame {
        let mut bytes = Vec::new();
        wire::encode(
            MavHeader {
                system_id: sys.into(),
                component_id: comp,
                sequence: 0,
            },
            &msg,
            &mut bytes,
        );
        let (mut stats, mut frames) = (wire::RxStats::default(), Vec::new());
        wire::decode(&bytes, false, &mut stats, &mut frames);
        frames.remove(0)
    }

    fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA::default())
    }

    fn command(target: (u8, u8)) -> MavMessage {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            target_system: target.0,
            target_component: target.1,
            ..Default::default()
        })
    }

    fn routed(r: &mut Router, from: usize, f: &Frame, now: f64) -> Vec<usize> {
        let mut out = Vec::new();
        r.route(from, f, now, &mut out);
        out
    }

    /// The FC, the controller (1, 192), a ground station (255, 190) and flightd (1, 191)
    /// have each spoken once.
    fn introduced() -> Router {
        let mut r = router();
        for (e, id) in [
            (FC, (1, 1)),
            (CONTROLLER, (1, 192)),
            (GCS, (255, 190)),
            (LOCAL, (1, 191)),
        ] {
            routed(&mut r, e, &frame(id.0, id.1, heartbeat()), 0.0);
        }
        r
    }

    #[test]
    fn broadcasts_reach_every_other_endpoint() {
        let mut r = router();
        assert_eq!(
            routed(&mut r, FC, &frame(1, 1, heartbeat()), 0.0),
            [CONTROLLER, GCS, LOCAL]
        );
        assert_eq!(r.endpoint_of(1, 1), Some(FC));
    }

    #[test]
    fn commands_go_where_their_target_was_heard() {
        let mut r = introduced();
        // The ground station arms the autopilot: only the FC gets it.
        assert_eq!(
            routed(&mut r, GCS, &frame(255, 190, command((1, 1))), 0.0),
            [FC]
        );
        // ... or starts flightd's race: only flightd.
        assert_eq!(
            routed(&mut r, GCS, &frame(255, 190, command((1, 191))), 0.0),
            [LOCAL]
        );
        // The FC's ack for the ground station goes back to it (and to the controller, which
        // counts every frame of the FC's by sequence number), the controller's to it.
        let ack = |to: (u8, u8)| {
            MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                target_system: to.0,
                target_component: to.1,
                ..Default::default()
            })
        };
        assert_eq!(
            routed(&mut r, FC, &frame(1, 1, ack((255, 190))), 0.0),
            [GCS, CONTROLLER]
        );
        assert_eq!(
            routed(&mut r, FC, &frame(1, 1, ack((1, 192))), 0.0),
            [CONTROLLER]
        );
        // Component 0: every endpoint that heard system 1, but not back to the sender, and
        // from a ground station not to the controller.
        let mut all = routed(&mut r, GCS, &frame(255, 190, command((1, 0))), 0.0);
        all.sort();
        assert_eq!(all, [FC, LOCAL]);
        let mut all = routed(&mut r, LOCAL, &frame(1, 191, command((1, 0))), 0.0);
        all.sort();
        assert_eq!(all, [FC, CONTROLLER]);
    }

    #[test]
    fn an_unknown_target_goes_to_the_flight_controller_only() {
        let mut r = introduced();
        assert_eq!(
            routed(&mut r, GCS, &frame(255, 190, command((1, 100))), 0.0),
            [FC]
        );
        assert_eq!(
            routed(&mut r, FC, &frame(1, 1, command((7, 7))), 0.0),
            [CONTROLLER]
        );
    }

    #[test]
    fn fast_streams_are_thinned_for_ground_stations_only() {
        let mut r = introduced();
        let odometry = frame(1, 1, MavMessage::ODOMETRY(ODOMETRY_DATA::default()));
        let mut to_gcs = 0;
        let mut to_controller = 0;
        for i in 0..250 {
            let out = routed(&mut r, FC, &odometry, f64::from(i) * 0.004);
            to_gcs += out.iter().filter(|&&e| e == GCS).count();
            to_controller += out.iter().filter(|&&e| e == CONTROLLER).count();
        }
        assert_eq!(to_controller, 250);
        assert!((9..=11).contains(&to_gcs), "{to_gcs} in one second");
        // A status text is never thinned.
        let text = frame(1, 1, MavMessage::STATUSTEXT(STATUSTEXT_DATA::default()));
        for _ in 0..5 {
            assert!(routed(&mut r, FC, &text, 1.0).contains(&GCS));
        }
    }

    #[test]
    fn the_route_table_is_bounded_and_keeps_the_vehicle_s_entries() {
        let mut r = introduced();
        for i in 0..200u32 {
            let forged = frame((i % 250) as u8 + 2, 1, heartbeat());
            routed(&mut r, GCS, &forged, 0.0);
        }
        assert!(r.routes.len() <= MAX_ROUTES);
        assert_eq!(r.endpoint_of(1, 1), Some(FC));
        assert_eq!(r.endpoint_of(1, 192), Some(CONTROLLER));
        assert_eq!(r.endpoint_of(1, 191), Some(LOCAL));
    }

    #[test]
    fn a_ground_station_s_frames_never_reach_the_companion() {
        let mut r = introduced();
        assert_eq!(
            routed(&mut r, GCS, &frame(255, 190, heartbeat()), 0.0),
            [FC, LOCAL]
        );
        // For the controller: only the flight controller hears it (an unknown target).
        assert_eq!(
            routed(&mut r, GCS, &frame(255, 190, command((1, 192))), 0.0),
            [FC]
        );
    }

    #[test]
    fn the_rate_limit_passes_its_rate_and_a_second_s_burst() {
        let mut limit = RateLimit::new(500.0);
        // A 10 kHz flood for two seconds: the burst, then the rate.
        let passed = (0..20_000)
            .filter(|i| limit.take(f64::from(*i) * 1e-4))
            .count();
        assert!((1450..=1510).contains(&passed), "{passed}");
        assert_eq!(limit.refused, 20_000 - passed as u64);
        // A quiet spell refills it, to one second's worth and no more.
        assert!((0..500).all(|i| limit.take(100.0 + f64::from(i) * 1e-6)));
        assert!(!limit.take(100.001));
    }

    #[test]
    fn a_ground_station_cannot_take_the_autopilot_s_route() {
        let mut r = introduced();
        // A forged (1, 1) heartbeat and command from the ground link: dropped, and the
        // controller's setpoints still reach the flight controller.
        assert!(routed(&mut r, GCS, &frame(1, 1, heartbeat()), 0.0).is_empty());
        assert!(routed(&mut r, GCS, &frame(1, 50, command((1, 1))), 0.0).is_empty());
        assert_eq!(r.spoofed, 2);
        assert_eq!(r.endpoint_of(1, 1), Some(FC));
        let setpoint = frame(1, 192, command((1, 1)));
        assert_eq!(routed(&mut r, CONTROLLER, &setpoint, 0.0), [FC]);
    }
}
