//! The simulator's scenario parser, `SimConfig::from_toml_str`, on any text.
#![no_main]

use std::path::Path;

use flotilla_sim::config::SimConfig;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = SimConfig::from_toml_str(text, Path::new("fuzz.toml"));
    }
});
