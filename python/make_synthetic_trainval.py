#!/usr/bin/env python3
"""Build a synthetic nuScenes v1.0-trainval data root from the v1.0-mini tables.

The result has the row counts of the real v1.0-trainval tables (850 scenes, 34,149 samples,
1,166,187 sample_annotation, 2,631,083 sample_data and ego_pose rows, 64,386 instances, 10,200
calibrated_sensor, 12 sensors, 68 logs, 4 maps, 23 categories, 8 attributes, 4 visibility
levels) in the official JSON schema and layout (one JSON array per table, written like the
official files: `indent=0`), so loaders can be timed on tables of the real size. The content is
made from the ten mini scenes:

* The 850 scenes carry the official train (700) and val (150) scene names, read from sim-eval's
  `src/data/splits.rs`; a name that is a mini scene replays that scene, every other name replays
  the mini scenes in turn. Each log replays one mini log (location, so the maps match).
* Every table row gets a fresh token (md5 of the seed and the row's place), every scene a time
  offset of its own (a week per log replica, a minute per scene within a log).
* Samples and annotations are the mini ones (trimmed to the target counts: some scenes lose
  their last sample, some instances are dropped, and the kept tracks are shortened to a
  contiguous window). The ego pose of every sample_data row is the mini LIDAR_TOP ego track
  interpolated at that row's time (held at the first pose before it).
* All 12 channels get sample_data rows at the nominal nuScenes rates: LIDAR_TOP 20 Hz (its key
  frames at the sample times), the 6 cameras 12 Hz and the 5 radars 13 Hz (key frame: the frame
  nearest each sample). The last few thousand rows that the target count asks for are sweeps
  just before each scene's first sample.
* Fields the mini tables lack are synthetic stand-ins, not measurements: camera/radar
  calibrations are nominal mountings (LIDAR_TOP keeps the mini calibration), annotation
  attributes come from the track speed, and visibility / num_lidar_pts / num_radar_pts from the
  distance to the ego vehicle.

Tables are written scene by scene (the 2.6M sample_data and ego_pose rows are never held in
memory together) into `<out>.partial`, which is renamed to `<out>` only when every table is
complete. The same seed and inputs give the same bytes.

Usage:
    python3 python/make_synthetic_trainval.py --out /work/synthetic-trainval \
        [--mini /path/to/nuscenes-mini] [--splits src/data/splits.rs] [--seed 0] [--force]

The mini data is CC BY-NC-SA: the output is derived from it and must stay outside the repo.
"""

from __future__ import annotations

import argparse
import bisect
import datetime as dt
import hashlib
import json
import math
import os
import re
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

VERSION = "v1.0-trainval"

# Row counts of the official nuScenes v1.0-trainval tables.
TARGET = {
    "scene": 850,
    "sample": 34_149,
    "sample_annotation": 1_166_187,
    "sample_data": 2_631_083,
    "ego_pose": 2_631_083,
    "instance": 64_386,
    "calibrated_sensor": 10_200,
    "sensor": 12,
    "log": 68,
    "map": 4,
    "category": 23,
    "attribute": 8,
    "visibility": 4,
}

# The 23 official categories; `index` is the nuScenes-lidarseg label index (1..23 in name order).
CATEGORIES = [
    "animal",
    "human.pedestrian.adult",
    "human.pedestrian.child",
    "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer",
    "human.pedestrian.stroller",
    "human.pedestrian.wheelchair",
    "movable_object.barrier",
    "movable_object.debris",
    "movable_object.pushable_pullable",
    "movable_object.trafficcone",
    "static_object.bicycle_rack",
    "vehicle.bicycle",
    "vehicle.bus.bendy",
    "vehicle.bus.rigid",
    "vehicle.car",
    "vehicle.construction",
    "vehicle.emergency.ambulance",
    "vehicle.emergency.police",
    "vehicle.motorcycle",
    "vehicle.trailer",
    "vehicle.truck",
]

ATTRIBUTES = [
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "pedestrian.moving",
]

# Official visibility levels (tokens "1".."4" as in nuScenes).
VISIBILITY = [
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
]

EGO_CHANNEL = "LIDAR_TOP"


@dataclass(frozen=True)
class Channel:
    name: str
    modality: str
    rate_hz: float
    fileformat: str
    ext: str
    width: int
    height: int
    # Nominal mounting (not nuScenes' measured calibration): position in the ego frame (m),
    # yaw of the sensor (deg) and, for cameras, the pinhole (fx = fy, cx, cy) in pixels.
    translation: tuple = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0
    pinhole: tuple | None = None


