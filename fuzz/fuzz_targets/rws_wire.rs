//! Fuzz target `rws_wire`: the property is `tests/fuzz_checks.rs::rws_wire`.
#![no_main]
#[allow(dead_code)] // each target uses one of the shared checks
mod checks {
    include!("../../tests/fuzz_checks.rs");
}
libfuzzer_sys::fuzz_target!(|data: &[u8]| checks::rws_wire(data));
