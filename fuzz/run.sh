#!/usr/bin/env bash
# Runs every fuzz target for a bounded time, one after another (never two at
# once), and prints a table: target, runs, execs/s, corpus size, crashes.
#
#   fuzz/run.sh [SECONDS]        # default 60 s per target
#   TARGETS="can_decoder" fuzz/run.sh 30
#   FUZZ_ARGS="-max_len=65536" fuzz/run.sh
#
# Inputs come from corpus/<target>/ (committed, read-only here); new finds
# go to work/<target>/ (ignored by git; minimise them into corpus/ with
# `cargo fuzz cmin`, see README.md). Crash inputs land in artifacts/<target>/.
# Built without a sanitizer (the fuzzed crates deny unsafe code) but with debug
# assertions and overflow checks.
set -euo pipefail
secs=${1:-60}
cd "$(dirname "$0")"
targets=${TARGETS:-"serial_decoder can_decoder mesh_loaders config_parser"}
export RUSTC_BOOTSTRAP=1
build=(-s none -a)
cargo fuzz build "${build[@]}" >/dev/null 2>build.log || { cat build.log; exit 1; }
rm -f build.log
mkdir -p logs
rows=()
for t in $targets; do
    mkdir -p "work/$t" "artifacts/$t"
    before=$(ls "artifacts/$t" | wc -l)
    log="logs/$t.log"
    set +e
    # shellcheck disable=SC2086
    cargo fuzz run "${build[@]}" "$t" "work/$t" "corpus/$t" -- \
        -max_total_time="$secs" -rss_limit_mb=2048 -timeout=10 -print_final_stats=1 ${FUZZ_ARGS:-} >"$log" 2>&1
    rc=$?
    set -e
    stat() { grep -m1 "^stat::$1:" "$log" | awk '{print $2}'; }
    runs=$(stat number_of_executed_units)
    eps=$(stat average_exec_per_sec)
    files=$(cat <(ls "corpus/$t") <(ls "work/$t") | sort -u | wc -l)
    bytes=$(du -cb "corpus/$t" "work/$t" | tail -1 | cut -f1)
    crashes=$(( $(ls "artifacts/$t" | wc -l) - before ))
    [ "$rc" -ne 0 ] && [ "$crashes" -eq 0 ] && crashes="rc=$rc"
    rows+=("$(printf '%-16s %12s %9s %7s %9s %8s' "$t" "${runs:-?}" "${eps:-?}" "$files" "$((bytes / 1024))K" "$crashes")")
done
printf '%-16s %12s %9s %7s %9s %8s\n' target runs execs/s inputs corpus crashes
printf '%s\n' "${rows[@]}"
echo "(${secs} s per target; logs in fuzz/logs/, crash inputs in fuzz/artifacts/)"
