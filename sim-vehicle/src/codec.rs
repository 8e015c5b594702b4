//! MAVLink frames to and from bytes, as pure functions over a datagram.
//!
//! [`decode_datagram`] splits one UDP datagram into MAVLink 1 / 2 frames, checks each CRC with the
//! message's CRC_EXTRA (ardupilotmega dialect) and parses the payload with rust-mavlink's
//! generated code. It never panics on any input: every frame is either a message or a counted
//! [`Dropped`] reason. Signed frames are accepted without checking the signature (ArduPilot
//! without a key does the same). [`encode`] serialises one message as a MAVLink 2 frame.
//!
//! One special case: a COMMAND_LONG / COMMAND_INT whose command number the dialect does not know
//! cannot be parsed into `MavCmd`, yet ArduPilot answers it with COMMAND_ACK UNSUPPORTED; such a
//! frame comes back as [`Frame::UnknownCommand`], and [`encode_command_ack`] writes the ACK with
//! the raw command number.

use mavlink::dialects::ardupilotmega::{MavMessage, MavResult, COMMAND_ACK_DATA};
use mavlink::error::ParserError;
use mavlink::{calculate_crc, MAVLinkV2MessageRaw, MavHeader, Message, MessageData};

/// MAVLink 1 start byte.
const STX_V1: u8 = 0xFE;
/// MAVLink 2 start byte.
const STX_V2: u8 = 0xFD;
/// MAVLink 2 incompatibility flag: the frame carries a 13-byte signature.
const IFLAG_SIGNED: u8 = 0x01;
/// COMMAND_INT and COMMAND_LONG message ids.
const ID_COMMAND_INT: u32 = 75;
const ID_COMMAND_LONG: u32 = 76;

/// One frame found in a datagram.
// A frame is moved once from the decoder to the vehicle: boxing the message buys nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum Frame {
    /// A parsed message with its sender.
    Message(MavHeader, MavMessage),
    /// A COMMAND_LONG / COMMAND_INT with a command number unknown to the dialect.
    UnknownCommand {
        /// Sender.
        header: MavHeader,
        /// Raw MAV_CMD number.
        command: u16,
        /// Addressed system (0 = broadcast).
        target_system: u8,
        /// Addressed component (0 = broadcast).
        target_component: u8,
    },
}

/// Why bytes were dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Dropped {
    /// Bytes before a start marker, or a frame cut short by the datagram's end.
    Malformed,
    /// CRC does not match.
    BadCrc,
    /// Message id not in the ardupilotmega dialect.
    UnknownMessage,
    /// Known id but the payload does not parse (an enum value out of range, say).
    BadPayload,
    /// MAVLink 2 incompatibility flags this decoder does not understand.
    UnsupportedFlags,
}

/// What one datagram held.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Decoded {
    /// Frames in order.
    pub frames: Vec<Frame>,
    /// Byte range of `frames[i]` in the datagram (start byte to the end of its signature).
    pub spans: Vec<std::ops::Range<usize>>,
    /// Reasons for every dropped frame or run of junk bytes, in order.
    pub dropped: Vec<Dropped>,
}

/// Split `bytes` (one datagram, or any chunk that holds whole frames) into frames.
///
/// Junk between frames is skipped and counted once per run. A frame whose CRC fails is counted
/// and decoding resumes at the next byte after its start marker, as a stream parser would.
pub fn decode_datagram(bytes: &[u8]) -> Decoded {
    let mut out = Decoded::default();
    let mut i = 0;
    let mut in_junk = false;
    while i < bytes.len() {
        let stx = bytes[i];
        if stx != STX_V1 && stx != STX_V2 {
            if !in_junk {
                out.dropped.push(Dropped::Malformed);
                in_junk = true;
            }
            i += 1;
            continue;
        }
        in_junk = false;
        match decode_frame(&bytes[i..]) {
            Ok((frame, len)) => {
                out.frames.push(frame);
                out.spans.push(i..i + len);
                i += len;
            }
            Err((reason, skip)) => {
                out.dropped.push(reason);
                i += skip;
            }
        }
    }
    out
}

