"""Inference with a route-input policy (20 inputs, env/route.py): the likelihood and its fast twin with the route
inputs, the route inputs read from trajectory tables on hand cases, and on live roundabout runs the route inputs
the env gave the agents, estimates at the truth, an unfinished path left out and reported, the ``infer`` and
``accuracy`` commands on recorded rollouts and SUMO FCD, and EFT refusing such a policy.

The route-input policy is the shipped ring policy (which explains roundabout agents to 99.7 %, docs/results.md)
with two route-input columns added to its first layer, as large as its other weights: it drives and responds to c
like the ring policy, and its actions depend on the route inputs, so wrong route inputs would miss the truth.
"""

from __future__ import annotations

import copy
import dataclasses
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import torch

from character_rl.analysis.accuracy import AccuracyConfig, run_accuracy
from character_rl.cli import main
from character_rl.eft.protocol import ProtocolConfig, run_protocol
from character_rl.env.layout import OBS_DIM, ROUTE_COLUMNS, ROUTE_INPUT_DIM, CharacterSpace, policy_input_dim
from character_rl.env.network import make_traffic
from character_rl.env.route import RouteMeter, path_route_inputs
from character_rl.inference import estimator
from character_rl.inference.estimator import EstimatorConfig, estimate_characters
from character_rl.inference.fast_nll import ActorNLL
from character_rl.inference.infer import NO_ESTIMATE_COLUMN
from character_rl.inference.likelihood import negative_log_likelihood, proto_actions
from character_rl.inference.routes import trajectory_route_inputs, with_route_inputs
from character_rl.inference.samples import policy_rows, samples_from_trajectories
from character_rl.rl.networks import Actor
from character_rl.rl.policy import Policy
from character_rl.rl.policy_env import policy_env_config
from character_rl.scenario import load
from character_rl.scenario.roundabout import RoundaboutScenario
from character_rl.sim.binaries import sumo_binary
from character_rl.trajectories.drive import drive
from character_rl.trajectories.schema import TrajectoryMeta, write_trajectories
from character_rl.trajectories.table import recordings_frame, trajectory_meta
from tests.helpers import meta_with, ring_recording
from tests.test_fast_nll import random_samples, reference

SPACE = CharacterSpace()
AGENTS, STEPS = 6, 800  # the agents' first trips end from about step 300 on
ROUTE_DIM = policy_input_dim(True)
FAST = ["--iterations", "40", "--restarts", "1", "--start-grid", "0"]
ESTIMATOR = EstimatorConfig()
UNKNOWN_ROUTE = "no path seen to its exit: route inputs unknown"


def with_route(samples: Any, seed: int) -> Any:
    """``samples`` with random route inputs: distances in [-1, 1], the lane flag +-1."""
    g = torch.Generator().manual_seed(seed)
    shape = tuple(samples.mask.shape)
    route = torch.stack([torch.rand(shape, generator=g) * 2 - 1,
                         torch.where(torch.rand(shape, generator=g) < 0.5, -1.0, 1.0)], dim=-1)
    return dataclasses.replace(samples, route=route)


# ---- the likelihood with route inputs -----------------------------------------------------------------------------
def test_the_route_inputs_are_the_actors_last_two_inputs() -> None:
    samples = dataclasses.replace(random_samples(2, 3, seed=0),
                                  route=torch.tensor([[[-0.5, 1.0], [0.25, -1.0], [1.0, 1.0]]] * 2))
    seen: list[torch.Tensor] = []

    def actor(x: torch.Tensor) -> torch.Tensor:
        seen.append(x)
        return torch.zeros(len(x), 2)

    proto_actions(actor, torch.ones(2, 3), samples, SPACE)  # c = 1: scaled 0
    x = seen[0].view(2, 3, ROUTE_DIM)
    assert torch.equal(x[..., :OBS_DIM], samples.obs_scaled) and (x[..., OBS_DIM:OBS_DIM + 3] == 0).all()
    assert torch.equal(x[..., OBS_DIM + 3], samples.v_target_scaled)
    assert x[0, :, ROUTE_COLUMNS].tolist() == [[-0.5, 1.0], [0.25, -1.0], [1.0, 1.0]]


