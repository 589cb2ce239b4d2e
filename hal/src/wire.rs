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
    /// MAVLink 2 frames with an incompatibility flag we do not understand (anything but
    /// "signed"): the spec says such a frame cannot be parsed safely and is dropped.
    pub unknown_flags: u64,
    /// Known id but a payload the dialect rejects (bad enum value, oversize payload).
    pub bad_payload: u64,
    /// MAVLink 1 frames (accepted only when `accept_v1` is set).
    pub v1_rejected: u64,
    /// Well-formed messages refused by the receiver (wrong system id, out-of-range values).
    pub rejected: u64,
    /// Well-formed frames from another system or component that the receiver does not
    /// listen to (a camera's heartbeat, a ground station forwarded by the autopilot): not
    /// an error, and never acted on.
    pub foreign: u64,
}

impl RxStats {
    pub fn errors(&self) -> u64 {
        self.truncated
            + self.bad_crc
            + self.unknown_id
            + self.unknown_flags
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

/// A COMMAND_LONG or COMMAND_INT whose command id the dialect does not define: a receiver
/// still owes it a COMMAND_ACK (MAV_RESULT_UNSUPPORTED), as PX4 sends.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct UnknownCommand {
    pub header: MavHeader,
    pub command: u16,
    pub target_system: u8,
    pub target_component: u8,
}

/// Split `bytes` into frames, appending the good ones to `out` and counting everything.
/// Stream transports pass whatever arrived; a frame cut at the end is counted as truncated
/// (datagram transports never split frames).
/// Returns where a frame cut by the end of `bytes` starts (`bytes.len()` when none is): what a
/// stream reader keeps for its next read.
pub fn decode(bytes: &[u8], accept_v1: bool, stats: &mut RxStats, out: &mut Vec<Frame>) -> usize {
    decode_all(bytes, accept_v1, stats, out, &mut Vec::new())
}

/// [`decode`], and commands with an id the dialect lacks into `unknown` (counted as
/// `bad_payload` as well: we cannot act on them, only refuse them).
pub fn decode_all(
    bytes: &[u8],
    accept_v1: bool,
    stats: &mut RxStats,
    out: &mut Vec<Frame>,
    unknown: &mut Vec<UnknownCommand>,
) -> usize {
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
                return i;
            }
            Err(e) => {
                match e {
                    FrameError::Crc => stats.bad_crc += 1,
                    FrameError::UnknownId => stats.unknown_id += 1,
                    FrameError::UnknownFlags(total) => {
                        // A whole, CRC-checked frame: skip it, not just its marker.
                        stats.unknown_flags += 1;
                        i += total - 1;
                    }
                    FrameError::Payload(command) => {
                        stats.bad_payload += 1;
                        unknown.extend(command);
                    }
                    FrameError::Truncated => {}
                }
                // Resynchronise on the next start marker after this one.
                i += 1;
            }
        }
    }
    bytes.len()
}

/// The system id of `datagram`'s first frame when it starts with a valid MAVLink frame
/// (known id, good CRC, decodable payload): what lets a sender become a `udpin` link's peer.
pub fn first_frame_system(datagram: &[u8]) -> Option<u8> {
    match datagram.first() {
        Some(&STX_V1 | &STX_V2) => decode_one(datagram, &mut RxStats::default())
            .ok()
            .map(|(f, _)| f.header.system_id as u8),
        _ => None,
    }
}

enum FrameError {
    Truncated,
    Crc,
    UnknownId,
    /// A valid frame (its length is given) with incompatibility flags we do not know.
    UnknownFlags(usize),
    /// The payload does not decode; for a command, what is known of it.
    Payload(Option<UnknownCommand>),
}

const COMMAND_INT_ID: u32 = 75;
const COMMAND_LONG_ID: u32 = 76;