# The 12 nuScenes channels at their nominal rates: cameras 12 Hz, radars 13 Hz, lidar 20 Hz.
CHANNELS = [
    Channel("CAM_FRONT", "camera", 12.0, "jpg", "jpg", 1600, 900,
            (1.70, 0.02, 1.51), 0.0, (1266.4, 816.3, 491.5)),
    Channel("CAM_FRONT_RIGHT", "camera", 12.0, "jpg", "jpg", 1600, 900,
            (1.55, -0.49, 1.50), -55.0, (1260.8, 807.9, 495.3)),
    Channel("CAM_FRONT_LEFT", "camera", 12.0, "jpg", "jpg", 1600, 900,
            (1.52, 0.49, 1.51), 55.0, (1272.6, 826.6, 479.8)),
    Channel("CAM_BACK", "camera", 12.0, "jpg", "jpg", 1600, 900,
            (0.03, 0.00, 1.58), 180.0, (809.2, 829.2, 481.8)),
    Channel("CAM_BACK_LEFT", "camera", 12.0, "jpg", "jpg", 1600, 900,
            (1.04, 0.48, 1.56), 110.0, (1256.7, 792.1, 492.8)),
    Channel("CAM_BACK_RIGHT", "camera", 12.0, "jpg", "jpg", 1600, 900,
            (1.03, -0.48, 1.59), -110.0, (1259.5, 807.3, 501.2)),
    Channel("LIDAR_TOP", "lidar", 20.0, "pcd", "pcd.bin", 0, 0),
    Channel("RADAR_FRONT", "radar", 13.0, "pcd", "pcd", 0, 0, (3.41, 0.00, 0.50), 0.0),
    Channel("RADAR_FRONT_LEFT", "radar", 13.0, "pcd", "pcd", 0, 0, (2.42, 0.80, 0.78), 90.0),
    Channel("RADAR_FRONT_RIGHT", "radar", 13.0, "pcd", "pcd", 0, 0, (2.42, -0.80, 0.77), -90.0),
    Channel("RADAR_BACK_LEFT", "radar", 13.0, "pcd", "pcd", 0, 0, (-0.56, 0.61, 0.53), 180.0),
    Channel("RADAR_BACK_RIGHT", "radar", 13.0, "pcd", "pcd", 0, 0, (-0.56, -0.61, 0.53), 180.0),
]

# Vehicle prefix and fixed UTC offset of the synthetic log names, per location prefix.
LOG_STYLE = {"boston": ("n008", -4), "singapore": ("n015", 8)}

US = 1_000_000
WEEK_US = 7 * 24 * 3600 * US
SCENE_SPACING_US = 60 * US


class GenError(Exception):
    """Bad input or a target the mini data cannot reach; the message names the file or value."""


# ---------------------------------------------------------------------------------------------
# Reading the mini tables.


def read_table(tables: Path, name: str) -> list:
    path = tables / f"{name}.json"
    try:
        with open(path, encoding="utf-8") as f:
            rows = json.load(f)
    except FileNotFoundError:
        raise GenError(f"missing nuScenes table file {path}") from None
    except json.JSONDecodeError as e:
        raise GenError(f"{path}: not valid JSON: {e}") from None
    except OSError as e:
        raise GenError(f"cannot read {path}: {e}") from None
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise GenError(f"{path}: expected a JSON array of objects")
    return rows


def need(path: Path, row: dict, key: str, kind):
    """Field `key` of `row` with the given type, or an error naming file, row and field."""
    if key not in row:
        raise GenError(f"{path} row {row.get('token')!r}: missing field {key!r}")
    v = row[key]
    ok = isinstance(v, kind) and not (kind in (int, (int, float)) and isinstance(v, bool))
    if not ok:
        raise GenError(f"{path} row {row.get('token')!r}: field {key!r} has the wrong type: {v!r}")
    return v


def need_vec(path: Path, row: dict, key: str, n: int) -> list:
    v = need(path, row, key, list)
    if len(v) != n or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise GenError(f"{path} row {row.get('token')!r}: field {key!r} must be {n} numbers: {v!r}")
    if not all(math.isfinite(x) for x in v):
        raise GenError(f"{path} row {row.get('token')!r}: field {key!r} is not finite: {v!r}")
    return [float(x) for x in v]


def lookup(table: dict, token: str, path: Path, row: dict, key: str, other: str):
    try:
        return table[token]
    except KeyError:
        raise GenError(f"{path} row {row.get('token')!r}: {key} {token!r} is not in {other}") from None


@dataclass
class BaseTrack:
    category: str
    # (sample index, translation, size, rotation, speed m/s) in chain order
    anns: list


@dataclass
class BaseScene:
    name: str
    description: str
    location: str
    date: str
    sample_ts: list  # sample timestamps (us), in chain order
    ego_t: list  # LIDAR_TOP ego pose times (us), sorted
    ego_pose: list  # (translation, rotation) for ego_t
    lidar_calib: tuple  # (translation, rotation) of the mini LIDAR_TOP calibrated_sensor
    tracks: list = field(default_factory=list)
    map_filename: str = ""


