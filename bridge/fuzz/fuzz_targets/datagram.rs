//! The bridge's receive path: `signing::handle_datagram` (frame parser + signing check) and,
//! for every frame it accepts, the router's `RouteTable::route`, as a link task and the router
//! run them on every UDP datagram.
//!
//! Input: a flags byte, then chunks, each prefixed by its length (one byte), each one datagram.
//! Flags: bit 0 a signing key is set; bit 1 each chunk is made into a frame signed with that
//! key (so the fuzzer gets past the check into the router): chunk = sysid, compid, message
//! selector, payload bytes (any content, valid CRC); bit 2 the link is a ground station's (else
//! a boat's); bit 3 frames are stream-rate requests for the router.
#![no_main]

use flotilla::runtime::route::{FrameKind, LinkRole, Route, RouteTable};
use flotilla::runtime::signing::{handle_datagram, Signer, SigningKey, SigningState};
use libfuzzer_sys::fuzz_target;
use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{calculate_crc, Message};

/// 2026-01-01T00:00:00Z in Unix microseconds.
const NOW_US: u64 = 1_767_225_600_000_000;
const KEY: [u8; 32] = [9; 32];
/// Messages the bridge acts on (and a few it only forwards).
const MSGIDS: [u32; 16] = [
    0, 11, 20, 22, 23, 24, 30, 32, 33, 66, 70, 75, 76, 77, 109, 253,
];

/// An unsigned MAVLink 2 frame of message `msgid` with these payload bytes and a valid CRC.
fn frame(sysid: u8, compid: u8, seq: u8, msgid: u32, payload: &[u8]) -> Vec<u8> {
    let payload = &payload[..payload.len().min(255)];
    let id = msgid.to_le_bytes();
    let mut f = vec![
        0xFD,
        payload.len() as u8,
        0,
        0,
        seq,
        sysid,
        compid,
        id[0],
        id[1],
        id[2],
    ];
    f.extend_from_slice(payload);
    let crc = calculate_crc(&f[1..], MavMessage::extra_crc(msgid));
    f.extend_from_slice(&crc.to_le_bytes());
    f
}

fuzz_target!(|data: &[u8]| {
    let [flags, rest @ ..] = data else {
        return;
    };
    let mut state = (flags & 1 != 0).then(|| SigningState::new(SigningKey::new(KEY)));
    let mut signer = Signer::new(SigningKey::new(KEY));
    // Links 0, 1 carry boats (sysids 1, 2 and 3), link 2 is a ground station.
    let mut table = RouteTable::new(
        vec![LinkRole::Boat, LinkRole::Boat, LinkRole::Gcs],
        &[(0, 1), (0, 2), (1, 3)],
        200,
    );
    let link = if flags & 4 != 0 {
        2
    } else {
        usize::from(flags >> 4) % 2
    };
    let kind = if flags & 8 != 0 {
        FrameKind::StreamRate
    } else {
        FrameKind::Other
    };
    let mut rest = rest;
    let mut t_us = NOW_US;
    let mut seq = 0u8;
    while let [len, tail @ ..] = rest {
        let n = usize::from(*len).min(tail.len());
        let (chunk, next) = tail.split_at(n);
        rest = next;
        let bytes = match chunk {
            [sysid, compid, sel, payload @ ..] if flags & 2 != 0 => {
                let f = frame(
                    *sysid,
                    *compid,
                    seq,
                    MSGIDS[usize::from(*sel) % 16],
                    payload,
                );
                seq = seq.wrapping_add(1);
                signer.sign_frame(&f, *sel, t_us).unwrap_or(f)
            }
            _ => chunk.to_vec(),
        };
        let checked = handle_datagram(state.as_mut(), link, &bytes, t_us);
        for f in &checked.frames {
            assert!(f.bytes.len() <= 280, "a frame longer than MAVLink 2 allows");
            table.learn(link, f.sysid);
            match table.route(link, f.sysid, f.compid, f.target(), kind) {
                Route::Boat { forward, .. }
                | Route::Bridge { forward }
                | Route::Forward(forward) => {
                    assert!(!forward.contains(&link), "routed back where it came from");
                }
                Route::Drop => {}
            }
        }
        if let Some(s) = &state {
            let r = s.rejections();
            assert!(r.total() as usize >= checked.rejected.len());
        }
        t_us += 1_000;
    }
});
