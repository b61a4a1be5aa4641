#!/usr/bin/env bash
# Coverage-guided fuzzing on the stable toolchain.
#
#   fuzz/run.sh [SECONDS_PER_TARGET] [TARGET...]
#
# libFuzzer (compiled from source by the libfuzzer-sys crate with the
# machine's C++ compiler), driven by rustc's stable sanitizer-coverage
# pass: the flags below are those cargo-fuzz passes, minus the nightly-only
# `-Zsanitizer=address` (debug assertions and overflow checks stay on, so
# arithmetic overflow and out-of-range indexing abort like a crash).
# The seed corpora are read from fixtures/fuzz/TARGET (never written);
# what the fuzzer finds goes to fuzz/corpus/TARGET, crashes to
# fuzz/artifacts/TARGET. Prints libFuzzer's final stats per target.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/.." && pwd)"
secs="${1:-60}"
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(points rapid_literal rapid_module rws_wire vc_request)
export RUSTFLAGS="--cfg fuzzing -Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4 \
-Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table \
-Cllvm-args=-sanitizer-coverage-trace-compares -Cdebug-assertions -Coverflow-checks"
# An explicit --target keeps RUSTFLAGS off build scripts and proc-macros
# (they would need libFuzzer's symbols to link), as cargo-fuzz does.
triple="$(rustc -vV | sed -n 's/^host: //p')"
cargo build --release --manifest-path "$here/Cargo.toml" --target-dir "$here/target" --target "$triple" --bins
bin="$here/target/$triple/release"
status=0
for t in "${targets[@]}"; do
    mkdir -p "$here/corpus/$t" "$here/artifacts/$t"
    echo "== $t: ${secs} s"
    if ! "$bin/$t" -max_total_time="$secs" -print_final_stats=1 -max_len=65536 \
        -artifact_prefix="$here/artifacts/$t/" "$here/corpus/$t" "$root/fixtures/fuzz/$t" 2>"$here/$t.log"; then
        status=1
        echo "   CRASH: see $here/$t.log and $here/artifacts/$t/"
    fi
    grep -E "^(#[0-9]+\s+DONE|stat::number_of_executed_units|stat::average_exec_per_sec|stat::new_units_added|stat::peak_rss_mb)" "$here/$t.log" || true
    tail -n 20 "$here/$t.log" | grep -E "cov: [0-9]+ ft: [0-9]+" | tail -n 1 || true
done
"$here/summary.sh"
exit $status
