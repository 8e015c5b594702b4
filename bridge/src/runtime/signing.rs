//! MAVLink 2 message signing on every link of the bridge, as ArduPilot applies it with a key set.
//!
//! The signature (MAVLink guide, "Message signing") is the first 48 bits of
//! `sha256(secret_key + frame header + payload + CRC + link_id + timestamp)`; rust-mavlink
//! computes it (`MAVLinkV2MessageRaw::calculate_signature`, feature `mav2-message-signing`). The
//! crate's `SigningData` is not used: it reads the system clock inside (time is an argument
//! here), it answers only yes or no (the bridge counts every rejection by reason), and it checks
//! the timestamp before the signature (a forged frame with an old timestamp would count as a
//! replay). What is written here by hand is that policy, after ArduPilot
//! (`libraries/GCS_MAVLink/GCS_Signing.cpp`) and the C library's `mavlink_signature_check`:
//!
//! - no key: every frame is accepted and nothing is signed;
//! - a key: on every link, boat or ground station (ArduPilot signs all its links once a key is
//!   set), an unsigned frame (MAVLink 1 included) is dropped unless it is RADIO_STATUS or RADIO,
//!   which radios inject; a signature that does not match the key is dropped; for each stream
//!   (signature link id, sysid, compid) a timestamp not newer than the last accepted one is a
//!   replay; a new stream more than 60 s behind the bridge's own timestamp is stale. The stream
//!   table is one for the whole bridge, as ArduPilot's `signing_streams` is shared by its
//!   channels: a frame recorded on one link and replayed on another is a replay too.
//! - the bridge's own frames are signed with the link's index (mod 256) as link id and a
//!   timestamp (10 us units since 2015-01-01) that grows by at least one per frame.
//!
//! Frames forwarded between links keep the signature of the peer that made them (every peer
//! shares the key), as mavlink-router does; only accepted frames are forwarded.
//!
//! [`handle_datagram`] is the whole receive path of one datagram: bytes, the state, the time in,
//! accepted frames and rejections out. No sockets, no clock.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use mavlink::{calculate_crc, MAVLinkV2MessageRaw, MavHeader, Message};

use super::route::LinkId;
use super::wire::{parse_datagram, Frame, Msg};

/// Length of a secret key (bytes).
pub const KEY_LEN: usize = 32;
/// Signature block: link id (1), timestamp (6), signature (6).
pub const SIGNATURE_LEN: usize = 13;
/// The MAVLink signing epoch, 2015-01-01T00:00:00Z, in Unix microseconds.
const EPOCH_2015_UNIX_US: u64 = 1_420_070_400_000_000;
/// A new stream may start at most this far behind the bridge's timestamp (60 s in 10 us).
const NEW_STREAM_WINDOW: u64 = 60 * 100_000;
/// Streams tracked at most. Only a correctly signed frame opens a stream, so only key holders
/// can fill the table; the bound is far above ArduPilot's 16 because one bridge hears many
/// boats (a thousand boats and their components fit).
pub const MAX_STREAMS: usize = 8192;
/// Distinct (link, sysid, compid, reason) whose first rejection is logged; later ones are only
/// counted, so a flood of random system ids cannot flood the log.
const MAX_LOGGED: usize = 1024;
/// RADIO_STATUS and RADIO: the only unsigned messages ArduPilot takes with a key set.
pub const UNSIGNED_ACCEPTED: [u32; 2] = [109, 166];
/// MAVLink 2 start byte and the SIGNED incompatibility flag.
const STX_V2: u8 = 0xFD;
const IFLAG_SIGNED: u8 = 0x01;
/// MAVLink 2 header before the payload, start byte included (8-bit system id).
const HEADER_V2: usize = 10;

/// A 32-byte secret key. Its `Debug` output never shows the bytes.
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey([u8; KEY_LEN]);

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SigningKey(<redacted>)")
    }
}

/// A key file that cannot be used. No variant carries key material.
#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    /// The file cannot be read.
    #[error("signing key {path}: cannot be read: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// Neither 32 raw bytes nor 64 hex digits.
    #[error("signing key {path}: {len} bytes; want 32 raw bytes or 64 hex digits (whitespace around the digits is ignored)")]
    Format {
        /// File.
        path: PathBuf,
        /// The file's length.
        len: usize,
    },
}

impl SigningKey {
    /// A key from its bytes.
    #[must_use]
    pub fn new(bytes: [u8; KEY_LEN]) -> Self {
        Self(bytes)
    }

