"""SUMO FCD output -> the trajectory table, so that characters of SUMO-driven vehicles can be estimated.

Any SUMO run on a ring or roundabout scenario with ``--fcd-output FILE`` will do (docs/inference.md lists what is
checked; a roundabout's net is read with its scenario folder, as ``character-rl scenario roundabout`` writes it).
From every time step's vehicles (lane, lane position, speed) this rebuilds the ring positions, the six-neighbour
observations of every vehicle and who its neighbours are (:func:`character_rl.env.observation.ring_neighbours`),
and the observed actions. SUMO's FCD carries no vehicle lengths: all vehicles are taken to be
``vehicle_length_m`` long (SUMO's default passenger car, 5 m). The observer model is the env the policy was
trained in (``env``, from the policy's metadata; without it :class:`~character_rl.env.core.EnvConfig`'s defaults).
"""

from __future__ import annotations

import functools
import gzip
import math
import warnings
import xml.etree.ElementTree as ET
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from character_rl.env.config import EnvConfig
from character_rl.env.lane_history import LaneHistory
from character_rl.env.neighbours_kernel import lane_graph_neighbours
from character_rl.env.network import ROUTE_HORIZON
from character_rl.env.observation import ring_neighbours
from character_rl.scenario import Scenario, kind_of, load
from character_rl.scenario.lane_graph import LaneGraph
from character_rl.scenario.ring import RingGeometry, RingScenario
from character_rl.scenario.roundabout import RoundaboutScenario
from character_rl.trajectories.drive import Recording, lane_changes
from character_rl.trajectories.schema import (
    STEP_TOLERANCE_S,
    TrajectoryMeta,
    check_step_length,
    check_target_velocities,
    validate_trajectories,
)
from character_rl.trajectories.table import recording_frame, trajectory_meta

_VEHICLE_ATTRIBUTES = ("id", "lane", "pos", "speed")


def _number(text: str | None, what: str, path: Path) -> float:
    """``text`` as a finite number; anything else is a ValueError naming the file and ``what`` it is."""
    try:
        value = float(text) if text is not None else math.nan
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise ValueError(f"fcd: {path}: {what} is {text!r}; it must be a finite number")
    return value


def _vehicle(v: ET.Element, time: str | None, path: Path) -> tuple[str, str, float, float]:
    """(id, lane id, lane position m, speed m/s) of one ``<vehicle>``; a missing or non-numeric attribute is
    named with the vehicle and the time."""
    a = v.attrib
    if missing := [name for name in _VEHICLE_ATTRIBUTES if name not in a]:
        raise ValueError(f"fcd: {path}: a <vehicle> at time {time} lacks the attribute(s) {missing}; need "
                         f"{list(_VEHICLE_ATTRIBUTES)} (SUMO's --fcd-output writes them)")
    if "_" not in a["lane"] or not a["lane"].rsplit("_", 1)[1].isdigit():
        raise ValueError(f"fcd: {path}: vehicle {a['id']!r} at time {time}: lane {a['lane']!r} is not "
                         "'<edge>_<index>' with an integer index")
    pos, speed = (_number(a[name], f"vehicle {a['id']!r} at time {time}: {name}", path) for name in ("pos", "speed"))
    return a["id"], a["lane"], pos, speed


def _check_step(step: list[tuple[str, str, float, float]], lanes: np.ndarray, time: float, path: Path,
                geometry: RingGeometry, v_max_mps: float) -> None:
    """Every vehicle of one time step on one of the ring's lanes, at a speed in [0, v_max] (m/s): the policy's
    inputs are speeds over v_max, and the observer model caps speeds there."""
    if (off_ring := lanes >= geometry.n_lanes).any():
        i = int(np.argmax(off_ring))
        raise ValueError(f"fcd: {path}: vehicle {step[i][0]!r} at time {time:g}: lane {step[i][1]!r}: the index "
                         f"must be in 0..{geometry.n_lanes - 1} (the ring has {geometry.n_lanes} lanes)")
    _check_speeds(step, time, path, v_max_mps)


