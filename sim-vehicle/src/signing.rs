//! MAVLink 2 message signing as ArduPilot applies it with a key set.
//!
//! The signature (MAVLink guide, "Message signing") is the first 48 bits of
//! `sha256(secret_key + header + payload + CRC + link_id + timestamp)`; rust-mavlink computes
//! it (`MAVLinkV2MessageRaw::calculate_signature`, feature `mav2-message-signing`). The policy
//! around it is ArduPilot's (`libraries/GCS_MAVLink/GCS_Signing.cpp` and the C library's
//! `mavlink_signature_check`), written here because the crate's `SigningData` reads the clock
//! itself and answers only yes or no, while the simulator counts every rejection by reason:
//!
//! - no key: every frame is accepted and a signature is not checked; SETUP_SIGNING from anyone
//!   sets the key (ArduPilot does the same: the first peer to send one wins);
//! - a key: unsigned frames (MAVLink 1 included) are dropped except RADIO_STATUS and RADIO, which
//!   radios inject; a signature that does not match is dropped; for each stream
//!   (link id, sysid, compid) a timestamp not newer than the last accepted one is a replay; a new
//!   stream more than 60 s older than the vehicle's own timestamp is stale; at most 16 streams
//!   are kept (`MAVLINK_MAX_SIGNING_STREAMS`). ArduPilot's exception for channel 0 (USB) has no
//!   counterpart: every UDP port is a radio link here.
//! - outgoing frames are signed on link [`LINK_ID`] with a timestamp that never goes backwards
//!   and grows by one per frame.
//!
//! Time is an argument: callers pass Unix time in microseconds.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{calculate_crc, MAVLinkV2MessageRaw, Message};
use thiserror::Error;

/// Length of a secret key (bytes).
pub const KEY_LEN: usize = 32;
/// Link id the simulator puts in its signatures (not 0: ArduPilot's channel 0 is USB).
pub const LINK_ID: u8 = 1;
/// Signature block: link id (1), timestamp (6), signature (6).
pub const SIGNATURE_LEN: usize = 13;
/// The MAVLink signing epoch, 2015-01-01T00:00:00Z, in Unix seconds.
const EPOCH_2015_UNIX_S: u64 = 1_420_070_400;
/// A new stream may start at most this far behind the vehicle's timestamp (60 s in 10 us).
const NEW_STREAM_WINDOW: u64 = 60 * 100_000;
/// `MAVLINK_MAX_SIGNING_STREAMS`.
pub const MAX_STREAMS: usize = 16;
/// RADIO_STATUS and RADIO: the only unsigned messages ArduPilot takes with a key set.
const UNSIGNED_ACCEPTED: [u32; 2] = [109, 166];
/// MAVLink 2 start byte and the SIGNED incompatibility flag.
const STX_V2: u8 = 0xFD;
const IFLAG_SIGNED: u8 = 0x01;

/// A 32-byte secret key. Its `Debug` output never shows the bytes.
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey([u8; KEY_LEN]);

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SigningKey(<redacted>)")
    }
}

/// A key file that cannot be used. No variant carries key material.
#[derive(Debug, Error)]
pub enum KeyError {
    /// The file cannot be read.
    #[error("signing key {path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// Neither 32 raw bytes nor 64 hex digits.
    #[error(
        "signing key {path}: {len} bytes; want 32 raw bytes or 64 hex digits (whitespace around them is ignored)"
    )]
    Format {
        /// File.
        path: PathBuf,
        /// Length found (after trimming, for text).
        len: usize,
    },
}

impl SigningKey {
    /// A key from its bytes.
    pub fn new(bytes: [u8; KEY_LEN]) -> Self {
        Self(bytes)
    }

    /// The key's bytes.
    pub fn bytes(&self) -> &[u8; KEY_LEN] {
        &self.0
    }

    /// Read a key file: exactly 32 raw bytes, or 64 hex digits with optional surrounding
    /// whitespace (a trailing newline, say).
    ///
    /// # Errors
    /// [`KeyError`] naming the file; the message never includes the file's content.
    pub fn load(path: &Path) -> Result<Self, KeyError> {
        let raw = std::fs::read(path).map_err(|source| KeyError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&raw).ok_or_else(|| KeyError::Format {
            path: path.to_owned(),
            len: raw.trim_ascii().len(),
        })
    }

