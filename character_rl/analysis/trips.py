"""Roundabout-only behaviour metrics of a recorded episode: how long the learning agents' trips stay in the
roundabout, and the gap they accept when they enter it.

A trip is an agent's rows of one trip number (:class:`~character_rl.trajectories.drive.Recording`'s ``trip``).
Its time in the roundabout is the time (s) it spends on the circulating edges and the junctions' internal
lanes, counted over the trips seen from their entry arm to their exit arm. The accepted gap is the gap (m) to
the car behind in the circulating lane at the trip's first step there: the room the agent took in front of
the circulating traffic (a trip with nobody behind within the sensing range gives none).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from character_rl.env.layout import OBS_INDEX
from character_rl.scenario.roundabout import RoundaboutScenario
from character_rl.trajectories.drive import Recording

TRIP_METRICS = ("time_in_roundabout_s", "entry_gap_m")


@dataclass(frozen=True)
class RoundaboutEdges:
    """The edge ids of a roundabout's circulating ring, entry arms and exit arms."""

    ring: frozenset[str]
    entries: frozenset[str]
    exits: frozenset[str]

    @classmethod
    def of(cls, scenario: RoundaboutScenario) -> RoundaboutEdges:
        return cls(frozenset(scenario.ring_edges), frozenset(a.entry for a in scenario.arms),
                   frozenset(a.exit for a in scenario.arms))


def trip_metrics(rec: Recording, edges: RoundaboutEdges, sensing_range_m: float, warmup_steps: int = 0
                 ) -> dict[str, float]:
    """:data:`TRIP_METRICS` of the learning agents' trips in ``rec`` that start after ``warmup_steps``, their
    means over trips (NaN where no trip qualifies)."""
    if rec.lane_ids is None or rec.lane_code is None or rec.trip is None:
        raise ValueError("recording: trip metrics need the lanes and trips a roundabout rollout records")
    edge = [lane.rpartition("_")[0] for lane in rec.lane_ids]
    ring = np.array([e in edges.ring for e in edge])
    inside = ring | np.array([e.startswith(":") for e in edge])  # the junctions are all on the ring
    entry, leave = (np.array([e in group for e in edge]) for group in (edges.entries, edges.exits))
    times, gaps = [], []
    for v in np.flatnonzero(rec.is_agent).tolist():
        code, trip = rec.lane_code[:, v], rec.trip[:, v]
        for number in np.unique(trip[code > 0]).tolist():
            steps = np.flatnonzero((trip == number) & (code > 0))
            if steps[0] < warmup_steps:
                continue
            on = code[steps]
            if entry[on].any() and leave[on].any():
                times.append(float(inside[on].sum()) * rec.dt_s)
            first = steps[ring[on]][:1]
            if first.size:
                gap = float(rec.obs_phys[first[0], v, OBS_INDEX["dp_fS"]])
                if gap < sensing_range_m:
                    gaps.append(gap)
    return {"time_in_roundabout_s": float(np.mean(times)) if times else float("nan"),
            "entry_gap_m": float(np.mean(gaps)) if gaps else float("nan")}
