"""The roundabout's trip metrics (character_rl/analysis/trips.py) on a hand-made recording."""

from __future__ import annotations

import numpy as np
import pytest

from character_rl.analysis.trips import RoundaboutEdges, trip_metrics
from character_rl.env.layout import OBS_INDEX
from character_rl.trajectories.drive import Recording

EDGES = RoundaboutEdges(ring=frozenset({"c0", "c1"}), entries=frozenset({"in0"}), exits=frozenset({"out1"}))
LANES = ["", "in0_0", ":j0_0_0", "c0_0", "c0_1", ":j1_1_0", "out1_0"]  # codes 0..6


def _recording(codes: list[list[int]], trips: list[list[int]], gaps: list[list[float]]) -> Recording:
    """One agent and one SUMO car over len(codes) steps, 0.5 s apart: lane codes, trip numbers, follower gaps."""
    code, trip = np.array(codes), np.array(trips)  # [T, V]
    obs = np.full((*code.shape, 14), 1.0)
    obs[:, :, OBS_INDEX["dp_fS"]] = np.array(gaps)
    obs[code == 0] = np.nan  # absent
    return Recording(["agent_0", "car"], np.array([True, False]), np.full((2, 3), np.nan), np.full(2, 3.5),
                     obs, np.full((code.shape[0] - 1, 2, 2), np.nan), 0.5, lane_ids=LANES, lane_code=code, trip=trip)


def test_time_in_the_roundabout_and_the_accepted_gap_of_whole_trips() -> None:
    # trip 1: in0, junction, c0 (follower 12 m behind), c0, junction, out1 -> 4 steps inside, 2 s
    # trip 2: starts on in0 and enters c0 with 40 m behind, never leaves: a gap, no time
    codes = [[1, 1], [2, 1], [3, 1], [4, 1], [5, 1], [6, 1], [0, 1], [1, 1], [3, 1], [3, 1]]
    trips = [[1, 0], [1, 0], [1, 0], [1, 0], [1, 0], [1, 0], [1, 0], [2, 0], [2, 0], [2, 0]]
    gaps = [[300.0, 5.0], [300.0, 5.0], [12.0, 5.0], [11.0, 5.0], [300.0, 5.0], [300.0, 5.0], [0.0, 5.0],
            [300.0, 5.0], [40.0, 5.0], [39.0, 5.0]]
    out = trip_metrics(_recording(codes, trips, gaps), EDGES, sensing_range_m=300.0)
    assert out["time_in_roundabout_s"] == pytest.approx(2.0)  # only trip 1 is whole: 4 steps x 0.5 s
    assert out["entry_gap_m"] == pytest.approx((12.0 + 40.0) / 2)  # the SUMO car's rows never count
    late = trip_metrics(_recording(codes, trips, gaps), EDGES, sensing_range_m=300.0, warmup_steps=1)
    assert np.isnan(late["time_in_roundabout_s"]) and late["entry_gap_m"] == pytest.approx(40.0)


def test_nobody_behind_within_range_gives_no_gap_and_a_ring_recording_is_refused() -> None:
    codes, trips = [[1, 1], [3, 1], [6, 1]], [[1, 0], [1, 0], [1, 0]]
    out = trip_metrics(_recording(codes, trips, [[300.0, 1.0]] * 3), EDGES, sensing_range_m=300.0)
    assert np.isnan(out["entry_gap_m"]) and out["time_in_roundabout_s"] == pytest.approx(0.5)
    rec = _recording(codes, trips, [[1.0, 1.0]] * 3)
    rec.trip = None
    with pytest.raises(ValueError, match="trip metrics need the lanes and trips"):
        trip_metrics(rec, EDGES, sensing_range_m=300.0)
