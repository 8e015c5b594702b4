//! MAVLink on the wire: datagram -> frames, message -> frame bytes, endpoint addresses.
//!
//! The decoder is a pure function over one datagram (rust-mavlink's frame parser, which skips
//! garbage and bad CRCs); every frame keeps its raw bytes so that it can be forwarded to a
//! ground station unchanged and written to the `.tlog` as received.
//!
//! Byte streams (TCP, serial) have no datagram boundaries: [`StreamParser`] keeps the bytes
//! of a frame split across reads until the frame is whole, then hands exactly that frame to the
//! same parser; a candidate that fails its CRC costs one byte of resynchronisation.

use std::net::SocketAddr;

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavHeader, MavlinkReader, Message};

/// The dialect the bridge speaks.
pub type Msg = MavMessage;

/// One MAVLink frame as received: raw bytes plus the decoded message when the dialect knows it.
#[derive(Debug, Clone)]
pub struct Frame {
    /// The frame exactly as it came off the wire (MAVLink 1 or 2).
    pub bytes: Vec<u8>,
    /// Sender system id (values above 255 are not used by this bridge and are dropped).
    pub sysid: u8,
    /// Sender component id.
    pub compid: u8,
    /// Message id.
    pub msgid: u32,
    /// The decoded message, `None` if the payload does not decode.
    pub msg: Option<Msg>,
}

impl Frame {
    /// The (system, component) this frame is addressed to, if its message has target fields.
    /// `None` means broadcast; a target system of 0 is broadcast too.
    #[must_use]
    pub fn target(&self) -> Option<(u8, u8)> {
        let msg = self.msg.as_ref()?;
        let sys = msg.target_system_id()?;
        Some((sys, msg.target_component_id().unwrap_or(0)))
    }
}

/// Split one datagram (or any chunk holding whole frames) into frames. Never panics; garbage,
/// truncated frames and bad CRCs are skipped.
#[must_use]
pub fn parse_datagram(buf: &[u8]) -> Vec<Frame> {
    let mut reader = MavlinkReader::new(buf);
    let mut frames = Vec::new();
    // Each successful read consumes at least one frame; the bound only guards a parser bug.
    for _ in 0..=buf.len() {
        let Ok(raw) = reader.read_any_raw_message::<Msg>() else {
            break;
        };
        let Ok(sysid) = u8::try_from(raw.system_id()) else {
            continue;
        };
        let bytes = match &raw {
            MAVLinkMessageRaw::V1(m) => m.raw_bytes().to_vec(),
            MAVLinkMessageRaw::V2(m) => m.raw_bytes().to_vec(),
        };
        let msg = Msg::parse(raw.version(), raw.message_id(), raw.payload()).ok();
        frames.push(Frame {
            bytes,
            sysid,
            compid: raw.component_id(),
            msgid: raw.message_id(),
            msg,
        });
    }
    frames
}

/// MAVLink 1 start byte.
const MAGIC_V1: u8 = 0xfe;
/// MAVLink 2 start byte.
const MAGIC_V2: u8 = 0xfd;
/// MAVLink 2 incompat flag: the frame carries a 13-byte signature.
const IFLAG_SIGNED: u8 = 0x01;

/// Frames out of a byte stream whose reads split frames anywhere (TCP, serial).
///
/// The buffer never holds more than one maximal frame (280 bytes) plus the last read: a
/// candidate is decided as soon as its length is known and its bytes are in.
#[derive(Debug, Default)]
pub struct StreamParser {
    buf: Vec<u8>,
}

impl StreamParser {
    /// An empty parser.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// Bytes held back waiting for the rest of a frame.
    #[must_use]
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    /// Append one read's bytes; return every frame completed by them, in order.
    pub fn push(&mut self, bytes: &[u8]) -> Vec<Frame> {
        self.buf.extend_from_slice(bytes);
        let mut frames = Vec::new();
        let mut start = 0;
        while let Some(off) = next_magic(&self.buf[start..]) {
            start += off;
            match whole_frame(&self.buf[start..]) {
                Candidate::Frame(f) => {
                    start += f.bytes.len();
                    frames.push(*f);
                }
                // Not a frame (bad CRC, unknown message): one byte of resynchronisation.
                Candidate::Invalid => start += 1,
                Candidate::Incomplete => {
                    // A garbage start byte can announce up to 280 bytes: rather than wait for
                    // them, skip it if a whole valid frame already starts later in the buffer.
                    let later = (start + 1..self.buf.len()).find(|&i| {
                        matches!(self.buf[i], MAGIC_V1 | MAGIC_V2)
                            && matches!(whole_frame(&self.buf[i..]), Candidate::Frame(_))
                    });
                    match later {
                        Some(i) => start = i,
                        None => {
                            self.buf.drain(..start);
                            return frames;
                        }
                    }
                }
            }
        }
        self.buf.clear();
        frames
    }
}

