#!/usr/bin/env python3
"""Time the official nuscenes-devkit loading a nuScenes data root, and check lookups on it.

Prints one JSON line on stdout:

    {"tool": "nuscenes-devkit", "devkit_version": ..., "dataroot": ..., "version": ...,
     "load_tables_s": ..., "reverse_index_s": ..., "total_s": ..., "peak_rss_bytes": ...,
     "rss_before_bytes": ..., "rows": {table: count}, "loadavg_before": [1, 5, 15 min],
     "loadavg_after": [...], "checks": {...}}

* load_tables_s: wall time of the devkit's 13 `__load_table__` calls (json.load of each table);
* reverse_index_s: wall time of its `__make_reverse_index__`;
* total_s: wall time of the whole `NuScenes(version, dataroot, verbose=True)` constructor;
* peak_rss_bytes: the process's peak resident set (VmHWM), which the load dominates;
* checks: counts of the lookups made after the timing (every scene's sample chain, each
  sample's key-frame sample_data / ego_pose / calibrated_sensor, every annotation and instance
  chain, `get_sample_data`, and for v1.0-trainval the official train/val split names).
  A failed check is an error (exit 1, no JSON); `--no-checks` skips them.

The devkit's own progress lines go to stderr. Needs the devkit installed
(`pip install -r python/devkit-requirements.txt`, in a venv outside the repo).

Usage: bench_devkit_load.py --dataroot PATH [--version v1.0-trainval] [--no-checks]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import resource
import sys
import time

TABLES = ["category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
          "log", "scene", "sample", "sample_data", "sample_annotation", "map"]


class BenchError(Exception):
    pass


def proc_status_bytes(field: str) -> int | None:
    """A `kB` field of /proc/self/status (VmRSS, VmHWM) in bytes, or None where there is none."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def peak_rss_bytes() -> int:
    hwm = proc_status_bytes("VmHWM")
    if hwm is not None:
        return hwm
    # ru_maxrss is in KiB on Linux, in bytes on macOS.
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r if sys.platform == "darwin" else r * 1024


def check(cond: bool, what: str):
    if not cond:
        raise BenchError(f"check failed: {what}")


def run_checks(nusc, version: str) -> dict:
    """Walk the tables through the devkit's lookups; raises BenchError on the first mismatch."""
    channels = {s["channel"] for s in nusc.sensor}
    n_samples = n_keyframes = n_anns = 0
    for scene in nusc.scene:
        tok, prev, count = scene["first_sample_token"], "", 0
        while tok:
            sample = nusc.get("sample", tok)
            check(sample["scene_token"] == scene["token"], f"sample {tok} is in scene {scene['name']}")
            check(sample["prev"] == prev, f"sample {tok}: prev is {prev!r}")
            check(set(sample["data"]) == channels,
                  f"sample {tok} has key frames for {sorted(sample['data'])}, not all of {sorted(channels)}")
            for ch, sd_tok in sample["data"].items():
                sd = nusc.get("sample_data", sd_tok)
                check(sd["sample_token"] == tok and sd["is_key_frame"] and sd["channel"] == ch,
                      f"sample_data {sd_tok} is the {ch} key frame of sample {tok}")
                nusc.get("ego_pose", sd["ego_pose_token"])
                nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
                n_keyframes += 1
            for ann_tok in sample["anns"]:
                check(nusc.get("sample_annotation", ann_tok)["sample_token"] == tok,
                      f"annotation {ann_tok} is in sample {tok}")
            n_anns += len(sample["anns"])
            prev, tok = tok, sample["next"]
            count += 1
        check(count == scene["nbr_samples"], f"scene {scene['name']}: {count} samples, nbr_samples "
              f"{scene['nbr_samples']}")
        check(prev == scene["last_sample_token"], f"scene {scene['name']}: last sample is {prev}")
        nusc.get("log", scene["log_token"])
        n_samples += count
    check(n_samples == len(nusc.sample), f"the scenes' chains hold {n_samples} of {len(nusc.sample)} samples")
    check(n_anns == len(nusc.sample_annotation),
          f"the samples list {n_anns} of {len(nusc.sample_annotation)} annotations")

    n_chain = 0
    for inst in nusc.instance:
        tok, count, last = inst["first_annotation_token"], 0, ""
        while tok:
            ann = nusc.get("sample_annotation", tok)
            check(ann["instance_token"] == inst["token"], f"annotation {tok} is of instance {inst['token']}")
            last, tok = tok, ann["next"]
            count += 1
        check(count == inst["nbr_annotations"] and last == inst["last_annotation_token"],
              f"instance {inst['token']}: chain of {count} annotations ending {last}")
        nusc.get("category", inst["category_token"])
        n_chain += count
    check(n_chain == len(nusc.sample_annotation),
          f"the instances' chains hold {n_chain} of {len(nusc.sample_annotation)} annotations")

    # One full devkit lookup with boxes moved into the sensor frame (no sensor file is read).
    first = nusc.get("sample", nusc.scene[0]["first_sample_token"])
    lidar = first["data"].get("LIDAR_TOP")
    check(lidar is not None, "the first sample has a LIDAR_TOP key frame")
    _, boxes, _ = nusc.get_sample_data(lidar)
    check(len(boxes) == len(first["anns"]), "get_sample_data gives a box per annotation of the sample")

    out = {"scenes": len(nusc.scene), "samples_walked": n_samples, "key_frames_looked_up": n_keyframes,
           "annotations_walked": n_chain, "instances_walked": len(nusc.instance)}
    if version == "v1.0-trainval":
        from nuscenes.utils.splits import create_splits_scenes

        splits = create_splits_scenes()
        for split in ("train", "val"):
            found = 0
            for name in splits[split]:
                found += len(nusc.field2token("scene", "name", name)) == 1
            check(found == len(splits[split]), f"{found} of the {len(splits[split])} {split} scene names")
            out[f"{split}_scenes_found"] = found
    return out


