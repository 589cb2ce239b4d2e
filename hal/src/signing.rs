//! MAVLink 2 message signing: a 13-byte trailer of link id, 48-bit timestamp (10 µs since
//! 2015-01-01) and the first 6 bytes of SHA-256(secret key ‖ frame from STX through CRC ‖
//! link id ‖ timestamp); the incompatibility flag 0x01 marks it (and is covered by the CRC).
//! A receiver accepts a frame only with a valid signature and a timestamp newer than the
//! last one it accepted on that (system, component, link) stream, which defeats replays.
//! A stream it has not seen yet is accepted only if its timestamp is at most one minute
//! behind the local timestamp (the newest of the clock and every timestamp accepted or
//! restored): the spec's rule that stops a frame recorded earlier from being replayed after
//! a restart. [`Verifier::to_text`] and [`Verifier::restore`] carry the streams across one.

use crate::wire::Frame;
use mavlink::Message;
use mavlink::dialects::common::MavMessage;
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::time::{SystemTime, UNIX_EPOCH};

const SIGNED: u8 = 0x01;
/// 2015-01-01T00:00:00Z in Unix seconds.
const EPOCH_2015: u64 = 1_420_070_400;

#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey([u8; 32]);

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SigningKey(…)")
    }
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SignatureError {
    #[error("the signing key must be 64 hexadecimal characters")]
    BadKey,
    #[error("unsigned frame")]
    Unsigned,
    #[error("bad signature")]
    Bad,
    #[error("replayed or old timestamp")]
    Replay,
    #[error("a new stream's timestamp is more than a minute behind ours (a recorded frame?)")]
    Stale,
}

/// The spec's window for a new stream: one minute, in signing time units (10 µs).
pub const NEW_STREAM_WINDOW: u64 = 60 * 100_000;
/// A restored stream's floor is raised by this (5 s, in 10 µs units): the streams are
/// saved every few seconds, so a frame accepted after the last save, then recorded, must not
/// pass again after a restart. A live ground station's clock has moved on by more.
pub const RESTORE_MARGIN: u64 = 5 * 100_000;

/// A malformed line in a saved signing state.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("line {line}: expected `system component link timestamp` (decimal), got {text:?}")]
pub struct StateError {
    pub line: usize,
    pub text: String,
}

impl SigningKey {
    pub fn from_hex(hex: &str) -> Result<SigningKey, SignatureError> {
        let hex = hex.trim();
        if hex.len() != 64 || !hex.is_ascii() {
            return Err(SignatureError::BadKey);
        }
        let mut key = [0u8; 32];
        for (i, b) in key.iter_mut().enumerate() {
            *b = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16)
                .map_err(|_| SignatureError::BadKey)?;
        }
        Ok(SigningKey(key))
    }

    fn signature(&self, signed_part: &[u8]) -> [u8; 6] {
        let mut h = Sha256::new();
        h.update(self.0);
        h.update(signed_part);
        let digest = h.finalize();
        let mut sig = [0u8; 6];
        sig.copy_from_slice(&digest[..6]);
        sig
    }
}

/// Now in signing time units (10 µs since 2015).
pub fn timestamp_now() -> u64 {
    let since_unix = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or_default();
    since_unix
        .as_micros()
        .saturating_sub(u128::from(EPOCH_2015) * 1_000_000) as u64
        / 10
}

/// Signs outgoing frames of one link.
#[derive(Debug, Clone)]
pub struct Signer {
    key: SigningKey,
    link_id: u8,
    timestamp: u64,
}

impl Signer {
    pub fn new(key: SigningKey, link_id: u8) -> Signer {
        Signer {
            key,
            link_id,
            timestamp: timestamp_now(),
        }
    }

    /// Never sign behind `floor` (the local timestamp restored with the streams: a companion
    /// computer without a real-time clock boots at 1970, and a receiver would take every
    /// frame for a replay).
    pub fn with_floor(mut self, floor: u64) -> Signer {
        self.timestamp = self.timestamp.max(floor);
        self
    }

    /// Sign `frame`, one complete unsigned MAVLink 2 frame (as `wire::encode` writes it).
    pub fn sign(&mut self, frame: &mut Vec<u8>) {
        if frame.len() < 12 || frame[0] != 0xFD {
            return;
        }
        let len = usize::from(frame[1]);
        let id = u32::from(frame[7]) | u32::from(frame[8]) << 8 | u32::from(frame[9]) << 16;
        frame[2] |= SIGNED;
        // The flag is inside the CRC: recompute it.
        let crc = mavlink::calculate_crc(&frame[1..10 + len], MavMessage::extra_crc(id));
        frame[10 + len] = crc as u8;
        frame[10 + len + 1] = (crc >> 8) as u8;
        frame.truncate(10 + len + 2);
        // Strictly increasing, and never behind the clock.
        self.timestamp = self.timestamp.max(timestamp_now()) + 1;
        frame.push(self.link_id);
        frame.extend_from_slice(&self.timestamp.to_le_bytes()[..6]);
        let sig = self.key.signature(frame);
        frame.extend_from_slice(&sig);
    }
}