/// What starts at a start byte.
enum Candidate {
    /// Exactly one valid frame (boxed: the other variants are empty).
    Frame(Box<Frame>),
    /// The announced length is not in the buffer yet.
    Incomplete,
    /// The announced bytes are there and are not a valid frame.
    Invalid,
}

fn next_magic(buf: &[u8]) -> Option<usize> {
    buf.iter().position(|b| *b == MAGIC_V1 || *b == MAGIC_V2)
}

/// Decide the candidate frame at the start of `rest` (which begins with a start byte).
fn whole_frame(rest: &[u8]) -> Candidate {
    let need = match rest {
        [MAGIC_V1, len, ..] => 6 + usize::from(*len) + 2,
        [MAGIC_V2, len, flags, ..] => {
            let sig = if flags & IFLAG_SIGNED != 0 { 13 } else { 0 };
            10 + usize::from(*len) + 2 + sig
        }
        _ => return Candidate::Incomplete,
    };
    if rest.len() < need {
        return Candidate::Incomplete;
    }
    // Accept only exactly one frame spanning the candidate, so that a start byte inside a
    // corrupt frame can still begin the next real one.
    match parse_datagram(&rest[..need]).pop() {
        Some(f) if f.bytes.len() == need => Candidate::Frame(Box::new(f)),
        _ => Candidate::Invalid,
    }
}

/// Serialise a message as a MAVLink 2 frame sent by (sysid, compid) with sequence `seq`.
#[must_use]
pub fn encode(sysid: u8, compid: u8, seq: u8, msg: &Msg) -> Vec<u8> {
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message(
        MavHeader {
            system_id: u32::from(sysid),
            component_id: compid,
            sequence: seq,
        },
        msg,
    );
    raw.raw_bytes().to_vec()
}

/// A MAVLink endpoint address as written in the config.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    /// Listen on this address; answer every peer that has sent to it.
    UdpIn(SocketAddr),
    /// Send to this address from an ephemeral port; take replies from anywhere.
    UdpOut(SocketAddr),
    /// TCP client to HOST:PORT, reconnecting with back-off.
    Tcp(String),
    /// Serial port and baud (8N1, no flow control).
    Serial { path: String, baud: u32 },
}

/// Why an endpoint string was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EndpointError {
    /// The scheme before the first colon is not one of udpin, udpout, tcp, serial.
    #[error("endpoint `{text}`: unknown scheme (expected udpin:, udpout:, tcp: or serial:)")]
    Scheme { text: String },
    /// HOST:PORT did not parse as a socket address.
    #[error("endpoint `{text}`: `{addr}` is not HOST:PORT with a numeric IP address")]
    Address { text: String, addr: String },
    /// serial:PATH:BAUD with a bad baud.
    #[error("endpoint `{text}`: expected serial:PATH:BAUD")]
    Serial { text: String },
}

impl Endpoint {
    /// Parse `udpin:HOST:PORT`, `udpout:HOST:PORT`, `tcp:HOST:PORT` or `serial:PATH:BAUD`.
    ///
    /// # Errors
    /// [`EndpointError`] naming the text and what is wrong with it.
    pub fn parse(text: &str) -> Result<Self, EndpointError> {
        let (scheme, rest) = text.split_once(':').ok_or_else(|| EndpointError::Scheme {
            text: text.to_owned(),
        })?;
        let addr = |rest: &str| {
            rest.parse::<SocketAddr>()
                .map_err(|_| EndpointError::Address {
                    text: text.to_owned(),
                    addr: rest.to_owned(),
                })
        };
        match scheme {
            "udpin" => Ok(Self::UdpIn(addr(rest)?)),
            "udpout" | "udp" => Ok(Self::UdpOut(addr(rest)?)),
            "tcp" | "tcpout" => {
                addr(rest)?;
                Ok(Self::Tcp(rest.to_owned()))
            }
            "serial" => {
                let (path, baud) = rest.rsplit_once(':').ok_or_else(|| EndpointError::Serial {
                    text: text.to_owned(),
                })?;
                let baud = baud.parse().map_err(|_| EndpointError::Serial {
                    text: text.to_owned(),
                })?;
                Ok(Self::Serial {
                    path: path.to_owned(),
                    baud,
                })
            }
            _ => Err(EndpointError::Scheme {
                text: text.to_owned(),
            }),
        }
    }
}

impl std::fmt::Display for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::UdpIn(a) => write!(f, "udpin:{a}"),
            Self::UdpOut(a) => write!(f, "udpout:{a}"),
            Self::Tcp(a) => write!(f, "tcp:{a}"),
            Self::Serial { path, baud } => write!(f, "serial:{path}:{baud}"),
        }
    }
}