    /// The key's bytes.
    #[must_use]
    pub fn bytes(&self) -> &[u8; KEY_LEN] {
        &self.0
    }

    /// A key from a file's content: exactly 32 raw bytes, or 64 hex digits with optional
    /// whitespace around them (a trailing newline, say). `None` if it is neither.
    #[must_use]
    pub fn parse(raw: &[u8]) -> Option<Self> {
        if let Ok(bytes) = <[u8; KEY_LEN]>::try_from(raw) {
            // 32 bytes that happen to be ASCII are still a raw key: hex is the only text form.
            return Some(Self(bytes));
        }
        let text = raw.trim_ascii();
        if text.len() != 2 * KEY_LEN {
            return None;
        }
        let mut out = [0u8; KEY_LEN];
        for (o, pair) in out.iter_mut().zip(text.chunks_exact(2)) {
            *o = hex_digit(pair[0])? << 4 | hex_digit(pair[1])?;
        }
        Some(Self(out))
    }

    /// Read a key file (see [`SigningKey::parse`]).
    ///
    /// # Errors
    /// [`KeyError`] naming the file and the rule; never the file's content.
    pub fn load(path: &Path) -> Result<Self, KeyError> {
        let raw = std::fs::read(path).map_err(|source| KeyError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&raw).ok_or_else(|| KeyError::Format {
            path: path.to_owned(),
            len: raw.len(),
        })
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

/// A signing timestamp (10 us units since 2015-01-01) for a Unix time in microseconds.
#[must_use]
pub fn timestamp_from_unix_us(unix_us: u64) -> u64 {
    unix_us.saturating_sub(EPOCH_2015_UNIX_US) / 10
}

/// Why a received frame was dropped with a key set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Rejected {
    /// Not signed (MAVLink 1, or MAVLink 2 without the SIGNED flag), and not RADIO_STATUS.
    Unsigned,
    /// Signed, but not with this key (or altered on the way).
    BadSignature,
    /// Timestamp not newer than the last accepted one of its (link id, sysid, compid).
    Replay,
    /// A new stream whose timestamp is more than 60 s behind the bridge's.
    Stale,
    /// A new stream when [`MAX_STREAMS`] are already tracked.
    TooManyStreams,
}

impl Rejected {
    /// Short name for logs and counters.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Unsigned => "unsigned",
            Self::BadSignature => "bad signature",
            Self::Replay => "replay",
            Self::Stale => "stale",
            Self::TooManyStreams => "too many streams",
        }
    }
}

/// Counts of dropped frames, by reason.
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
    /// Count one rejection.
    pub fn add(&mut self, r: Rejected) {
        let n = match r {
            Rejected::Unsigned => &mut self.unsigned,
            Rejected::BadSignature => &mut self.bad_signature,
            Rejected::Replay => &mut self.replay,
            Rejected::Stale => &mut self.stale,
            Rejected::TooManyStreams => &mut self.too_many_streams,
        };
        *n += 1;
    }

    /// Sum over every reason.
    #[must_use]
    pub fn total(&self) -> u64 {
        self.unsigned + self.bad_signature + self.replay + self.stale + self.too_many_streams
    }
}

impl std::fmt::Display for Rejections {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "unsigned={} bad_signature={} replay={} stale={} too_many_streams={}",
            self.unsigned, self.bad_signature, self.replay, self.stale, self.too_many_streams
        )
    }
}

/// One dropped frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rejection {
    /// The bridge link it came in on.
    pub link: LinkId,
    /// Sender system id.
    pub sysid: u8,
    /// Sender component id.
    pub compid: u8,
    /// Message id.
    pub msgid: u32,
    /// Why.
    pub reason: Rejected,
    /// The first rejection for this reason of this (link, sysid, compid): log it.
    pub first: bool,
}

/// What came of one datagram (or one read of a stream).
#[derive(Debug, Default)]
pub struct Checked {
    /// Frames that passed, in order.
    pub frames: Vec<Frame>,
    /// Frames dropped, in order.
    pub rejected: Vec<Rejection>,
}

/// The receive side with a key: the streams heard, the bridge's timestamp, the counters.
#[derive(Debug)]
pub struct SigningState {
    key: SigningKey,
    /// Raised to the clock and to every accepted timestamp (10 us since 2015).
    timestamp: u64,
    streams: HashMap<(u8, u8, u8), u64>,
    counts: Rejections,
    logged: HashSet<(LinkId, u8, u8, Rejected)>,
}

