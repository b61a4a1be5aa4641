//! Fuzz target `points`: the property is `tests/fuzz_checks.rs::points`.
#![no_main]
#[allow(dead_code)] // each target uses one of the shared checks
mod checks {
    include!("../../tests/fuzz_checks.rs");
}
libfuzzer_sys::fuzz_target!(|data: &[u8]| checks::points(data));