def bench(dataroot: str, version: str, do_checks: bool) -> dict:
    table_root = os.path.join(dataroot, version)
    if not os.path.isdir(table_root):
        raise BenchError(f"no table folder {table_root} (--dataroot {dataroot!r}, --version {version!r})")
    missing = [t for t in TABLES if not os.path.isfile(os.path.join(table_root, t + ".json"))]
    if missing:
        raise BenchError(f"missing nuScenes table file(s) in {table_root}: "
                         + ", ".join(t + ".json" for t in missing))
    try:
        from importlib.metadata import version as pkg_version

        from nuscenes.nuscenes import NuScenes
    except ImportError as e:
        raise BenchError(f"cannot import the nuscenes-devkit ({e}); install python/devkit-requirements.txt "
                         "in a venv outside the repo and run this script with its python") from None

    timings = {"tables": 0.0, "reverse": 0.0}

    class TimedNuScenes(NuScenes):
        def __load_table__(self, table_name):
            t = time.perf_counter()
            try:
                return super().__load_table__(table_name)
            finally:
                timings["tables"] += time.perf_counter() - t

        def __make_reverse_index__(self, verbose):
            t = time.perf_counter()
            try:
                return super().__make_reverse_index__(verbose)
            finally:
                timings["reverse"] += time.perf_counter() - t

    load_before = list(os.getloadavg())
    rss_before = proc_status_bytes("VmRSS")
    with contextlib.redirect_stdout(sys.stderr):
        t0 = time.perf_counter()
        try:
            nusc = TimedNuScenes(version=version, dataroot=dataroot, verbose=True)
        except Exception as e:  # the devkit asserts and raises KeyError on bad tables
            raise BenchError(f"the devkit failed to load {table_root}: {type(e).__name__}: {e}") from None
        total = time.perf_counter() - t0
    peak = peak_rss_bytes()
    load_after = list(os.getloadavg())
    result = {
        "tool": "nuscenes-devkit",
        "devkit_version": pkg_version("nuscenes-devkit"),
        "python": platform.python_version(),
        "dataroot": os.path.abspath(dataroot),
        "version": version,
        "load_tables_s": round(timings["tables"], 3),
        "reverse_index_s": round(timings["reverse"], 3),
        "total_s": round(total, 3),
        "peak_rss_bytes": peak,
        "rss_before_bytes": rss_before,
        "rows": {t: len(getattr(nusc, t)) for t in TABLES},
        "loadavg_before": [round(x, 2) for x in load_before],
        "loadavg_after": [round(x, 2) for x in load_after],
        "cpus": os.cpu_count(),
    }
    if do_checks:
        try:
            result["checks"] = run_checks(nusc, version)
        except (KeyError, IndexError) as e:
            raise BenchError(f"check failed: lookup of a missing token {e}") from None
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataroot", required=True, help="nuScenes data root (holds <version>/ and maps/)")
    ap.add_argument("--version", default="v1.0-trainval", help="table folder, e.g. v1.0-trainval or v1.0-mini")
    ap.add_argument("--no-checks", action="store_true", help="only time the load; skip the lookup checks")
    args = ap.parse_args(argv)
    try:
        result = bench(args.dataroot, args.version, not args.no_checks)
    except BenchError as e:
        print(f"bench_devkit_load: error: {e}", file=sys.stderr)
        return 1
    sys.stdout.write(json.dumps(result) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
