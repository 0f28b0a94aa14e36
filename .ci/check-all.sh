#!/usr/bin/env bash
# The drift gate: every shipped scenario against its committed baseline, from an empty
# planner cache, in two processes (check --processes 2: one thread each, taking the
# scenarios from one queue, the most expensive first, merged into one table and one exit
# status). A highway-env scenario holds its process's embedded interpreter for its whole
# run, so a second process is what puts the second core to work (docs/ci.md).
set -euo pipefail
cd "$(dirname "$0")/.."
exec ./target/release/sim-eval check --all --processes 2 --threads 2 --cache-dir "$(mktemp -d)"