impl SigningState {
    /// Require frames signed with `key`.
    #[must_use]
    pub fn new(key: SigningKey) -> Self {
        Self {
            key,
            timestamp: 0,
            streams: HashMap::new(),
            counts: Rejections::default(),
            logged: HashSet::new(),
        }
    }

    /// Frames dropped so far, by reason.
    #[must_use]
    pub fn rejections(&self) -> Rejections {
        self.counts
    }

    /// Streams tracked.
    #[must_use]
    pub fn streams(&self) -> usize {
        self.streams.len()
    }

    /// Check one frame at Unix time `unix_us`; the stream table changes only on acceptance.
    ///
    /// # Errors
    /// The reason it is dropped.
    pub fn check(&mut self, f: &Frame, unix_us: u64) -> Result<(), Rejected> {
        let b = &f.bytes;
        let signed = b.len() > HEADER_V2 && b[0] == STX_V2 && b[2] & IFLAG_SIGNED != 0;
        if !signed {
            return if UNSIGNED_ACCEPTED.contains(&f.msgid) {
                Ok(())
            } else {
                Err(Rejected::Unsigned)
            };
        }
        let mut raw = MAVLinkV2MessageRaw::new();
        let buf = raw.as_mut_slice();
        // The parser never yields more than 280 bytes; guard anyway rather than panic.
        if b.len() > buf.len() || b.len() < HEADER_V2 + 2 + SIGNATURE_LEN {
            return Err(Rejected::BadSignature);
        }
        buf[..b.len()].copy_from_slice(b);
        let mut expect = [0u8; 6];
        raw.calculate_signature(self.key.bytes(), &mut expect);
        // Signature first: a frame not made with the key is a forgery whatever its timestamp.
        // Compared without an early exit, so timing does not tell how many bytes matched.
        let diff = expect
            .iter()
            .zip(raw.signature_value())
            .fold(0u8, |acc, (x, y)| acc | (x ^ y));
        if diff != 0 {
            return Err(Rejected::BadSignature);
        }
        self.timestamp = self.timestamp.max(timestamp_from_unix_us(unix_us));
        let ts = raw.signature_timestamp();
        let stream = (raw.signature_link_id(), f.sysid, f.compid);
        match self.streams.get(&stream) {
            Some(&last) if ts <= last => return Err(Rejected::Replay),
            Some(_) => {}
            None => {
                if ts.saturating_add(NEW_STREAM_WINDOW) < self.timestamp {
                    return Err(Rejected::Stale);
                }
                if self.streams.len() >= MAX_STREAMS {
                    return Err(Rejected::TooManyStreams);
                }
            }
        }
        self.streams.insert(stream, ts);
        self.timestamp = self.timestamp.max(ts);
        Ok(())
    }

    /// Check the frames of one read from `link` at Unix time `unix_us`: keep those that pass,
    /// count the others by reason.
    pub fn filter(&mut self, link: LinkId, frames: Vec<Frame>, unix_us: u64) -> Checked {
        let mut out = Checked::default();
        for f in frames {
            match self.check(&f, unix_us) {
                Ok(()) => out.frames.push(f),
                Err(reason) => {
                    self.counts.add(reason);
                    let key = (link, f.sysid, f.compid, reason);
                    let first = !self.logged.contains(&key) && self.logged.len() < MAX_LOGGED;
                    if first {
                        self.logged.insert(key);
                    }
                    out.rejected.push(Rejection {
                        link,
                        sysid: f.sysid,
                        compid: f.compid,
                        msgid: f.msgid,
                        reason,
                        first,
                    });
                }
            }
        }
        out
    }
}

/// The receive path of one datagram from `link` at Unix time `unix_us`: split it into frames
/// ([`parse_datagram`]: garbage and bad CRCs are skipped), then, with a signing state, drop and
/// count what is not correctly signed. Never panics.
pub fn handle_datagram(
    signing: Option<&mut SigningState>,
    link: LinkId,
    buf: &[u8],
    unix_us: u64,
) -> Checked {
    let frames = parse_datagram(buf);
    match signing {
        Some(s) => s.filter(link, frames, unix_us),
        None => Checked {
            frames,
            rejected: Vec::new(),
        },
    }
}

