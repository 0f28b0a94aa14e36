"""Thin bridge between sim-eval (Rust, through pyo3) and highway-env.

Everything here only drives the environment and reads its state back as plain Python
floats, lists and dicts; metrics, control and resampling live on the Rust side
(``src/sim/highway/``). ``expert_plan`` answers "what would the IDM/MOBIL expert do from
here" on a deep copy, leaving the environment as it was.

Coordinates are highway-env's world frame, read as a mathematical (x, y) frame: the
heading is the angle from +x towards +y and a positive steering angle increases it,
so "positive = counter-clockwise = left" as in sim-eval (highway-env's screen draws y
downwards, which mirrors the picture, not the maths).

The environment is made with ``policy_frequency = simulation_frequency`` so that one
``step`` advances exactly one simulation frame (the Rust side chooses when to replan and
sets the action at every frame), and with an empty observation (the bridge reads the
state it needs directly).
"""

from __future__ import annotations

import copy
import hashlib
import math
import os
import random
import warnings

# Headless: highway-env imports pygame even without rendering.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import gymnasium as gym  # noqa: E402
import highway_env  # noqa: E402,F401  (registers the environments)
import numpy as np  # noqa: E402
from highway_env.envs.merge_env import MergeEnv  # noqa: E402
from highway_env.envs.roundabout_env import RoundaboutEnv  # noqa: E402
from highway_env.road.lane import StraightLane  # noqa: E402
from highway_env.vehicle.objects import Landmark  # noqa: E402
from highway_env.road.road import Road  # noqa: E402
from highway_env.vehicle.behavior import IDMVehicle  # noqa: E402


def _scalar_action_rewards(cls) -> None:
    """merge-v0 and roundabout-v0 compute a reward term ``action in [0, 2]`` that only works
    for discrete actions: with ContinuousAction (a 2-vector) it raises at every ``reset``
    and ``step``. The bridge never uses rewards, so their ``_rewards`` sees ``None`` in
    place of a vector action (the term is then ``False``); nothing else changes."""
    original = cls._rewards
    if getattr(original, "_sim_eval_patched", False):
        return

    def _rewards(self, action):
        if isinstance(action, np.ndarray) and action.size != 1:
            action = None
        return original(self, action)

    _rewards._sim_eval_patched = True
    cls._rewards = _rewards


for _cls in (MergeEnv, RoundaboutEnv):
    _scalar_action_rewards(_cls)

# Spacing of the samples of a curved lane centre line, metres.
LANE_SAMPLE_M = 2.0

# Longest look-ahead ``expert_plan`` accepts, seconds (bounds the time one query can take).
EXPERT_MAX_HORIZON_S = 60.0


class Handle:
    """One environment and the bookkeeping the bridge needs."""

    def __init__(self, env, env_id: str):
        self.env = env
        self.env_id = env_id
        self.next_id = 0
        self.expert = False
        # The ego's speed at reset: the target speed of the expert run's IDM (IDMVehicle
        # defaults it to the speed it is made at), given to every queried expert too.
        self.expert_target_speed = None

    @property
    def base(self):
        return self.env.unwrapped


def make(env_id: str, config: dict, seed: int) -> Handle:
    """A headless environment with a ContinuousAction ego, one simulation frame per step.

    ``config`` keys (all optional): simulation_frequency, lanes_count, vehicles_count,
    duration; anything else is passed to highway-env as is.
    """
    cfg = dict(config)
    sim_f = int(cfg.get("simulation_frequency", 10))
    cfg["simulation_frequency"] = sim_f
    cfg["policy_frequency"] = sim_f
    cfg["action"] = {"type": "ContinuousAction"}
    # The bridge reads the state itself; highway-env's default Kinematics observation
    # (pandas) would cost about two thirds of every frame. It uses no randomness, so the
    # episodes are the same either way.
    cfg.setdefault("observation", {"type": "AttributesObservation", "attributes": []})
    h = Handle(_gym_make(env_id, cfg), env_id)
    reset(h, seed)
    return h


