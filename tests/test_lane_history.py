"""What SUMO remembers of each car (LaneHistory) and the search's rules that use it, by hand on a real roundabout,
and the compiled search against the numpy reference with those inputs, value for value."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from character_rl.env import neighbours, neighbours_kernel
from character_rl.env.lane_history import MAX_REAR_LANES, LaneHistory
from character_rl.env.layout import I_DP
from character_rl.env.neighbours import SUMO_MIN_GAP_M
from character_rl.scenario.lane_graph import LaneGraph, read_lane_graph
from character_rl.scenario.roundabout import RoundaboutSpec, build_roundabout

R = 200.0  # sensing range (m)


@pytest.fixture(scope="module")
def graph(tmp_path_factory: pytest.TempPathFactory) -> LaneGraph:
    """``character-rl scenario roundabout --lanes 2 --arms 4``: at r1 the entry ``in1`` merges into ``c1_0`` over
    ``:r1_0_0`` (yielding), the ring's lanes run on over ``:r1_2_0`` / ``:r1_2_1``."""
    folder = build_roundabout(RoundaboutSpec(lanes=2, arms=4, demand_vph=300.0), tmp_path_factory.mktemp("rb") / "rb")
    return read_lane_graph(folder / "roundabout.net.xml")


def _rear(graph: LaneGraph, history: LaneHistory, steps: list[tuple[str, float]], time_s: float = 0.0
          ) -> tuple[list[str], float]:
    """Feed one car's (lane id, position) states one step apart; its rear lanes and junction entry time after."""
    for k, (lane, pos) in enumerate(steps):
        rear, entered = history.update(["car"], graph.lanes([lane]), np.array([pos]), np.array([5.0]), time_s + k)
    return [graph.lane_ids[x] for x in rear[0] if x >= 0], float(entered[0])


def test_moving_on_the_lanes_passed_stay_under_the_rear_while_its_length_reaches(graph: LaneGraph) -> None:
    history = LaneHistory(graph)
    rear, entered = _rear(graph, history, [(":r1_2_0", 11.0), ("c1_0", 2.0)])
    assert rear == [":r1_2_0"] and math.isnan(entered)
    assert _rear(graph, history, [("c1_0", 6.0)])[0] == []  # the rear has left the junction
    # a car going so fast that it passes a whole internal lane in one step
    history.reset()
    assert _rear(graph, history, [("c0_0", 38.0), ("c1_0", 1.0)])[0] == [":r1_2_0"]


def test_a_lane_change_moves_the_rear_to_the_parallel_lane_or_keeps_it_where_there_is_none(graph: LaneGraph) -> None:
    history = LaneHistory(graph)
    # from the ring's lane 0 onto lane 1 just past r1: the rear moves to the inner internal lane
    assert _rear(graph, history, [(":r1_2_0", 12.0), ("c1_0", 1.0), ("c1_1", 1.5)])[0] == [":r1_2_1"]
    # entering from in1 and changing lane at once: no inner lane behind on the entry's junction edge, the rear stays
    history.reset()
    assert _rear(graph, history, [(":r1_0_0", 8.0), ("c1_0", 1.0), ("c1_1", 1.5)])[0] == [":r1_0_0"]


def test_the_junction_entry_time_is_kept_while_on_the_junction(graph: LaneGraph) -> None:
    history = LaneHistory(graph)
    rear, entered = _rear(graph, history, [("c0_0", 37.0), (":r1_2_0", 1.0), (":r1_2_0", 2.0)], time_s=10.0)
    assert entered == 11.0 and rear == ["c0_0"]
    assert math.isnan(_rear(graph, history, [("c1_0", 1.0)])[1])
    # a car seen for the first time: the lanes back while there is one way in
    history.reset()
    assert _rear(graph, history, [("c1_1", 2.0)])[0] == [":r1_2_1"]


