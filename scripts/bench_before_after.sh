#!/usr/bin/env bash
# The tick benchmark (benches/tick.rs) of an earlier commit and of this tree in one run: REV is
# built in a temporary worktree and measured first (criterion baseline "before"), then this
# tree is measured against it, so each benchmark prints its time and its change from REV.
#
#   scripts/bench_before_after.sh REV [CRITERION_FILTER]
#   scripts/bench_before_after.sh 5312bda tick_compute
#
# Both builds share one target directory (dependencies compile once) and one criterion
# directory under it. Run it on a quiet machine: a parallel job is noise in both columns.
set -euo pipefail
rev="${1:?usage: $0 REV [CRITERION_FILTER]}"
filter="${2:-}"
cd "$(dirname "$0")/.."
here="$PWD"
work="$(mktemp -d)"
trap 'git -C "$here" worktree remove --force "$work/before" >/dev/null 2>&1 || true; rm -rf "$work"' EXIT

git worktree add -q --detach "$work/before" "$rev"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$here/target}"
export CRITERION_HOME="$CARGO_TARGET_DIR/criterion-before-after"
rm -rf "$CRITERION_HOME"

echo "== before: $rev ($(git log -1 --format=%s "$rev"))"
(cd "$work/before" && cargo bench -q -p sfa_sim --bench tick -- --save-baseline before --noplot $filter)
echo "== after: this tree ($(git log -1 --format='%h %s'))"
cargo bench -q -p sfa_sim --bench tick -- --baseline before --noplot $filter