def _gym_make(env_id: str, cfg: dict):
    with warnings.catch_warnings():
        # merge-v0 / roundabout-v0 are "out of date" for gymnasium's registry; they are the
        # versions sim-eval pins.
        warnings.simplefilter("ignore", DeprecationWarning)
        return gym.make(env_id, config=cfg, render_mode=None, disable_env_checker=True)


def _vid(h: Handle, v) -> int:
    """A stable id per vehicle: the order in which the bridge first saw it."""
    i = getattr(v, "_sim_eval_id", None)
    if i is None:
        i = h.next_id
        h.next_id += 1
        v._sim_eval_id = i
    return i


def state(h: Handle) -> dict:
    """The ego and its surroundings now, as plain Python values."""
    base = h.base
    ego = base.vehicle
    road = base.road
    net = road.network
    lane_index = net.get_closest_lane_index(ego.position, ego.heading)
    lane = net.get_lane(lane_index)
    s, r = lane.local_coordinates(ego.position)
    neighbours = []
    for v in road.vehicles:
        if v is ego:
            continue
        neighbours.append(
            (
                _vid(h, v),
                float(v.position[0]),
                float(v.position[1]),
                float(v.heading),
                float(v.speed),
                float(v.LENGTH),
                float(v.WIDTH),
            )
        )
    return {
        "time": float(base.time),
        "x": float(ego.position[0]),
        "y": float(ego.position[1]),
        "heading": float(ego.heading),
        "speed": float(ego.speed),
        "length": float(ego.LENGTH),
        "width": float(ego.WIDTH),
        "crashed": bool(ego.crashed),
        "on_road": bool(ego.on_road),
        "lane_index": [str(lane_index[0]), str(lane_index[1]), int(lane_index[2])],
        "lane_offset": float(r),
        "lane_heading": float(lane.heading_at(s)),
        "neighbours": neighbours,
    }


def reset(h: Handle, seed: int) -> dict:
    """Reset to the episode of ``seed`` (a fresh road and traffic; the ego is not the IDM)."""
    h.env.reset(seed=int(seed))
    h.env.action_space.seed(int(seed))
    h.next_id = 0
    h.expert = False
    h.expert_target_speed = float(h.base.vehicle.speed)
    for v in h.base.road.vehicles:
        _vid(h, v)
    return state(h)


def use_idm_expert(h: Handle) -> dict:
    """Replace the ego by an IDM/MOBIL vehicle at the same state; ``step`` then ignores
    its action and the IDM drives. The road's seeded ``np_random`` is used for its route
    choices, as for every other vehicle."""
    base = h.base
    road = base.road
    ego = base.vehicle
    idm = IDMVehicle(road, ego.position, heading=ego.heading, speed=ego.speed)
    idm._sim_eval_id = getattr(ego, "_sim_eval_id", None)
    road.vehicles[road.vehicles.index(ego)] = idm
    base.controlled_vehicles[0] = idm
    h.expert = True
    return state(h)


def step(h: Handle, accel_norm: float, steer_norm: float) -> dict:
    """One simulation frame with the normalised action ([-1, 1] each, clipped by
    highway-env: acceleration [-5, 5] m/s², steering [-pi/4, pi/4] rad)."""
    h.env.step(np.array([accel_norm, steer_norm], dtype=np.float64))
    return state(h)


def _expert_copy(h: Handle):
    """A deep copy of the environment whose ego is a fresh IDM/MOBIL vehicle in the ego's
    state (position, heading, speed), with the expert run's target speed (the ego's speed
    at reset; left to its default, the IDM would keep whatever speed the ego has slowed
    to). At reset this is the vehicle ``use_idm_expert`` makes. The copy has its own road,
    vehicles and random generator (``AbstractEnv.__deepcopy__`` copies everything but the
    viewer), so nothing done to it reaches ``h``."""
    c = copy.deepcopy(h.base)
    road = c.road
    ego = c.vehicle
    idm = IDMVehicle(
        road,
        ego.position,
        heading=ego.heading,
        speed=ego.speed,
        target_speed=h.expert_target_speed,
    )
    road.vehicles[road.vehicles.index(ego)] = idm
    c.controlled_vehicles[0] = idm
    return c