/// A fixed-length MAVLink string field from text (truncated, NUL padded).
#[must_use]
pub fn char_array<const N: usize>(text: &str) -> mavlink::types::CharArray<N> {
    let mut out = [0u8; N];
    for (dst, src) in out.iter_mut().zip(text.bytes()) {
        *dst = src;
    }
    mavlink::types::CharArray::new(out)
}

/// A MAVLink string field as text, up to its first NUL.
#[must_use]
pub fn char_text<const N: usize>(field: &mavlink::types::CharArray<N>) -> String {
    let bytes: [u8; N] = (*field).into();
    let end = bytes.iter().position(|b| *b == 0).unwrap_or(N);
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::{
        MavAutopilot, MavModeFlag, MavState, MavType, HEARTBEAT_DATA,
    };

    fn heartbeat() -> Msg {
        Msg::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 4,
            mavtype: MavType::MAV_TYPE_SURFACE_BOAT,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    }

    #[test]
    fn round_trip_two_frames_in_one_datagram_with_garbage() {
        let mut buf = vec![0x00, 0xfd, 0x13];
        buf.extend(encode(3, 1, 7, &heartbeat()));
        buf.extend([0xaa; 5]);
        buf.extend(encode(200, 191, 8, &heartbeat()));
        let frames = parse_datagram(&buf);
        assert_eq!(frames.len(), 2);
        assert_eq!(
            (frames[0].sysid, frames[0].compid, frames[0].msgid),
            (3, 1, 0)
        );
        assert_eq!((frames[1].sysid, frames[1].compid), (200, 191));
        assert!(matches!(frames[0].msg, Some(Msg::HEARTBEAT(ref h)) if h.custom_mode == 4));
        assert_eq!(frames[0].bytes, encode(3, 1, 7, &heartbeat()));
    }

    #[test]
    fn every_truncation_is_skipped_without_panic() {
        let frame = encode(1, 1, 0, &heartbeat());
        for n in 0..frame.len() {
            assert!(parse_datagram(&frame[..n]).is_empty(), "prefix {n}");
        }
    }

    /// Three frames (v2, v1-sized garbage, v2) fed in chunks of every size from 1 to the whole
    /// stream: the same frames come out whatever the split, and nothing stays pending.
    #[test]
    fn stream_parser_is_independent_of_the_read_size() {
        let mut stream = vec![0x00, 0xfd, 0x13, 0xfe];
        stream.extend(encode(3, 1, 7, &heartbeat()));
        // A corrupt frame (bad CRC) between two good ones.
        let mut bad = encode(4, 1, 8, &heartbeat());
        let last = bad.len() - 1;
        bad[last] ^= 0xff;
        stream.extend(&bad);
        stream.extend(encode(200, 191, 9, &heartbeat()));
        let want: Vec<(u8, u8)> = vec![(3, 7), (200, 9)];
        for chunk in 1..=stream.len() {
            let mut p = StreamParser::new();
            let mut got = Vec::new();
            for c in stream.chunks(chunk) {
                for f in p.push(c) {
                    got.push((f.sysid, f.bytes[4]));
                }
            }
            assert_eq!(got, want, "chunk size {chunk}");
            assert_eq!(p.pending(), 0, "chunk size {chunk}");
        }
    }

    #[test]
    fn stream_parser_holds_a_partial_frame_until_it_is_whole() {
        let frame = encode(5, 1, 0, &heartbeat());
        let mut p = StreamParser::new();
        assert!(p.push(&frame[..frame.len() - 1]).is_empty());
        assert_eq!(p.pending(), frame.len() - 1);
        let f = p.push(&frame[frame.len() - 1..]);
        assert_eq!(f.len(), 1);
        assert_eq!(f[0].bytes, frame);
    }

    #[test]
    fn endpoints_parse_and_name_the_fault() {
        assert_eq!(
            Endpoint::parse("udpout:127.0.0.1:14560"),
            Ok(Endpoint::UdpOut("127.0.0.1:14560".parse().unwrap()))
        );
        assert!(matches!(
            Endpoint::parse("serial:/dev/ttyUSB0:57600"),
            Ok(Endpoint::Serial { baud: 57600, .. })
        ));
        assert!(matches!(
            Endpoint::parse("udpin:localhost"),
            Err(EndpointError::Address { .. })
        ));
        assert!(matches!(
            Endpoint::parse("http://x"),
            Err(EndpointError::Scheme { .. })
        ));
    }

    #[test]
    fn char_array_round_trip() {
        let a: mavlink::types::CharArray<16> = char_array("SYSID_MYGCS");
        assert_eq!(char_text(&a), "SYSID_MYGCS");
    }
}