/// Decode the frame starting at `b[0]` (a start marker). On success the frame and its length;
/// on failure the reason and how many bytes to skip.
fn decode_frame(b: &[u8]) -> Result<(Frame, usize), (Dropped, usize)> {
    let v2 = b[0] == STX_V2;
    let header_len = if v2 { 10 } else { 6 };
    if b.len() < header_len {
        return Err((Dropped::Malformed, b.len()));
    }
    let payload_len = b[1] as usize;
    let (seq, sysid, compid, msgid, sig_len) = if v2 {
        let incompat = b[2];
        if incompat & !IFLAG_SIGNED != 0 {
            return Err((Dropped::UnsupportedFlags, 1));
        }
        let sig = if incompat & IFLAG_SIGNED != 0 { 13 } else { 0 };
        (
            b[4],
            b[5],
            b[6],
            u32::from_le_bytes([b[7], b[8], b[9], 0]),
            sig,
        )
    } else {
        (b[2], b[3], b[4], u32::from(b[5]), 0)
    };
    let crc_end = header_len + payload_len;
    let total = crc_end + 2 + sig_len;
    if b.len() < total {
        return Err((Dropped::Malformed, 1));
    }
    if MavMessage::default_message_from_id(msgid).is_none() {
        // Cannot check the CRC without CRC_EXTRA: skip by the declared length.
        return Err((Dropped::UnknownMessage, total));
    }
    let crc = calculate_crc(&b[1..crc_end], MavMessage::extra_crc(msgid));
    if crc != u16::from_le_bytes([b[crc_end], b[crc_end + 1]]) {
        return Err((Dropped::BadCrc, 1));
    }
    let header = MavHeader {
        system_id: u32::from(sysid),
        component_id: compid,
        sequence: seq,
    };
    let payload = &b[header_len..crc_end];
    let version = if v2 {
        mavlink::MavlinkVersion::V2
    } else {
        mavlink::MavlinkVersion::V1
    };
    match MavMessage::parse(version, msgid, payload) {
        Ok(msg) => Ok((Frame::Message(header, msg), total)),
        Err(ParserError::InvalidEnum { .. })
            if msgid == ID_COMMAND_LONG || msgid == ID_COMMAND_INT =>
        {
            // command (u16) sits after the float params: offset 28 in COMMAND_LONG, 28 in
            // COMMAND_INT (4 floats + 2 i32 + 1 float); targets follow it.
            let mut p = [0u8; 32];
            let n = payload.len().min(32);
            p[..n].copy_from_slice(&payload[..n]);
            Ok((
                Frame::UnknownCommand {
                    header,
                    command: u16::from_le_bytes([p[28], p[29]]),
                    target_system: p[30],
                    target_component: p[31],
                },
                total,
            ))
        }
        Err(_) => Err((Dropped::BadPayload, total)),
    }
}

/// Serialise `msg` as one MAVLink 2 frame from `header`.
pub fn encode(header: MavHeader, msg: &MavMessage) -> Vec<u8> {
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message(header, msg);
    raw.raw_bytes().to_vec()
}

