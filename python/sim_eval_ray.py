#!/usr/bin/env python3
"""Run a sweep of sim-eval scenarios as Ray tasks, one task per shard, and merge the shards.

Each scenario's work (its rows' training jobs × seeds × folds, and its episode batches) is
split into N deterministic shards (`sim-eval run NAME --shard k/N`); every shard is one Ray
task that runs the sim-eval binary, and `sim-eval merge` turns each complete set into the
report a single-process `sim-eval run NAME` writes, byte for byte (docs/scale-out.md).

    python python/sim_eval_ray.py nuscenes-mini-cv nuscenes-mini-cv-inputs --shards 4 \\
        --binary target/release/sim-eval --cache-dir /shared/cache --reports reports

Local: `ray.init()` with this machine's cores (or `--num-cpus`). Cluster: set RAY_ADDRESS
(or `--address`), start the head with `ray start --head` and the workers with
`ray start --address HEAD:6379`; the binary, the data root (`--dataroot` or
NUSCENES_DATAROOT) and, to train each planner once, the cache (`--cache-dir`) must be on
storage every node sees at the same path.

Prints one line per finished task with its wall time and the peak RSS of its sim-eval
process, and writes them to `<shard-dir>/tasks.json`.
"""
import argparse
import json
import os
import subprocess
import sys
import time


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenarios", nargs="+", help="scenario names (scenarios/NAME.toml) or .toml paths")
    p.add_argument("--shards", type=int, default=2, help="shards (Ray tasks) per scenario")
    p.add_argument("--binary", default="target/release/sim-eval", help="the sim-eval binary (same path on every node)")
    p.add_argument("--shard-dir", default="shards", help="where the shard files go (shared storage on a cluster)")
    p.add_argument("--reports", default="reports", help="where the merged reports go")
    p.add_argument("--cache-dir", default=None, help="planner cache shared by the tasks (default: sim-eval's)")
    p.add_argument("--dataroot", default=None, help="nuScenes data root (default: $NUSCENES_DATAROOT)")
    p.add_argument("--threads", type=int, default=1, help="threads of each task's sim-eval (its Ray num_cpus)")
    p.add_argument("--address", default=None, help="Ray cluster address (default: $RAY_ADDRESS, else a local instance)")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of a local instance (default: all cores)")
    a = p.parse_args(argv)
    if a.shards < 1:
        p.error("--shards must be at least 1")
    if a.threads < 1:
        p.error("--threads must be at least 1")
    return a


def shard_command(a, scenario, k):
    cmd = [os.path.abspath(a.binary), "run", scenario, "--shard", f"{k}/{a.shards}",
           "--shard-dir", os.path.abspath(a.shard_dir), "--threads", str(a.threads)]
    if a.cache_dir:
        cmd += ["--cache-dir", os.path.abspath(a.cache_dir)]
    if a.dataroot:
        cmd += ["--dataroot", os.path.abspath(a.dataroot)]
    return cmd


def run_task(cmd, cwd):
    """One shard: run sim-eval and report its wall time and its own peak RSS (wait4)."""
    import tempfile

    t0 = time.time()
    with tempfile.TemporaryFile(mode="w+") as err:
        p = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=err, text=True)
        _, status, usage = os.wait4(p.pid, 0)
        p.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        tail = err.read()[-2000:]
    return {
        "command": " ".join(cmd),
        "returncode": p.returncode,
        "wall_s": round(time.time() - t0, 2),
        "peak_rss_mib": round(usage.ru_maxrss / 1024, 1),
        "stderr_tail": tail,
    }


def main(argv=None):
    a = parse_args(sys.argv[1:] if argv is None else argv)
    import ray

    if not os.path.exists(a.binary):
        sys.exit(f"sim_eval_ray: the binary {a.binary} does not exist (build it with cargo build --release)")
    address = a.address or os.environ.get("RAY_ADDRESS") or None
    if address:
        ray.init(address=address)
    else:
        ray.init(num_cpus=a.num_cpus, include_dashboard=False, _node_ip_address="127.0.0.1")
    os.makedirs(a.shard_dir, exist_ok=True)
    # Shard files of an earlier sweep would be merged with these: start clean.
    for s in a.scenarios:
        name = os.path.splitext(os.path.basename(s))[0]
        for f in os.listdir(a.shard_dir):
            if f.startswith(name + ".shard-"):
                os.remove(os.path.join(a.shard_dir, f))
    task = ray.remote(num_cpus=a.threads)(run_task)
    cwd = os.getcwd()
    pending = {}
    for s in a.scenarios:
        for k in range(1, a.shards + 1):
            cmd = shard_command(a, s, k)
            pending[task.remote(cmd, cwd)] = (s, k)
    done = []
    started = time.time()
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        s, k = pending.pop(ready[0])
        r = ray.get(ready[0])
        r.update(scenario=s, shard=f"{k}/{a.shards}")
        done.append(r)
        print(f"sim_eval_ray: {s} shard {k}/{a.shards} rc {r['returncode']} in {r['wall_s']} s, "
              f"peak RSS {r['peak_rss_mib']} MiB; {len(done)}/{len(done) + len(pending)} tasks, "
              f"{time.time() - started:.0f} s", file=sys.stderr, flush=True)
        if r["returncode"] != 0:
            sys.exit(f"sim_eval_ray: {s} shard {k}/{a.shards} failed:\n{r['stderr_tail']}")
    with open(os.path.join(a.shard_dir, "tasks.json"), "w") as f:
        json.dump(sorted(done, key=lambda r: (r["scenario"], r["shard"])), f, indent=2)
    files = []
    for s in a.scenarios:
        name = os.path.splitext(os.path.basename(s))[0]
        files += [os.path.join(a.shard_dir, f"{name}.shard-{k}-of-{a.shards}.json") for k in range(1, a.shards + 1)]
    p = subprocess.run([os.path.abspath(a.binary), "merge", *files, "--reports", a.reports], capture_output=True, text=True)
    sys.stdout.write(p.stdout)
    sys.stderr.write(p.stderr)
    ray.shutdown()
    return p.returncode


if __name__ == "__main__":
    sys.exit(main())