    /// A key from a file's content (see [`SigningKey::load`]); `None` if it is neither form.
    pub fn parse(raw: &[u8]) -> Option<Self> {
        if let Ok(bytes) = <[u8; KEY_LEN]>::try_from(raw) {
            // 32 raw bytes could also be 32 ASCII characters: that is still a raw key, as
            // 64 hex digits are the only text form.
            return Some(Self(bytes));
        }
        let text = raw.trim_ascii();
        if text.len() != 2 * KEY_LEN {
            return None;
        }
        let mut out = [0u8; KEY_LEN];
        for (o, pair) in out.iter_mut().zip(text.chunks_exact(2)) {
            let hi = hex_digit(pair[0])?;
            let lo = hex_digit(pair[1])?;
            *o = hi << 4 | lo;
        }
        Some(Self(out))
    }
}

fn hex_digit(c: u8) -> Option<u8> {
    match c {
        b'0'..=b'9' => Some(c - b'0'),
        b'a'..=b'f' => Some(c - b'a' + 10),
        b'A'..=b'F' => Some(c - b'A' + 10),
        _ => None,
    }
}

/// Why a frame was rejected with a key set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Rejected {
    /// Not signed (MAVLink 1, or MAVLink 2 without the SIGNED flag), and not RADIO_STATUS.
    Unsigned,
    /// Signed, but not with this key (or altered on the way).
    BadSignature,
    /// Timestamp not newer than the last accepted one of its (link, sysid, compid).
    Replay,
    /// A new stream whose timestamp is more than 60 s behind the vehicle's.
    Stale,
    /// A new stream when [`MAX_STREAMS`] are already tracked.
    TooManyStreams,
}

/// Counts of rejected frames, by reason.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Rejections {
    /// [`Rejected::Unsigned`].
    pub unsigned: u64,
    /// [`Rejected::BadSignature`].
    pub bad_signature: u64,
    /// [`Rejected::Replay`].
    pub replay: u64,
    /// [`Rejected::Stale`].
    pub stale: u64,
    /// [`Rejected::TooManyStreams`].
    pub too_many_streams: u64,
}

impl Rejections {
    /// Count one rejection; returns the new count for its reason.
    pub fn add(&mut self, r: Rejected) -> u64 {
        let n = match r {
            Rejected::Unsigned => &mut self.unsigned,
            Rejected::BadSignature => &mut self.bad_signature,
            Rejected::Replay => &mut self.replay,
            Rejected::Stale => &mut self.stale,
            Rejected::TooManyStreams => &mut self.too_many_streams,
        };
        *n += 1;
        *n
    }

    /// Sum over every reason.
    pub fn total(&self) -> u64 {
        self.unsigned + self.bad_signature + self.replay + self.stale + self.too_many_streams
    }
}

impl std::fmt::Display for Rejections {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "unsigned={},bad_signature={},replay={},stale={},too_many_streams={}",
            self.unsigned, self.bad_signature, self.replay, self.stale, self.too_many_streams
        )
    }
}

/// A signing timestamp (10 us units since 2015-01-01) for a Unix time in microseconds.
pub fn timestamp_from_unix_us(unix_us: u64) -> u64 {
    unix_us.saturating_sub(EPOCH_2015_UNIX_S * 1_000_000) / 10
}

/// One vehicle's signing state: its key (if any), its own timestamp and the streams it heard.
#[derive(Debug, Clone)]
pub struct Signing {
    key: Option<SigningKey>,
    /// Link id written into outgoing signatures.
    link_id: u8,
    /// The vehicle's timestamp: last one it signed with, raised to the clock and to every
    /// accepted incoming timestamp.
    timestamp: u64,
    streams: HashMap<(u8, u8, u8), u64>,
}

impl Signing {
    /// Signing with `key`, or off (accept everything, sign nothing) with `None`.
    pub fn new(key: Option<SigningKey>) -> Self {
        Self {
            key,
            link_id: LINK_ID,
            timestamp: 0,
            streams: HashMap::new(),
        }
    }

    /// Whether a key is set.
    pub fn enabled(&self) -> bool {
        self.key.is_some()
    }

    /// The vehicle's current signing timestamp (10 us since 2015).
    pub fn timestamp(&self) -> u64 {
        self.timestamp
    }

    /// SETUP_SIGNING: install `key` with `initial_timestamp`, or switch signing off when the key
    /// is all zeros and the timestamp 0 (ArduPilot's `load_signing_key`). Streams heard so far
    /// are kept, as ArduPilot keeps its shared `signing_streams`.
    pub fn setup(&mut self, key: [u8; KEY_LEN], initial_timestamp: u64) {
        if initial_timestamp == 0 && key.iter().all(|&b| b == 0) {
            self.key = None;
        } else {
            self.key = Some(SigningKey(key));
            self.timestamp = self.timestamp.max(initial_timestamp);
        }
    }

