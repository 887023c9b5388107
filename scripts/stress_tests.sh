#!/usr/bin/env bash
# Run pytest tests N times in a row with one core kept busy by a CPU burner: what a wall-clock
# test must survive before it is committed (CONTRIBUTING: "run it 20 times with one core busy").
#
#   scripts/stress_tests.sh [-n RUNS] PYTEST_ARGS...
#   scripts/stress_tests.sh -n 20 tests/test_fault_authority.py -k stalled
#
# Prints one line per run and a closing "N passed, N failed" line; exits 1 if any run failed.
# Each run's log is kept in a fresh folder (printed first), so two stress runs never mix logs.
# The burner is a plain busy loop at normal priority (what a compiler or a second job is), so
# the loop and I/O threads keep their real-time priority where the OS grants it.
set -euo pipefail
runs=20
if [[ "${1:-}" == "-n" ]]; then
    runs="$2"
    shift 2
fi
if [[ $# -eq 0 ]]; then
    echo "usage: $0 [-n RUNS] PYTEST_ARGS..." >&2
    exit 2
fi

python3 -c 'while True: pass' &
burner=$!
trap 'kill "$burner" 2>/dev/null || true' EXIT

logs="$(mktemp -d /tmp/stress.XXXXXX)"
echo "logs: $logs"
passed=0
failed=0
for ((k = 1; k <= runs; k++)); do
    start_ns=$(date +%s%N)
    if python3 -m pytest -q -p no:cacheprovider "$@" > "$logs/run_$k.log" 2>&1; then
        passed=$((passed + 1))
        verdict=ok
    else
        failed=$((failed + 1))
        verdict="FAILED (log: $logs/run_$k.log)"
    fi
    elapsed_ms=$((($(date +%s%N) - start_ns) / 1000000))
    printf 'run %2d/%d: %s in %d.%03d s\n' "$k" "$runs" "$verdict" $((elapsed_ms / 1000)) $((elapsed_ms % 1000))
done
echo "stress: $passed passed, $failed failed"
[[ $failed -eq 0 ]]
