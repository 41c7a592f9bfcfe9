"""The shipped policy drives differently for every c (README): its actions depend on c, and on real SUMO its extreme
characters keep the documented order of follower gap and lane changes (docs/results.md, behaviour); its provenance
file agrees with the policy file."""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from character_rl.analysis.behaviour import summarise_run
from character_rl.env.config import EnvConfig
from character_rl.env.core import RingTraffic
from character_rl.paths import DEFAULT_POLICY
from character_rl.rl.policy import Policy, torch_threads
from character_rl.rl.policy_env import policy_env_config
from character_rl.trajectories.drive import drive
from tests.helpers import ROOT, load_script


@pytest.fixture(scope="module")
def shipped() -> tuple[Policy, EnvConfig]:
    """The shipped policy and the env it was trained in (its traffic mix; no sensor noise)."""
    policy = Policy.default()
    return policy, policy_env_config(policy)


def _inputs_of_a_drive(policy: Policy, env: EnvConfig) -> np.ndarray:
    """Policy inputs [240, 18]: every 10th step of 200 steps of the policy's own driving at c = (1, 1, 1), seed 0."""
    core = RingTraffic(replace(env, episode_steps=200))
    try:
        core.reset(0, np.ones((env.n_agents, 3)), np.full(env.n_agents, env.v_target_mps))
        inputs = [core.policy_inputs(core.observations()[1])]
        for _ in range(199):
            inputs.append(core.step(policy.act(inputs[-1])).inputs.copy())
    finally:
        core.close()
    return np.concatenate(inputs[::10])


def test_the_shipped_policys_actions_depend_on_every_component_of_c(shipped: tuple[Policy, EnvConfig]) -> None:
    """On a fixed batch of observations (its own driving), moving c_k from 0 to 2 (the other two at 1) moves the
    acceleration proto-action by 0.84 / 0.44 / 0.43 on average for k = 1, 2, 3, and any two corners of C give actions
    at least 0.21 apart on average (2026-12-25); the margins: 0.2 and 0.1."""
    policy, env = shipped
    x = _inputs_of_a_drive(policy, env)
    with torch_threads(1):
        for k in range(3):
            low, high = x.copy(), x.copy()
            low[:, 14:17] = high[:, 14:17] = 0.0  # c = 1 scaled to [-1, 1]
            low[:, 14 + k], high[:, 14 + k] = -1.0, 1.0  # c_k = 0 and 2
            moved = np.abs(policy.act(high) - policy.act(low)).mean(axis=0)
            assert moved[0] >= 0.2, (k + 1, moved)
        actions = []
        for corner in itertools.product((-1.0, 1.0), repeat=3):
            at_corner = x.copy()
            at_corner[:, 14:17] = corner
            actions.append(policy.act(at_corner))
    apart = [np.abs(a - b).mean(axis=0).max() for a, b in itertools.combinations(actions, 2)]
    assert min(apart) >= 0.1, apart


def _behaviour(policy: Policy, env: EnvConfig, c: tuple[float, float, float], seed: int,
               steps: int) -> dict[str, float]:
    """One run of ``steps`` steps in which every learning agent has character c, summarised as Figure 7 does
    (after a warm-up of a tenth of the run, as Figure 7's 300 of 3000 steps)."""
    env = replace(env, episode_steps=steps)
    core = RingTraffic(env)
    try:
        with torch_threads(1):
            rec = drive(env, policy.act, np.tile(c, (env.n_agents, 1)), np.full(env.n_agents, env.v_target_mps),
                        seed, steps, core=core)
        return summarise_run(rec, core.sensing_range_m, warmup_steps=steps // 10)
    finally:
        core.close()


def test_the_shipped_policys_extreme_characters_keep_the_documented_order(shipped: tuple[Policy, EnvConfig]) -> None:
    """Inside C (the other two weights at 1, where docs/results.md finds all three trends), seeds 0 and 1:
    c2 = 2 keeps a larger gap to the follower than c2 = 0 (1000 steps: 44.7 / 46.3 m against 38.7 / 34.4 m; over
    seeds 0-4, with a 200-step warm-up, larger in every one by 6.7-17.6 m), and c3 = 0 changes lanes more often than
    c3 = 2 (3000 steps: 4.22 / 1.70 against 1.46 / 1.15 per vehicle-minute; more in each of seeds 0-4, by 1.5-19x;
    at 1000 steps the order is not robust). Margins on the means over the two seeds: 5 m (measured 9.0 m) and a
    factor 1.5 (measured 2.2) (2026-12-25)."""
    policy, env = shipped
    seeds = (0, 1)

    def mean(metric: str, c: tuple[float, float, float], steps: int) -> float:
        return float(np.mean([_behaviour(policy, env, c, s, steps)[metric] for s in seeds]))

    assert mean("follower_gap_m", (1, 2, 1), 1000) >= mean("follower_gap_m", (1, 0, 1), 1000) + 5.0
    assert mean("lane_changes_per_min", (1, 1, 0), 3000) >= 1.5 * mean("lane_changes_per_min", (1, 1, 2), 3000)


def test_the_shipped_provenance_agrees_with_the_policy_file(tmp_path: Path) -> None:
    """assets/provenance.json is what runners/shipped_provenance.py writes from the policy file (run again, the same
    bytes), and its fields agree with the file: sizes, the weights' hash, C, and the config against the counts."""
    script = load_script(ROOT / "runners" / "shipped_provenance.py")
    shipped_record = DEFAULT_POLICY.parent / "provenance.json"
    script.main(["--out", str(tmp_path / "provenance.json")])
    assert (tmp_path / "provenance.json").read_text() == shipped_record.read_text()
    record = json.loads(shipped_record.read_text())
    policy = Policy.default()
    weights = policy.actor.mlp.flat.detach().numpy()
    facts = record["policy_file"]
    assert facts["actor_sha256"] == hashlib.sha256(weights.tobytes()).hexdigest()
    assert facts["bytes"] == DEFAULT_POLICY.stat().st_size
    config = record["config"]
    hidden = config["td3"]["hidden"]
    assert facts["hidden"] == list(policy.actor.hidden) == hidden == record["td3_config"]["hidden"]
    sizes = [18, *hidden, 2]  # a bias and the weights per layer
    assert facts["parameters"] == weights.size == sum((a + 1) * b for a, b in itertools.pairwise(sizes))
    assert record["td3_config"] == config["td3"]
    space = config["env"]["character_space"]
    assert facts["character_space"] == space == {"low": list(policy.character_space.low),
                                                 "high": list(policy.character_space.high)}
    assert record["v_max_mps"] == config["env"]["v_max_mps"] and record["seed"] == config["seed"]
    assert record["env_steps"] == config["total_env_steps"]
    assert record["episodes"] == config["total_env_steps"] // config["env"]["episode_steps"]
    # one update per env step from the step at which the buffer first holds learning_starts transitions
    first_update = math.ceil(config["learning_starts"] / config["env"]["n_agents"])
    assert config["updates_per_env_step"] == 1.0
    assert record["n_updates"] == config["total_env_steps"] - first_update + 1
    assert record["not_recorded"] and record["cpu_capability"].startswith("not recorded")
