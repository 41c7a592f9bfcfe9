"""Episodic future thinking on a roundabout with arms (character_rl/eft/network_world.py, docs/eft.md): D on the
lane graph by hand and against SUMO's next step, the rebuilt observations against the env's, oracle predictions,
online inference among the flows and trips (its window against the recorded inference's samples, its estimates
against the truth), and the protocol's files, on the shipped roundabout."""

from __future__ import annotations

import copy
from collections import Counter
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from character_rl.eft.agent import EftDriver, drive_episode, lane_graph_world_of
from character_rl.eft.config import MODES, EftConfig
from character_rl.eft.network_world import LaneGraphWorld, NetworkState, continuations
from character_rl.eft.protocol import FILES, ProtocolConfig, for_world, run_protocol
from character_rl.env.config import EnvConfig
from character_rl.env.lane_history import MAX_REAR_LANES, LaneHistory
from character_rl.env.network import NetworkTraffic, make_traffic
from character_rl.inference.samples import policy_rows, samples_from_trajectories
from character_rl.rl.policy import Policy, torch_threads
from character_rl.rl.policy_env import policy_env_config
from character_rl.scenario import load
from character_rl.scenario.roundabout import RoundaboutScenario
from character_rl.trajectories.drive import drive
from character_rl.trajectories.table import recording_frame

SPEED_MPS = 3.0  # every agent starts at this speed and is commanded to keep it


@pytest.fixture(scope="module")
def policy() -> Policy:
    return Policy.default("roundabout")


@pytest.fixture(scope="module")
def env(policy: Policy) -> EnvConfig:
    """The shipped roundabout as the policy trained there (12 agents among the scenario's flows), agents moving."""
    return replace(policy_env_config(policy, scenario="roundabout"), initial_speed_mps=SPEED_MPS)


@pytest.fixture
def core(env: EnvConfig) -> Iterator[NetworkTraffic]:
    """One libsumo engine per test, closed after it: libsumo runs one simulation per process, and run_protocol
    builds its own engine."""
    traffic = make_traffic(env)
    assert isinstance(traffic, NetworkTraffic)
    yield traffic
    traffic.close()


def _characters(policy: Policy, seed: int, n: int = 12) -> np.ndarray:
    return policy.character_space.sample(np.random.default_rng(seed), n)


# ---- D by hand ----------------------------------------------------------------------------------------------
def _hand_world() -> tuple[LaneGraphWorld, RoundaboutScenario]:
    """The shipped roundabout's lane graph (no SUMO): 2 ring lanes c0..c3, 2-lane arms in0..in3 / out0..out3."""
    scenario = load("roundabout")
    assert isinstance(scenario, RoundaboutScenario)
    world = LaneGraphWorld(graph=scenario.graph, n_lanes=2, sensing_range_m=100.0, v_max_mps=10.0, dt_s=0.1,
                           a_min_mps2=-1.0, a_max_mps2=1.0)
    return world, scenario


def _state(world: LaneGraphWorld, lanes: list[str], position_m: list[float], speed_mps: list[float],
           routes: list[list[str]]) -> NetworkState:
    g = world.graph
    n = len(lanes)
    route = np.full((n, 12), -1, dtype=np.int64)
    for i, edges in enumerate(routes):
        route[i, : len(edges)] = g.edges(edges)
    ids = [f"v{i}" for i in range(n)]
    history = LaneHistory(g)
    lane, length = g.lanes(lanes), np.full(n, 5.0)
    rear, entered = history.update(ids, lane, np.array(position_m), length, 0.0)
    return NetworkState(lane, np.array(position_m), np.array(speed_mps), np.ones(n, dtype=bool), route, rear, entered,
                        length, tuple(ids), (history,), 0.0)