def _search(graph: LaneGraph, cars: list[tuple[str, float]], rear: list[list[str]] | None = None,
            entered: list[float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The numpy search and its compiled twin on cars (lane id, front position m), 5 m long, standing; both must
    give the same numbers."""
    lane, pos = graph.lanes([c[0] for c in cars]), np.array([c[1] for c in cars])
    rear_lanes = None
    if rear is not None:
        rear_lanes = np.full((len(cars), MAX_REAR_LANES), -1, dtype=np.int64)
        for i, lanes in enumerate(rear):
            rear_lanes[i, : len(lanes)] = graph.lanes(lanes)
    times = None if entered is None else np.array(entered)
    args = (graph, lane, pos, np.zeros(len(cars)), np.full(len(cars), 5.0), R, None, rear_lanes, times)
    obs, who = neighbours.lane_graph_neighbours(*args)
    obs_k, who_k = neighbours_kernel.lane_graph_neighbours(*args)
    np.testing.assert_array_equal(obs, obs_k)
    np.testing.assert_array_equal(who, who_k)
    return obs, who


def test_a_car_whose_rear_stayed_on_the_entry_leads_and_follows_there(graph: LaneGraph) -> None:
    # car 0 changed onto c1_1 right after entering, its rear still on :r1_0_0; car 1 waits at in1's stop line,
    # car 2 drives on c1_0 with its rear 3 m past the lane's start
    cars = [("c1_1", 1.0), ("in1_0", 135.0), ("c1_0", 8.0)]
    rear = [[":r1_0_0"], [], []]
    obs, who = _search(graph, cars, rear, [math.nan] * 3)
    end = graph.length_m[graph.lane("in1_0")]
    assert who[1, 1] == 0 and obs[1, I_DP][1] == pytest.approx(end - 135.0 + 8.68 + 1.0 - 5.0, abs=0.02)
    assert who[2, 4] == 0 and obs[2, I_DP][4] == pytest.approx(3.0)  # SUMO: the follower at the ego's rear
    # without what SUMO remembers, car 0's rear is on c1_1's one way in, the inner ring lane
    obs, who = _search(graph, cars)
    assert who[1, 1] != 0 and who[2, 4] != 0


def test_of_two_cars_merging_on_the_junction_the_one_that_entered_first_leads(graph: LaneGraph) -> None:
    cars = [(":r1_2_0", 2.0), (":r1_0_0", 6.0)]  # car 1 is nearer the merge into c1_0
    assert _search(graph, cars, [[], []], [10.0, 5.0])[1][0, 1] == 1
    assert _search(graph, cars, [[], []], [10.0, 15.0])[1][0, 1] == -1
    assert _search(graph, cars)[1][0, 1] == 1  # without entry times: always


def test_a_merging_car_behind_the_stop_line_leads_a_min_gap_past_it(graph: LaneGraph) -> None:
    # car 1 has just entered r1 on the ring; car 0 waits 2 m before in1's stop line: its placed gap is short
    end = graph.length_m[graph.lane("in1_0")]
    obs, who = _search(graph, [("in1_0", end - 2.0), (":r1_2_0", 1.0)])
    assert who[0, 1] == 1 and obs[0, I_DP][1] == pytest.approx(2.0 + SUMO_MIN_GAP_M)


def test_the_compiled_search_equals_the_reference_with_rear_lanes_and_entry_times(graph: LaneGraph) -> None:
    rng = np.random.default_rng(7)
    internal = np.flatnonzero(graph.internal)
    for _ in range(60):
        n = int(rng.integers(1, 25))
        lane = rng.choice(graph.n_lanes, n)
        on_junction = rng.random(n) < 0.4
        lane[on_junction] = rng.choice(internal, int(on_junction.sum()))
        pos = rng.uniform(0.0, 1.0, n) * graph.length_m[lane]
        pos[rng.random(n) < 0.2] = 0.0
        rear = np.full((n, MAX_REAR_LANES), -1, dtype=np.int64)
        for i in range(n):
            back = graph.predecessors(int(lane[i]))
            if back.size and rng.random() < 0.6:
                rear[i, 0] = int(rng.choice(back)) if rng.random() < 0.8 else int(rng.choice(internal))
        entered = np.where(graph.internal[lane], rng.integers(0, 5, n).astype(float), math.nan)
        length = rng.choice([4.5, 5.0, 16.0], n)
        speed = rng.uniform(0.0, 10.0, n)
        for r, e in ((rear, entered), (rear, None), (None, entered)):
            args = (graph, lane, pos, speed, length, R, None, r, e)
            obs, who = neighbours.lane_graph_neighbours(*args)
            obs_k, who_k = neighbours_kernel.lane_graph_neighbours(*args)
            np.testing.assert_array_equal(obs, obs_k)
            np.testing.assert_array_equal(who, who_k)


def test_bad_history_inputs_raise_one_clear_error(graph: LaneGraph, tmp_path: Path) -> None:
    lane, pos = graph.lanes(["c1_0"]), np.array([3.0])
    with pytest.raises(ValueError, match="rear_lanes needs shape"):
        neighbours.lane_graph_neighbours(graph, lane, pos, pos, pos, R, None, np.zeros((2, 1), dtype=np.int64))
    with pytest.raises(ValueError, match="entered_s needs shape"):
        neighbours_kernel.lane_graph_neighbours(graph, lane, pos, pos, pos, R, None, None, np.zeros(3))
