//! Config parsing: `Config::from_toml_str` (TOML into the raw structs, then every rule), and for
//! a config it accepts, the run settings builder `cli::settings_from_config` (system ids,
//! endpoints, output profiles). Neither may panic, whatever the text.
#![no_main]

use flotilla::config::Config;
use flotilla::runtime::cli::settings_from_config;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(cfg) = Config::from_toml_str(text, "fuzz") {
        if let Ok(s) = settings_from_config(&cfg) {
            assert_eq!(s.boats.len(), cfg.boats.len());
            assert!(
                s.signing_key.is_none(),
                "a key never comes from the config text"
            );
        }
    }
});
