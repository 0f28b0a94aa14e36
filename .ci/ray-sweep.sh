#!/usr/bin/env bash
# The Ray sweep test (docs/scale-out.md): a two-scenario sweep on a local Ray instance on
# 127.0.0.1, 2 shards per scenario, whose merged reports must equal the single-process
# runs' byte for byte. Ray lives in its own pinned venv (.venv-ray).
set -euo pipefail
cd "$(dirname "$0")/.."
PY311="${PYO3_PYTHON:?set PYO3_PYTHON}"
t0=$(date +%s)
[ -x .venv-ray/bin/python ] || "$PY311" -m venv .venv-ray
.venv-ray/bin/pip install -q --disable-pip-version-check -r python/ray-requirements.txt
echo "ray install took $(( $(date +%s) - t0 )) s"
work="$(mktemp -d)"
bin=target/release/sim-eval
scenarios=(expert-replay nuscenes-mini-val)
.venv-ray/bin/python python/sim_eval_ray.py "${scenarios[@]}" --shards 2 --num-cpus 2 \
  --binary "$bin" --shard-dir "$work/shards" --reports "$work/ray" --cache-dir "$work/cache" > /dev/null
for s in "${scenarios[@]}"; do
  "$bin" run "$s" --reports "$work/single" --cache-dir "$work/cache" > /dev/null 2>&1
  cmp "$work/single/$s.json" "$work/ray/$s.json" || { echo "ray sweep: $s differs from the single-process run"; exit 1; }
  cmp "$work/single/$s.png" "$work/ray/$s.png" || { echo "ray sweep: $s plot differs"; exit 1; }
done
python3 - "$work/shards/tasks.json" <<'PYEOF'
import json, sys
for t in json.load(open(sys.argv[1])):
    print(f"ray task {t['scenario']} {t['shard']}: {t['wall_s']} s, peak RSS {t['peak_rss_mib']} MiB")
PYEOF
echo "ray sweep: merged reports equal the single-process runs byte for byte"