def load_mini(mini_root: Path) -> tuple[list[BaseScene], dict[str, str]]:
    """The mini scenes, and the map filename of each location."""
    tables = mini_root / "v1.0-mini"
    if not tables.is_dir():
        raise GenError(f"no mini table folder {tables}")
    p = {n: tables / f"{n}.json" for n in
         ("scene", "sample", "sample_data", "ego_pose", "sample_annotation", "instance",
          "category", "log", "map", "sensor", "calibrated_sensor")}
    scenes = read_table(tables, "scene")
    samples = {need(p["sample"], r, "token", str): r for r in read_table(tables, "sample")}
    logs = {need(p["log"], r, "token", str): r for r in read_table(tables, "log")}
    cats = {need(p["category"], r, "token", str): need(p["category"], r, "name", str)
            for r in read_table(tables, "category")}
    for name in cats.values():
        if name not in CATEGORIES:
            raise GenError(f"{p['category']}: category {name!r} is not an official nuScenes category")
    sensors = {need(p["sensor"], r, "token", str): need(p["sensor"], r, "channel", str)
               for r in read_table(tables, "sensor")}
    calibs = {}
    for r in read_table(tables, "calibrated_sensor"):
        ch = lookup(sensors, need(p["calibrated_sensor"], r, "sensor_token", str),
                    p["calibrated_sensor"], r, "sensor_token", "sensor.json")
        calibs[need(p["calibrated_sensor"], r, "token", str)] = (
            ch, need_vec(p["calibrated_sensor"], r, "translation", 3),
            need_vec(p["calibrated_sensor"], r, "rotation", 4))
    ego = {}
    for r in read_table(tables, "ego_pose"):
        ego[need(p["ego_pose"], r, "token", str)] = (
            need(p["ego_pose"], r, "timestamp", int),
            need_vec(p["ego_pose"], r, "translation", 3),
            need_vec(p["ego_pose"], r, "rotation", 4))
    map_of_location = {}
    location_of_log = {t: need(p["log"], r, "location", str) for t, r in logs.items()}
    for r in read_table(tables, "map"):
        fn = need(p["map"], r, "filename", str)
        for lt in need(p["map"], r, "log_tokens", list):
            loc = lookup(location_of_log, lt, p["map"], r, "log_tokens entry", "log.json")
            if map_of_location.setdefault(loc, fn) != fn:
                raise GenError(f"{p['map']}: location {loc!r} has two map files")

    # Sample chains.
    sample_index = {}  # sample token -> (scene position, index in chain)
    base = []
    for si, s in enumerate(scenes):
        name = need(p["scene"], s, "name", str)
        log = lookup(logs, need(p["scene"], s, "log_token", str), p["scene"], s, "log_token", "log.json")
        loc = log["location"]
        if not any(loc.startswith(k) for k in LOG_STYLE):
            raise GenError(f"{p['log']} row {log['token']!r}: unknown location {loc!r}")
        if loc not in map_of_location:
            raise GenError(f"{p['map']}: no map row for location {loc!r} (scene {name})")
        ts = []
        tok = need(p["scene"], s, "first_sample_token", str)
        from_path, from_row, from_key = p["scene"], s, "first_sample_token"  # who links to `tok`
        while tok:
            r = lookup(samples, tok, from_path, from_row, from_key, "sample.json")
            if tok in sample_index:
                raise GenError(f"{p['sample']} row {tok!r}: sample chain of scene {name} loops")
            if need(p["sample"], r, "scene_token", str) != s["token"]:
                raise GenError(f"{p['sample']} row {tok!r}: scene_token is not scene {name}")
            sample_index[tok] = (si, len(ts))
            t = need(p["sample"], r, "timestamp", int)
            if ts and t <= ts[-1]:
                raise GenError(f"{p['sample']} row {tok!r}: timestamp {t} is not after the previous sample")
            ts.append(t)
            from_path, from_row, from_key = p["sample"], r, "next"
            tok = need(p["sample"], r, "next", str)
        if len(ts) < 2:
            raise GenError(f"{p['scene']} row {s['token']!r} ({name}): fewer than 2 samples")
        base.append(BaseScene(name, s.get("description", ""), loc,
                              need(p["log"], log, "date_captured", str), ts, [], [], None,
                              map_filename=map_of_location[loc]))

    # LIDAR_TOP ego track of each scene.
    tracks_ego = [dict() for _ in base]
    for r in read_table(tables, "sample_data"):
        cs = lookup(calibs, need(p["sample_data"], r, "calibrated_sensor_token", str), p["sample_data"], r,
                    "calibrated_sensor_token", "calibrated_sensor.json")
        if cs[0] != EGO_CHANNEL:
            continue
        si, _ = lookup(sample_index, need(p["sample_data"], r, "sample_token", str), p["sample_data"], r,
                       "sample_token", "sample.json")
        t, tr, rot = lookup(ego, need(p["sample_data"], r, "ego_pose_token", str), p["sample_data"], r,
                            "ego_pose_token", "ego_pose.json")
        tracks_ego[si][t] = (tr, rot)
        if base[si].lidar_calib is None:
            base[si].lidar_calib = (cs[1], cs[2])
    for b, e in zip(base, tracks_ego):
        if not e:
            raise GenError(f"{p['sample_data']}: scene {b.name} has no {EGO_CHANNEL} rows")
        b.ego_t = sorted(e)
        b.ego_pose = [e[t] for t in b.ego_t]

    # Annotation tracks per instance.
    anns = {}
    for r in read_table(tables, "sample_annotation"):
        anns[need(p["sample_annotation"], r, "token", str)] = r
    for r in read_table(tables, "instance"):
        cat = lookup(cats, need(p["instance"], r, "category_token", str), p["instance"], r,
                     "category_token", "category.json")
        tok = need(p["instance"], r, "first_annotation_token", str)
        track = []
        scene_of = None
        prev_row, prev_key = r, "first_annotation_token"
        while tok:
            a = lookup(anns, tok, p["instance"] if prev_row is r else p["sample_annotation"], prev_row, prev_key,
                       "sample_annotation.json")
            si, k = lookup(sample_index, need(p["sample_annotation"], a, "sample_token", str),
                           p["sample_annotation"], a, "sample_token", "sample.json")
            if scene_of is None:
                scene_of = si
            elif si != scene_of or k <= track[-1][0]:
                raise GenError(f"{p['sample_annotation']} row {tok!r}: annotation chain of instance "
                               f"{r['token']!r} leaves its scene or goes back in time")
            track.append([k, need_vec(p["sample_annotation"], a, "translation", 3),
                          need_vec(p["sample_annotation"], a, "size", 3),
                          need_vec(p["sample_annotation"], a, "rotation", 4), 0.0])
            prev_row, prev_key = a, "next"
            tok = need(p["sample_annotation"], a, "next", str)
        if not track:
            continue
        ts = base[scene_of].sample_ts
        for i, a in enumerate(track):
            lo, hi = track[max(i - 1, 0)], track[min(i + 1, len(track) - 1)]
            if lo is not hi:
                d = math.hypot(hi[1][0] - lo[1][0], hi[1][1] - lo[1][1])
                a[4] = d / ((ts[hi[0]] - ts[lo[0]]) / US)
        base[scene_of].tracks.append(BaseTrack(cat, [tuple(a) for a in track]))
    return base, map_of_location