/// The send side: signs the bridge's own frames.
#[derive(Debug, Clone)]
pub struct Signer {
    key: SigningKey,
    /// Next timestamp to use at least (10 us since 2015).
    next: u64,
}

impl Signer {
    /// Sign with `key`.
    #[must_use]
    pub fn new(key: SigningKey) -> Self {
        Self { key, next: 0 }
    }

    /// Serialise `msg` as a signed MAVLink 2 frame from (`sysid`, `compid`) with sequence `seq`,
    /// link id `link_id`, at Unix time `unix_us`. The timestamp is the clock's, or one more
    /// than the last one used if the clock has not moved on (it never repeats).
    pub fn encode(
        &mut self,
        sysid: u8,
        compid: u8,
        seq: u8,
        link_id: u8,
        msg: &Msg,
        unix_us: u64,
    ) -> Vec<u8> {
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.serialize_message_for_signing(
            MavHeader {
                system_id: u32::from(sysid),
                component_id: compid,
                sequence: seq,
            },
            msg,
        );
        self.finish(&mut raw, link_id, unix_us);
        raw.raw_bytes().to_vec()
    }

    /// Sign one unsigned MAVLink 2 frame of a known message (8-bit system id): set the SIGNED
    /// flag, recompute the CRC, append link id, timestamp and signature. `None` for anything
    /// else. Tests and fuzzing use it to make signed traffic out of arbitrary frames.
    pub fn sign_frame(&mut self, frame: &[u8], link_id: u8, unix_us: u64) -> Option<Vec<u8>> {
        let [STX_V2, len, 0, ..] = frame else {
            return None;
        };
        let crc_end = HEADER_V2 + usize::from(*len);
        if frame.len() != crc_end + 2 {
            return None;
        }
        let msgid = u32::from_le_bytes([frame[7], frame[8], frame[9], 0]);
        Msg::default_message_from_id(msgid)?;
        let mut raw = MAVLinkV2MessageRaw::new();
        let buf = raw.as_mut_slice();
        buf[..frame.len()].copy_from_slice(frame);
        buf[2] = IFLAG_SIGNED;
        let crc = calculate_crc(&buf[1..crc_end], Msg::extra_crc(msgid));
        buf[crc_end..crc_end + 2].copy_from_slice(&crc.to_le_bytes());
        self.finish(&mut raw, link_id, unix_us);
        Some(raw.raw_bytes().to_vec())
    }

    /// Write link id, timestamp and signature into a frame whose SIGNED flag is set.
    fn finish(&mut self, raw: &mut MAVLinkV2MessageRaw, link_id: u8, unix_us: u64) {
        let ts = self.next.max(timestamp_from_unix_us(unix_us));
        self.next = ts + 1;
        *raw.signature_link_id_mut() = link_id;
        raw.signature_timestamp_bytes_mut()
            .copy_from_slice(&ts.to_le_bytes()[..6]);
        let mut sig = [0u8; 6];
        raw.calculate_signature(self.key.bytes(), &mut sig);
        raw.signature_value_mut().copy_from_slice(&sig);
    }
}

/// Unix time now, in microseconds (the runtime's clock for [`SigningState`] and [`Signer`]).
#[must_use]
pub fn unix_now_us() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_micros()).unwrap_or(u64::MAX))
}

