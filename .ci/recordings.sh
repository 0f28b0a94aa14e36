#!/usr/bin/env bash
# Recordings: every checked-in artifact verifies with the pinned rerun CLI, and a fresh one
# regenerates, verifies and holds the documented entity paths.
set -euo pipefail
cd "$(dirname "$0")/.."
rerun=.venv/bin/rerun
for f in artifacts/*.rrd; do "$rerun" rrd verify "$f"; done
tmp_rrd="$(mktemp -d)/expert-replay.rrd"
./target/release/sim-eval run expert-replay --reports "$(mktemp -d)" --rrd "$tmp_rrd"
"$rerun" rrd verify "$tmp_rrd"
"$rerun" rrd stats "$tmp_rrd" > "$tmp_rrd.stats"
for e in ego/box ego/trail plan/closed_loop plan/open_loop agents log/path map/drivable_area metrics/d metrics/heading_error metrics/speed metrics/collision metrics/offroad; do
  grep -q "^/episodes/scene-0103/t[0-9.]*/$e:" "$tmp_rrd.stats" || { echo "recording lacks /episodes/scene-0103/*/$e"; exit 1; }
done
# A planner that reads the scene (route, agents, drivable area): its recording also holds
# what it saw at every replan (obs/*), which the expert's above has no inputs for. A tiny
# inline planner (2 epochs, 2-fold CV over the two mini_val scenes) keeps this quick; the
# ego-only counterpart is tests/recording.rs.
aware_dir="$(mktemp -d)"
cat > "$aware_dir/scene-aware-rec.toml" <<'TOML'
description = "CI recording check: a tiny planner that reads route, agents and drivable"
horizon_s = 2.0

[source]
version = "v1.0-mini"
split = "mini_val"
max_starts_per_scene = 1

[planner]
cv_folds = 2
baselines = false

[planner.train]
encoding = "relative"
inputs = ["ego", "route", "agents", "drivable"]
epochs = 2
hidden = [16]
TOML
aware_rrd="$aware_dir/scene-aware.rrd"
./target/release/sim-eval run "$aware_dir/scene-aware-rec.toml" --reports "$aware_dir/reports" --cache-dir "$aware_dir/cache" --rrd "$aware_rrd"
"$rerun" rrd verify "$aware_rrd"
"$rerun" rrd stats "$aware_rrd" > "$aware_rrd.stats"
for e in obs/route obs/agents obs/agent_velocities obs/rays ego/box plan/closed_loop; do
  grep -q "^/episodes/scene-0103/t[0-9.]*/$e:" "$aware_rrd.stats" || { echo "scene-aware recording lacks /episodes/scene-0103/*/$e"; exit 1; }
done