def _check_plan_args(horizon_s, every_s) -> int:
    """The number of samples of a look-ahead, or a ValueError naming the bad value."""
    for name, v in (("horizon_s", horizon_s), ("every_s", every_s)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"expert_plan: {name} must be a finite number of seconds, got {v!r}")
        if v <= 0:
            raise ValueError(f"expert_plan: {name} must be > 0 s, got {v!r}")
    if horizon_s > EXPERT_MAX_HORIZON_S:
        raise ValueError(
            f"expert_plan: horizon_s must be at most {EXPERT_MAX_HORIZON_S} s, got {horizon_s!r}"
        )
    if every_s > horizon_s:
        raise ValueError(
            f"expert_plan: every_s ({every_s!r} s) must not exceed horizon_s ({horizon_s!r} s)"
        )
    n = round(horizon_s / every_s)
    if abs(n * every_s - horizon_s) > 1e-9 * horizon_s:
        raise ValueError(
            f"expert_plan: horizon_s ({horizon_s!r} s) must be a whole multiple of every_s "
            f"({every_s!r} s)"
        )
    return n


def _lane_offset(net, x: float, y: float, heading: float) -> float:
    p = np.array([x, y])
    lane = net.get_lane(net.get_closest_lane_index(p, heading))
    return float(lane.local_coordinates(p)[1])


def _wrap(a: float) -> float:
    """An angle in (-pi, pi], as sim-eval's ``wrap_angle`` (unchanged when already in it)."""
    if -math.pi < a <= math.pi:
        return a
    r = math.fmod(a + math.pi, 2.0 * math.pi)
    if r < 0.0:
        r += 2.0 * math.pi
    r -= math.pi
    if r <= -math.pi:
        r += 2.0 * math.pi
    return r


class _LaneCoordinateCache:
    """Lane classes whose ``local_coordinates`` remembers its answers by the position's
    bytes, for the lanes of an expert query's road copy. ``local_coordinates`` is a pure
    function of the lane's constants and the position, so a remembered answer is the one
    the lane would compute again, bit for bit; it pays because IDM/MOBIL asks
    ``Road.neighbour_vehicles`` about every vehicle on every lane several times per frame
    (in highway-env 1.12.1 about 90% of those projections repeat one already made in the
    same frame). ``isinstance`` checks still see the lane's own class (a subclass)."""

    _classes: dict = {}

    @classmethod
    def lane(cls, lane):
        sub = cls._classes.get(type(lane))
        if sub is None:
            sub = cls._subclass(type(lane))
            cls._classes[type(lane)] = sub
        c = object.__new__(sub)
        # The lane's arrays are shared, never written (lanes are static in highway-env).
        c.__dict__.update(lane.__dict__)
        c._sim_eval_lc = {}
        return c

    @staticmethod
    def _subclass(base):
        compute = base.local_coordinates

        def local_coordinates(self, position):
            if (
                type(position) is np.ndarray
                and position.dtype == np.float64
                and position.shape == (2,)
            ):
                key = position.tobytes()
                r = self._sim_eval_lc.get(key)
                if r is None:
                    r = compute(self, position)
                    self._sim_eval_lc[key] = r
                return r
            return compute(self, position)

        return type(base.__name__, (base,), {"local_coordinates": local_coordinates})


def _neighbour_lane_table(road, lane_index, lane):
    """The vehicles and objects ``Road.neighbour_vehicles`` (highway-env 1.12.1) matches on
    ``lane_index``, in its order, each with its longitudinal coordinate in that lane's
    frame: for each entry of ``road.vehicles + road.objects`` but landmarks, the first of
    the lane and (with ``neighbour_vehicles_connected_lanes``) its connected lanes that it
    is on (margin 1 m), with that lane's offset. Its code, with the per-vehicle part taken
    out of the loop: the table does not depend on which vehicle asks."""
    lanes_offsets = [(lane, 0)]
    if road.neighbour_vehicles_connected_lanes:
        _from, _to, _id = lane_index
        for next_lanes in road.network.graph.get(_to, {}).values():
            if _id < len(next_lanes):
                lanes_offsets.append((next_lanes[_id], lane.length))
            elif next_lanes:
                lanes_offsets.append((next_lanes[0], lane.length))
        for to_dict in road.network.graph.values():
            if _from in to_dict:
                prev_lanes = to_dict[_from]
                if _id < len(prev_lanes):
                    prev_lane = prev_lanes[_id]
                elif prev_lanes:
                    prev_lane = prev_lanes[0]
                else:
                    continue
                lanes_offsets.append((prev_lane, -prev_lane.length))
    table = []
    for v in road.vehicles + road.objects:
        if isinstance(v, Landmark):
            continue
        for search_lane, offset in lanes_offsets:
            s_v, lat_v = search_lane.local_coordinates(v.position)
            if not search_lane.on_lane(v.position, s_v, lat_v, margin=1):
                continue
            s_v += offset
            table.append((v, s_v))
            break
    return table