    /// Check one whole frame (`frame` from its start byte to its end, CRC already checked) from
    /// message `msgid`, at Unix time `unix_us`. With no key every frame passes.
    ///
    /// # Errors
    /// The [`Rejected`] reason; the stream state is then unchanged.
    pub fn check(&mut self, frame: &[u8], msgid: u32, unix_us: u64) -> Result<(), Rejected> {
        let Some(key) = &self.key else {
            return Ok(());
        };
        let signed = frame.len() > 10 && frame[0] == STX_V2 && frame[2] & IFLAG_SIGNED != 0;
        if !signed {
            return if UNSIGNED_ACCEPTED.contains(&msgid) {
                Ok(())
            } else {
                Err(Rejected::Unsigned)
            };
        }
        let mut raw = MAVLinkV2MessageRaw::new();
        let buf = raw.as_mut_slice();
        // A frame the codec split off is at most 280 bytes; anything longer cannot be signed.
        if frame.len() > buf.len() || frame.len() < 10 + 2 + SIGNATURE_LEN {
            return Err(Rejected::BadSignature);
        }
        buf[..frame.len()].copy_from_slice(frame);
        let mut expect = [0u8; 6];
        raw.calculate_signature(key.bytes(), &mut expect);
        if expect != raw.signature_value() {
            return Err(Rejected::BadSignature);
        }
        self.timestamp = self.timestamp.max(timestamp_from_unix_us(unix_us));
        let ts = raw.signature_timestamp();
        let stream = (
            raw.signature_link_id(),
            raw.system_id() as u8,
            raw.component_id(),
        );
        match self.streams.get(&stream) {
            Some(&last) if ts <= last => return Err(Rejected::Replay),
            Some(_) => {}
            None => {
                if self.streams.len() >= MAX_STREAMS {
                    return Err(Rejected::TooManyStreams);
                }
                if ts + NEW_STREAM_WINDOW < self.timestamp {
                    return Err(Rejected::Stale);
                }
            }
        }
        self.streams.insert(stream, ts);
        self.timestamp = self.timestamp.max(ts);
        Ok(())
    }

