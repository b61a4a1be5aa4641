//! Fuzz target `rapid_literal`: the property is `tests/fuzz_checks.rs::rapid_literal`.
#![no_main]
#[allow(dead_code)] // each target uses one of the shared checks
mod checks {
    include!("../../tests/fuzz_checks.rs");
}
libfuzzer_sys::fuzz_target!(|data: &[u8]| checks::rapid_literal(data));
