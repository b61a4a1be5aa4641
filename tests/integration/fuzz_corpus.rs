//! The fuzz targets' properties (`tests/fuzz_checks.rs`) on every input of
//! the seed corpora in `fixtures/fuzz/TARGET/`, which also keeps each input
//! a fuzzer once crashed on (`crash-*`): a fixed bug stays fixed without a
//! fuzzer in CI.

mod checks {
    include!("../fuzz_checks.rs");
}

fn replay(target: &str, check: fn(&[u8])) {
    let dir = format!("{}/fixtures/fuzz/{target}", env!("CARGO_MANIFEST_DIR"));
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap().flatten() {
        let bytes = std::fs::read(e.path()).unwrap();
        let name = e.path().display().to_string();
        if std::panic::catch_unwind(|| check(&bytes)).is_err() {
            panic!("{target}: {name} fails its property");
        }
        n += 1;
    }
    assert!(n >= 2, "{target}: a seed corpus of {n} input(s) in {dir}");
}

#[test]
fn the_seed_corpora_and_past_crashes_keep_their_properties() {
    replay("points", checks::points);
    replay("rapid_literal", checks::rapid_literal);
    replay("rapid_module", checks::rapid_module);
    replay("rws_wire", checks::rws_wire);
    replay("vc_request", checks::vc_request);
}