    /// Sign one unsigned MAVLink 2 frame (as `codec::encode` writes it) at Unix time `unix_us`:
    /// set the SIGNED flag, recompute the CRC, append link id, timestamp and signature. With no
    /// key, or for anything that is not an unsigned MAVLink 2 frame of a known message, the frame
    /// comes back unchanged.
    pub fn sign(&mut self, mut frame: Vec<u8>, unix_us: u64) -> Vec<u8> {
        let Some(key) = &self.key else {
            return frame;
        };
        if frame.len() < 12 || frame[0] != STX_V2 || frame[2] != 0 {
            return frame;
        }
        let crc_end = 10 + usize::from(frame[1]);
        if frame.len() != crc_end + 2 {
            return frame;
        }
        let msgid = u32::from_le_bytes([frame[7], frame[8], frame[9], 0]);
        if MavMessage::default_message_from_id(msgid).is_none() {
            return frame;
        }
        frame[2] = IFLAG_SIGNED;
        let crc = calculate_crc(&frame[1..crc_end], MavMessage::extra_crc(msgid));
        frame[crc_end..].copy_from_slice(&crc.to_le_bytes());
        self.timestamp = self.timestamp.max(timestamp_from_unix_us(unix_us));
        frame.push(self.link_id);
        frame.extend_from_slice(&self.timestamp.to_le_bytes()[..6]);
        frame.extend_from_slice(&[0u8; 6]);
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.as_mut_slice()[..frame.len()].copy_from_slice(&frame);
        let mut sig = [0u8; 6];
        raw.calculate_signature(key.bytes(), &mut sig);
        let n = frame.len();
        frame[n - 6..].copy_from_slice(&sig);
        self.timestamp += 1;
        frame
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::{decode_datagram, encode, Frame};
    use mavlink::dialects::ardupilotmega::{
        MavAutopilot, MavModeFlag, MavState, MavType, HEARTBEAT_DATA,
    };
    use mavlink::MavHeader;

    /// 2026-01-01T00:00:00Z in Unix microseconds.
    const NOW_US: u64 = 1_767_225_600_000_000;

    fn key(b: u8) -> SigningKey {
        SigningKey([b; KEY_LEN])
    }

    fn gcs_heartbeat() -> Vec<u8> {
        encode(
            MavHeader {
                system_id: 255,
                component_id: 190,
                sequence: 3,
            },
            &MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: MavType::MAV_TYPE_GCS,
                autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                base_mode: MavModeFlag::empty(),
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            }),
        )
    }

    /// The golden key in hex.
    const PYMAVLINK_KEY_HEX: &str =
        "000102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f";

    #[test]
    fn key_file_forms() {
        let hex = PYMAVLINK_KEY_HEX;
        let k = SigningKey::parse(format!("{hex}\n").as_bytes()).unwrap();
        assert_eq!(k.bytes()[31], 0x1f);
        assert_eq!(SigningKey::parse(hex.to_uppercase().as_bytes()), Some(k));
        assert_eq!(SigningKey::parse(&[7u8; 32]), Some(key(7)));
        assert_eq!(SigningKey::parse(&[7u8; 31]), None);
        assert_eq!(SigningKey::parse(&[b'g'; 64]), None);
        assert_eq!(SigningKey::parse(b""), None);
        assert_eq!(format!("{:?}", key(0xAB)), "SigningKey(<redacted>)");
    }

    #[test]
    fn without_a_key_everything_passes_and_nothing_is_signed() {
        let mut s = Signing::new(None);
        let f = gcs_heartbeat();
        assert_eq!(s.check(&f, 0, NOW_US), Ok(()));
        assert_eq!(s.sign(f.clone(), NOW_US), f);
    }

    #[test]
    fn signed_frames_round_trip_and_decode() {
        let mut tx = Signing::new(Some(key(1)));
        let mut rx = Signing::new(Some(key(1)));
        let f = tx.sign(gcs_heartbeat(), NOW_US);
        assert_eq!(f.len(), gcs_heartbeat().len() + SIGNATURE_LEN);
        assert_eq!(f[2], IFLAG_SIGNED);
        let d = decode_datagram(&f);
        assert!(d.dropped.is_empty(), "{:?}", d.dropped);
        assert!(matches!(d.frames[..], [Frame::Message(..)]));
        assert_eq!(rx.check(&f, 0, NOW_US), Ok(()));
        // Timestamp: the clock in 10 us units since 2015, then one more per frame.
        assert_eq!(
            u64::from_le_bytes([
                f[f.len() - 12],
                f[f.len() - 11],
                f[f.len() - 10],
                f[f.len() - 9],
                f[f.len() - 8],
                f[f.len() - 7],
                0,
                0
            ]),
            timestamp_from_unix_us(NOW_US)
        );
        let g = tx.sign(gcs_heartbeat(), NOW_US);
        assert_eq!(rx.check(&g, 0, NOW_US), Ok(()));
        assert_eq!(tx.timestamp(), timestamp_from_unix_us(NOW_US) + 2);
    }

    #[test]
    fn unsigned_is_rejected_except_radio_status() {
        let mut rx = Signing::new(Some(key(1)));
        assert_eq!(
            rx.check(&gcs_heartbeat(), 0, NOW_US),
            Err(Rejected::Unsigned)
        );
        // MAVLink 1 cannot carry a signature.
        let v1 = [0xFE, 0, 0, 255, 190, 0, 0, 0];
        assert_eq!(rx.check(&v1, 0, NOW_US), Err(Rejected::Unsigned));
        assert_eq!(rx.check(&gcs_heartbeat(), 109, NOW_US), Ok(()));
        assert_eq!(rx.check(&gcs_heartbeat(), 166, NOW_US), Ok(()));
    }

    #[test]
    fn another_key_or_a_flipped_bit_is_a_bad_signature() {
        let mut other = Signing::new(Some(key(2)));
        let mut rx = Signing::new(Some(key(1)));
        let f = other.sign(gcs_heartbeat(), NOW_US);
        assert_eq!(rx.check(&f, 0, NOW_US), Err(Rejected::BadSignature));
        let mut tx = Signing::new(Some(key(1)));
        let mut g = tx.sign(gcs_heartbeat(), NOW_US);
        let n = g.len();
        g[n - 9] ^= 1; // timestamp byte: covered by the signature
        assert_eq!(rx.check(&g, 0, NOW_US), Err(Rejected::BadSignature));
    }

    #[test]
    fn replay_and_old_timestamps_are_rejected_per_stream() {
        let mut tx = Signing::new(Some(key(1)));
        let mut rx = Signing::new(Some(key(1)));
        let a = tx.sign(gcs_heartbeat(), NOW_US);
        let b = tx.sign(gcs_heartbeat(), NOW_US);
        assert_eq!(rx.check(&b, 0, NOW_US), Ok(()));
        assert_eq!(rx.check(&b, 0, NOW_US), Err(Rejected::Replay));
        assert_eq!(rx.check(&a, 0, NOW_US), Err(Rejected::Replay));
        // Another component is another stream: its own first frame passes.
        let mut other_comp = gcs_heartbeat();
        other_comp[6] = 191;
        let c = tx.sign(other_comp, NOW_US);
        assert_eq!(rx.check(&c, 0, NOW_US), Ok(()));
    }

    #[test]
    fn a_new_stream_more_than_a_minute_old_is_stale() {
        let mut old = Signing::new(Some(key(1)));
        let mut rx = Signing::new(Some(key(1)));
        let f = old.sign(gcs_heartbeat(), NOW_US - 61_000_000);
        assert_eq!(rx.check(&f, 0, NOW_US), Err(Rejected::Stale));
        let mut recent = Signing::new(Some(key(1)));
        let g = recent.sign(gcs_heartbeat(), NOW_US - 59_000_000);
        assert_eq!(rx.check(&g, 0, NOW_US), Ok(()));
    }

    #[test]
    fn at_most_sixteen_streams() {
        let mut tx = Signing::new(Some(key(1)));
        let mut rx = Signing::new(Some(key(1)));
        for sysid in 1..=17u8 {
            let mut f = gcs_heartbeat();
            f[5] = sysid;
            let f = tx.sign(f, NOW_US);
            let want = if sysid <= 16 {
                Ok(())
            } else {
                Err(Rejected::TooManyStreams)
            };
            assert_eq!(rx.check(&f, 0, NOW_US), want, "sysid {sysid}");
        }
    }

    #[test]
    fn setup_with_zeros_switches_signing_off() {
        let mut s = Signing::new(None);
        s.setup([5; KEY_LEN], 1000);
        assert!(s.enabled());
        assert_eq!(s.timestamp(), 1000);
        s.setup([0; KEY_LEN], 0);
        assert!(!s.enabled());
    }

    /// Golden bytes: a HEARTBEAT (sysid 255, compid 190, seq 0, MAV_TYPE_GCS) that pymavlink
    /// 2.4.50 signed with key 00 01 .. 1f, link id 0, timestamp 1000. Computed outside this
    /// crate, so a mistake shared by our signer and our checker would still show here.
    #[test]
    fn golden_pymavlink_signed_frame() {
        let k = SigningKey::new(golden::KEY);
        let frame = golden::PYMAVLINK_HEARTBEAT;
        let mut rx = Signing::new(Some(k.clone()));
        assert_eq!(rx.check(frame, 0, golden::UNIX_US), Ok(()));
        assert_eq!(rx.check(frame, 0, golden::UNIX_US), Err(Rejected::Replay));
        // Our signer writes the same bytes from the same unsigned frame, link id and timestamp.
        let unsigned = encode(
            MavHeader {
                system_id: 255,
                component_id: 190,
                sequence: 0,
            },
            &MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: MavType::MAV_TYPE_GCS,
                autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                base_mode: MavModeFlag::empty(),
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            }),
        );
        let mut tx = Signing::new(Some(k));
        tx.link_id = 0;
        assert_eq!(tx.sign(unsigned, golden::UNIX_US), frame);
    }

    mod golden {
        /// Key 00 01 02 .. 1f.
        pub const KEY: [u8; 32] = [
            0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23,
            24, 25, 26, 27, 28, 29, 30, 31,
        ];
        /// Unix time of signing timestamp 1000 (2015-01-01 plus 10 ms).
        pub const UNIX_US: u64 = 1_420_070_400_000_000 + 10_000;
        /// `MAVLink(srcSystem=255, srcComponent=190)`, `signing.secret_key = bytes(range(32))`,
        /// `link_id = 0`, `timestamp = 1000`, `heartbeat_send(MAV_TYPE_GCS,
        /// MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE)`.
        pub const PYMAVLINK_HEARTBEAT: &[u8] = &[
            0xFD, 0x09, 0x01, 0x00, 0x00, 0xFF, 0xBE, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
            0x06, 0x08, 0x00, 0x04, 0x03, 0xDA, 0xB0, 0x00, 0xE8, 0x03, 0x00, 0x00, 0x00, 0x00,
            0xC1, 0xD2, 0x7B, 0x7B, 0xC7, 0x3D,
        ];
    }
}
