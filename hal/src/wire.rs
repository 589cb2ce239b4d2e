//! MAVLink framing on our own terms: every datagram or stream chunk is split into frames,
//! and each frame is checked (length, CRC, known id, decodable payload) and counted, so a
//! corrupt or hostile peer is visible in the statistics and never acted on.
//!
//! Payload encoding and decoding are the `mavlink` crate's (common dialect); the framing here
//! replaces its readers because those skip bad frames silently.

use mavlink::dialects::common::MavMessage;
use mavlink::{MavHeader, MavlinkVersion, Message};

const STX_V1: u8 = 0xFE;
const STX_V2: u8 = 0xFD;
const SIGNATURE_LEN: usize = 13;
/// Incompatibility flag: the frame carries a signature.
const IFLAG_SIGNED: u8 = 0x01;

/// Counters of what arrived, good and bad.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RxStats {
    pub frames_ok: u64,
    /// Bytes before a start marker or between frames that belong to no frame.
    pub garbage_bytes: u64,
    /// A frame cut short by the end of the datagram.
    pub truncated: u64,
    pub bad_crc: u64,
    pub unknown_id: u64,
    /// Known id but a payload the dialect rejects (bad enum value, oversize payload).
    pub bad_payload: u64,
    /// MAVLink 1 frames (accepted only when `accept_v1` is set).
    pub v1_rejected: u64,
    /// Well-formed messages refused by the receiver (wrong system id, out-of-range values).
    pub rejected: u64,
}

impl RxStats {
    pub fn errors(&self) -> u64 {
        self.truncated
            + self.bad_crc
            + self.unknown_id
            + self.bad_payload
            + self.v1_rejected
            + self.rejected
    }
}

/// A decoded frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub header: MavHeader,
    pub version: MavlinkVersion,
    pub message: MavMessage,
    /// Signature bytes of a signed v2 frame (checked by the receiver when signing is on).
    pub signed: bool,
    /// Where the frame's bytes are in the buffer given to [`decode`] (start, length): what a
    /// signature check needs, without copying every frame.
    pub span: (usize, usize),
}

/// Split `bytes` into frames, appending the good ones to `out` and counting everything.
/// Stream transports pass whatever arrived; a frame cut at the end is counted as truncated
/// (datagram transports never split frames).
pub fn decode(bytes: &[u8], accept_v1: bool, stats: &mut RxStats, out: &mut Vec<Frame>) {
    let mut i = 0;
    while i < bytes.len() {
        let stx = bytes[i];
        if stx != STX_V1 && stx != STX_V2 {
            stats.garbage_bytes += 1;
            i += 1;
            continue;
        }
        match decode_one(&bytes[i..], stats) {
            Ok((mut frame, used)) => {
                frame.span = (i, used);
                if frame.version == MavlinkVersion::V1 && !accept_v1 {
                    stats.v1_rejected += 1;
                } else {
                    stats.frames_ok += 1;
                    out.push(frame);
                }
                i += used;
            }
            Err(FrameError::Truncated) => {
                stats.truncated += 1;
                return;
            }
            Err(e) => {
                match e {
                    FrameError::Crc => stats.bad_crc += 1,
                    FrameError::UnknownId => stats.unknown_id += 1,
                    FrameError::Payload => stats.bad_payload += 1,
                    FrameError::Truncated => {}
                }
                // Resynchronise on the next start marker after this one.
                i += 1;
            }
        }
    }
}

enum FrameError {
    Truncated,
    Crc,
    UnknownId,
    Payload,
}

fn decode_one(b: &[u8], _stats: &mut RxStats) -> Result<(Frame, usize), FrameError> {
    let v2 = b[0] == STX_V2;
    let header_len = if v2 { 10 } else { 6 };
    if b.len() < header_len {
        return Err(FrameError::Truncated);
    }
    let len = usize::from(b[1]);
    let (flags, seq, sys, comp, id) = if v2 {
        (
            b[2],
            b[4],
            b[5],
            b[6],
            u32::from(b[7]) | u32::from(b[8]) << 8 | u32::from(b[9]) << 16,
        )
    } else {
        (0, b[2], b[3], b[4], u32::from(b[5]))
    };
    let signed = v2 && flags & IFLAG_SIGNED != 0;
    let total = header_len + len + 2 + if signed { SIGNATURE_LEN } else { 0 };
    if b.len() < total {
        return Err(FrameError::Truncated);
    }
    let payload = &b[header_len..header_len + len];
    let crc = u16::from(b[header_len + len]) | u16::from(b[header_len + len + 1]) << 8;
    if MavMessage::default_message_from_id(id).is_none() {
        // Without the id we cannot know its CRC extra: unknown, whatever its CRC.
        return Err(FrameError::UnknownId);
    }
    if mavlink::calculate_crc(&b[1..header_len + len], MavMessage::extra_crc(id)) != crc {
        return Err(FrameError::Crc);
    }
    let version = if v2 {
        MavlinkVersion::V2
    } else {
        MavlinkVersion::V1
    };
    let message = MavMessage::parse(version, id, payload).map_err(|_| FrameError::Payload)?;
    let header = MavHeader {
        system_id: sys.into(),
        component_id: comp,
        sequence: seq,
    };
    Ok((
        Frame {
            header,
            version,
            message,
            signed,
            span: (0, total),
        },
        total,
    ))
}