def test_d_follows_the_route_through_junctions_and_drops_arrivals() -> None:
    world, _ = _hand_world()
    g = world.graph
    arm, junction, exit_lane = (float(g.length_m[g.lane(x)]) for x in ("in0_0", ":r0_0_0", "out2_0"))
    state = _state(world, ["in0_0", "c0_1", "c0_0", "out2_0", "c1_0", "in0_0"],
                   [arm - 0.3, 31.0, 10.0, exit_lane - 0.15, 5.0, 50.0], [10.0, 10.0, 10.0, 1.0, 5.0, 5.0],
                   [["c0", "c1", "out2"], ["out1"], ["c1", "out2"], [], ["c2", "out3"], ["c0", "c1", "out2"]])
    nxt = world.step(state, np.zeros(6), np.array([0, 0, 1, 0, 1, -1]))
    lanes = [g.lane_ids[x] for x in nxt.lane]
    # 0.7 m past the arm's end, on the junction's internal lane to c0; the hint stays (that junction leads to c0)
    assert lanes[0] == ":r0_0_0" and nxt.position_m[0] == pytest.approx(0.7)
    assert nxt.route[0, :3].tolist() == g.edges(["c0", "c1", "out2"]).tolist()
    # the ring's inner lane leads to no exit: a car whose next edge is one stops at the lane's end
    assert lanes[1] == "c0_1" and nxt.position_m[1] == g.length_m[g.lane("c0_1")] and nxt.speed_mps[1] == 0.0
    # to the left lane, which leads on to c1 as well; on c1, to c1_1, which leads to c2
    assert lanes[2] == "c0_1" and lanes[4] == "c1_1"
    # within SUMO's POSITION_EPS of its route's end: arrived, dropped (its observation row is zeros)
    assert not nxt.present[3] and nxt.present[[0, 1, 2, 4, 5]].all()
    # no lane on the right of lane 0: kept
    assert lanes[5] == "in0_0" and nxt.position_m[5] == pytest.approx(50.5)
    assert nxt.time_s == pytest.approx(0.1) and nxt.history[0] is not state.history[0]
    obs = world.observe(nxt)
    assert (obs[3] == 0).all() and np.isfinite(obs).all()
    # a 1 s step at 10 m/s from 0.5 m before the arm's end: over the junction's 8.77 m lane onto the ring, the
    # remainder carried, the hint moved on by one edge
    long_step = replace(world, dt_s=1.0)
    crossed = long_step.step(replace(state, position_m=np.full(6, arm - 0.5), lane=np.full(6, g.lane("in0_0"))),
                             np.zeros(6), np.zeros(6, dtype=np.int64))
    assert g.lane_ids[crossed.lane[0]] == "c0_0" and crossed.position_m[0] == pytest.approx(10.0 - 0.5 - junction)
    assert crossed.route[0, :2].tolist() == g.edges(["c1", "out2"]).tolist() and crossed.route[0, 2] == -1
    # from the ring's outer lane, an exit's link to its rightmost lane (SUMO's choice here); the inner lane has none
    toward = continuations(g)
    exit_link = int(toward[g.lane("c0_0"), g.edge("out1")])
    assert g.lane_ids[int(g.successors(exit_link)[0])] == "out1_0"
    assert toward[g.lane("c0_1"), g.edge("out1")] == -1


def test_a_lane_change_off_the_route_or_on_a_junction_is_not_made() -> None:
    world, _ = _hand_world()
    g = world.graph
    # c0_0 -> left c0_1, whose lane does not lead to the route's next edge out1: refused; on a junction: refused
    state = _state(world, ["c0_0", ":r0_4_0"], [5.0, 2.0], [1.0, 1.0], [["out1"], ["c0", "c1"]])
    nxt = world.step(state, np.zeros(2), np.array([1, 1]))
    assert [g.lane_ids[x] for x in nxt.lane] == ["c0_0", ":r0_4_0"]
    assert nxt.rear_lanes.shape == (2, MAX_REAR_LANES)


