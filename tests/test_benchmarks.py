"""The benchmarks' own logic: the learner's interleaved rounds and product count, the env benchmark's verdict, and
every script's refusal of bad input."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType, SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import torch

from character_rl.env.layout import CharacterSpace
from character_rl.rl.td3 import TD3, TD3Config
from tests.helpers import ROOT, load_script


@pytest.fixture(scope="module")
def bench() -> ModuleType:
    return load_script(ROOT / "benchmarks" / "train_step.py")


def test_rounds_are_interleaved_across_learners(bench: ModuleType, monkeypatch: pytest.MonkeyPatch) -> None:
    """On a clock that only the updates move: a's update takes 10 ms in round 1 and 20 ms in round 2, b's 40 ms."""
    calls: list[str] = []
    clock = [0.0]
    monkeypatch.setattr(bench, "time", SimpleNamespace(perf_counter=lambda: clock[0]))

    def update_of(name: str) -> Callable[[object], None]:
        def update(batch: object) -> None:
            calls.append(name)
            clock[0] += 0.04 if name == "b" else (0.01 if calls.count("a") <= 203 else 0.02)
        return update

    buffer = bench.filled_buffer(64)
    updates = {(name, 8): update_of(name) for name in ("a", "b")}
    rates = bench.updates_per_second(updates, buffer, n_updates=3, rounds=2)
    # (best, median) updates/s: a 3 / 0.03 s = 100 and 3 / 0.06 s = 50; b 3 / 0.12 s = 25 in both rounds
    assert rates == {("a", 8): pytest.approx((100.0, 75.0)), ("b", 8): pytest.approx((25.0, 25.0))}
    # 200 warm-up updates each, then round 1 of a and of b, then round 2 of both.
    assert calls[:400] == ["a"] * 200 + ["b"] * 200
    assert calls[400:] == ["a"] * 3 + ["b"] * 3 + ["a"] * 3 + ["b"] * 3


def test_the_plain_learner_runs_42_products_per_actor_step(bench: ModuleType, monkeypatch: pytest.MonkeyPatch) -> None:
    # A critic-only update: actor target and critic target forward (3 + 3), critic forward (3), critic backward
    # (3 weight gradients, 2 hidden-input gradients) = 14. The actor step adds critic 1 forward (3), its backward
    # to the action only (2 hidden + 1 input), the actor forward (3) and backward (3 + 2) = 14: 14 + 14 + 14.
    learner = TD3(TD3Config(batch_size=16), CharacterSpace(), seed=0)
    products = bench.learner_products(learner, bench.filled_buffer(64), 16)
    assert len(products) == 42
    assert all(a.shape[-1] == b.shape[-2] for a, b, _ in products)  # every recorded pair is a valid product
    # The replay reads the learner's own tensors (so its layouts): the forward products read the weights as
    # transposed views of the networks' flat parameters.
    weights = {net.mlp.flat.untyped_storage().data_ptr() for net in (learner.actor, learner.critic)}
    assert sum(b.untyped_storage().data_ptr() in weights and not b.is_contiguous() for _, b, _ in products) >= 9
    ticks = iter([0.0, 0.5, 1.0, 2.0])  # the torch replay's round takes 0.5 s, the numpy one's 1 s
    monkeypatch.setattr(bench, "time", SimpleNamespace(perf_counter=lambda: next(ticks)))
    rates = bench.products_per_second(products, 2, rounds=1)
    assert rates == {"torch": pytest.approx(100 * 2 / 0.5), "numpy": pytest.approx(100 * 2 / 1.0)}  # updates/s
    # the numpy replay computes the same products, on the same memory
    for (a, b, out), (an, bn, on) in zip(products, bench.numpy_products(products), strict=True):
        assert out is None or np.shares_memory(on, out.numpy())
        np.testing.assert_allclose(np.matmul(an, bn), torch.bmm(a, b).numpy(), rtol=1e-4, atol=1e-5)


def test_the_products_timed_inside_updates_are_a_part_of_their_time_and_bmm_is_given_back(bench: ModuleType) -> None:
    learner, buffer, real = TD3(TD3Config(batch_size=16), CharacterSpace(), seed=0), bench.filled_buffer(64), torch.bmm
    start = time.perf_counter()
    with bench.WatchedProducts(keep=False) as watch:
        for _ in range(4):
            learner.update(buffer.sample(16))
    elapsed = time.perf_counter() - start
    assert torch.bmm is real and watch.products == []
    assert 0 < watch.seconds < elapsed  # 84 products, each timed by itself, within the updates' own time
    with bench.WatchedProducts() as kept:
        for _ in range(4):
            learner.update(buffer.sample(16))
    assert len(kept.products) == 84 and kept.seconds > 0
    assert 0 < bench.products_in_updates(learner, buffer, 16, n_updates=2, rounds=2) < float("inf")


def test_the_ablation_runner_reads_a_runs_progress_and_prints_its_table(tmp_path: Path) -> None:
    ablation = load_script(ROOT / "runners" / "ablation.py")
    assert ablation.trained_steps(tmp_path) == 0  # nothing trained yet
    (tmp_path / "metrics.csv").write_text("env_step,episode\n1000,0\n2000,1\n")
    assert ablation.trained_steps(tmp_path) == 2000
    table = pd.DataFrame({"variant": ["plain"], "seed": [0], "rho_c1": [-0.9643]})
    assert ablation.markdown(table).splitlines() == ["| variant | seed | rho_c1 |", "|---|---|---|",
                                                     "| plain | 0 | -0.96 |"]


@pytest.mark.parametrize(("script", "argv", "message"), [
    ("train_step.py", ["--updates", "0"], "argument --updates: must be an integer >= 1, got 0"),
    ("train_step.py", ["--buffer-rows", "10"], "--buffer-rows: need at least 512 (the largest batch), got 10"),
    ("sim_step.py", ["--steps", "-5"], "argument --steps: must be an integer >= 1, got -5"),
    ("env_step.py", ["--steps", "5000"], "--steps: must be in [1, 3000], got 5000"),
    ("env_step.py", ["--scenario", "roundabout", "--steps", "5000"], "--steps: must be in [1, 3000], got 5000"),
    ("inference.py", ["--policy", "nope.pt"], "policy file not found: nope.pt"),
    ("collect_scaling.py", ["--rounds", "0"], "argument --rounds: must be an integer >= 1, got 0"),
    ("collect_scaling.py", ["--env-steps", "5000"], "--env-steps: must be in [1, 3000], got 5000"),
])
def test_a_benchmark_refuses_bad_input_in_one_line_before_any_work(
        script: str, argv: list[str], message: str, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    module = load_script(ROOT / "benchmarks" / script)
    monkeypatch.setattr("sys.argv", [script, *argv])
    with pytest.raises(SystemExit) as exit_:
        module.main()
    captured = capsys.readouterr()
    assert exit_.value.code == 2 and captured.out == ""
    assert captured.err == f"error: {message} (see {script} --help)\n"


@pytest.mark.parametrize(("scenario", "goal"), [("ring", 0.5), ("roundabout", 0.4)])
def test_the_env_benchmark_ends_with_its_verdict_and_none_when_the_replay_did_other_work(
        scenario: str, goal: float, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    module = load_script(ROOT / "benchmarks" / "env_step.py")
    monkeypatch.setattr("sys.argv", ["env_step.py", "--scenario", scenario, "--steps", "30", "--repeats", "1"])
    module.main()
    out = capsys.readouterr().out.splitlines()
    ratio = float(next(line for line in out if line.startswith("ratio env / raw")).split()[-1])
    assert "raw replay reproduced the env's final states: yes" in out
    head, verdict = out[-1].rsplit(": ", 1)
    assert head == f"goal: env / raw >= {goal:g} (median wall-time ratio)" and verdict in ("met", "NOT met")
    if abs(ratio - goal) > 0.005:  # the printed ratio is rounded to 2 decimals
        assert verdict == ("met" if ratio > goal else "NOT met")
    monkeypatch.setattr(module, "same_states", lambda a, b: False)
    module.main()
    assert capsys.readouterr().out.splitlines()[-1].endswith("NOT judged (the replay did other work than the env)")


def test_collection_rates_are_the_agent_steps_of_every_worker_over_the_rounds_wall_time() -> None:
    """Two workers whose env steps give 6 and 4 agent-steps (transitions), on a clock that reads 0 s and 3 s."""
    module = load_script(ROOT / "benchmarks" / "collect_scaling.py")

    class CountingWorker:
        def __init__(self, agents: int) -> None:
            self.agents, self.steps = agents, 0

        def submit(self, actor_state: object, n_steps: int, random_actions: bool = False) -> None:
            self.steps = n_steps

        def result(self) -> list[int]:  # as long as Transitions of that many agent-steps
            return [0] * (self.agents * self.steps)

    ticks = iter([0.0, 3.0])
    rate = module.rate([CountingWorker(6), CountingWorker(4)], {}, steps=5, rounds=3, clock=lambda: next(ticks))
    assert rate == pytest.approx(3 * 5 * (6 + 4) / 3.0)  # 150 agent-steps in 3 s
    assert module.efficiency(100.0, 150.0) == pytest.approx(0.75) and module.efficiency(100.0, 200.0) == 1.0
