"""sim-eval's reader for ScenarioNet scenario pickles (called from Rust through pyo3).

ScenarioNet (https://github.com/metadriverse/scenarionet) stores one driving scenario per
pickle: a dict with ``metadata``, ``tracks``, ``map_features`` and ``dynamic_map_states``
whose leaves are numpy arrays. This module opens such files and hands back plain Python
values only (dicts, lists, str, float, int, None), so the Rust side never sees numpy. All the
interpretation (times, keyframes, agent classes, lanes) happens in ``src/data/scenarionet.rs``;
this module only checks the structure and flattens the arrays.

Pickles can run code when they are loaded. The unpickler here therefore only resolves the
few globals that ScenarioNet files contain (numpy arrays, dtypes and scalars, plain
containers, and MetaDrive's ``ScenarioDescription`` dict subclass, read as a dict) and
refuses anything else. Set ``SIM_EVAL_SCENARIONET_UNSAFE_PICKLE=1`` to fall back to plain
``pickle.load`` for files you trust that need more.

Errors are raised as ``ScenarioNetError`` with a message that says what is wrong; the Rust
caller adds the file name.
"""

import os
import pickle

import numpy as np

SUMMARY_FILE = "dataset_summary.pkl"
MAPPING_FILE = "dataset_mapping.pkl"
UNSAFE_ENV = "SIM_EVAL_SCENARIONET_UNSAFE_PICKLE"

# The state arrays every track must have, and those giving the box size.
_REQUIRED_STATE = ("position", "heading", "valid")
_SIZE_STATE = ("width", "length", "height")


class ScenarioNetError(ValueError):
    """A file that is not a (well-formed) ScenarioNet scenario."""


class _ScenarioDescription(dict):
    """Stand-in for metadrive's ``ScenarioDescription`` (a dict subclass) in old pickles."""


_NUMPY_CORE = ("numpy.core.multiarray", "numpy._core.multiarray")
_NUMPY_NUMERIC = ("numpy.core.numeric", "numpy._core.numeric")
_BUILTINS = {
    "set", "frozenset", "complex", "slice", "range", "bytearray", "bytes", "list",
    "dict", "tuple", "bool", "int", "float", "str",
}


class _SafeUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module in _NUMPY_CORE and name in ("_reconstruct", "scalar"):
            return super().find_class(module, name)
        if module in _NUMPY_NUMERIC and name == "_frombuffer":
            return super().find_class(module, name)
        if module == "numpy" and name in ("ndarray", "dtype"):
            return getattr(np, name)
        if module == "numpy.dtypes" and name.endswith("DType"):
            return super().find_class(module, name)
        if module == "builtins" and name in _BUILTINS:
            return super().find_class(module, name)
        if module == "collections" and name in ("OrderedDict", "defaultdict"):
            return super().find_class(module, name)
        if module == "_codecs" and name == "encode":
            return super().find_class(module, name)
        if module == "copyreg" and name in ("_reconstructor", "__newobj__"):
            return super().find_class(module, name)
        if name == "ScenarioDescription" and ("metadrive" in module or "scenarionet" in module):
            return _ScenarioDescription
        raise pickle.UnpicklingError(
            f"the pickle refers to {module}.{name}, which is neither a numpy array nor a plain "
            f"container; sim-eval does not run arbitrary pickle code (set {UNSAFE_ENV}=1 to "
            f"load files you trust with plain pickle.load)"
        )


def _unpickle(path):
    with open(path, "rb") as f:
        if os.environ.get(UNSAFE_ENV, "") not in ("", "0"):
            return pickle.load(f)
        try:
            return _SafeUnpickler(f).load()
        except pickle.UnpicklingError:
            raise
        except (EOFError, ValueError, TypeError, KeyError, IndexError, AttributeError) as e:
            raise pickle.UnpicklingError(f"not a readable pickle ({type(e).__name__}: {e})") from None