# ---- against SUMO -------------------------------------------------------------------------------------------
def test_d_on_the_lane_graph_is_sumos_next_state(core: NetworkTraffic, policy: Policy) -> None:
    """The agents are commanded to keep their speed and lane; SUMO's flows drive themselves. Given every vehicle's
    acceleration and lane change as SUMO realised them (the agents' are 0 but where the safety layer or SUMO's
    right of way held them), D's next lane and position of every vehicle is SUMO's within 1e-6 m, through arms,
    junction lanes, the ring and exits, and arrivals are dropped as SUMO takes them off; the observations rebuilt
    from D's state are the env's own next ones within 1e-6.

    Left out, for a stated reason: a vehicle SUMO inserts in the step (a flow's departure, an agent's next trip
    under the same id) is unknown to D, so its row is not predicted, and the other rows' observations are compared
    only in steps without an insertion (a newcomer can be anyone's neighbour)."""
    n = len(core.agent_ids)
    driver = EftDriver(core, policy, ["none"] * n)
    world, g = driver.world, core.graph
    driver.reset(11, _characters(policy, 11), np.full(n, 3.5))  # (seed 7 places two agents too close at 3 m/s)
    seen: Counter[str] = Counter()
    for _ in range(900):
        ids, _, now = driver.state()
        assert isinstance(now, NetworkState)
        result = core.step(np.zeros((len(core.agent_ids_driving()), 2)))
        seen["held agents"] += int((np.abs(result.accel_realised - result.accel_applied) > 1e-6).sum())
        seen["agent steps"] += len(result.accel_realised)
        after_ids, obs_next, after = driver.state()
        assert isinstance(after, NetworkState)
        row = {v: j for j, v in enumerate(after_ids)}
        was = {v for v, here in zip(ids, now.present, strict=True) if here}
        inserted = [v for v in after_ids if v not in was]
        accel, change = np.zeros(len(ids)), np.zeros(len(ids), dtype=np.int64)
        for i, v in enumerate(ids):
            if v in row and now.present[i]:
                accel[i] = (after.speed_mps[row[v]] - now.speed_mps[i]) / world.dt_s
                change[i] = g.lane_change_between(int(now.lane[i]), int(after.lane[row[v]]))
        predicted = world.step(now, accel, change)
        for i, v in enumerate(ids):
            if not now.present[i]:
                continue
            assert bool(predicted.present[i]) == (v in row), v  # dropped exactly when SUMO took it off
            if v not in row:
                seen["arrived"] += 1
                continue
            j = row[v]
            assert predicted.lane[i] == after.lane[j], (v, g.lane_ids[now.lane[i]], g.lane_ids[after.lane[j]])
            assert predicted.position_m[i] == pytest.approx(after.position_m[j], abs=1e-6)
            assert predicted.route[i].tolist() == after.route[j].tolist()
            before_lane, after_lane = g.lane_ids[now.lane[i]], g.lane_ids[after.lane[j]]
            if not g.internal[now.lane[i]] and g.internal[after.lane[j]]:
                seen["into a junction" if before_lane.startswith("in") else "along or off the ring"] += 1
            elif g.internal[now.lane[i]] and not g.internal[after.lane[j]]:
                seen["out of a junction to " + after_lane[:-2].rstrip("0123456789")] += 1
            seen["lane changes"] += int(change[i] != 0)
        if inserted:
            seen["steps with insertions"] += 1
            continue
        rebuilt = world.observe(predicted)
        keep = [(i, row[v]) for i, v in enumerate(ids) if predicted.present[i]]
        rows, rows_next = (np.array(x) for x in zip(*keep, strict=True))
        np.testing.assert_allclose(rebuilt[rows], obs_next[rows_next], rtol=0, atol=1e-6)
        seen["observations compared"] += len(keep)
    assert seen["into a junction"] >= 10 and seen["out of a junction to c"] >= 20, seen  # arm -> junction -> ring
    assert seen["out of a junction to out"] >= 5 and seen["arrived"] >= 2 and seen["lane changes"] >= 10, seen
    assert seen["observations compared"] >= 15_000 and seen["steps with insertions"] < 100, seen
    assert seen["held agents"] < 0.2 * seen["agent steps"], seen  # mostly constant speed


