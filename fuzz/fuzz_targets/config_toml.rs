//! The config loader: arbitrary text as `pilot.toml` (parse, types, ranges, cross-key rules).
//! A refusal must name a key or a location; nothing may panic.
#![no_main]
use gril_pilot::config::PilotConfig;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    match PilotConfig::from_toml_str(text) {
        Ok(c) => {
            // A config that loads is valid by construction.
            assert!(c.link.setpoint_rate_hz >= 1.0 && c.link.setpoint_rate_hz <= 200.0);
        }
        Err(e) => {
            assert!(!e.to_string().is_empty());
        }
    }
});