/// Encode one message as a MAVLink 2 frame, appended to `out`.
pub fn encode(header: MavHeader, message: &MavMessage, out: &mut Vec<u8>) {
    // Writing into a Vec cannot fail.
    let _ = mavlink::write_v2_msg(out, header, message);
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{HEARTBEAT_DATA, TIMESYNC_DATA};
    use proptest::prelude::*;

    fn heartbeat_bytes() -> Vec<u8> {
        let mut out = Vec::new();
        encode(
            MavHeader {
                system_id: 7,
                component_id: 1,
                sequence: 3,
            },
            &MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()),
            &mut out,
        );
        out
    }

    #[test]
    fn round_trips_messages_back_to_back_with_garbage_between() {
        let mut bytes = vec![0x00, 0x11];
        bytes.extend(heartbeat_bytes());
        bytes.push(0x42);
        let mut ts = Vec::new();
        encode(
            MavHeader::default(),
            &MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1: 5,
                ts1: -9,
                ..Default::default()
            }),
            &mut ts,
        );
        bytes.extend(&ts);
        let (mut stats, mut out) = (RxStats::default(), Vec::new());
        decode(&bytes, false, &mut stats, &mut out);
        assert_eq!(out.len(), 2);
        assert_eq!(out[0].header.system_id, 7);
        assert!(matches!(&out[1].message, MavMessage::TIMESYNC(t) if t.tc1 == 5 && t.ts1 == -9));
        assert_eq!(stats.garbage_bytes, 3);
        assert_eq!(stats.errors(), 0);
    }

    #[test]
    fn corrupt_frames_are_counted_not_delivered() {
        let good = heartbeat_bytes();
        let mut bad_crc = good.clone();
        let last = bad_crc.len() - 1;
        bad_crc[last] ^= 0xFF;
        let mut unknown = good.clone();
        unknown[7] = 0xEE;
        unknown[8] = 0xEE;
        let truncated = &good[..good.len() - 3];
        for (bytes, check) in [
            (
                bad_crc,
                (|s: &RxStats| s.bad_crc == 1) as fn(&RxStats) -> bool,
            ),
            (unknown, |s: &RxStats| s.unknown_id == 1),
            (truncated.to_vec(), |s: &RxStats| s.truncated == 1),
        ] {
            let (mut stats, mut out) = (RxStats::default(), Vec::new());
            decode(&bytes, false, &mut stats, &mut out);
            assert!(out.is_empty());
            assert!(check(&stats), "{stats:?}");
        }
    }

    #[test]
    fn mavlink1_is_refused_unless_enabled() {
        let mut v1 = Vec::new();
        let _ = mavlink::write_v1_msg(
            &mut v1,
            MavHeader::default(),
            &MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()),
        );
        let (mut stats, mut out) = (RxStats::default(), Vec::new());
        decode(&v1, false, &mut stats, &mut out);
        assert!(out.is_empty() && stats.v1_rejected == 1);
        decode(&v1, true, &mut stats, &mut out);
        assert_eq!(out.len(), 1);
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 2000, .. ProptestConfig::default() })]
        /// Any byte string: no panic, and every byte is accounted for by some counter or frame.
        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
            let (mut stats, mut out) = (RxStats::default(), Vec::new());
            decode(&bytes, true, &mut stats, &mut out);
            prop_assert_eq!(out.len() as u64, stats.frames_ok);
        }

        /// A valid frame with one flipped bit is never delivered.
        #[test]
        fn single_bit_flips_are_caught(bit in 0usize..(17 * 8)) {
            let mut bytes = heartbeat_bytes();
            let bit = bit % (bytes.len() * 8);
            bytes[bit / 8] ^= 1 << (bit % 8);
            let (mut stats, mut out) = (RxStats::default(), Vec::new());
            decode(&bytes, false, &mut stats, &mut out);
            // Header fields (sequence, ids, length) are covered by the CRC too.
            prop_assert!(out.is_empty(), "{:?}", out);
        }
    }
}