def scenario_files(folder):
    """The scenario files of a ScenarioNet dataset folder, as paths.

    With ``dataset_summary.pkl`` (what ScenarioNet's converters write): its keys are the
    scenario file names, found under the sub-folder that ``dataset_mapping.pkl`` names for
    each (ScenarioNet's combined datasets); without it: every ``*.pkl`` in the folder other
    than the summary and mapping files.
    """
    summary_path = os.path.join(folder, SUMMARY_FILE)
    if os.path.isfile(summary_path):
        summary = _unpickle(summary_path)
        if not isinstance(summary, dict):
            raise ScenarioNetError(f"{summary_path} is not a dict of scenario file names")
        mapping_path = os.path.join(folder, MAPPING_FILE)
        mapping = _unpickle(mapping_path) if os.path.isfile(mapping_path) else {}
        if not isinstance(mapping, dict):
            raise ScenarioNetError(f"{mapping_path} is not a dict of file name -> sub-folder")
        out = []
        for name in summary:
            p = os.path.join(folder, str(mapping.get(name, "")), str(name))
            if not os.path.isfile(p):
                raise ScenarioNetError(f"{summary_path} lists {name}, but {p} does not exist")
            out.append(p)
        return sorted(out)
    return sorted(
        os.path.join(folder, n)
        for n in os.listdir(folder)
        if n.endswith(".pkl") and n not in (SUMMARY_FILE, MAPPING_FILE)
        and os.path.isfile(os.path.join(folder, n))
    )


def _kind(obj):
    if isinstance(obj, np.ndarray):
        return f"a numpy array of shape {obj.shape}"
    return f"a {type(obj).__name__}"


def _steps(arr, what, track, cols=None):
    """``arr`` as a float array of T rows (and ``cols`` columns when given, else 1-D)."""
    a = np.asarray(arr)
    if a.dtype == object or a.ndim == 0:
        raise ScenarioNetError(f"track {track!r}: state {what!r} is {_kind(arr)}, expected an array per step")
    a = a.astype(np.float64)
    if cols is None:
        if a.ndim == 2 and a.shape[1] == 1:
            a = a[:, 0]
        if a.ndim != 1:
            raise ScenarioNetError(f"track {track!r}: state {what!r} has shape {a.shape}, expected (T,) or (T, 1)")
    elif a.ndim != 2 or a.shape[1] < cols:
        raise ScenarioNetError(f"track {track!r}: state {what!r} has shape {a.shape}, expected (T, {cols}) or (T, 3)")
    return a


def _track(tid, track, n_steps):
    if not isinstance(track, dict):
        raise ScenarioNetError(f"track {tid!r} is {_kind(track)}, expected a dict with 'type' and 'state'")
    state = track.get("state")
    if not isinstance(state, dict):
        raise ScenarioNetError(f"track {tid!r} has no 'state' dict")
    missing = [k for k in _REQUIRED_STATE + _SIZE_STATE if k not in state]
    if missing:
        raise ScenarioNetError(f"track {tid!r}: state lacks {', '.join(repr(m) for m in missing)}")
    pos = _steps(state["position"], "position", tid, cols=2)
    arrays = {"position": pos}
    for k in ("heading", "valid") + _SIZE_STATE:
        arrays[k] = _steps(state[k], k, tid)
    lengths = {k: len(v) for k, v in arrays.items()}
    if len(set(lengths.values())) != 1:
        detail = ", ".join(f"{k} {n}" for k, n in lengths.items())
        raise ScenarioNetError(f"track {tid!r}: state arrays have mismatched lengths ({detail})")
    n = len(pos)
    if n_steps is not None and n != n_steps:
        raise ScenarioNetError(
            f"track {tid!r} has {n} steps but the scenario has {n_steps} (metadata.ts / length)"
        )
    valid = arrays["valid"] > 0.5
    steps = np.nonzero(valid)[0]
    meta = track.get("metadata")
    category = meta.get("type") if isinstance(meta, dict) else None
    first = int(steps[0]) if len(steps) else None
    size = (
        [float(arrays[k][first]) for k in _SIZE_STATE] if first is not None else [0.0, 0.0, 0.0]
    )
    return n, {
        "id": str(tid),
        "type": str(track.get("type", "")),
        "category": None if category is None else str(category),
        "steps": steps.tolist(),
        "x": pos[steps, 0].tolist(),
        "y": pos[steps, 1].tolist(),
        "heading": arrays["heading"][steps].tolist(),
        "size": size,
    }


def _width(fid, feature):
    """A lane's ``width`` in each layout ScenarioNet writes, as ``(width, width_lr)``.

    ``(N, 2)`` (the Waymo conversion: per point, the distances from the centre line to the left
    and to the right boundary) gives ``width_lr``, a list of ``[left, right]``; ``(N,)`` or
    ``(N, 1)`` (one full width per point) and a scalar (one full width) give ``width``, a list of
    full widths; no ``width`` gives ``(None, None)``. The Rust side checks the values and reduces
    them to one width per lane.
    """
    w = feature.get("width")
    if w is None:
        return None, None
    try:
        a = np.asarray(w, dtype=np.float64)
    except (TypeError, ValueError):
        raise ScenarioNetError(f"map feature {fid!r}: width is {_kind(w)}, expected numbers") from None
    if a.ndim == 0:
        return [float(a)], None
    if a.ndim == 1 or (a.ndim == 2 and a.shape[1] == 1):
        return a.reshape(-1).tolist(), None
    if a.ndim == 2 and a.shape[1] == 2:
        return None, a.tolist()
    raise ScenarioNetError(
        f"map feature {fid!r}: width has shape {a.shape}, expected a scalar, (N,), (N, 1) or "
        f"(N, 2) (distances to the left and right boundary)"
    )