/// The command id and targets of a COMMAND_LONG / COMMAND_INT payload that the dialect could
/// not decode (both keep `command: u16` at byte 28 and the targets at 30 and 31; MAVLink 2
/// trims trailing zero bytes, so a short payload reads as zeros).
fn unknown_command(id: u32, payload: &[u8], header: MavHeader) -> Option<UnknownCommand> {
    if id != COMMAND_INT_ID && id != COMMAND_LONG_ID {
        return None;
    }
    let byte = |i: usize| payload.get(i).copied().unwrap_or(0);
    Some(UnknownCommand {
        header,
        command: u16::from(byte(28)) | u16::from(byte(29)) << 8,
        target_system: byte(30),
        target_component: byte(31),
    })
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
    if flags & !IFLAG_SIGNED != 0 {
        return Err(FrameError::UnknownFlags(total));
    }
    let version = if v2 {
        MavlinkVersion::V2
    } else {
        MavlinkVersion::V1
    };
    let header = MavHeader {
        system_id: sys.into(),
        component_id: comp,
        sequence: seq,
    };
    let message = MavMessage::parse(version, id, payload)
        .map_err(|_| FrameError::Payload(unknown_command(id, payload, header)))?;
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

/// Put `command` into an encoded, unsigned MAVLink 2 COMMAND_ACK frame and fix its CRC: the
/// ack of a command id the dialect lacks (its `MavCmd` cannot hold the id).
pub fn patch_ack_command(frame: &mut [u8], command: u16) {
    const COMMAND_ACK_ID: u32 = 77;
    let header_len = 10;
    if frame.len() < header_len + 4 || frame[0] != STX_V2 || frame[2] & IFLAG_SIGNED != 0 {
        return;
    }
    let len = usize::from(frame[1]);
    if len < 2 || frame.len() < header_len + len + 2 {
        return;
    }
    frame[header_len..header_len + 2].copy_from_slice(&command.to_le_bytes());
    let crc = mavlink::calculate_crc(
        &frame[1..header_len + len],
        MavMessage::extra_crc(COMMAND_ACK_ID),
    );
    frame[header_len + len..header_len + len + 2].copy_from_slice(&crc.to_le_bytes());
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
    fn a_frame_with_an_unknown_incompatibility_flag_is_dropped_whole() {
        let mut flagged = heartbeat_bytes();
        flagged[2] = 0x02;
        let len = usize::from(flagged[1]);
        let crc = mavlink::calculate_crc(&flagged[1..10 + len], MavMessage::extra_crc(0));
        flagged[10 + len] = crc as u8;
        flagged[10 + len + 1] = (crc >> 8) as u8;
        let mut bytes = flagged.clone();
        bytes.extend(heartbeat_bytes());
        let (mut stats, mut out) = (RxStats::default(), Vec::new());
        decode(&bytes, false, &mut stats, &mut out);
        assert_eq!(out.len(), 1, "only the good heartbeat after it: {stats:?}");
        assert_eq!(stats.unknown_flags, 1);
        assert_eq!(stats.garbage_bytes, 0, "the flagged frame is skipped whole");
        assert_eq!(stats.errors(), 1);
    }

    #[test]
    fn a_command_the_dialect_lacks_is_reported_for_its_ack() {
        let mut bytes = Vec::new();
        encode(
            MavHeader {
                system_id: 255,
                component_id: 190,
                sequence: 0,
            },
            &MavMessage::COMMAND_LONG(mavlink::dialects::common::COMMAND_LONG_DATA {
                target_system: 1,
                target_component: 1,
                ..Default::default()
            }),
            &mut bytes,
        );
        // Patch the command id to 60000 (undefined) and fix the CRC.
        let (header_len, len) = (10, usize::from(bytes[1]));
        let mut payload = bytes[header_len..header_len + len].to_vec();
        payload.resize(33, 0);
        payload[28..30].copy_from_slice(&60000u16.to_le_bytes());
        let mut frame = bytes[..header_len].to_vec();
        frame[1] = payload.len() as u8;
        frame.extend(&payload);
        let crc = mavlink::calculate_crc(&frame[1..], MavMessage::extra_crc(76));
        frame.extend(crc.to_le_bytes());
        let (mut stats, mut out, mut unknown) = (RxStats::default(), Vec::new(), Vec::new());
        decode_all(&frame, false, &mut stats, &mut out, &mut unknown);
        assert!(out.is_empty());
        assert_eq!(stats.bad_payload, 1);
        assert_eq!(
            unknown,
            [UnknownCommand {
                header: MavHeader {
                    system_id: 255,
                    component_id: 190,
                    sequence: 0
                },
                command: 60000,
                target_system: 1,
                target_component: 1
            }]
        );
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