def read_splits(path: Path) -> tuple[list[str], list[str]]:
    """The official train (700) and val (150) scene names from sim-eval's splits.rs."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise GenError(f"cannot read the split lists {path}: {e}") from None
    out = []
    for const, n in (("TRAIN", 700), ("VAL", 150)):
        m = re.search(r"pub const %s: \[&str; (\d+)\] = \[(.*?)\];" % const, text, re.S)
        if not m:
            raise GenError(f"{path}: no `pub const {const}: [&str; N]` array")
        names = re.findall(r'"([^"]*)"', m.group(2))
        if len(names) != n or int(m.group(1)) != n:
            raise GenError(f"{path}: {const} has {len(names)} names, expected {n}")
        bad = [s for s in names if not re.fullmatch(r"scene-\d{4}", s)]
        if bad:
            raise GenError(f"{path}: {const} has names that are not scene-NNNN: {bad[:3]}")
        out.append(names)
    both = set(out[0]) | set(out[1])
    if len(both) != 850:
        raise GenError(f"{path}: TRAIN and VAL overlap or repeat names ({len(both)} distinct, expected 850)")
    return out[0], out[1]


# ---------------------------------------------------------------------------------------------
# Deterministic choices: every choice is keyed by md5, so no RNG state and no Python-version
# dependence.


class Tokens:
    def __init__(self, seed: int):
        self.prefix = f"sim-eval synthetic trainval/{seed}/".encode()

    def tok(self, *parts) -> str:
        return hashlib.md5(self.prefix + "/".join(map(str, parts)).encode()).hexdigest()

    def key(self, *parts) -> int:
        return int(self.tok("choice", *parts)[:16], 16)


def quat_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def yaw_quat(deg: float):
    h = math.radians(deg) / 2.0
    return (math.cos(h), 0.0, 0.0, math.sin(h))


def nominal_calibration(ch: Channel, lidar_calib) -> tuple[list, list, list]:
    """(translation, rotation, camera_intrinsic) of a channel, rounded so no libm digit shows."""
    if ch.name == EGO_CHANNEL:
        return list(lidar_calib[0]), list(lidar_calib[1]), []
    q = yaw_quat(ch.yaw_deg)
    if ch.modality == "camera":
        # Optical frame (x right, y down, z forward) to the ego frame, then the mount's yaw.
        q = quat_mul(q, (0.5, -0.5, 0.5, -0.5))
    rot = [round(x, 12) + 0.0 for x in q]
    intr = []
    if ch.pinhole:
        f, cx, cy = ch.pinhole
        intr = [[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]]
    return list(ch.translation), rot, intr


# ---------------------------------------------------------------------------------------------
# Plan: which mini scene, log, samples, instances and frames each synthetic scene gets. Small
# (one entry per scene and per instance); the big tables are expanded from it while writing.


@dataclass
class Log:
    base: int  # index of the mini scene (and so mini log) it replays
    replica: int
    token: str
    location: str
    logfile: str
    date: str
    vehicle: str


@dataclass
class Scene:
    name: str
    base: int
    log: int
    offset_us: int
    n_samples: int
    token: str
    instances: list = field(default_factory=list)  # (global id, track index, start, length)
    lead: list = field(default_factory=list)  # extra leading frames per channel


def plan(base: list[BaseScene], train: list[str], val: list[str], tk: Tokens) -> tuple[list[Log], list[Scene]]:
    names = sorted(train + val)
    mini_pos = {b.name: i for i, b in enumerate(base)}
    nb = len(base)
    # Base of each scene: its own mini scene if it has one, else the mini scenes in turn.
    bases, rr = [], 0
    for n in names:
        if n in mini_pos:
            bases.append(mini_pos[n])
        else:
            bases.append(rr % nb)
            rr += 1

    # Logs: log j replays mini scene j % nb; a base's scenes fill its logs in name order.
    n_logs = TARGET["log"]
    logs_of = [[j for j in range(n_logs) if j % nb == b] for b in range(nb)]
    if any(not lo for lo in logs_of):
        raise GenError(f"{n_logs} logs cannot cover {nb} mini scenes")
    scenes_of = [[k for k in range(len(names)) if bases[k] == b] for b in range(nb)]
    log_of, pos_in_log = [0] * len(names), [0] * len(names)
    for b in range(nb):
        m, nl = len(scenes_of[b]), len(logs_of[b])
        for i, k in enumerate(scenes_of[b]):
            slot = i * nl // m
            log_of[k] = logs_of[b][slot]
            pos_in_log[k] = i - next(ii for ii in range(m) if ii * nl // m == slot)

    logs = []
    for j in range(n_logs):
        b = j % nb
        r = j // nb
        start = base[b].sample_ts[0] + r * WEEK_US
        vehicle, tz = next(v for k, v in LOG_STYLE.items() if base[b].location.startswith(k))
        local = dt.datetime(1970, 1, 1) + dt.timedelta(microseconds=start + tz * 3600 * US)
        logfile = f"{vehicle}-{local:%Y-%m-%d-%H-%M-%S}{'+' if tz >= 0 else '-'}{abs(tz):02d}00"
        logs.append(Log(b, r, tk.tok("log", j), base[b].location, logfile, f"{local:%Y-%m-%d}", vehicle))

    scenes = []
    for k, n in enumerate(names):
        b = bases[k]
        off = logs[log_of[k]].replica * WEEK_US + pos_in_log[k] * SCENE_SPACING_US
        scenes.append(Scene(n, b, log_of[k], off, len(base[b].sample_ts), tk.tok("scene", k)))

    # Samples: drop last samples (one per scene per round, scenes in key order) to the target.
    excess = sum(s.n_samples for s in scenes) - TARGET["sample"]
    if excess < 0:
        raise GenError(f"the mini scenes give {TARGET['sample'] + excess} samples, fewer than the "
                       f"{TARGET['sample']} asked for")
    order = sorted(range(len(scenes)), key=lambda k: tk.key("trim", k))
    while excess > 0:
        progressed = False
        for k in order:
            if excess == 0:
                break
            if scenes[k].n_samples > 2:
                scenes[k].n_samples -= 1
                excess -= 1
                progressed = True
        if not progressed:
            raise GenError("cannot trim samples to the target without scenes of fewer than 2 samples")

    # Instances: tracks cut to the scene's samples; drop instances (key order) to the target.
    cands = []  # [scene, track index, length]
    for k, s in enumerate(scenes):
        for ti, tr in enumerate(base[s.base].tracks):
            n = sum(1 for a in tr.anns if a[0] < s.n_samples)
            if n:
                cands.append([k, ti, n])
    drop = len(cands) - TARGET["instance"]
    if drop < 0:
        raise GenError(f"the mini instances give {len(cands)} instances, fewer than the "
                       f"{TARGET['instance']} asked for")
    dropped = set(sorted(range(len(cands)), key=lambda i: tk.key("drop", *cands[i][:2]))[:drop])
    kept = [c for i, c in enumerate(cands) if i not in dropped]

    # Annotations: shorten each kept track in proportion, then hand out the rest one by one.
    total = sum(c[2] for c in kept)
    want = TARGET["sample_annotation"]
    if total < want:
        raise GenError(f"the kept instances carry {total} annotations, fewer than the {want} asked for")
    length = [max(1, c[2] * want // total) for c in kept]
    diff = want - sum(length)
    order = sorted(range(len(kept)), key=lambda i: tk.key("grow", *kept[i][:2]))
    while diff != 0:
        progressed = False
        for i in order:
            if diff > 0 and length[i] < kept[i][2]:
                length[i] += 1
                diff -= 1
                progressed = True
            elif diff < 0 and length[i] > 1:
                length[i] -= 1
                diff += 1
                progressed = True
            if diff == 0:
                break
        if not progressed:
            raise GenError("cannot reach the annotation target")
    for g, (c, ln) in enumerate(zip(kept, length)):
        k, ti, n = c
        start = tk.key("window", k, ti) % (n - ln + 1)
        scenes[k].instances.append((g, ti, start, ln))

    # Frames: count them at the nominal rates, then add the rest as leading sweeps.
    base_frames = 0
    for k, s in enumerate(scenes):
        ts = sample_times(base[s.base], s)
        for c, ch in enumerate(CHANNELS):
            base_frames += len(channel_times(ts, ch, phase_frac(tk, k, c), 0)[0])
    extra = TARGET["sample_data"] - base_frames
    if extra < 0:
        raise GenError(f"the nominal sensor rates give {base_frames} sample_data rows, more than the "
                       f"{TARGET['sample_data']} asked for")
    slots = sorted(((k, c) for k in range(len(scenes)) for c in range(len(CHANNELS))),
                   key=lambda kc: tk.key("lead", *kc))
    per, rest = divmod(extra, len(slots))
    for s in scenes:
        s.lead = [per] * len(CHANNELS)
    for k, c in slots[:rest]:
        scenes[k].lead[c] += 1
    return logs, scenes


def sample_times(b: BaseScene, s: Scene) -> list[int]:
    return [t + s.offset_us for t in b.sample_ts[:s.n_samples]]


def phase_frac(tk: Tokens, k: int, c: int) -> float:
    """Where a free-running sensor's frame falls before the first sample, as a share of half a period."""
    return (tk.key("phase", k, c) % 1000) / 1000.0