class _ExpertRoad(Road):
    """The road of an expert query's copy: ``neighbour_vehicles`` answers from a table per
    lane (``_neighbour_lane_table``) built once per frame instead of projecting every
    vehicle on the lane at every call. The table holds between two ``step``s, when no
    position moves (``act`` only chooses actions), so every answer is the one
    ``Road.neighbour_vehicles`` gives, the same vehicle object, ties included."""

    def neighbour_vehicles(self, vehicle, lane_index=None):
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        if type(lane_index) is not tuple or len(lane_index) != 3:
            return Road.neighbour_vehicles(self, vehicle, lane_index)
        lane = self.network.get_lane(lane_index)
        s = lane.local_coordinates(vehicle.position)[0]
        table = self._sim_eval_tables.get(lane_index)
        if table is None:
            table = _neighbour_lane_table(self, lane_index, lane)
            self._sim_eval_tables[lane_index] = table
        s_front = s_rear = None
        v_front = v_rear = None
        for v, s_v in table:
            if v is vehicle:
                continue
            if s <= s_v and (s_front is None or s_v <= s_front):
                s_front = s_v
                v_front = v
            if s_v < s and (s_rear is None or s_v > s_rear):
                s_rear = s_v
                v_rear = v
        return v_front, v_rear

    def step(self, dt: float) -> None:
        self._sim_eval_tables.clear()
        Road.step(self, dt)
        self._sim_eval_tables.clear()


def _simulates_by_road_only(base) -> bool:
    """Whether ``env.step`` of this environment's class is highway-env's ``AbstractEnv.step``
    with its ``_simulate`` (true of every env_id sim-eval accepts): then a frame changes the
    road only through ``action_type.act``, ``road.act`` and ``road.step``."""
    from highway_env.envs.common.abstract import AbstractEnv

    cls = type(base)
    return cls.step is AbstractEnv.step and cls._simulate is AbstractEnv._simulate


def _expert_road(h: Handle):
    """The road of ``_expert_copy`` without the rest of the environment: a deep copy of the
    road and its vehicles, objects and random generator, whose lanes are copies of the
    (static) lanes with a coordinate cache (``_LaneCoordinateCache``), and whose ego is a
    fresh IDM/MOBIL vehicle in the ego's state with the expert run's target speed. Returns
    (road, idm)."""
    base = h.base
    memo = {}
    for to_dict in base.road.network.graph.values():
        for lane_list in to_dict.values():
            for lane in lane_list:
                memo[id(lane)] = _LaneCoordinateCache.lane(lane)
    road = copy.deepcopy(base.road, memo)
    ego = memo[id(base.vehicle)]
    idm = IDMVehicle(
        road,
        ego.position,
        heading=ego.heading,
        speed=ego.speed,
        target_speed=h.expert_target_speed,
    )
    road.vehicles[road.vehicles.index(ego)] = idm
    if type(road) is Road:
        road.__class__ = _ExpertRoad
        road._sim_eval_tables = {}
    return road, idm


def _frame_of(v) -> tuple:
    """What a query reads of the expert vehicle each frame: x, y, heading, speed, crashed."""
    return (
        float(v.position[0]),
        float(v.position[1]),
        float(v.heading),
        float(v.speed),
        bool(v.crashed),
    )


