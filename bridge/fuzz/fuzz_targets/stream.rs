//! The TCP / serial receive path: `wire::StreamParser` fed the input in chunks of sizes the
//! input chooses, then the signing check on what it yields, as the stream link tasks do.
//!
//! Input: a flags byte (bit 0: a signing key is set; bits 4..8: chunk size 1..=16, 0 = whole
//! input at once), then the stream bytes.
#![no_main]

use flotilla::runtime::signing::{SigningKey, SigningState};
use flotilla::runtime::wire::{parse_datagram, StreamParser};
use libfuzzer_sys::fuzz_target;

const NOW_US: u64 = 1_767_225_600_000_000;

fuzz_target!(|data: &[u8]| {
    let [flags, stream @ ..] = data else {
        return;
    };
    let chunk = match usize::from(flags >> 4) {
        0 => stream.len().max(1),
        k => k,
    };
    let mut state = (flags & 1 != 0).then(|| SigningState::new(SigningKey::new([9; 32])));
    let mut p = StreamParser::new();
    let mut n_frames = 0usize;
    for c in stream.chunks(chunk) {
        let frames = p.push(c);
        for f in &frames {
            // Every frame out of the stream is exactly one valid frame.
            assert_eq!(parse_datagram(&f.bytes).len(), 1);
            assert!(f.bytes.len() <= 280);
        }
        n_frames += frames.len();
        if let Some(s) = &mut state {
            let _ = s.filter(0, frames, NOW_US);
        }
        // At most one maximal frame plus the last read stays pending.
        assert!(p.pending() <= 280 + c.len(), "pending {}", p.pending());
    }
    assert!(n_frames <= stream.len() / 8 + 1);
});