/// A COMMAND_ACK frame for a raw command number (known to the dialect or not), with the
/// MAVLink 2 extension fields as ArduPilot fills them: progress 0, result_param2 0, and the
/// requester in target_system / target_component. (The pinned rust-mavlink is built without
/// extension fields, so this frame is written by hand; CRC_EXTRA covers base fields only.)
pub fn encode_command_ack(
    header: MavHeader,
    command: u16,
    result: MavResult,
    target_system: u8,
    target_component: u8,
) -> Vec<u8> {
    // command u16, result u8, progress u8, result_param2 i32, target_system u8, target_component u8
    let mut payload = [0u8; 10];
    payload[..2].copy_from_slice(&command.to_le_bytes());
    payload[2] = result as u8;
    payload[8] = target_system;
    payload[9] = target_component;
    // Trailing zero bytes are truncated in MAVLink 2 (at least one byte stays).
    let mut len = payload.len();
    while len > 1 && payload[len - 1] == 0 {
        len -= 1;
    }
    let mut f = vec![
        STX_V2,
        len as u8,
        0,
        0,
        header.sequence,
        header.system_id as u8,
        header.component_id,
    ];
    f.extend_from_slice(&COMMAND_ACK_DATA::ID.to_le_bytes()[..3]);
    f.extend_from_slice(&payload[..len]);
    let crc = calculate_crc(&f[1..], COMMAND_ACK_DATA::EXTRA_CRC);
    f.extend_from_slice(&crc.to_le_bytes());
    f
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::{
        MavAutopilot, MavCmd, MavModeFlag, MavState, MavType, HEARTBEAT_DATA,
    };

    /// CRC-16/MCRF4XX as the MAVLink guide writes it, independent of the crate.
    fn x25(data: &[u8], extra: u8) -> u16 {
        let mut crc: u16 = 0xFFFF;
        for &b in data.iter().chain(std::iter::once(&extra)) {
            let mut tmp = b ^ (crc & 0xFF) as u8;
            tmp ^= tmp << 4;
            let t = u16::from(tmp);
            crc = (crc >> 8) ^ (t << 8) ^ (t << 3) ^ (t >> 4);
        }
        crc
    }

    fn hb() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 15,
            mavtype: MavType::MAV_TYPE_SURFACE_BOAT,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    #[test]
    fn golden_heartbeat_frame() {
        // Hand-assembled: STX, len 9, flags 0 0, seq 7, sysid 3, compid 1, msgid 0 (3 bytes),
        // custom_mode 15 (u32 LE), type 11 (SURFACE_BOAT), autopilot 3 (ARDUPILOTMEGA),
        // base_mode 0x81, system_status 4 (ACTIVE), mavlink_version 3, CRC (extra 50).
        let header = MavHeader {
            system_id: 3,
            component_id: 1,
            sequence: 7,
        };
        let bytes = encode(header, &hb());
        let mut expect = vec![
            0xFD, 9, 0, 0, 7, 3, 1, 0, 0, 0, 15, 0, 0, 0, 11, 3, 0x81, 4, 3,
        ];
        let crc = x25(&expect[1..], 50);
        expect.extend_from_slice(&crc.to_le_bytes());
        assert_eq!(bytes, expect);
        assert_eq!(calculate_crc(&expect[1..19], 50), crc);
    }

    #[test]
    fn roundtrip_and_every_chunking_of_two_frames() {
        let h = MavHeader {
            system_id: 9,
            component_id: 1,
            sequence: 1,
        };
        let mut both = encode(h, &hb());
        both.extend(encode(h, &hb()));
        let d = decode_datagram(&both);
        assert_eq!(d.frames.len(), 2);
        assert!(d.dropped.is_empty());
        // A split frame is malformed in that chunk, never a panic.
        for cut in 0..both.len() {
            let a = decode_datagram(&both[..cut]);
            let b = decode_datagram(&both[cut..]);
            assert!(a.frames.len() + b.frames.len() <= 2);
        }
    }

    #[test]
    fn bad_crc_junk_and_unknown_are_counted() {
        let h = MavHeader {
            system_id: 9,
            component_id: 1,
            sequence: 1,
        };
        let mut f = encode(h, &hb());
        let last = f.len() - 1;
        f[last] ^= 0xFF;
        let d = decode_datagram(&f);
        assert!(d.frames.is_empty());
        assert_eq!(d.dropped[0], Dropped::BadCrc);

        let d = decode_datagram(&[1, 2, 3, 4]);
        assert_eq!(d.dropped, vec![Dropped::Malformed]);

        // msgid 0xABCDE is in no dialect.
        let mut u = vec![0xFD, 1, 0, 0, 0, 1, 1, 0xDE, 0xBC, 0x0A, 5];
        u.extend_from_slice(&[0, 0]);
        let d = decode_datagram(&u);
        assert_eq!(d.dropped, vec![Dropped::UnknownMessage]);
    }

    #[test]
    fn unknown_command_number_is_recovered_and_acked_raw() {
        // COMMAND_LONG with command 65000: build it from a known one and patch the number.
        let h = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        };
        let msg = MavMessage::COMMAND_LONG(mavlink::dialects::ardupilotmega::COMMAND_LONG_DATA {
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            target_system: 1,
            target_component: 1,
            param1: 1.0,
            ..Default::default()
        });
        let mut f = encode(h, &msg);
        f[10 + 28..10 + 30].copy_from_slice(&65000u16.to_le_bytes());
        let end = f.len() - 2;
        let crc = calculate_crc(&f[1..end], MavMessage::extra_crc(76));
        f[end..].copy_from_slice(&crc.to_le_bytes());
        let d = decode_datagram(&f);
        match &d.frames[..] {
            [Frame::UnknownCommand {
                command: 65000,
                target_system: 1,
                ..
            }] => {}
            other => panic!("{other:?}"),
        }
        let ack = encode_command_ack(
            MavHeader {
                system_id: 1,
                component_id: 1,
                sequence: 0,
            },
            65000,
            MavResult::MAV_RESULT_UNSUPPORTED,
            255,
            190,
        );
        assert_eq!(ack[1], 10);
        assert_eq!(&ack[10..20], &[0xE8, 0xFD, 3, 0, 0, 0, 0, 0, 255, 190][..]);
        assert_eq!(
            x25(&ack[1..20], 143),
            u16::from_le_bytes([ack[20], ack[21]])
        );
        // The dialect cannot parse command 65000 into MavCmd, so the ACK reads back as a bad
        // payload: its CRC was right (not BadCrc).
        assert_eq!(decode_datagram(&ack).dropped, vec![Dropped::BadPayload]);
    }

    proptest::proptest! {
        #[test]
        fn any_bytes_decode_without_panic(bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..600)) {
            let d = decode_datagram(&bytes);
            proptest::prop_assert!(d.frames.len() <= bytes.len() / 8 + 1);
        }

        #[test]
        fn a_valid_frame_survives_junk_around_it(pre in proptest::collection::vec(0u8..0xF0, 0..40), post in proptest::collection::vec(0u8..0xF0, 0..40)) {
            let h = MavHeader { system_id: 4, component_id: 1, sequence: 9 };
            let mut bytes = pre.clone();
            bytes.extend(encode(h, &hb()));
            bytes.extend(&post);
            let d = decode_datagram(&bytes);
            proptest::prop_assert_eq!(d.frames.len(), 1);
            proptest::prop_assert_eq!(&d.frames[0], &Frame::Message(h, hb()));
        }
    }
}
