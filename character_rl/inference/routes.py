"""The route inputs of recorded trajectories, for a policy that takes them (``EnvConfig.route_inputs``).

A route-input policy's two further inputs (:mod:`character_rl.env.route`: the distance to the route's exit edge,
whether the lane leads on) are not stored in a trajectory file: they follow from where each car was. On a
roundabout each car's path is the normal edges it is seen on, per (``vehicle_id``, ``trip``) in step order
(``lane_id``, ``lane_position_m``), and :func:`~character_rl.env.route.path_route_inputs` measures them on the
lane graph of the trajectories' scenario (``meta.scenario``) with the sensing range ``meta.sensing_range_m``,
which is what the env gave the car when the path is seen to its route's last edge. That is known when the path's
last row is on a lane without successors (an exit arm ends at the network's boundary; an agent's trip ends on its
exit arm); a path cut off by the end of the recording (a car still circulating) has unknown route inputs, and its
rows are left out. On a ring both inputs are +1 (:data:`~character_rl.env.route.RING_ROUTE_INPUTS`). They are
map knowledge: the recorder's observation noise never touches ``lane_id`` or ``lane_position_m``.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np
import pandas as pd

from character_rl.env.layout import ROUTE_INPUT_DIM, ROUTE_INPUT_NAMES
from character_rl.env.route import RING_ROUTE_INPUTS, RouteMeter, path_route_inputs
from character_rl.scenario import load
from character_rl.scenario.roundabout import RoundaboutScenario
from character_rl.trajectories.schema import TrajectoryMeta

ROUTE_INPUT_COLUMNS: tuple[str, ...] = tuple(f"route_{name}" for name in ROUTE_INPUT_NAMES)
"""The columns :func:`with_route_inputs` adds to the estimator's copy of the rows (scaled; never stored)."""
PATH_COLUMNS: tuple[str, ...] = ("lane_id", "lane_position_m")  # what a roundabout's route inputs are read from


@functools.lru_cache(maxsize=4)
def _network_meter(scenario: str) -> RouteMeter | None:
    """The route meter of the scenario a trajectory table names (``meta.scenario``), None for a ring: a ring's
    folder, the shipped ring (""), or the ``.net.xml`` a ring's FCD names (a roundabout's FCD names its folder)."""
    if scenario.endswith(".net.xml"):
        return None
    try:
        loaded = load(scenario)
    except (ValueError, OSError) as exc:
        raise ValueError(f"meta.scenario: {scenario!r} is not a scenario folder here ({exc}); a route-input policy's "
                         "route inputs are measured on the lane graph of the trajectories' scenario: read them where "
                         "it is, or rebuild it there with `character-rl scenario roundabout`") from None
    return RouteMeter(loaded.graph) if isinstance(loaded, RoundaboutScenario) else None


def _graph_lanes(meter: RouteMeter, lane_ids: pd.Series, scenario: str) -> np.ndarray:
    """The lane-graph lanes [n] of ``lane_ids``; a lane the scenario lacks is one ValueError naming it."""
    codes, names = pd.factorize(lane_ids)
    if unknown := sorted(set(names) - set(meter.graph.lane_ids)):
        raise ValueError(f"trajectories: lane_id {unknown[:3]} not lanes of the scenario {scenario!r} "
                         "(meta.scenario): were they recorded on another net?")
    return meter.graph.lanes(list(names))[codes]


def trajectory_route_inputs(rows: pd.DataFrame, meta: TrajectoryMeta) -> np.ndarray:
    """The scaled route inputs [n, 2] of each of ``rows`` (a trajectory table's), in their order (module
    docstring); NaN where the row's path was not seen to its exit. A roundabout's table without
    :data:`PATH_COLUMNS` is one ValueError naming them."""
    if not isinstance(meta.scenario, str):
        raise ValueError(f"meta.scenario: a route-input policy's route inputs need the trajectories' scenario "
                         f"folder; the metadata holds a description, {meta.scenario!r}")
    meter = _network_meter(meta.scenario)
    if meter is None:
        return np.tile(RING_ROUTE_INPUTS, (len(rows), 1))
    if missing := [c for c in PATH_COLUMNS if c not in rows.columns]:
        raise ValueError(f"trajectories: a route-input policy reads its route inputs on a roundabout from the columns "
                         f"{list(PATH_COLUMNS)}, and the table lacks {missing} (a table of schema version 1?): "
                         "record it again with `character-rl rollout`")
    lanes = _graph_lanes(meter, rows["lane_id"], meta.scenario)
    position = rows["lane_position_m"].to_numpy(dtype=np.float64)
    dead_end = np.diff(meter.graph.succ_ptr) == 0
    out = np.full((len(rows), ROUTE_INPUT_DIM), np.nan)
    keys = ["vehicle_id", *(["trip"] if "trip" in rows.columns else [])]
    steps = rows["step"].to_numpy()
    for at in rows.groupby(keys, sort=False).indices.values():
        path = np.take(at, np.argsort(steps[at], kind="stable"))
        if dead_end[lanes[path[-1]]]:
            out[path] = path_route_inputs(meter, lanes[path], position[path], meta.sensing_range_m)
    return out


def with_route_inputs(rows: pd.DataFrame, meta: TrajectoryMeta, vehicle_ids: Sequence[str] | None
                      ) -> tuple[pd.DataFrame, list[str] | None, list[str]]:
    """``rows`` of one episode (of ``vehicle_ids`` alone when given) with :data:`ROUTE_INPUT_COLUMNS`, only those
    whose route inputs are known; the target ids less the vehicles left with none (None stays None: every
    vehicle); and those vehicles, in order of first row. A ValueError when no target vehicle is left."""
    if vehicle_ids is not None:
        vehicle_ids = [str(v) for v in vehicle_ids]
        rows = rows[rows["vehicle_id"].isin(vehicle_ids)]
    route = trajectory_route_inputs(rows, meta)
    known = np.isfinite(route).all(axis=1)
    seen = set(rows.loc[known, "vehicle_id"])
    unknown = [str(v) for v in pd.unique(rows["vehicle_id"]) if v not in seen]
    if len(rows) and not known.any():
        raise ValueError("route inputs: no target vehicle's path is seen to its exit (its last row on a lane without "
                         "successors, where the network ends), so a route-input policy's inputs are unknown for "
                         f"all {len(unknown)}: each car was still driving when the recording ended; record longer")
    rows = rows.assign(**{column: route[:, i] for i, column in enumerate(ROUTE_INPUT_COLUMNS)})[known]
    if vehicle_ids is not None:
        vehicle_ids = [v for v in vehicle_ids if v not in unknown]
    return rows, vehicle_ids, unknown