def channel_times(ts: list[int], ch: Channel, phase: float, lead: int) -> tuple[list[int], list[int]]:
    """Frame times of one channel over a scene, and the frame index of each sample's key frame.

    LIDAR_TOP: key frames at the sample times and evenly spaced sweeps between them (50 ms).
    Cameras and radars run free at their rate; the key frame is the frame nearest each sample.
    `lead` more frames are put before the first sample. Frames end at the last key frame.
    """
    period = US / ch.rate_hz
    if ch.name == EGO_CHANNEL:
        times = [ts[0] - round((lead - j) * period) for j in range(lead)]
        keys = []
        for i in range(len(ts) - 1):
            keys.append(len(times))
            gap = ts[i + 1] - ts[i]
            m = max(1, round(gap / period))
            times.extend(ts[i] + round(j * gap / m) for j in range(m))
        keys.append(len(times))
        times.append(ts[-1])
        return times, keys
    first = ts[0] - round(phase * period / 2)
    idx = [round((t - first) / period) for t in ts]
    if any(b <= a for a, b in zip(idx, idx[1:])):
        raise GenError(f"two samples share one {ch.name} frame; samples are closer than {period:.0f} us")
    times = [first + round(j * period) for j in range(-lead, idx[-1] + 1)]
    return times, [i + lead for i in idx]