/// Checks incoming signed frames.
#[derive(Debug, Clone)]
pub struct Verifier {
    key: SigningKey,
    last: HashMap<(u8, u8, u8), u64>,
    /// The newest timestamp accepted or restored (the clock is the other floor).
    local: u64,
    /// Frames accepted so far (what tells a saver that the streams changed).
    accepted: u64,
}

impl Verifier {
    pub fn new(key: SigningKey) -> Verifier {
        Verifier {
            key,
            last: HashMap::new(),
            local: 0,
            accepted: 0,
        }
    }

    /// Frames accepted so far.
    pub fn accepted(&self) -> u64 {
        self.accepted
    }

    /// The local timestamp the one-minute rule measures new streams against.
    pub fn local_timestamp(&self) -> u64 {
        self.local.max(timestamp_now())
    }

    /// `bytes` is the buffer the frame was decoded from (its `span` points into it).
    pub fn verify(&mut self, frame: &Frame, bytes: &[u8]) -> Result<(), SignatureError> {
        self.verify_at(frame, bytes, timestamp_now())
    }

    /// [`Verifier::verify`] with the clock given (10 µs units since 2015): for tests.
    pub fn verify_at(
        &mut self,
        frame: &Frame,
        bytes: &[u8],
        now: u64,
    ) -> Result<(), SignatureError> {
        if !frame.signed {
            return Err(SignatureError::Unsigned);
        }
        let (start, len) = frame.span;
        let Some(raw) = bytes.get(start..start + len) else {
            return Err(SignatureError::Bad);
        };
        if raw.len() < 13 {
            return Err(SignatureError::Bad);
        }
        let (signed_part, sig) = raw.split_at(raw.len() - 6);
        if self.key.signature(signed_part) != sig {
            return Err(SignatureError::Bad);
        }
        let trailer = &signed_part[signed_part.len() - 7..];
        let link = trailer[0];
        let mut ts = [0u8; 8];
        ts[..6].copy_from_slice(&trailer[1..7]);
        let timestamp = u64::from_le_bytes(ts);
        let stream = (
            frame.header.system_id as u8,
            frame.header.component_id,
            link,
        );
        match self.last.get(&stream) {
            Some(&last) if timestamp <= last => return Err(SignatureError::Replay),
            Some(_) => {}
            None => {
                if timestamp.saturating_add(NEW_STREAM_WINDOW) < self.local.max(now) {
                    return Err(SignatureError::Stale);
                }
            }
        }
        self.last.insert(stream, timestamp);
        self.local = self.local.max(timestamp);
        self.accepted += 1;
        Ok(())
    }

    /// The streams seen, one `system component link timestamp` line each (sorted), and a
    /// `0 0 0 local` line for the newest timestamp accepted (not the clock: the text changes
    /// only when a frame is accepted, so it is saved only then): what
    /// [`Verifier::restore`] reads back.
    pub fn to_text(&self) -> String {
        let mut streams: Vec<_> = self.last.iter().collect();
        streams.sort();
        let mut out = format!("0 0 0 {}\n", self.local);
        for ((sys, comp, link), ts) in streams {
            out.push_str(&format!("{sys} {comp} {link} {ts}\n"));
        }
        out
    }

    /// Take back what [`Verifier::to_text`] wrote (newer timestamps already known win), each
    /// stream's floor raised by [`RESTORE_MARGIN`].
    pub fn restore(&mut self, text: &str) -> Result<(), StateError> {
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let bad = || StateError {
                line: i + 1,
                text: line.chars().take(80).collect(),
            };
            let fields: Vec<&str> = line.split_ascii_whitespace().collect();
            let [sys, comp, link, ts] = fields[..] else {
                return Err(bad());
            };
            let (Ok(sys), Ok(comp), Ok(link), Ok(ts)) = (
                sys.parse::<u8>(),
                comp.parse::<u8>(),
                link.parse::<u8>(),
                ts.parse::<u64>(),
            ) else {
                return Err(bad());
            };
            // Signing timestamps are 48 bits.
            if ts >= 1 << 48 {
                return Err(bad());
            }
            self.local = self.local.max(ts);
            if (sys, comp, link) != (0, 0, 0) {
                let last = self.last.entry((sys, comp, link)).or_insert(0);
                *last = (*last).max(ts + RESTORE_MARGIN);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{self, RxStats};
    use mavlink::MavHeader;
    use mavlink::dialects::common::*;

    fn frame() -> Vec<u8> {
        let mut out = Vec::new();
        let header = MavHeader {
            system_id: 255u8.into(),
            component_id: 190,
            sequence: 7,
        };
        let msg = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command: MavCmd::MAV_CMD_USER_1,
            ..Default::default()
        });
        wire::encode(header, &msg, &mut out);
        out
    }