def test_the_fast_nll_and_its_hessian_with_route_inputs_equal_autograd_and_depend_on_them() -> None:
    actor = Actor((16, 16), generator=torch.Generator().manual_seed(1), input_dim=ROUTE_DIM).requires_grad_(False)
    samples = with_route(random_samples(4, 30, seed=2), seed=3)
    u = torch.rand(2, 4, 3, generator=torch.Generator().manual_seed(4)) * 2 - 1
    nll, grad = ActorNLL(actor, samples, 0.4, 1e-3)(u, torch.ones(2, 4, dtype=torch.bool))
    expected_nll, expected_grad = reference(actor, u, samples)
    torch.testing.assert_close(nll, expected_nll, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(grad, expected_grad, rtol=1e-4, atol=1e-3)
    moved, _ = ActorNLL(actor, with_route(samples, seed=5), 0.4, 1e-3)(u, torch.ones(2, 4, dtype=torch.bool))
    assert (moved - nll).abs().max() > 0.1
    c_hat = np.full((4, 3), 0.7)
    config = EstimatorConfig(sigma=0.4)
    fast, _ = estimator._curvatures(actor, c_hat, samples, SPACE, config)
    slow, _ = estimator._autograd_curvatures(actor, c_hat, samples, SPACE, config)
    np.testing.assert_allclose(fast, slow.numpy(), rtol=1e-4, atol=1e-5)


def test_an_actor_and_samples_that_disagree_on_route_inputs_are_one_error() -> None:
    plain, routed = random_samples(2, 10, seed=6), with_route(random_samples(2, 10, seed=6), seed=7)
    u = torch.zeros(1, 2, 3)
    with pytest.raises(ValueError, match=r"takes 20 inputs .* built without route inputs.*route_inputs=policy"):
        ActorNLL(Actor((8,), input_dim=ROUTE_DIM), plain, 0.3, 1e-3)
    with pytest.raises(ValueError, match=r"takes 18 inputs .* built with route inputs"):
        negative_log_likelihood(Actor((8,)), u, routed, SPACE, 0.3)
    with pytest.raises(ValueError, match=r"samples.route must have shape \(2, 10, 2\)"):
        dataclasses.replace(plain, route=torch.zeros(2, 10, 3))


# ---- the route inputs of trajectory tables ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scenario(roundabout: Path) -> RoundaboutScenario:
    loaded = load(str(roundabout))
    assert isinstance(loaded, RoundaboutScenario)
    return loaded


def path_rows(scenario: RoundaboutScenario, vehicle: str, trip: int, edges: tuple[str, ...], first_step: int
              ) -> pd.DataFrame:
    """Rows of one car driving lane 0 of ``edges`` in order, at 1 m and half way along each."""
    lanes = [f"{edge}_0" for edge in edges for _ in range(2)]
    length = scenario.graph.length_m[scenario.graph.lanes(lanes)]
    position = np.where(np.arange(len(lanes)) % 2 == 0, 1.0, length / 2)
    return pd.DataFrame({"vehicle_id": vehicle, "trip": trip, "step": first_step + np.arange(len(lanes)),
                         "lane_id": lanes, "lane_position_m": position})


def test_a_tables_route_inputs_are_each_paths_per_trip_and_unknown_where_it_is_not_seen_to_its_exit(
        scenario: RoundaboutScenario) -> None:
    meta = meta_with(scenario=str(scenario.path), sensing_range_m=1000.0)
    route = scenario.route(0, 2)  # in at arm 0, out at arm 2: its last edge, the exit arm, is a dead end
    done = path_rows(scenario, "a", 1, route, 0)
    cut = path_rows(scenario, "a", 2, scenario.route(1, 3)[:-1], 100)  # the recording ended on the circle
    passing = path_rows(scenario, "b", 0, route[:2], 0)
    table = pd.concat([done, cut, passing], ignore_index=True).sample(frac=1.0, random_state=0)  # any row order
    got = trajectory_route_inputs(table, meta)
    expected = path_route_inputs(RouteMeter(scenario.graph), scenario.graph.lanes(list(done["lane_id"])),
                                 done["lane_position_m"].to_numpy(), 1000.0)
    np.testing.assert_array_equal(got[table["trip"].to_numpy() == 1], expected[table.loc[table["trip"] == 1,
                                                                                           "step"].to_numpy()])
    assert expected[-2:].tolist() == [[-1.0, 1.0], [-1.0, 1.0]]  # on the exit arm: distance 0, no lane to change to
    assert expected[0, 0] > expected[2, 0] > -1.0  # nearer the exit further on
    assert np.isnan(got[table["trip"].to_numpy() != 1]).all()
    rows, ids, unknown = with_route_inputs(table, meta, None)
    assert unknown == ["b"] and ids is None and set(rows["trip"]) == {1}  # "a" keeps its finished trip
    assert with_route_inputs(table, meta, ["b", "a"])[1:] == (["a"], ["b"])
    with pytest.raises(ValueError, match=r"no target vehicle.s path is seen to its exit.*record longer"):
        with_route_inputs(table, meta, ["b"])


def test_a_ring_tables_route_inputs_are_plus_one_and_a_missing_column_or_scenario_is_one_error(
        scenario: RoundaboutScenario) -> None:
    ring = meta_with(scenario="")  # the shipped ring
    table = recordings_frame([ring_recording(steps=120)], ring)
    plain = samples_from_trajectories(table, ring)
    target = samples_from_trajectories(table, ring, route_inputs=True)
    assert plain.samples.route is None and target.samples.route is not None
    assert (target.samples.route[target.samples.mask] == 1.0).all()
    assert torch.equal(target.samples.obs_scaled, plain.samples.obs_scaled)
    assert (trajectory_route_inputs(table, meta_with(scenario="fcd/ring.net.xml")) == 1.0).all()  # a ring's FCD
    rows = path_rows(scenario, "a", 1, scenario.route(0, 2), 0)
    network = meta_with(scenario=str(scenario.path))
    with pytest.raises(ValueError, match=r"columns \['lane_id', 'lane_position_m'\].*lacks \['lane_position_m'\]"):
        trajectory_route_inputs(rows.drop(columns="lane_position_m"), network)
    with pytest.raises(ValueError, match=r"lane_id \['elsewhere_0'\] not lanes of the scenario"):
        trajectory_route_inputs(rows.assign(lane_id="elsewhere_0"), network)
    with pytest.raises(ValueError, match=r"meta.scenario: 'synthetic' is not a scenario folder here"):
        trajectory_route_inputs(rows, meta_with(scenario="synthetic"))


# ---- live runs ------------------------------------------------------------------------------------------------------
def route_policy(scenario: Path, seed: int = 0) -> Policy:
    """The shipped ring policy with two route-input columns (module docstring), its env the roundabout's."""
    base = Policy.default("ring")
    actor = Actor(base.actor.hidden, input_dim=ROUTE_DIM)
    with torch.no_grad():
        for new, old in zip(actor.mlp.layers(actor.mlp.flat), base.actor.mlp.layers(base.actor.mlp.flat),
                            strict=True):
            new.zero_()
            new[..., : old.shape[2]] = old
        first = actor.mlp.layers(actor.mlp.flat)[0][0]
        first[:, -ROUTE_INPUT_DIM:] = float(first[:, 1:-ROUTE_INPUT_DIM].std()) * torch.randn(
            first.shape[0], ROUTE_INPUT_DIM, generator=torch.Generator().manual_seed(seed))
    metadata: dict[str, Any] = copy.deepcopy(base.metadata)
    metadata["config"]["env"] |= {"scenario": str(scenario), "route_inputs": True, "background": [],
                                  "n_agents": AGENTS}
    return Policy(actor, base.character_space, metadata)


@pytest.fixture(scope="module")
def policy(roundabout: Path) -> Policy:
    return route_policy(roundabout)


@pytest.fixture(scope="module")
def policy_file(policy: Policy, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("policy") / "route.pt"
    policy.save(path)
    return path


@dataclasses.dataclass(frozen=True)
class Driven:
    """A noise-free episode of the route-input policy: its table, and the route inputs the env gave each agent at
    each step it acted, by (agent, step)."""

    table: pd.DataFrame
    meta: TrajectoryMeta
    given: dict[tuple[str, int], np.ndarray]


@pytest.fixture(scope="module")
def driven(policy: Policy, roundabout: Path) -> Driven:
    env = policy_env_config(policy, scenario=str(roundabout), n_agents=AGENTS, steps=STEPS)
    assert env.route_inputs
    core = make_traffic(env)
    given: dict[tuple[str, int], np.ndarray] = {}
    step = [0]

    def act(x: np.ndarray) -> np.ndarray:
        for i, agent in enumerate(core.agent_ids_driving()):
            given[(agent, step[0])] = x[i, ROUTE_COLUMNS].astype(np.float64)
        step[0] += 1
        return policy.act(x)

    try:
        chars = env.character_space.sample(np.random.default_rng(0), AGENTS)
        rec = drive(env, act, chars, np.full(AGENTS, env.v_target_mps), 123, STEPS, core=core)
        meta = trajectory_meta(env, core.sensing_range_m, core.n_lanes, str(core.scenario.path))
    finally:
        core.close()
    return Driven(recordings_frame([rec], meta), meta, given)


def test_the_samples_route_inputs_are_those_the_env_gave_the_agents_on_every_finished_trip(driven: Driven) -> None:
    agents = driven.table[driven.table["is_agent"]].reset_index(drop=True)
    route = trajectory_route_inputs(agents, driven.meta)
    known = np.isfinite(route).all(axis=1)
    given = np.array([driven.given[key] for key in zip(agents["vehicle_id"], agents["step"], strict=True)])
    np.testing.assert_allclose(route[known], given[known], atol=1e-6)
    last_trip = (agents.groupby("vehicle_id")["trip"].transform("max") == agents["trip"]).to_numpy()
    assert known[~last_trip].all() and not known.all()  # an unfinished last trip is left out, every other kept
    assert agents.loc[known, "vehicle_id"].nunique() == AGENTS and known.sum() > 0.6 * len(agents)
    target = samples_from_trajectories(driven.table, driven.meta, ESTIMATOR,
                                       vehicle_ids=sorted(agents["vehicle_id"].unique()), route_inputs=True)
    assert target.samples.route is not None and not target.no_route
    for j, vehicle in enumerate(target.vehicle_ids):
        rows = policy_rows(agents[known & (agents["vehicle_id"] == vehicle).to_numpy()]).sort_values("step")
        n = int(target.samples.n_samples[j])
        assert n == len(rows)
        want = np.array([driven.given[(vehicle, s)] for s in rows["step"]])
        np.testing.assert_allclose(target.samples.route[j, :n].numpy(), want, atol=1e-6)


def test_noise_free_estimates_are_at_the_truth_which_needs_the_true_route_inputs(policy: Policy,
                                                                                  driven: Driven) -> None:
    ids = sorted(driven.table.loc[driven.table["is_agent"], "vehicle_id"].unique())
    target = samples_from_trajectories(driven.table, driven.meta, ESTIMATOR, vehicle_ids=ids, route_inputs=True)
    result = estimate_characters(policy.actor, policy.character_space, target.samples, ESTIMATOR, progress=False)
    err = np.abs(result.c_hat - target.truth)
    assert err.max() < 0.1 and 100.0 * (1.0 - err.mean() / 2.0) > 99.0  # SPEC §8 accuracy, C's width 2
    assert target.samples.route is not None
    truth = torch.tensor(target.truth, dtype=torch.float32)
    ring_like = dataclasses.replace(target.samples, route=torch.ones_like(target.samples.route))
    with torch.no_grad():
        at_truth = negative_log_likelihood(policy.actor, truth, target.samples, SPACE, ESTIMATOR.sigma)
        wrong_route = negative_log_likelihood(policy.actor, truth, ring_like, SPACE, ESTIMATOR.sigma)
    per_sample = at_truth.numpy() / target.samples.n_samples.numpy()
    assert (result.nll_per_sample <= per_sample + 1e-4).all()  # where off the truth, the data prefer the estimate
    assert (wrong_route > at_truth + 0.1 * target.samples.n_samples).all()  # route inputs +1 miss every agent


def test_infer_on_a_rollout_cut_short_names_the_agents_not_yet_at_an_exit_and_estimates_the_others(
        policy_file: Path, driven: Driven, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    agents = driven.table[driven.table["is_agent"]]
    cut = int(agents[agents["trip"] == 1].groupby("vehicle_id")["step"].max().min()) + 1  # the first trip's end
    kept = driven.table[driven.table["step"] < cut]
    last_lane = kept[kept["is_agent"]].sort_values("step").groupby("vehicle_id")["lane_id"].last()
    on_exit = last_lane.str.startswith("out")  # the exit arms (out<a>), where the network ends
    finished, driving = sorted(last_lane.index[on_exit]), sorted(last_lane.index[~on_exit])
    assert finished and driving
    trajectories = write_trajectories(kept, driven.meta, tmp_path / "cut.parquet")
    out = tmp_path / "characters.csv"
    assert main(["infer", "--policy", str(policy_file), "--trajectories", str(trajectories), *FAST, "--no-smooth",
                 "--out", str(out)]) == 0
    table = pd.read_csv(out, dtype={"vehicle_id": str}, keep_default_na=False, na_values=[""]).set_index("vehicle_id")
    assert table.loc[driving, NO_ESTIMATE_COLUMN].eq(UNKNOWN_ROUTE).all()
    assert table.loc[driving, ["c1", "c2", "c3"]].isna().all().all() and (table.loc[driving, "n_samples"] == 0).all()
    assert table.loc[finished, NO_ESTIMATE_COLUMN].isna().all() and table.loc[finished, "c1"].notna().all()
    printed = capsys.readouterr().out
    assert "not seen to the exit of any of their paths" in printed and driving[0] in printed


def test_accuracy_with_a_route_input_policy_runs_on_a_roundabout(policy_file: Path, roundabout: Path,
                                                                  tmp_path: Path) -> None:
    """``character-rl accuracy --policy route.pt --scenario rb --episodes 1 --steps 1000 --noise 0 --no-smooth``,
    through its API with a small likelihood landscape (figure A) to keep the test short."""
    policy = Policy.load(policy_file)
    config = AccuracyConfig(episodes=1, steps=1000, noise_levels=(0.0,), contour_grid=5, path_starts=1,
                            path_iterations=20, estimator=EstimatorConfig(restarts=1, start_grid=3, iterations=400))
    result = run_accuracy(policy, policy_env_config(policy, scenario=str(roundabout)), config, tmp_path / "acc",
                          progress=False)
    estimates = pd.read_csv(result.files["estimates"])
    assert len(estimates) >= AGENTS - 1 and estimates[["c1", "c2", "c3"]].notna().all().all()
    assert float(pd.read_csv(result.files["table"])["accuracy_pct"].iloc[0]) > 97.0


def test_an_fcd_of_a_plain_sumo_roundabout_run_infers_with_a_route_input_policy(
        policy_file: Path, roundabout: Path, tmp_path: Path) -> None:
    """``infer`` as it runs by default: the states smoothed (pooled over the scene) before the estimate."""
    fcd = tmp_path / "fcd.xml"
    subprocess.run([sumo_binary("sumo"), "-c", str(roundabout / "roundabout.sumocfg"), "--end", "120",
                    "--fcd-output", str(fcd), "--no-step-log"], check=True, capture_output=True, timeout=120)
    out = tmp_path / "characters.csv"
    assert main(["infer", "--policy", str(policy_file), "--trajectories", str(fcd), "--net",
                 str(roundabout / "roundabout.net.xml"), *FAST, "--out", str(out)]) == 0
    steps = list(ET.parse(fcd).iter("timestep"))
    seen = {v.get("id") for step in steps for v in step.iter("vehicle")}
    at_end = {v.get("id") for v in steps[-1].iter("vehicle")}
    table = pd.read_csv(out, dtype={"vehicle_id": str}, keep_default_na=False, na_values=[""]).set_index("vehicle_id")
    assert set(table.index) == seen
    unknown = set(table.index[table[NO_ESTIMATE_COLUMN] == UNKNOWN_ROUTE])
    assert unknown and unknown <= at_end  # only cars still on the road at the end lack their route inputs
    left = table.loc[sorted(seen - at_end)]
    assert left.loc[left["n_samples"] >= EstimatorConfig().min_samples, "c1"].notna().all()
    assert left["c1"].notna().sum() > 10


def test_eft_refuses_a_route_input_policy_before_any_output(policy: Policy, roundabout: Path,
                                                             tmp_path: Path) -> None:
    env = policy_env_config(policy, scenario=str(roundabout))
    with pytest.raises(ValueError, match=r"policy: EFT takes a policy of 18 inputs; this one takes 20.*route inputs"):
        run_protocol(policy, env, ProtocolConfig(groups=(1,), runs=1, steps=10), tmp_path / "eft", progress=False)
    assert not (tmp_path / "eft").exists()