def _expert_frames(h: Handle, n_frames: int):
    """The IDM expert's (x, y, heading, speed, crashed) now and after each of ``n_frames``
    simulation frames, stepping only a copy of the road: per frame what
    ``AbstractEnv._simulate`` does when policy_frequency = simulation_frequency (one frame
    per ``env.step``, as ``make`` sets it): ``action_type.act`` (whose controlled vehicle
    is the IDM, which ignores the action but decides again), ``road.act()``,
    ``road.step(1 / simulation_frequency)``; the observation, reward and termination that
    ``env.step`` also computes change nothing and are skipped. Equal bit for bit to
    ``_expert_frames_reference`` (tests/highway.rs checks it)."""
    base = h.base
    if not _simulates_by_road_only(base):
        return _expert_frames_reference(h, n_frames)
    cfg = base.config
    sim_f = cfg["simulation_frequency"]
    if cfg["policy_frequency"] != sim_f or cfg["manual_control"]:
        raise ValueError(
            f"expert_plan: the environment steps {sim_f} // {cfg['policy_frequency']} "
            f"frames per step (manual_control {cfg['manual_control']}); the bridge makes it "
            "with policy_frequency = simulation_frequency"
        )
    speed_range = getattr(base.action_type, "speed_range", None)
    road, idm = _expert_road(h)
    dt = 1 / sim_f

    frames = [_frame_of(idm)]
    for _ in range(n_frames):
        # action_type.act(action): ContinuousAction.get_action sets the speed range on the
        # controlled vehicle when it has one, and IDMVehicle.act ignores the action.
        if speed_range:
            idm.MIN_SPEED, idm.MAX_SPEED = speed_range
        idm.act()
        road.act()
        road.step(dt)
        frames.append(_frame_of(idm))
    return frames


def _expert_frames_reference(h: Handle, n_frames: int):
    """``_expert_frames`` the slow way, kept as the reference the fast one is tested
    against: a deep copy of the whole environment (``_expert_copy``) stepped with
    ``env.step`` (the IDM ignores the action), exactly as the expert run of
    ``use_idm_expert`` + ``step`` is. Checks that every ``env.step`` advanced one frame."""
    c = _expert_copy(h)
    idm = c.vehicle

    frames = [_frame_of(idm)]
    action = np.zeros(2)
    steps0 = c.steps
    for _ in range(n_frames):
        c.step(action)
        frames.append(_frame_of(idm))
    if c.steps - steps0 != n_frames:
        raise ValueError(
            f"expert_plan: {n_frames} env.step calls advanced {c.steps - steps0} simulation "
            "frames; the bridge needs one frame per step"
        )
    return frames


def expert_plan(h: Handle, horizon_s: float = 3.0, every_s: float = 0.5) -> list:
    """What the IDM/MOBIL expert would do from the current state, without changing ``h``.

    On a copy of the road (``_expert_road``), the ego is replaced by a fresh
    ``IDMVehicle`` in its state (with the expert run's target speed), and the copy is
    stepped (``_expert_frames``) exactly as the expert run of ``use_idm_expert`` + ``step``
    is, for ceil(horizon_s * simulation_frequency) frames. Returns one dict per sample at
    every_s, 2 every_s, ... horizon_s after the current frame: ``t`` (seconds after now),
    ``x``, ``y`` (highway-env's world frame, the box centre, as ``state``), ``heading``,
    ``speed``, ``crashed`` and ``lane_offset`` (from the closest lane's centre line, left
    positive). A sample between two frames (at 15 Hz, every 0.5 s falls halfway) is their
    linear interpolation, heading along the shorter arc, as sim-eval resamples frames.

    ``h``, its environment and every random generator are left as they were: the copy has
    its own generator (and highway-env 1.12.1's IDM draws nothing once made anyway).
    """
    return _expert_samples(h, horizon_s, every_s, _expert_frames)


def expert_plan_reference(h: Handle, horizon_s: float = 3.0, every_s: float = 0.5) -> list:
    """``expert_plan`` through ``_expert_frames_reference`` (a whole-environment copy stepped
    with ``env.step``): the reference the fast path is tested against, bit for bit."""
    return _expert_samples(h, horizon_s, every_s, _expert_frames_reference)


