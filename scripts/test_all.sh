#!/usr/bin/env bash
# Every test, tier by tier (CONTRIBUTING.md): the Rust crates, then pytest's fast tier, the
# slow tier (heavy computation, one process per core), the wall-clock tier (tests that only
# wait: four processes overlap their waits) and the rt tier alone, so nothing else runs
# beside a test that measures the loop's timing. The README's test command and .ci/run call
# this. Each tier prints its own time; any failure stops the run with its exit status.
set -euo pipefail
cd "$(dirname "$0")/.."

tier() {
    local name="$1"
    shift
    local start_s=$SECONDS
    echo "== $name: $*"
    "$@"
    echo "== $name: done in $((SECONDS - start_s)) s"
}

tier firmware make -C firmware host-test
tier rust cargo test --workspace --exclude sfa_py
# both STM32F405 images (docs/firmware.md), and their worst stack depth, which fails on
# recursion or a call through a pointer (tools/stack_depth.py); the wall-clock tier's firmware
# tests boot the sim image
tier firmware-arm make -s -C firmware sim hw stack
tier fast python3 -m pytest -q
tier slow python3 -m pytest -q -m "slow and not wallclock and not rt" -n 2
tier wallclock python3 -m pytest -q -m "wallclock and not rt" -n 4
tier rt python3 -m pytest -q -m rt
