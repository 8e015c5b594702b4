//! The key file parser `SigningKey::parse`: never panics; a key comes only from 32 raw bytes
//! or 64 hex digits (whitespace around them allowed), and its Debug never shows it.
#![no_main]

use flotilla::runtime::signing::SigningKey;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    match SigningKey::parse(data) {
        Some(k) => {
            let t = data.trim_ascii();
            assert!(data.len() == 32 || (t.len() == 64 && t.iter().all(u8::is_ascii_hexdigit)));
            assert_eq!(format!("{k:?}"), "SigningKey(<redacted>)");
        }
        None => assert!(data.len() != 32),
    }
});