def _polyline(fid, feature):
    pl = np.asarray(feature.get("polyline"), dtype=np.float64)
    if pl.ndim != 2 or pl.shape[1] < 2:
        raise ScenarioNetError(f"map feature {fid!r}: polyline has shape {pl.shape}, expected (N, 2) or (N, 3)")
    pl = pl[:, :2]
    return pl[np.all(np.isfinite(pl), axis=1)].tolist()


def _is_road_line(t):
    return t.startswith("ROAD_LINE") or t.startswith("ROAD_EDGE") or t.startswith("BOUNDARY")


def load_scenario(path):
    """One scenario file as plain values (see the Rust ``RawScenario``)."""
    data = _unpickle(path)
    if not isinstance(data, dict):
        raise ScenarioNetError(
            f"not a ScenarioNet scenario: the pickle holds {_kind(data)}, expected a dict with "
            f"'metadata' and 'tracks'"
        )
    missing = [k for k in ("metadata", "tracks") if k not in data]
    if missing:
        keys = ", ".join(repr(k) for k in list(data)[:12])
        raise ScenarioNetError(
            f"not a ScenarioNet scenario: the dict has no {' or '.join(repr(m) for m in missing)} "
            f"(keys present: {keys or 'none'})"
        )
    meta, tracks = data["metadata"], data["tracks"]
    if not isinstance(meta, dict):
        raise ScenarioNetError(f"not a ScenarioNet scenario: 'metadata' is {_kind(meta)}, expected a dict")
    if not isinstance(tracks, dict):
        raise ScenarioNetError(f"not a ScenarioNet scenario: 'tracks' is {_kind(tracks)}, expected a dict")
    sdc = meta.get("sdc_id")
    if sdc is None:
        raise ScenarioNetError("metadata has no 'sdc_id' (the id of the ego track)")
    if sdc not in tracks:
        sdc_s = str(sdc)
        if sdc_s in tracks:
            sdc = sdc_s
        else:
            raise ScenarioNetError(f"metadata.sdc_id {sdc!r} is not one of the {len(tracks)} tracks")

    ts = meta.get("ts")
    sample_rate = meta.get("sample_rate")
    sample_rate = None if sample_rate is None else float(sample_rate)
    n_steps = None
    if ts is not None:
        ts = np.asarray(ts, dtype=np.float64).ravel()
        n_steps = len(ts)
    elif data.get("length") is not None:
        n_steps = int(data["length"])

    out_tracks = []
    for tid, tr in tracks.items():
        n, t = _track(tid, tr, n_steps)
        n_steps = n if n_steps is None else n_steps
        out_tracks.append(t)
    if ts is None:
        if sample_rate is None or not sample_rate > 0:
            raise ScenarioNetError("metadata has neither 'ts' nor a positive 'sample_rate'")
        ts = np.arange(n_steps or 0) * sample_rate

    lanes, lines = [], []
    feats = data.get("map_features") or {}
    if not isinstance(feats, dict):
        raise ScenarioNetError(f"'map_features' is {_kind(feats)}, expected a dict")
    for fid, f in feats.items():
        if not isinstance(f, dict):
            continue
        t = str(f.get("type", ""))
        if "polyline" not in f:
            continue
        if t.startswith("LANE"):
            pts = _polyline(fid, f)
            if pts:
                width, width_lr = _width(fid, f)
                lanes.append({
                    "id": str(fid), "type": t, "polyline": pts, "width": width, "width_lr": width_lr,
                })
        elif _is_road_line(t):
            pts = _polyline(fid, f)
            if pts:
                lines.append({"id": str(fid), "type": t, "polyline": pts})

    sid = data.get("id", meta.get("scenario_id", meta.get("id")))
    return {
        "id": "" if sid is None else str(sid),
        "token": str(meta.get("scenario_token") or sid or ""),
        "location": str(meta.get("map") or meta.get("map_name") or meta.get("city") or ""),
        "dataset": "" if meta.get("dataset") is None else str(meta["dataset"]),
        "ts": ts.tolist(),
        "sample_rate": sample_rate,
        "sdc_id": str(sdc),
        "tracks": out_tracks,
        "lanes": lanes,
        "road_lines": lines,
    }
