"""Figure 7 as a reward ablation (SPEC §9): the character space on one axis, its draws, its relabelling, its
files and its sweeps."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from character_rl.analysis.behaviour import BehaviourConfig, sweep_jobs
from character_rl.analysis.figure7 import run_figure7
from character_rl.config import load_config
from character_rl.env.config import EnvConfig
from character_rl.env.layout import CharacterSpace
from character_rl.rl.networks import Actor
from character_rl.rl.policy import Policy
from character_rl.rl.replay import Batch
from character_rl.rl.td3 import TD3, TD3Config, character_space_from_state, character_space_state
from character_rl.rl.train import TrainConfig
from tests.helpers import ROOT

FIGURE7 = ROOT / "runners" / "configs" / "figure7"


@pytest.mark.parametrize(("axis", "others"), [(1, 0.0), (2, 0.0), (3, 0.0), (2, 0.25)])
def test_an_axis_space_draws_its_own_weight_alone(axis: int, others: float) -> None:
    space = CharacterSpace(axis=axis, others=others)
    c = space.sample(np.random.default_rng(0), 2000)
    off = [k for k in range(3) if k != axis - 1]
    assert (c[:, off] == others).all()
    assert 0 <= c[:, axis - 1].min() < 0.01 and 1.99 < c[:, axis - 1].max() <= 2  # uniform over [0, 2]
    assert space.contains(c).all()
    assert not space.contains(np.array([1.0, 1.0, 1.0]))  # inside the box, off the axis
    assert not space.contains(np.where(np.arange(3) == axis - 1, 1.0, others + 0.1))  # off by 0.1
    assert space.describe() == f"C_{axis} = {{c{axis} in [0, 2], c{off[0] + 1} = c{off[1] + 1} = {others:g}}}"


def test_the_full_box_draws_as_before() -> None:
    """No axis: the same stream gives the same characters as a plain uniform draw over the box."""
    c = CharacterSpace().sample(np.random.default_rng(3), 5)
    assert np.array_equal(c, np.random.default_rng(3).uniform(0.0, 2.0, size=(5, 3)))
    assert CharacterSpace().describe() == "C = [[0.0, 0.0, 0.0], [2.0, 2.0, 2.0]]"


def test_bad_axes_are_one_clear_error() -> None:
    with pytest.raises(ValueError, match=r"character_space.axis: must be 1, 2 or 3"):
        CharacterSpace(axis=4)
    with pytest.raises(ValueError, match=r"character_space.axis: must be 1, 2 or 3"):
        CharacterSpace(axis=True)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"others: with axis = 1, c2 is held at 0, which needs low <= others <="):
        CharacterSpace(low=(0.0, 0.5, 0.0), axis=1)
    with pytest.raises(ValueError, match=r"others: with axis = 2, c1 is held at 3, which needs"):
        CharacterSpace(axis=2, others=3.0)
    with pytest.raises(ValueError, match=r"character_space.others: holds the weights off an axis, so it needs axis"):
        CharacterSpace(others=0.5)


@pytest.mark.parametrize("others", [0.0, 0.25])
def test_relabelling_on_an_axis_keeps_the_other_weights_where_they_are_held(others: float) -> None:
    space = CharacterSpace(axis=2, others=others)
    td3 = TD3(TD3Config(hidden=(8, 8), relabel_fraction=1.0), space, seed=0)
    g = torch.Generator().manual_seed(0)
    batch = Batch(obs=torch.rand(400, 18, generator=g) * 2 - 1, action=torch.zeros(400, 2),
                  reward_terms=torch.randn(400, 4, generator=g), next_obs=torch.rand(400, 18, generator=g) * 2 - 1,
                  terminated=torch.zeros(400, 1))
    relabelled = td3.relabel(batch)
    c = space.unscale(relabelled.obs[:, 14:17].numpy().astype(np.float64))
    assert np.allclose(c[:, [0, 2]], others, atol=1e-6) and c[:, 1].min() < 0.05 and c[:, 1].max() > 1.95
    assert torch.equal(relabelled.obs[:, 14:17], relabelled.next_obs[:, 14:17])
    weights = td3.term_weights(relabelled.obs)
    assert torch.allclose(weights[:, [0, 2]], torch.full((400, 2), others), atol=1e-6)  # R1, R3 held there


def test_the_full_box_relabels_as_before() -> None:
    """Without an axis the relabelled characters are the plain uniform draw in [-1, 1] of the update stream."""
    td3 = TD3(TD3Config(hidden=(8, 8), relabel_fraction=1.0), CharacterSpace(), seed=0)
    batch = Batch(obs=torch.zeros(10, 18), action=torch.zeros(10, 2), reward_terms=torch.zeros(10, 4),
                  next_obs=torch.zeros(10, 18), terminated=torch.zeros(10, 1))
    expected = torch.rand(10, 3, generator=TD3(TD3Config(hidden=(8, 8)), CharacterSpace(), seed=0)._update_generator)
    assert torch.equal(td3.relabel(batch).obs[:, 14:17], expected * 2 - 1)


def test_the_axis_travels_in_checkpoints_and_policy_files() -> None:
    for space in (CharacterSpace(axis=3), CharacterSpace(axis=1, others=0.25)):
        assert character_space_from_state(character_space_state(space)) == space
    assert "axis" not in character_space_state(CharacterSpace())  # the ring's files are unchanged


@pytest.mark.parametrize("axis", [1, 2, 3])
def test_the_figure7_presets_train_on_their_axis(axis: int) -> None:
    config = load_config(TrainConfig, "quick", FIGURE7 / f"c{axis}.toml")
    quick = load_config(TrainConfig, "quick")
    assert config.env.character_space == CharacterSpace(axis=axis, others=0.25)
    assert config.env.background == quick.env.background and config.td3 == quick.td3
    assert config.total_env_steps == quick.total_env_steps


def test_a_sweep_on_an_axis_sweeps_that_axis_only(tmp_path: Path) -> None:
    env = EnvConfig(character_space=CharacterSpace(axis=2))
    config = BehaviourConfig(values=(0.0, 0.5, 1.0, 1.5, 2.0), seeds=(0, 1, 2))
    jobs = sweep_jobs(env, config)
    assert {labels["component"] for labels, _, _ in jobs} == {2} and len(jobs) == 15
    assert all(c[0] == 0 and c[2] == 0 for _, c, _ in jobs)
    with pytest.raises(ValueError, match=r"C_2 = \{c2 in \[0, 2\], c1 = c3 = 0\}"):
        sweep_jobs(env, BehaviourConfig(values=(0.0, 0.5, 1.0, 1.5, 2.0), seeds=(0, 1, 2), others=1.0))


def test_a_sweep_of_an_axis_policy_holds_the_other_two_where_it_trained_by_default() -> None:
    env = EnvConfig(character_space=CharacterSpace(axis=3, others=0.25))
    jobs = sweep_jobs(env, BehaviourConfig(seeds=(0, 1, 2)))
    assert all(c[0] == 0.25 and c[1] == 0.25 for _, c, _ in jobs) and {c[2] for _, c, _ in jobs} >= {0.0, 2.0}
    box = sweep_jobs(EnvConfig(), BehaviourConfig(seeds=(0, 1, 2)))  # all of C: the others at 0, Figure 7's edge
    assert all(np.delete(c, labels["component"] - 1).tolist() == [0, 0] for labels, c, _ in box)
    with pytest.raises(ValueError, match=r"others: the other two components' value must lie inside C_3"):
        sweep_jobs(env, BehaviourConfig(seeds=(0, 1, 2), others=0.0))


def _axis_policy(axis: int | None, others: float = 0.0) -> Policy:
    torch.manual_seed(axis or 0)
    return Policy(Actor((8,)), CharacterSpace(axis=axis, others=others), {"config": {"env": {"n_agents": 3}}})


def test_the_figure7_job_sweeps_each_axis_policy_on_its_axis_beside_the_multi_policy(
        default_scenario: Path, tmp_path: Path) -> None:
    axes = [_axis_policy(k, others=0.25) for k in (1, 2, 3)]
    config = BehaviourConfig(values=(0.0, 0.5, 1.0, 1.5, 2.0), seeds=(0, 1, 2), steps=12, warmup_steps=2)
    with pytest.raises(ValueError, match=r"the policy for c2 must be trained on the axis C_2"):
        run_figure7([axes[0], axes[0], axes[2]], None, tmp_path / "refused", config, progress=False)
    with pytest.raises(ValueError, match=r"must hold the other two weights at one value, got \[0.0, 0.25\]"):
        run_figure7([_axis_policy(1), axes[1], axes[2]], None, tmp_path / "refused", config, progress=False)
    with pytest.raises(ValueError, match=r"multi-character policy must be trained on all of C"):
        run_figure7(axes, axes[1], tmp_path / "refused", config, progress=False)
    assert not (tmp_path / "refused").exists()
    out = tmp_path / "f7"
    result = run_figure7(axes, _axis_policy(None), out, config, progress=False)
    runs = pd.read_csv(result.files["runs"])
    assert sorted(p.name for p in out.iterdir()) == ["figure7.png", "figure7_runs.csv", "figure7_trends.csv"]
    for k in (1, 2, 3):
        own = runs[runs.policy == f"C_{k}"]
        assert set(own.component) == {k} and len(own) == 5 * 3
    assert len(runs[runs.policy == "C"]) == 3 * 5 * 3
    table = result.trends
    assert len(table) == 6 and set(table.columns) >= {"policy", "spearman_rho", "holds", "bands_apart"}
    assert re.search(r"^[0-3] of 3 axis policies hold their trend", result.text, flags=re.M), result.text