def test_oracle_predicts_the_neighbours_own_actor_outputs(core: NetworkTraffic, policy: Policy) -> None:
    """``oracle`` without noise: every other agent's predicted proto-action is its own actor output; SUMO's flows
    keep their speed and lane (NaN), and so does the ego; the env's own lane history is left as it was."""
    n = len(core.agent_ids)
    driver = EftDriver(core, policy, ["oracle"] * n)
    x = driver.reset(3, _characters(policy, 3), np.full(n, 3.5))
    for _ in range(80):
        x = core.next_inputs(driver.step(driver.act(x)))
    history = core.lane_graph_state()[4]
    trails, last = copy.deepcopy(history._trails), history._last
    driver.act(x)
    assert driver.last is not None and history._trails == trails and history._last is last
    own = policy.act(x)  # every driving agent's actor output on its own observation, its own character
    rows = core.agent_rows()
    assert len(rows) >= n - 1
    flows = np.setdiff1d(np.arange(driver.last.proto.shape[1]), rows)
    assert flows.size and np.isnan(driver.last.proto[:, flows]).all()
    for e in range(len(rows)):
        others = np.arange(len(rows)) != e
        np.testing.assert_allclose(driver.last.proto[e, rows[others]], own[others], rtol=0, atol=1e-6)
        assert np.isnan(driver.last.proto[e, rows[e]]).all()
    assert driver.last.observation.shape == (len(rows), 14) and np.isfinite(driver.last.observation).all()


