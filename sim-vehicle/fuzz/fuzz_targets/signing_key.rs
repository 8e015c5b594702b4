//! The `--signing-key` file parser, `SigningKey::parse`, on any bytes.
#![no_main]

use flotilla_sim::signing::SigningKey;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Some(k) = SigningKey::parse(data) {
        assert!(data.len() == 32 || data.trim_ascii().len() == 64);
        assert_eq!(format!("{k:?}"), "SigningKey(<redacted>)");
    }
});