def ego_at(b: BaseScene, t_base: int):
    """The mini ego pose at base time `t_base`: linear in translation, nlerp in rotation."""
    i = bisect.bisect_right(b.ego_t, t_base) - 1
    if i < 0:
        return b.ego_pose[0]
    if i >= len(b.ego_t) - 1 or b.ego_t[i] == t_base:
        return b.ego_pose[i]
    t0, t1 = b.ego_t[i], b.ego_t[i + 1]
    a = (t_base - t0) / (t1 - t0)
    (p0, q0), (p1, q1) = b.ego_pose[i], b.ego_pose[i + 1]
    tr = [x + (y - x) * a for x, y in zip(p0, p1)]
    if sum(x * y for x, y in zip(q0, q1)) < 0:
        q1 = [-y for y in q1]
    q = [x + (y - x) * a for x, y in zip(q0, q1)]
    n = math.sqrt(sum(x * x for x in q))
    return tr, [x / n for x in q]


# ---------------------------------------------------------------------------------------------
# Writing, in the layout of the official files (json indent=0).


def fnum(x: float) -> str:
    return repr(float(x))


def fvec(v) -> str:
    if not v:
        return "[]"
    return "[\n" + ",\n".join(fnum(x) for x in v) + "\n]"


def jstr(s: str) -> str:
    return json.dumps(s)


class TableWriter:
    """Streams one JSON array, one object per `add`, and counts the rows."""

    def __init__(self, path: Path):
        self.path = path
        self.f = open(path, "w", encoding="utf-8", newline="\n", buffering=1 << 20)
        self.rows = 0
        self.f.write("[\n")

    def add_many(self, objs: list[str]):
        if not objs:
            return
        if self.rows:
            self.f.write(",\n")
        self.f.write(",\n".join(objs))
        self.rows += len(objs)

    def close(self):
        self.f.write("\n]" if self.rows else "]")
        self.f.close()


def obj(pairs) -> str:
    """An object as json.dumps(indent=0) writes it, from (key, already-encoded value) pairs."""
    return "{\n" + ",\n".join(f'"{k}": {v}' for k, v in pairs) + "\n}"


def write_small(path: Path, rows: list[dict]) -> int:
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        json.dump(rows, f, indent=0)
    return len(rows)


def attribute_of(category: str, speed: float, track_max_speed: float) -> str | None:
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return "cycle.with_rider" if speed > 1.0 else "cycle.without_rider"
    if category.startswith("vehicle."):
        if speed > 1.0:
            return "vehicle.moving"
        return "vehicle.stopped" if track_max_speed > 1.0 else "vehicle.parked"
    if category.startswith("human.pedestrian."):
        return "pedestrian.moving" if speed > 0.5 else "pedestrian.standing"
    return None


def sensor_counts(size, d: float) -> tuple[str, int, int]:
    """Synthetic visibility token, lidar and radar point counts from box size and distance."""
    area = max(size[0], size[1]) * size[2]
    dd = max(d, 1.0)
    lidar = int(6000.0 * area / (dd * dd) + 0.5)
    radar = int(8.0 * area / dd + 0.5) if d <= 100.0 else 0
    vis = "4" if d < 15.0 else "3" if d < 30.0 else "2" if d < 45.0 else "1"
    return vis, lidar, radar