def _check_speeds(step: list[tuple[str, str, float, float]], time: float, path: Path, v_max_mps: float) -> None:
    """Every vehicle of one time step at a speed in [0, v_max] (m/s)."""
    speeds = np.array([v[3] for v in step])
    if (out_of_range := (speeds < 0.0) | (speeds > v_max_mps + 1e-6)).any():
        i = int(np.argmax(out_of_range))
        raise ValueError(f"fcd: {path}: vehicle {step[i][0]!r} at time {time:g}: speed {speeds[i]:g} m/s must be "
                         f"in [0, v_max = {v_max_mps:g}]; SUMO drives above a lane's limit by a vType's "
                         "speedFactor/speedDev: give every vType speedFactor=\"1\" speedDev=\"0\"")


def _parse(path: Path) -> tuple[np.ndarray, list[list[tuple[str, str, float, float]]]]:
    """(times [T], per step the (id, lane id, lane position m, speed m/s) of every vehicle); ``.gz`` is read
    compressed."""
    times: list[float] = []
    steps: list[list[tuple[str, str, float, float]]] = []
    opener = gzip.open if path.name.lower().endswith(".gz") else open
    try:
        with opener(path, "rb") as source:
            for _, elem in ET.iterparse(source, events=("end",)):
                if elem.tag == "timestep":
                    times.append(_number(elem.get("time"), f"the time of <timestep> {len(times) + 1}", path))
                    steps.append([_vehicle(v, elem.get("time"), path) for v in elem.iter("vehicle")])
                    elem.clear()
    except (ET.ParseError, gzip.BadGzipFile, EOFError) as exc:
        raise ValueError(f"fcd: {path} is not valid XML ({exc})") from exc
    if len(times) < 2:
        raise ValueError(f"fcd: {path} has {len(times)} time step(s); need at least 2 (is it SUMO --fcd-output?)")
    return np.asarray(times), steps


def _time_step(times: np.ndarray, path: Path, env: EnvConfig) -> float:
    """The FCD file's step (s): evenly spaced, and the step the policy was trained with (``env``)."""
    dt = np.diff(times)
    if dt.min() <= 0 or np.ptp(dt) > STEP_TOLERANCE_S:
        raise ValueError(f"fcd: {path} must have evenly spaced time steps (found steps {np.unique(dt.round(6))[:5]})")
    check_step_length(float(dt[0]), env.step_length_s, f"fcd: {path}",
                      f"run SUMO with --step-length {env.step_length_s:g}")
    return float(dt[0])


def read_fcd(path: str | Path, net: str | Path, env: EnvConfig | None = None, v_target_mps: float | None = None,
             vehicle_length_m: float = 5.0) -> tuple[pd.DataFrame, TrajectoryMeta]:
    """The trajectory table (episode 0, truth unknown) and its metadata from an FCD file on ring ``net``.

    ``env``: the env the policy was trained in (module docstring; None: the defaults), whose speed scale v_max
    must be the speed limit of ``net`` (the policy's inputs are speeds over it, and the observer caps speeds at
    it); ``v_target_mps``: the v* every vehicle is given (default: ``env``'s)."""
    path, net = Path(path), Path(net)
    env = env or EnvConfig()
    for field, p in (("fcd", path), ("net (--net)", net)):
        if not p.exists():
            raise ValueError(f"{field}: file not found: {p}")
    v_target_mps = env.v_target_mps if v_target_mps is None else v_target_mps
    check_target_velocities(v_target_mps, env.v_max_mps, "target velocity (--target-velocity)")
    if (net.parent / "scenario.json").exists() and kind_of(net.parent) == "roundabout":
        return _read_network_fcd(path, load(net.parent), env, v_target_mps, vehicle_length_m)
    ring = RingScenario.from_net(net)
    ring.check(env, "fcd", traffic=False)  # the speed scale; the vehicles are the file's
    geometry = ring.geometry
    sensing_range_m = env.sensing_range_m or geometry.length_m
    times, steps = _parse(path)
    dt = _time_step(times, path, env)
    ids = sorted({v[0] for step in steps for v in step})
    index = {vid: i for i, vid in enumerate(ids)}
    obs = np.full((len(times), len(ids), 14), np.nan)
    neighbours = np.full((len(times), len(ids), 6), -1, dtype=np.int64)
    for t, step in enumerate(steps):
        if not step:
            continue
        edges, lanes = zip(*(lane.rsplit("_", 1) for _, lane, _, _ in step), strict=True)
        unknown = set(edges) - set(geometry.edges)
        if unknown:
            hint = (" (junction-internal lanes: build the net with netconvert --no-internal-links, as character-rl "
                    "scenario ring does)" if any(e.startswith(":") for e in unknown) else "")
            raise ValueError(f"fcd: vehicles on edges {sorted(unknown)[:3]} that are not part of the ring {net}{hint}")
        lane_index = np.array(lanes, dtype=np.int64)
        _check_step(step, lane_index, float(times[t]), path, geometry, env.v_max_mps)
        rows = np.array([index[v[0]] for v in step], dtype=np.int64)
        pos = geometry.ring_position(list(edges), np.array([v[2] for v in step]))
        obs[t, rows], who = ring_neighbours(pos, lane_index, np.array([v[3] for v in step]),
                                            np.full(len(step), vehicle_length_m), geometry.length_m,
                                            geometry.n_lanes, sensing_range_m)
        neighbours[t, rows] = np.where(who >= 0, rows[who], -1)
    # the env's facts, with the file's own measured step
    meta = replace(trajectory_meta(env, sensing_range_m, geometry.n_lanes, str(net)), dt_s=dt, source="fcd")
    return _table(_recording(ids, v_target_mps, obs, neighbours, dt), meta, times, path)


