#!/usr/bin/env bash
# One Markdown row per target from the logs fuzz/run.sh left (fuzz/TARGET.log):
# executions, speed, edges covered (libFuzzer's `cov`) of the instrumented
# PCs, features, corpus size, crashes.
here="$(cd "$(dirname "$0")" && pwd)"
echo "| target | executions | exec/s | edges covered / instrumented | features | corpus | crashes |"
echo "|---|---|---|---|---|---|---|"
for log in "$here"/*.log; do
    t="$(basename "$log" .log)"
    execs="$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -n1)"
    rate="$(sed -n 's/^stat::average_exec_per_sec: *//p' "$log" | tail -n1)"
    pcs="$(sed -n 's/.*PC tables (\([0-9]*\) PCs).*/\1/p' "$log" | head -n1)"
    last="$(grep -E 'cov: [0-9]+ ft: [0-9]+ corp: ' "$log" | tail -n1)"
    cov="$(sed -n 's/.*cov: \([0-9]*\).*/\1/p' <<<"$last")"
    ft="$(sed -n 's/.*ft: \([0-9]*\).*/\1/p' <<<"$last")"
    corp="$(sed -n 's/.*corp: \([0-9]*\/[0-9A-Za-z]*\).*/\1/p' <<<"$last")"
    crashes="$(grep -c 'ERROR: libFuzzer' "$log")"
    echo "| \`$t\` | ${execs:-?} | ${rate:-?} | ${cov:-?} / ${pcs:-?} | ${ft:-?} | ${corp:-?} | $crashes |"
done