def generate(mini_root: Path, splits: Path, out: Path, seed: int, force: bool) -> dict:
    t_start = time.perf_counter()
    repo = Path(__file__).resolve().parent.parent
    if out == repo or repo in out.parents:
        raise GenError(f"--out {out} is inside the repository {repo}; the data is CC BY-NC-SA and "
                       "must stay outside it")
    if out.exists() and not force:
        raise GenError(f"{out} exists; pass --force to replace it")
    base, map_of_location = load_mini(mini_root)
    train, val = read_splits(splits)
    tk = Tokens(seed)
    logs, scenes = plan(base, train, val, tk)

    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tables = tmp / VERSION
    tables.mkdir(parents=True)
    try:
        counts = write_root(mini_root, tables, base, map_of_location, logs, scenes, tk)
        for name, want in TARGET.items():
            if counts[name] != want:
                raise GenError(f"internal: wrote {counts[name]} {name} rows, expected {want}")
        manifest = {
            "what": "synthetic nuScenes v1.0-trainval tables made by sim-eval "
                    "python/make_synthetic_trainval.py from the v1.0-mini tables",
            "version": VERSION,
            "seed": seed,
            "mini_root": str(mini_root),
            "rows": counts,
        }
        (tmp / "synthetic.json").write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
        if out.exists():
            shutil.rmtree(out)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    manifest["seconds"] = round(time.perf_counter() - t_start, 1)
    manifest["out"] = str(out)
    return manifest