def _recording(ids: list[str], v_target_mps: float, obs: np.ndarray, neighbours: np.ndarray, dt_s: float,
               **world: Any) -> Recording:
    """The recording of an FCD file's vehicles, all SUMO-driven (no character, no commands), each given v*
    ``v_target_mps``; ``world``: the further :class:`Recording` fields a network's reader knows."""
    n = len(ids)
    return Recording(vehicle_ids=ids, is_agent=np.zeros(n, dtype=bool), characters=np.full((n, 3), np.nan),
                     v_target_mps=np.full(n, v_target_mps), obs_phys=obs,
                     proto=np.full((obs.shape[0] - 1, n, 2), np.nan), dt_s=dt_s, neighbours=neighbours, **world)


def _table(rec: Recording, meta: TrajectoryMeta, times: np.ndarray, path: Path) -> tuple[pd.DataFrame, TrajectoryMeta]:
    """The checked trajectory table of an FCD file's recording, at SUMO's own times."""
    df = recording_frame(rec, 0, meta)
    df["time_s"] = times[df["step"].to_numpy()]  # SUMO's simulation time, which need not start at 0
    if jumps := int((df["lane_change_observed"].abs() > 1).sum()):
        warnings.warn(f"fcd: {jumps} step(s) of {path} change two or more lanes at once; the policy changes one lane "
                      "per step, so each is read as one lane change that way", stacklevel=2)
    df["lane_change_observed"] = df["lane_change_observed"].clip(-1, 1)
    return validate_trajectories(df, meta), meta


