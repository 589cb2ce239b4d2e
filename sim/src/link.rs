//! One MAVLink link of the simulated flight controller, as PX4 runs an instance of its
//! `mavlink` module: a mode that sets the default stream rates, per-link rates changed by
//! SET_MESSAGE_INTERVAL, and its own sequence numbers.
//!
//! Default rates are PX4 1.14's (`src/modules/mavlink/mavlink_main.cpp`, `configure_streams`)
//! for the two links PX4 SITL starts (`ROMFS/px4fmu_common/init.d-posix/px4-rc.mavlink`):
//! the offboard-API link in "onboard" mode (MAVSDK, our controller) and the ground-station
//! link in "normal" mode with LOCAL_POSITION_NED, GLOBAL_POSITION_INT, ATTITUDE and
//! ATTITUDE_QUATERNION raised to 50 Hz.

/// The message ids the simulator can stream.
pub mod id {
    pub const HEARTBEAT: u32 = 0;
    pub const SYS_STATUS: u32 = 1;
    pub const GPS_RAW_INT: u32 = 24;
    pub const ATTITUDE: u32 = 30;
    pub const ATTITUDE_QUATERNION: u32 = 31;
    pub const LOCAL_POSITION_NED: u32 = 32;
    pub const GLOBAL_POSITION_INT: u32 = 33;
    pub const HIGHRES_IMU: u32 = 105;
    pub const BATTERY_STATUS: u32 = 147;
    pub const AUTOPILOT_VERSION: u32 = 148;
    pub const HOME_POSITION: u32 = 242;
    pub const EXTENDED_SYS_STATE: u32 = 245;
    pub const PROTOCOL_VERSION: u32 = 300;
    pub const ODOMETRY: u32 = 331;
}

/// Which of PX4's link modes a link runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LinkMode {
    /// `-m onboard`: a companion computer's link.
    Onboard,
    /// The ground-station link of PX4 SITL (normal mode with its raised rates).
    GroundStation,
}

/// The streamable messages, with their default rates [Hz] per mode (0: not streamed, only
/// sent on request).
const STREAMS: [(u32, f64, f64); 12] = [
    // id, onboard, ground station
    (id::HEARTBEAT, 1.0, 1.0),
    (id::SYS_STATUS, 5.0, 1.0),
    (id::GPS_RAW_INT, 5.0, 1.0),
    (id::ATTITUDE, 100.0, 50.0),
    (id::ATTITUDE_QUATERNION, 50.0, 50.0),
    (id::LOCAL_POSITION_NED, 30.0, 50.0),
    (id::GLOBAL_POSITION_INT, 50.0, 50.0),
    (id::HIGHRES_IMU, 50.0, 0.0),
    (id::BATTERY_STATUS, 0.5, 0.5),
    (id::HOME_POSITION, 0.5, 0.5),
    (id::EXTENDED_SYS_STATE, 5.0, 1.0),
    (id::ODOMETRY, 30.0, 0.0),
];

/// Messages that can be requested once (REQUEST_MESSAGE) besides the streams.
pub const REQUESTABLE: [u32; 2] = [id::AUTOPILOT_VERSION, id::PROTOCOL_VERSION];

#[derive(Clone, Copy, Debug)]
struct Stream {
    id: u32,
    default_interval: f64,
    /// Seconds between messages; 0 for off.
    interval: f64,
    next: f64,
}

/// Why SET_MESSAGE_INTERVAL was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum IntervalError {
    /// Not a message this link streams (PX4 answers FAILED), or HEARTBEAT (fixed at 1 Hz).
    NotStreamable,
    /// NaN, or an interval below 100 µs.
    BadInterval,
}

#[derive(Clone, Debug)]
pub struct Link {
    pub mode: LinkMode,
    sequence: u8,
    streams: Vec<Stream>,
}

impl Link {
    pub fn new(mode: LinkMode) -> Link {
        let streams = STREAMS
            .iter()
            .map(|&(id, onboard, ground)| {
                let hz = match mode {
                    LinkMode::Onboard => onboard,
                    LinkMode::GroundStation => ground,
                };
                let interval = if hz > 0.0 { 1.0 / hz } else { 0.0 };
                Stream {
                    id,
                    default_interval: interval,
                    interval,
                    next: 0.0,
                }
            })
            .collect();
        Link {
            mode,
            sequence: 0,
            streams,
        }
    }

