//! The daemon's TOML configuration (`Config::parse`, daemon/src/serve/config.rs,
//! included by path: the daemon is a binary crate) on arbitrary text.
//!
//! Invariants: no panic; every error names the file ("fuzz.toml"); a
//! config that parses yields its part table, and serialised back to TOML
//! parses again to the same config.
#![no_main]

#[allow(dead_code)]
#[path = "../../daemon/src/serve/config.rs"]
mod config;

/// What config.rs uses from the rest of the daemon crate (mirrors
/// daemon/src/serve/can_link.rs; add here what config.rs starts to use).
mod serve {
    pub mod can_link {
        pub const MAX_BASE_ID: u16 = 0x7F7;
    }
}

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    match config::Config::parse(text, "fuzz.toml") {
        Ok(cfg) => {
            assert!(cfg.part_ids().is_ok_and(|p| !p.is_empty()));
            let back = toml::to_string(&cfg).expect("a valid config serialises");
            match config::Config::parse(&back, "fuzz.toml") {
                Ok(again) => assert_eq!(format!("{again:?}"), format!("{cfg:?}"), "round trip of:\n{back}"),
                Err(e) => panic!("serialised config does not parse: {e:#}\n{back}"),
            }
        }
        Err(e) => {
            let msg = format!("{e:#}");
            assert!(msg.starts_with("fuzz.toml: "), "error does not name the file: {msg}");
        }
    }
});