def _read_network_fcd(path: Path, scenario: Scenario, env: EnvConfig, v_target_mps: float,
                      vehicle_length_m: float) -> tuple[pd.DataFrame, TrajectoryMeta]:
    """:func:`read_fcd` on a roundabout: observations by the lane-graph neighbour search, each vehicle's route
    (the hint of the search) the normal edges it is seen on, in order, and what SUMO kept of its way (the lanes
    its rear covers, when it entered its junction) followed step by step as the env does
    (:class:`~character_rl.env.lane_history.LaneHistory`); lane changes along the lanes' continuation; walls
    where a lane has no neighbour lane."""
    assert isinstance(scenario, RoundaboutScenario)
    scenario.check(env, "fcd", traffic=False, agents=False)
    graph = scenario.graph
    sensing_range_m = env.sensing_range_m or scenario.circumference_m
    times, steps = _parse(path)
    dt = _time_step(times, path, env)
    ids = sorted({v[0] for step in steps for v in step})
    index = {vid: i for i, vid in enumerate(ids)}
    lanes = _graph_lanes(steps, graph, Path(scenario.net), env.v_max_mps, times, path)
    hints = _route_hints(steps, lanes, index, graph)
    n_t, n_v = len(times), len(ids)
    obs = np.full((n_t, n_v, 14), np.nan)
    neighbours = np.full((n_t, n_v, 6), -1, dtype=np.int64)
    lane_code, walls = np.zeros((n_t, n_v), dtype=np.int64), np.zeros((n_t, n_v, 2), dtype=bool)
    lane_position = np.full((n_t, n_v), np.nan)
    history = LaneHistory(graph)  # where each car's rear is and when it entered its junction, as SUMO keeps them
    for t, step in enumerate(steps):
        if not step:
            history.reset()
            continue
        rows = np.array([index[v[0]] for v in step], dtype=np.int64)
        lane, position = lanes[t], np.array([v[2] for v in step])
        length = np.full(len(step), vehicle_length_m)
        rear, entered = history.update([v[0] for v in step], lane, position, length, float(times[t]))
        obs[t, rows], who = lane_graph_neighbours(graph, lane, position, np.array([v[3] for v in step]), length,
                                                  sensing_range_m, hints[t], rear, entered)
        lane_position[t, rows] = position
        neighbours[t, rows] = np.where(who >= 0, rows[who], -1)
        lane_code[t, rows] = lane + 1
        walls[t, rows] = np.stack([graph.right[lane] < 0, graph.left[lane] < 0], axis=1)
    meta = replace(trajectory_meta(env, sensing_range_m, scenario.n_lanes, str(scenario.path)), dt_s=dt,
                   source="fcd")
    lane_ids = ["", *graph.lane_ids]
    rec = _recording(ids, v_target_mps, obs, neighbours, dt, lane_ids=lane_ids, lane_code=lane_code,
                     lane_position_m=lane_position, walls=walls,
                     lane_change=lane_changes(lane_code, lane_ids, functools.partial(_lane_change, graph)))
    return _table(rec, meta, times, path)


def _lane_change(graph: LaneGraph, before: str, after: str) -> int:
    """The lane change from lane id ``before`` to ``after`` in one FCD step: on one edge the difference of the lane
    indices (a jump over two lanes is then warned about and read as one, as on the ring), across edges along the
    lanes' continuation."""
    (edge, _, index), (edge_after, _, index_after) = before.rpartition("_"), after.rpartition("_")
    if edge == edge_after:
        return int(index_after) - int(index)
    return graph.lane_change_between(graph.lane(before), graph.lane(after))


def _graph_lanes(steps: list[list[tuple[str, str, float, float]]], graph: LaneGraph, net: Path, v_max_mps: float,
                 times: np.ndarray, path: Path) -> list[np.ndarray]:
    """Per step the lane-graph lanes [n] of its vehicles; a lane the net lacks (an FCD of another net) or a
    speed outside [0, v_max] (m/s) is one ValueError."""
    out = []
    for t, step in enumerate(steps):
        unknown = sorted({lane for _, lane, _, _ in step if lane not in graph.lane_ids})
        if unknown:
            raise ValueError(f"fcd: {path}: vehicles on lane(s) {unknown[:3]} that are not part of {net}: is the FCD "
                             "of a run on another net?")
        out.append(graph.lanes([lane for _, lane, _, _ in step]))
        _check_speeds(step, float(times[t]), path, v_max_mps)
    return out


def _route_hints(steps: list[list[tuple[str, str, float, float]]], lanes: list[np.ndarray], index: dict[str, int],
                 graph: LaneGraph) -> list[np.ndarray]:
    """Per step [n, ROUTE_HORIZON] the next normal edges of each vehicle's route after the one it is on (-1 past
    its last): the route is the edges it is seen on, in order."""
    routes: list[list[int]] = [[] for _ in index]
    position = []
    for step, lane in zip(steps, lanes, strict=True):
        at = np.zeros(len(step), dtype=np.int64)
        for i, ((vid, _, _, _), ln) in enumerate(zip(step, lane.tolist(), strict=True)):
            route = routes[index[vid]]
            if not graph.internal[ln] and (not route or route[-1] != graph.lane_edge[ln]):
                route.append(int(graph.lane_edge[ln]))
            at[i] = len(route) - 1
        position.append(at)
    hints = []
    for step, at in zip(steps, position, strict=True):
        hint = np.full((len(step), ROUTE_HORIZON), -1, dtype=np.int64)
        for i, (vid, _, _, _) in enumerate(step):
            ahead = routes[index[vid]][at[i] + 1 : at[i] + 1 + ROUTE_HORIZON]
            hint[i, : len(ahead)] = ahead
        hints.append(hint)
    return hints