def test_fce_and_a_longer_horizon_drive_trips(core: NetworkTraffic, policy: Policy) -> None:
    """``fce`` drives the roundabout, also two steps ahead through the safety layer."""
    n = len(core.agent_ids)
    driver = EftDriver(core, policy, ["fce"] * (n // 2) + ["none"] * (n - n // 2), EftConfig(horizon=2, safety=True))
    episode = drive_episode(driver, 4, _characters(policy, 4), np.full(n, 3.5), 60)
    assert episode.steps == 60 and np.isfinite(episode.reward).all()
    assert isinstance(lane_graph_world_of(core), LaneGraphWorld)


# ---- online inference ---------------------------------------------------------------------------------------
WINDOW_STEPS = 1100  # seed 1: six agents end their first trip at steps 907-1089 and start the next one at once


def test_the_online_window_is_what_the_recorded_inference_builds(core: NetworkTraffic, env: EnvConfig,
                                                                 policy: Policy) -> None:
    """One agent infers (no estimate: only the window is compared), the others drive plainly, for 1100 steps; the
    same episode is then recorded (the same seed, the proto-actions replayed) and turned into samples the way
    ``character-rl infer`` does. For every vehicle with a window the online samples of its last 1000 pairs are the
    recorded path's of the same steps, to 1e-9: the same steps SUMO held (censored), the same lane changes (the
    env's reading between two lanes), no pair across two trips of an agent, SUMO's route lane changes left out.
    The vehicles the observer dropped are those that left the road; the agents whose trip ended keep theirs."""
    n = len(core.agent_ids)
    config = EftConfig(window=1000, every=10**6)
    driver = EftDriver(core, policy, ["inferred"] + ["none"] * (n - 1), config)
    characters, v_target = _characters(policy, 1), np.full(n, 3.5)
    x = driver.reset(1, characters, v_target)
    applied = []
    for _ in range(WINDOW_STEPS):
        applied.append(driver.act(x))
        x = core.next_inputs(driver.step(applied[-1]))
    online = driver.online
    assert online is not None and not online.estimates
    window = online.frame()
    counts = policy_rows(window)["vehicle_id"].value_counts()
    ids = [v for v in online.tracked if counts.get(v, 0) >= config.estimator.min_samples]
    got = online.samples(ids, window)
    on_road = set(core.all_vehicle_observations()[0])
    replay = iter(applied)
    recorded = recording_frame(drive(env, lambda _: next(replay), characters, v_target, 1, WINDOW_STEPS, core=core),
                               0, online.meta)
    recorded = recorded[recorded["step"] >= WINDOW_STEPS - config.window]
    want = samples_from_trajectories(recorded, online.meta, config.estimator, vehicle_ids=ids)
    for name in ("obs_scaled", "v_target_scaled", "accel_observed", "accel_upper", "accel_upper_low", "accel_lower",
                 "lane_observed", "lane_feasible", "mask"):
        a, b = getattr(got.samples, name), getattr(want.samples, name)
        assert a.shape == b.shape, name
        if a.dtype == torch.bool:
            assert torch.equal(a, b), name
        else:
            np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=0, atol=1e-9, err_msg=name)
    np.testing.assert_array_equal(got.truth, want.truth)
    # what the window holds: SUMO's holds, lane changes, agents' second trips, SUMO's route lane changes; and whom
    # the observer dropped: the flows that left, never an agent (on this net a lane change along the lane graph is
    # the lane index's difference in every row: tests/test_eft.py holds the observer to the world's reading)
    assert len(ids) >= 30 and window["accel_held"].sum() >= 500 and window["lane_by_world"].sum() >= 1
    assert (window["lane_change_observed"] != 0).sum() >= 20
    assert (window.groupby("vehicle_id")["trip"].nunique() >= 2).sum() >= 3
    assert set(online.tracked) == on_road | set(core.agent_ids)
    left = set(recorded["vehicle_id"]) - on_road - set(core.agent_ids)  # flows that drove in the window and left
    assert left and not left & set(online.tracked)


def test_inferred_estimates_converge_to_the_truth(core: NetworkTraffic, policy: Policy) -> None:
    """Six agents infer, six drive plainly, for 300 steps (three re-estimations, the protocol's settings): every
    plain agent estimated comes within 0.1 of the truth (the ring's tolerance, tests/test_eft.py), and the mean error
    does not grow from the first estimate to the last. The inferring agents' own estimates are looser, for a stated
    reason: their actions are EFT actions, pi(o_foreseen; c), which the observer's likelihood takes as pi(o; c), and
    on the roundabout a one-step foresight moves the acceleration proto-action by 0.18 on average (p90 0.78;
    0.0001 on the ring; `oracle`, docs/eft.md): measured mean |estimate - truth| 0.175-0.214 at step 300 over seeds
    1, 3, 4, 5 (the plain agents' 0.006 / 0.31 / 0.19 / 0.021: seeds 3 and 4 still converging from 0.7), so 0.25
    here."""
    n = len(core.agent_ids)
    driver = EftDriver(core, policy, ["inferred"] * 6 + ["none"] * (n - 6), EftConfig())
    x = driver.reset(1, _characters(policy, 1), np.full(n, 3.5))
    plain_errors, thinking_errors = [], []
    with torch_threads(1):  # as the protocol runs (a second thread only spins against the machine's other jobs)
        for _ in range(300):
            x = core.next_inputs(driver.step(driver.act(x)))
            online = driver.online
            assert online is not None
            if online.due:
                plain = {a: driver.truth[a] - online.estimates[a] for a in core.agent_ids[6:] if a in online.estimates}
                thinking = [driver.truth[a] - online.estimates[a] for a in core.agent_ids[:6] if a in online.estimates]
                plain_errors.append(plain)
                thinking_errors.append(np.abs(thinking).mean())
    assert len(plain_errors) == 3 and len(plain_errors[-1]) >= 5
    worst = {a: float(np.abs(e).max()) for a, e in plain_errors[-1].items()}
    assert max(worst.values()) < 0.1, worst
    first, last = (np.mean([np.abs(e).mean() for e in errors.values()]) for errors in plain_errors[::2])
    assert last <= first, (first, last)
    assert thinking_errors[-1] < 0.25, thinking_errors
    assert driver.online is not None and policy.character_space.contains(np.array(list(
        driver.online.estimates.values()))).all()


# ---- the protocol -------------------------------------------------------------------------------------------
def test_the_protocol_runs_on_the_roundabout(policy: Policy, tmp_path: Path) -> None:
    """All four modes by default, as on the ring; ``inferred`` re-estimates at step 100 and reports its error."""
    base = policy_env_config(policy, scenario="roundabout")
    resolved = for_world(ProtocolConfig(), base)
    assert resolved.agents == base.n_agents == 12 and resolved.modes == MODES
    config = ProtocolConfig(groups=(1, 2), runs=1, steps=150)
    result = run_protocol(policy, base, config, tmp_path / "rb", progress=False)
    assert all(p.is_file() for p in result.files.values()) and {p.name for p in result.files.values()} == set(
        FILES.values())
    runs = result.runs
    assert len(runs) == 8 and (runs["steps"] == 150).all() and np.isfinite(runs["reward_per_agent"]).all()
    assert set(runs["mode"]) == set(MODES) and "trips" in runs.columns
    assert (runs.groupby("groups")["seed"].nunique() == 1).all()  # paired: one SUMO seed per (n, run)
    mae = runs.set_index("mode")["inferred_mae"]
    assert np.isfinite(mae["inferred"]).all() and mae.drop("inferred").isna().all()
    assert "inferred" in result.text
