#!/usr/bin/env bash
# The drift gate: every shipped scenario against its committed baseline, from an empty
# planner cache, in two processes (check --processes 2: shards 1/2 and 2/2 of the
# scenarios, one thread each, merged into one table and one exit status). A highway-env
# scenario holds its process's embedded interpreter for its whole run, so a second process
# is what puts the second core to work (docs/ci.md).
set -euo pipefail
cd "$(dirname "$0")/.."
exec ./target/release/sim-eval check --all --processes 2 --threads 2 --cache-dir "$(mktemp -d)"