/// Put the signing check between link `link`'s task and the router: returns the sender the
/// link task writes to and the filter task. The state is shared by every link (one stream
/// table); the first rejection per reason and stream is logged at warn, the rest counted.
pub(super) fn spawn_filter(
    link: LinkId,
    state: std::sync::Arc<std::sync::Mutex<SigningState>>,
    to_router: tokio::sync::mpsc::Sender<super::bridge::Received>,
) -> (
    tokio::sync::mpsc::Sender<super::bridge::Received>,
    tokio::task::JoinHandle<()>,
) {
    let (tx, mut rx) = tokio::sync::mpsc::channel::<super::bridge::Received>(4096);
    let task = tokio::spawn(async move {
        loop {
            let mut r = tokio::select! {
                r = rx.recv() => match r { Some(r) => r, None => break },
                () = to_router.closed() => break,
            };
            let checked = {
                // A panic elsewhere while holding the lock leaves counters only: keep going.
                let mut s = state
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner);
                s.filter(link, std::mem::take(&mut r.frames), unix_now_us())
            };
            for j in checked.rejected.iter().filter(|j| j.first) {
                tracing::warn!(
                    link = j.link,
                    sysid = j.sysid,
                    compid = j.compid,
                    msgid = j.msgid,
                    "signing: dropped a frame ({}); further ones from this sender are only counted",
                    j.reason.name()
                );
            }
            if checked.frames.is_empty() {
                continue;
            }
            r.frames = checked.frames;
            if to_router.send(r).await.is_err() {
                break;
            }
        }
    });
    (tx, task)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::wire::encode;
    use mavlink::dialects::ardupilotmega::{
        MavAutopilot, MavCmd, MavModeFlag, MavState, MavType, COMMAND_LONG_DATA, HEARTBEAT_DATA,
        RADIO_STATUS_DATA,
    };
    use proptest::prelude::*;

    /// 2026-01-01T00:00:00Z in Unix microseconds.
    const NOW_US: u64 = 1_767_225_600_000_000;

    fn key(b: u8) -> SigningKey {
        SigningKey::new([b; KEY_LEN])
    }

    fn heartbeat() -> Msg {
        Msg::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_GCS,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    fn arm() -> Msg {
        Msg::COMMAND_LONG(COMMAND_LONG_DATA {
            target_system: 200,
            target_component: 191,
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            confirmation: 0,
            param1: 1.0,
            param2: 0.0,
            param3: 0.0,
            param4: 0.0,
            param5: 0.0,
            param6: 0.0,
            param7: 0.0,
        })
    }

    fn ts_of(frame: &[u8]) -> u64 {
        let n = frame.len();
        let mut b = [0u8; 8];
        b[..6].copy_from_slice(&frame[n - 12..n - 6]);
        u64::from_le_bytes(b)
    }

    const HEX: &str = "000102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f";

    #[test]
    fn key_file_forms_and_redacted_debug() {
        let k = SigningKey::parse(format!("{HEX}\n").as_bytes()).expect("hex with newline");
        assert_eq!(k.bytes()[31], 0x1f);
        assert_eq!(
            SigningKey::parse(HEX.to_uppercase().as_bytes()),
            Some(k.clone())
        );
        assert_eq!(SigningKey::parse(&[7u8; 32]), Some(key(7)));
        assert_eq!(SigningKey::parse(&[7u8; 31]), None);
        assert_eq!(SigningKey::parse(&[7u8; 33]), None);
        assert_eq!(SigningKey::parse(&[b'g'; 64]), None);
        assert_eq!(SigningKey::parse(b""), None);
        assert_eq!(format!("{k:?}"), "SigningKey(<redacted>)");
        let st = format!("{:?}", SigningState::new(key(0xab)));
        assert!(!st.contains("171") && !st.contains("ab, "), "{st}");
    }

    #[test]
    fn key_errors_name_the_file_and_rule_not_the_content() {
        let dir = std::env::temp_dir().join(format!("flotilla-key-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let short = dir.join("short.key");
        std::fs::write(&short, "secretsecret").expect("write");
        let e = SigningKey::load(&short).expect_err("12 bytes").to_string();
        assert!(e.contains("short.key") && e.contains("32 raw bytes or 64 hex digits"));
        assert!(!e.contains("secret"), "{e}");
        let e = SigningKey::load(&dir.join("none.key"))
            .expect_err("missing")
            .to_string();
        assert!(
            e.contains("none.key") && e.contains("cannot be read"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn signed_frames_pass_and_the_timestamp_is_the_clock_then_strictly_increasing() {
        let mut tx = Signer::new(key(1));
        let mut rx = SigningState::new(key(1));
        let a = tx.encode(200, 191, 0, 3, &heartbeat(), NOW_US);
        let b = tx.encode(200, 191, 1, 3, &heartbeat(), NOW_US);
        assert_eq!(
            a.len(),
            encode(200, 191, 0, &heartbeat()).len() + SIGNATURE_LEN
        );
        assert_eq!(a[a.len() - SIGNATURE_LEN], 3, "link id");
        assert_eq!(ts_of(&a), timestamp_from_unix_us(NOW_US));
        assert_eq!(ts_of(&b), ts_of(&a) + 1);
        let mut buf = a.clone();
        buf.extend(&b);
        let c = handle_datagram(Some(&mut rx), 0, &buf, NOW_US);
        assert_eq!(c.frames.len(), 2);
        assert!(c.rejected.is_empty());
        assert!(matches!(c.frames[0].msg, Some(Msg::HEARTBEAT(_))));
        // The clock going back does not take the timestamp back.
        let d = tx.encode(200, 191, 2, 3, &heartbeat(), NOW_US - 1_000_000);
        assert_eq!(ts_of(&d), ts_of(&b) + 1);
    }

    #[test]
    fn unsigned_wrong_key_and_replay_are_dropped_and_counted() {
        let mut good = Signer::new(key(1));
        let mut other = Signer::new(key(2));
        let mut rx = SigningState::new(key(1));
        let unsigned = encode(255, 190, 0, &arm());
        let forged = other.encode(255, 190, 1, 0, &arm(), NOW_US);
        let signed = good.encode(255, 190, 2, 0, &arm(), NOW_US);
        for (bytes, want) in [
            (&unsigned, Some(Rejected::Unsigned)),
            (&forged, Some(Rejected::BadSignature)),
            (&signed, None),
            (&signed, Some(Rejected::Replay)),
        ] {
            let c = handle_datagram(Some(&mut rx), 4, bytes, NOW_US + 10);
            assert_eq!(c.rejected.first().map(|r| r.reason), want);
            assert_eq!(c.frames.len(), usize::from(want.is_none()));
        }
        // The same recorded frame on another link is still a replay (one table).
        let c = handle_datagram(Some(&mut rx), 5, &signed, NOW_US + 20);
        assert_eq!(c.rejected[0].reason, Rejected::Replay);
        assert_eq!(
            rx.rejections(),
            Rejections {
                unsigned: 1,
                bad_signature: 1,
                replay: 2,
                stale: 0,
                too_many_streams: 0
            }
        );
        // A forged frame with an old timestamp counts as a forgery, not as a replay.
        let mut old = Signer::new(key(2));
        let c = handle_datagram(
            Some(&mut rx),
            4,
            &old.encode(255, 190, 3, 0, &arm(), NOW_US - 5),
            NOW_US,
        );
        assert_eq!(c.rejected[0].reason, Rejected::BadSignature);
    }

    #[test]
    fn first_rejection_per_reason_and_stream_is_marked_for_the_log() {
        let mut rx = SigningState::new(key(1));
        let f = encode(255, 190, 0, &heartbeat());
        let firsts: Vec<bool> = (0..3)
            .map(|_| handle_datagram(Some(&mut rx), 0, &f, NOW_US).rejected[0].first)
            .collect();
        assert_eq!(firsts, [true, false, false]);
        // Another component is another stream.
        let g = encode(255, 191, 0, &heartbeat());
        assert!(handle_datagram(Some(&mut rx), 0, &g, NOW_US).rejected[0].first);
        assert_eq!(rx.rejections().unsigned, 4);
    }

    #[test]
    fn radio_status_unsigned_is_accepted_as_ardupilot_does() {
        let mut rx = SigningState::new(key(1));
        let radio = encode(
            51,
            68,
            0,
            &Msg::RADIO_STATUS(RADIO_STATUS_DATA {
                rssi: 100,
                remrssi: 90,
                txbuf: 100,
                noise: 10,
                remnoise: 12,
                rxerrors: 0,
                fixed: 0,
            }),
        );
        let c = handle_datagram(Some(&mut rx), 0, &radio, NOW_US);
        assert_eq!((c.frames.len(), rx.rejections().total()), (1, 0));
    }

    #[test]
    fn a_new_stream_more_than_a_minute_old_is_stale() {
        let mut rx = SigningState::new(key(1));
        let mut tx = Signer::new(key(1));
        let old = tx.encode(255, 190, 0, 0, &heartbeat(), NOW_US - 61_000_000);
        let c = handle_datagram(Some(&mut rx), 0, &old, NOW_US);
        assert_eq!(c.rejected[0].reason, Rejected::Stale);
        let recent = tx.encode(255, 190, 1, 0, &heartbeat(), NOW_US - 59_000_000);
        assert!(handle_datagram(Some(&mut rx), 0, &recent, NOW_US)
            .rejected
            .is_empty());
    }

    /// An ARM signed by pymavlink 2.4.50 (key 0..=31, link id 5, timestamp 0x12_3456_789A):
    /// the bridge accepts it, and its signer writes the same bytes.
    #[test]
    fn golden_pymavlink_signed_frame() {
        let golden = "fd20010000ffbe4c00000000803f000000000000000000000000000000000000000000000000\
                      9001c8bfb3e6059a7856341200c1977650146b";
        let golden: Vec<u8> = (0..golden.len() / 2)
            .map(|i| u8::from_str_radix(&golden[2 * i..2 * i + 2], 16).expect("hex"))
            .collect();
        let key = SigningKey::parse(HEX.as_bytes()).expect("key");
        let at_us = EPOCH_2015_UNIX_US + 0x12_3456_789A * 10;
        let mut rx = SigningState::new(key.clone());
        let c = handle_datagram(Some(&mut rx), 0, &golden, at_us);
        assert_eq!((c.frames.len(), c.rejected.len()), (1, 0));
        let mut tx = Signer::new(key);
        assert_eq!(tx.encode(255, 190, 0, 5, &arm(), at_us), golden);
    }

    #[test]
    fn without_a_key_everything_passes() {
        let f = encode(255, 190, 0, &arm());
        let c = handle_datagram(None, 0, &f, NOW_US);
        assert_eq!((c.frames.len(), c.rejected.len()), (1, 0));
    }

    #[test]
    fn sign_frame_matches_encode_and_refuses_what_it_cannot_sign() {
        let mut a = Signer::new(key(1));
        let mut b = Signer::new(key(1));
        let plain = encode(7, 1, 9, &heartbeat());
        assert_eq!(
            a.sign_frame(&plain, 2, NOW_US),
            Some(b.encode(7, 1, 9, 2, &heartbeat(), NOW_US))
        );
        let signed = b.encode(7, 1, 10, 2, &heartbeat(), NOW_US);
        assert_eq!(a.sign_frame(&signed, 2, NOW_US), None);
        assert_eq!(a.sign_frame(&plain[..plain.len() - 1], 2, NOW_US), None);
        assert_eq!(a.sign_frame(&[], 2, NOW_US), None);
    }

    /// Any flip of one bit of a signed frame: the frame is dropped (bad CRC, so never parsed,
    /// or a bad signature), or, if the flip hits the signature block's timestamp and still
    /// matches... it cannot: the signature covers the timestamp.
    #[test]
    fn every_single_bit_flip_of_a_signed_frame_is_dropped() {
        let mut tx = Signer::new(key(1));
        let f = tx.encode(255, 190, 0, 0, &arm(), NOW_US);
        for bit in 0..f.len() * 8 {
            let mut m = f.clone();
            m[bit / 8] ^= 1 << (bit % 8);
            let mut rx = SigningState::new(key(1));
            let c = handle_datagram(Some(&mut rx), 0, &m, NOW_US);
            assert!(c.frames.is_empty(), "bit {bit} flipped still accepted");
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]

        /// Any byte string, with and without a key: returns, and what passes with a key was
        /// signed (it cannot be: random bytes do not carry a valid signature).
        #[test]
        fn any_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..600),
                                 with_key in any::<bool>()) {
            let mut rx = SigningState::new(key(1));
            let c = handle_datagram(with_key.then_some(&mut rx), 0, &bytes, NOW_US);
            if with_key {
                for f in &c.frames {
                    prop_assert!(UNSIGNED_ACCEPTED.contains(&f.msgid) || f.bytes[2] & IFLAG_SIGNED != 0);
                }
                prop_assert_eq!(c.frames.len() + c.rejected.len(), parse_datagram(&bytes).len());
            }
        }

        /// A signed frame with arbitrary bytes overwritten, inserted or cut: never panics, and
        /// anything accepted is exactly the original frame (the signature admits nothing else).
        #[test]
        fn signed_then_mutated_never_panics(
            edits in proptest::collection::vec((any::<usize>(), any::<u8>(), 0u8..3), 0..8),
            prefix in proptest::collection::vec(any::<u8>(), 0..8),
        ) {
            let mut tx = Signer::new(key(1));
            let orig = tx.encode(255, 190, 0, 0, &arm(), NOW_US);
            let mut m = prefix;
            m.extend(&orig);
            for (pos, byte, op) in edits {
                let i = pos % (m.len() + 1);
                match op {
                    0 if i < m.len() => m[i] = byte,
                    1 => m.insert(i, byte),
                    _ if i < m.len() => { m.remove(i); }
                    _ => {}
                }
            }
            let mut rx = SigningState::new(key(1));
            let c = handle_datagram(Some(&mut rx), 0, &m, NOW_US);
            for f in &c.frames {
                prop_assert_eq!(&f.bytes, &orig);
            }
        }
    }
}
