#!/usr/bin/env bash
# The drift gate: every shipped scenario against its committed baseline, from an empty
# planner cache, as two shards in parallel processes (docs/ci.md: a highway-env scenario
# holds the embedded interpreter's lock for its whole run, so a second process is what
# puts the second core to work), then merged into one table and one exit status.
set -euo pipefail
cd "$(dirname "$0")/.."
cache="$(mktemp -d)"
shards="$(mktemp -d)"
n=2
pids=()
for k in $(seq 1 $n); do
  ./target/release/sim-eval check --all --shard "$k/$n" --threads 1 --cache-dir "$cache" \
    --shard-dir "$shards" > "$shards/table-$k.txt" &
  pids+=($!)
done
rc=0
for p in "${pids[@]}"; do wait "$p" || rc=$?; done
./target/release/sim-eval merge "$shards"/check.shard-*.json --reports "$(mktemp -d)"
exit $rc