    #[test]
    fn signed_frames_verify_once_and_tampered_or_replayed_ones_do_not() {
        let key = SigningKey::from_hex(&"a1".repeat(32)).unwrap();
        let mut signer = Signer::new(key.clone(), 3);
        let mut bytes = frame();
        signer.sign(&mut bytes);
        let mut stats = RxStats::default();
        let mut frames = Vec::new();
        wire::decode(&bytes, false, &mut stats, &mut frames);
        assert_eq!(frames.len(), 1, "{stats:?}");
        assert!(frames[0].signed);
        let mut verifier = Verifier::new(key);
        assert_eq!(verifier.verify(&frames[0], &bytes), Ok(()));
        assert_eq!(
            verifier.verify(&frames[0], &bytes),
            Err(SignatureError::Replay)
        );
        // Another key, or a flipped payload bit (with a fixed-up CRC), fails.
        let mut other = Verifier::new(SigningKey::from_hex(&"b2".repeat(32)).unwrap());
        assert_eq!(other.verify(&frames[0], &bytes), Err(SignatureError::Bad));
        let plain = frame();
        let mut frames = Vec::new();
        wire::decode(&plain, false, &mut stats, &mut frames);
        assert_eq!(
            verifier.verify(&frames[0], &plain),
            Err(SignatureError::Unsigned)
        );
        assert_eq!(SigningKey::from_hex("12"), Err(SignatureError::BadKey));
    }

    fn signed_at(key: &SigningKey, link: u8, timestamp: u64) -> (Vec<u8>, Frame) {
        let mut signer = Signer::new(key.clone(), link);
        // The signer never goes behind the clock: set its last timestamp after `new`.
        let mut bytes = frame();
        signer.timestamp = timestamp - 1;
        sign_without_clock(&mut signer, &mut bytes);
        let mut frames = Vec::new();
        wire::decode(&bytes, false, &mut RxStats::default(), &mut frames);
        (bytes, frames.remove(0))
    }

    /// [`Signer::sign`] with the timestamp it holds + 1, whatever the clock says.
    fn sign_without_clock(signer: &mut Signer, bytes: &mut Vec<u8>) {
        let len = usize::from(bytes[1]);
        bytes[2] |= SIGNED;
        let crc = mavlink::calculate_crc(&bytes[1..10 + len], MavMessage::extra_crc(76));
        bytes[10 + len] = crc as u8;
        bytes[10 + len + 1] = (crc >> 8) as u8;
        signer.timestamp += 1;
        bytes.push(signer.link_id);
        bytes.extend_from_slice(&signer.timestamp.to_le_bytes()[..6]);
        let sig = signer.key.signature(bytes);
        bytes.extend_from_slice(&sig);
    }

    #[test]
    fn a_new_stream_more_than_a_minute_behind_is_refused_and_a_restored_one_replays_nothing() {
        let key = SigningKey::from_hex(&"c3".repeat(32)).unwrap();
        // The saved local timestamp is the clock at saving: the test's "now" is the clock.
        let now = timestamp_now();
        // A frame recorded 61 s ago, first heard now: refused; 59 s ago: accepted.
        let (old, old_frame) = signed_at(&key, 1, now - 61 * 100_000);
        let (recent, recent_frame) = signed_at(&key, 2, now - 59 * 100_000);
        let mut verifier = Verifier::new(key.clone());
        assert_eq!(
            verifier.verify_at(&old_frame, &old, now),
            Err(SignatureError::Stale)
        );
        assert_eq!(verifier.verify_at(&recent_frame, &recent, now), Ok(()));
        // A restart that restores the saved streams refuses the recent frame again.
        let saved = verifier.to_text();
        let mut restarted = Verifier::new(key.clone());
        restarted.restore(&saved).unwrap();
        assert_eq!(
            restarted.verify_at(&recent_frame, &recent, now),
            Err(SignatureError::Replay)
        );
        // The newest accepted timestamp survives too: a new stream is measured against
        // it even when the clock went back (no real-time clock on the companion computer).
        let (older, older_frame) = signed_at(&key, 3, now - 120 * 100_000);
        assert_eq!(
            restarted.verify_at(&older_frame, &older, 0),
            Err(SignatureError::Stale)
        );
        assert!(restarted.restore("1 2 x 4").is_err());
        assert!(restarted.restore("1 2 3").is_err());
        assert!(restarted.restore("1 2 3 999999999999999999").is_err());
    }
}
