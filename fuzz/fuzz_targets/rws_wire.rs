//! Fuzz target `rws_wire`: the property is `tests/fuzz_checks.rs::rws_wire`.
#![no_main]
mod checks {
    include!("../../tests/fuzz_checks.rs");
}
libfuzzer_sys::fuzz_target!(|data: &[u8]| checks::rws_wire(data));