    /// The next sequence number of this link.
    pub fn next_sequence(&mut self) -> u8 {
        self.sequence = self.sequence.wrapping_add(1);
        self.sequence
    }

    pub fn is_streamable(message: u32) -> bool {
        STREAMS.iter().any(|s| s.0 == message)
    }

    /// SET_MESSAGE_INTERVAL's param2 in µs: −1 stops the stream, 0 restores its default,
    /// a positive value is the interval.
    pub fn set_interval(
        &mut self,
        message: u32,
        interval_us: f32,
        now: f64,
    ) -> Result<(), IntervalError> {
        if message == id::HEARTBEAT {
            return Err(IntervalError::NotStreamable);
        }
        let s = self
            .streams
            .iter_mut()
            .find(|s| s.id == message)
            .ok_or(IntervalError::NotStreamable)?;
        s.interval = match interval_us {
            v if v.is_nan() => return Err(IntervalError::BadInterval),
            v if v < 0.0 => 0.0,
            0.0 => s.default_interval,
            v if v < 100.0 => return Err(IntervalError::BadInterval),
            v => f64::from(v) * 1e-6,
        };
        s.next = now;
        Ok(())
    }

    /// The interval [µs] MESSAGE_INTERVAL reports: −1 for off, 0 for unknown.
    pub fn interval_us(&self, message: u32) -> i32 {
        match self.streams.iter().find(|s| s.id == message) {
            Some(s) if s.interval > 0.0 => (s.interval * 1e6).round() as i32,
            Some(_) => -1,
            None => 0,
        }
    }

    /// Whether a stream is on at all (lockstep sends the state after every step where it is).
    pub fn streams(&self, message: u32) -> bool {
        self.streams
            .iter()
            .any(|s| s.id == message && s.interval > 0.0)
    }

    /// The streams due at `now`, each rescheduled; appended to `due`.
    pub fn due(&mut self, now: f64, due: &mut Vec<u32>) {
        for s in &mut self.streams {
            if s.interval > 0.0 && now >= s.next {
                // Keep the cadence, but never run a backlog after a pause.
                s.next = (s.next + s.interval).max(now);
                due.push(s.id);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn count(link: &mut Link, message: u32, seconds: f64, dt: f64) -> usize {
        let mut due = Vec::new();
        let mut t = 0.0;
        let mut n = 0;
        while t < seconds - 1e-9 {
            due.clear();
            link.due(t, &mut due);
            n += due.iter().filter(|&&m| m == message).count();
            t += dt;
        }
        n
    }

    #[test]
    fn onboard_link_streams_px4_rates_and_takes_new_intervals() {
        let mut link = Link::new(LinkMode::Onboard);
        assert_eq!(count(&mut link, id::ODOMETRY, 1.0, 0.001), 30);
        let mut link = Link::new(LinkMode::Onboard);
        link.set_interval(id::ODOMETRY, 4000.0, 0.0).unwrap();
        assert_eq!(link.interval_us(id::ODOMETRY), 4000);
        assert_eq!(count(&mut link, id::ODOMETRY, 1.0, 0.001), 250);
        link.set_interval(id::ODOMETRY, -1.0, 0.0).unwrap();
        assert!(!link.streams(id::ODOMETRY));
        assert_eq!(link.interval_us(id::ODOMETRY), -1);
        link.set_interval(id::ODOMETRY, 0.0, 0.0).unwrap();
        assert_eq!(link.interval_us(id::ODOMETRY), 33333);
    }

    #[test]
    fn heartbeat_unknown_ids_and_nan_intervals_are_refused() {
        let mut link = Link::new(LinkMode::GroundStation);
        assert_eq!(
            link.set_interval(id::HEARTBEAT, 1000.0, 0.0),
            Err(IntervalError::NotStreamable)
        );
        assert_eq!(
            link.set_interval(9999, 1000.0, 0.0),
            Err(IntervalError::NotStreamable)
        );
        assert_eq!(
            link.set_interval(id::ATTITUDE, f32::NAN, 0.0),
            Err(IntervalError::BadInterval)
        );
        assert!(
            !link.streams(id::ODOMETRY),
            "no ODOMETRY to a ground station"
        );
    }
}