def write_root(mini_root, tables, base, map_of_location, logs, scenes, tk) -> dict:
    counts = {}
    root = tables.parent

    # Maps: link the mini geojson files (the data stays outside the repo).
    for loc, fn in sorted(map_of_location.items()):
        src = (mini_root / fn).resolve()
        if not src.is_file():
            raise GenError(f"map file {mini_root / fn} (location {loc}) does not exist")
        dst = root / fn
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(src, dst)

    cat_tok = {n: tk.tok("category", n) for n in CATEGORIES}
    att_tok = {n: tk.tok("attribute", n) for n in ATTRIBUTES}
    sensor_tok = [tk.tok("sensor", ch.name) for ch in CHANNELS]
    counts["category"] = write_small(tables / "category.json", [
        {"token": cat_tok[n], "name": n, "description": "", "index": i + 1} for i, n in enumerate(CATEGORIES)])
    counts["attribute"] = write_small(tables / "attribute.json", [
        {"token": att_tok[n], "name": n, "description": ""} for n in ATTRIBUTES])
    counts["visibility"] = write_small(tables / "visibility.json", [
        {"description": d, "token": t, "level": lv} for t, lv, d in VISIBILITY])
    counts["sensor"] = write_small(tables / "sensor.json", [
        {"token": sensor_tok[c], "channel": ch.name, "modality": ch.modality} for c, ch in enumerate(CHANNELS)])
    counts["log"] = write_small(tables / "log.json", [
        {"token": lg.token, "logfile": lg.logfile, "vehicle": lg.vehicle, "date_captured": lg.date,
         "location": lg.location} for lg in logs])
    counts["map"] = write_small(tables / "map.json", [
        {"category": "drivable_area", "token": tk.tok("map", loc), "filename": fn,
         "log_tokens": [lg.token for lg in logs if lg.location == loc]}
        for loc, fn in sorted(map_of_location.items())])

    calib_rows = []
    for k, s in enumerate(scenes):
        for c, ch in enumerate(CHANNELS):
            tr, rot, intr = nominal_calibration(ch, base[s.base].lidar_calib)
            calib_rows.append({"token": tk.tok("cs", k, c), "sensor_token": sensor_tok[c],
                               "translation": tr, "rotation": rot, "camera_intrinsic": intr})
    counts["calibrated_sensor"] = write_small(tables / "calibrated_sensor.json", calib_rows)
    del calib_rows

    scene_rows, sample_rows, inst_rows = [], [], []
    w_sd = TableWriter(tables / "sample_data.json")
    w_ep = TableWriter(tables / "ego_pose.json")
    w_sa = TableWriter(tables / "sample_annotation.json")
    try:
        for k, s in enumerate(scenes):
            b = base[s.base]
            lg = logs[s.log]
            ts = sample_times(b, s)
            n = len(ts)
            st = [tk.tok("sample", k, i) for i in range(n)]
            scene_rows.append({"token": s.token, "log_token": lg.token, "nbr_samples": n,
                               "first_sample_token": st[0], "last_sample_token": st[-1], "name": s.name,
                               "description": f"synthetic replay of mini {b.name}"})
            for i in range(n):
                sample_rows.append({"token": st[i], "timestamp": ts[i], "prev": st[i - 1] if i else "",
                                    "next": st[i + 1] if i + 1 < n else "", "scene_token": s.token})

            # sample_data and ego_pose, channel by channel.
            sd_objs, ep_objs = [], []
            for c, ch in enumerate(CHANNELS):
                times, keys = channel_times(ts, ch, phase_frac(tk, k, c), s.lead[c])
                m = len(times)
                sd_tok = [tk.tok("sd", k, c, j) for j in range(m)]
                cs_tok = jstr(tk.tok("cs", k, c))
                key_of = {j: i for i, j in enumerate(keys)}
                nxt = 0  # index of the first sample whose key frame is at or after frame j
                for j, t in enumerate(times):
                    while keys[nxt] < j:
                        nxt += 1
                    is_key = key_of.get(j) is not None
                    ep_tok = tk.tok("ep", k, c, j)
                    folder = "samples" if is_key else "sweeps"
                    fn = f"{folder}/{ch.name}/{lg.logfile}__{ch.name}__{t}.{ch.ext}"
                    sd_objs.append(obj((
                        ("token", jstr(sd_tok[j])),
                        ("sample_token", jstr(st[nxt])),
                        ("ego_pose_token", jstr(ep_tok)),
                        ("calibrated_sensor_token", cs_tok),
                        ("timestamp", str(t)),
                        ("fileformat", jstr(ch.fileformat)),
                        ("is_key_frame", "true" if is_key else "false"),
                        ("height", str(ch.height)),
                        ("width", str(ch.width)),
                        ("filename", jstr(fn)),
                        ("prev", jstr(sd_tok[j - 1] if j else "")),
                        ("next", jstr(sd_tok[j + 1] if j + 1 < m else "")),
                    )))
                    tr, rot = ego_at(b, t - s.offset_us)
                    ep_objs.append(obj((
                        ("token", jstr(ep_tok)),
                        ("timestamp", str(t)),
                        ("rotation", fvec(rot)),
                        ("translation", fvec(tr)),
                    )))
            w_sd.add_many(sd_objs)
            w_ep.add_many(ep_objs)
            del sd_objs, ep_objs

            # Instances and their annotation windows.
            ego_xy = [ego_at(b, t - s.offset_us)[0] for t in ts]
            sa_objs = []
            for g, ti, start, ln in s.instances:
                tr_ = b.tracks[ti]
                window = [a for a in tr_.anns if a[0] < n][start:start + ln]
                vmax = max(a[4] for a in tr_.anns)
                at = [tk.tok("ann", g, j) for j in range(ln)]
                inst_tok = tk.tok("inst", g)
                inst_rows.append({"token": inst_tok, "category_token": cat_tok[tr_.category],
                                  "nbr_annotations": ln, "first_annotation_token": at[0],
                                  "last_annotation_token": at[-1]})
                for j, (si, trn, size, rot, speed) in enumerate(window):
                    attr = attribute_of(tr_.category, speed, vmax)
                    e = ego_xy[si]
                    vis, nl, nr = sensor_counts(size, math.hypot(trn[0] - e[0], trn[1] - e[1]))
                    sa_objs.append(obj((
                        ("token", jstr(at[j])),
                        ("sample_token", jstr(st[si])),
                        ("instance_token", jstr(inst_tok)),
                        ("visibility_token", jstr(vis)),
                        ("attribute_tokens", "[\n" + jstr(att_tok[attr]) + "\n]" if attr else "[]"),
                        ("translation", fvec(trn)),
                        ("size", fvec(size)),
                        ("rotation", fvec(rot)),
                        ("prev", jstr(at[j - 1] if j else "")),
                        ("next", jstr(at[j + 1] if j + 1 < ln else "")),
                        ("num_lidar_pts", str(nl)),
                        ("num_radar_pts", str(nr)),
                    )))
            w_sa.add_many(sa_objs)
            del sa_objs
    finally:
        for w in (w_sd, w_ep, w_sa):
            w.close()
    counts["sample_data"], counts["ego_pose"], counts["sample_annotation"] = w_sd.rows, w_ep.rows, w_sa.rows
    counts["scene"] = write_small(tables / "scene.json", scene_rows)
    counts["sample"] = write_small(tables / "sample.json", sample_rows)
    counts["instance"] = write_small(tables / "instance.json", inst_rows)
    return {name: counts[name] for name in TARGET}


def main(argv=None) -> int:
    here = Path(__file__).resolve().parent
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, type=Path, help="data root to create (outside the repo)")
    ap.add_argument("--mini", type=Path,
                    default=Path(os.environ.get("NUSCENES_DATAROOT", "/work/shared/data/nuscenes-mini")),
                    help="nuScenes mini data root holding v1.0-mini/ and maps/ (default: $NUSCENES_DATAROOT)")
    ap.add_argument("--splits", type=Path, default=here.parent / "src" / "data" / "splits.rs",
                    help="sim-eval's splits.rs with the official TRAIN and VAL scene names")
    ap.add_argument("--seed", type=int, default=0, help="seed of the tokens and the choices (default 0)")
    ap.add_argument("--force", action="store_true", help="replace --out if it exists")
    args = ap.parse_args(argv)
    try:
        manifest = generate(args.mini.resolve(), args.splits, args.out.resolve(), args.seed, args.force)
    except GenError as e:
        print(f"make_synthetic_trainval: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # e.g. a full disk while writing; the partial output is already removed
        print(f"make_synthetic_trainval: error: {e}", file=sys.stderr)
        return 1
    print(json.dumps(manifest))
    return 0


if __name__ == "__main__":
    sys.exit(main())
