//! Fuzz target `vc_request`: the property is `tests/fuzz_checks.rs::vc_request`.
#![no_main]
#[allow(dead_code)] // each target uses one of the shared checks
mod checks {
    include!("../../tests/fuzz_checks.rs");
}
libfuzzer_sys::fuzz_target!(|data: &[u8]| checks::vc_request(data));