def _expert_samples(h: Handle, horizon_s, every_s, frames_of) -> list:
    n = _check_plan_args(horizon_s, every_s)
    sim_f = int(h.base.config["simulation_frequency"])
    n_frames = int(math.ceil(horizon_s * sim_f - 1e-9))
    frames = frames_of(h, n_frames)
    net = h.base.road.network
    out = []
    for j in range(1, n + 1):
        t = j * every_s
        f = t * sim_f
        k = min(int(math.floor(f + 1e-9)), n_frames)
        s = f - k
        if s <= 1e-9 or k == n_frames:
            x, y, heading, speed, crashed = frames[k]
        else:
            a, b = frames[k], frames[k + 1]
            x = a[0] + (b[0] - a[0]) * s
            y = a[1] + (b[1] - a[1]) * s
            heading = _wrap(a[2] + _wrap(b[2] - a[2]) * s)
            speed = a[3] + (b[3] - a[3]) * s
            crashed = a[4]
        out.append(
            {
                "t": float(t),
                "x": x,
                "y": y,
                "heading": heading,
                "speed": speed,
                "crashed": crashed,
                "lane_offset": _lane_offset(net, x, y, heading),
            }
        )
    return out


def _generator_state(g) -> str:
    if isinstance(g, np.random.Generator):
        return repr(g.bit_generator.state)
    if isinstance(g, np.random.RandomState):
        return _legacy_state(g.get_state())
    return f"no generator ({type(g).__name__})"


def _legacy_state(st) -> str:
    name, keys, pos, has_gauss, gauss = st
    return f"{name}:{keys.tobytes().hex()}:{pos}:{has_gauss}:{gauss!r}"


def rng_fingerprint(h: Handle) -> str:
    """A hash of every random generator an episode could draw from: the env's
    ``np_random``, the road's, the action space's, numpy's global one and Python's
    ``random`` (for checking that a query leaves them as they were)."""
    base = h.base
    parts = [
        _generator_state(base.np_random),
        _generator_state(base.road.np_random),
        _generator_state(h.env.action_space.np_random),
        _legacy_state(np.random.get_state()),
        repr(random.getstate()),
    ]
    return hashlib.sha256("|".join(parts).encode()).hexdigest()


def lanes(h: Handle) -> list:
    """Lane centre lines of the road network as polylines [[x, y], ...]: straight lanes
    by their two end points, curved ones every ``LANE_SAMPLE_M`` metres."""
    out = []
    net = h.base.road.network
    for _from, to_dict in net.graph.items():
        for _to, lane_list in to_dict.items():
            for lane in lane_list:
                length = float(lane.length)
                if isinstance(lane, StraightLane):
                    ss = [0.0, length]
                else:
                    n = max(2, int(np.ceil(length / LANE_SAMPLE_M)) + 1)
                    ss = list(np.linspace(0.0, length, n))
                pts = []
                for s in ss:
                    p = lane.position(float(s), 0.0)
                    pts.append([float(p[0]), float(p[1])])
                out.append(pts)
    return out


def close(h: Handle) -> None:
    h.env.close()


def bench_pure_python(
    env_id: str, config: dict, seed: int, n_steps: int, policy_frequency: int | None = None
) -> dict:
    """Reference timing: ``env.step`` called from pure Python, zero action, nothing read
    back, resetting on a crash. With ``policy_frequency`` None the environment is the one
    ``make`` builds (one frame per step); otherwise highway-env's own policy-rate stepping
    (simulation_frequency // policy_frequency frames per step)."""
    import time

    if policy_frequency is None:
        env = make(env_id, config, seed).env
    else:
        cfg = dict(config)
        cfg["policy_frequency"] = int(policy_frequency)
        cfg["action"] = {"type": "ContinuousAction"}
        env = _gym_make(env_id, cfg)
        env.reset(seed=int(seed))
    action = np.zeros(2)
    t0 = time.perf_counter()
    for _ in range(n_steps):
        _, _, terminated, _, _ = env.step(action)
        if terminated:
            env.reset(seed=int(seed))
    dt = time.perf_counter() - t0
    env.close()
    return {"steps": n_steps, "seconds": dt}
