"""Cost of an EFT step per agent, by mode and horizon, against a plain env step measured in the same run; and
whether the paper's protocol (5 group counts x 10 runs x 4 modes x 3000 steps) fits the goal of 2 hours.

World: the protocol's, 21 learning agents alone on the shipped ring, the shipped policy, every agent in the mode
timed (``character-rl eft``'s episodes, :func:`character_rl.eft.agent.drive_episode`), one torch thread.

* yardstick, mode ``none``: the policy on every agent's observation and one env step (the plain protocol step);
* ``oracle`` and ``fce`` at horizons ``--horizons`` (default 1 2 3): foresight for all 21 agents. Short episodes
  of ``--steps`` (default 500) alternate with the yardstick ``--repeats`` times (default 3); each is compared
  with the yardstick run just before it, and the medians are reported: the step (ms), the extra cost per
  thinking agent ((mode - plain) / 21, ms) and the ratio mode / plain. A shared machine's speed drifts by up to
  2x within seconds; the ratios drift less than the times.
* ``inferred`` (horizon 1, ``EftConfig``'s defaults): its cost is the re-estimation every ``every`` steps on
  windows that fill over the first ``window`` steps, so it is timed on whole episodes of the protocol's 3000
  steps (``--inferred-episodes``, default 1), with the time spent in the estimates apart (cold: a vehicle's
  first, warm: the later ones).

The estimate of the protocol scales each mode's measured time per step (horizon 1) to 3000-step episodes, 50 of
each mode, and says whether the sum fits within 2 hours; if not, how much the inferred episodes' estimates must
shrink (window x warm iterations / every). Wall time and CPU time of this thread are both printed.
Run: .venv/bin/python benchmarks/eft_step.py [--steps 500] [--repeats 3] [--horizons 1 2 3]
[--inferred-episodes 1]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from character_rl.cli import Parser, count_arg, integer_at_least
from character_rl.eft.agent import EftDriver, drive_episode
from character_rl.eft.config import EftConfig
from character_rl.eft.online import OnlineInference
from character_rl.env.network import make_traffic
from character_rl.rl.policy import Policy, torch_threads
from character_rl.rl.policy_env import policy_env_config

AGENTS = 21
EPISODES = 5 * 10  # the protocol's group counts x runs, each an episode in every mode
STEPS = 3000  # the protocol's T
GOAL_S = 2 * 3600.0  # the whole protocol within 2 hours on this machine


@dataclass
class Seconds:
    """Wall clock and this thread's CPU time (s) of the timed code; ``estimates``: the wall-clock part of it
    spent re-estimating characters (:meth:`OnlineInference.update`)."""

    wall: float = 0.0
    cpu: float = 0.0
    estimates: float = 0.0


@dataclass
class Timed:
    """Per (mode, horizon): the runs' times and the steps each drove."""

    runs: dict[tuple[str, int], list[Seconds]] = field(default_factory=dict)
    steps: dict[tuple[str, int], int] = field(default_factory=dict)

    def add(self, mode: str, horizon: int, seconds: Seconds, steps: int) -> None:
        self.runs.setdefault((mode, horizon), []).append(seconds)
        self.steps[(mode, horizon)] = steps

    def ms_per_step(self, mode: str, horizon: int) -> float:
        return 1e3 * statistics.median(s.wall for s in self.runs[(mode, horizon)]) / self.steps[(mode, horizon)]


def _timing_estimates(online: OnlineInference, seconds: Seconds) -> None:
    """Count the time ``online`` spends in :meth:`~OnlineInference.update` into ``seconds.estimates``."""
    update = online.update

    def timed() -> list[str]:
        start = time.perf_counter()
        try:
            return update()
        finally:
            seconds.estimates += time.perf_counter() - start

    online.update = timed  # type: ignore[method-assign]


def run_episode(core: Any, policy: Policy, mode: str, config: EftConfig, steps: int, seed: int) -> Seconds:
    """Time one episode of ``steps`` with every agent in ``mode`` (the reset included, as in the protocol)."""
    driver = EftDriver(core, policy, [mode] * AGENTS, config)
    seconds = Seconds()
    if driver.online is not None:
        _timing_estimates(driver.online, seconds)
    chars = policy.character_space.sample(np.random.default_rng(seed), AGENTS)
    wall, cpu = time.perf_counter(), time.thread_time()
    drive_episode(driver, seed, chars, np.full(AGENTS, core.config.v_target_mps), steps)
    seconds.wall, seconds.cpu = time.perf_counter() - wall, time.thread_time() - cpu
    return seconds


def protocol_seconds(ms_per_step: dict[str, float]) -> dict[str, float]:
    """Seconds the protocol spends in each mode's episodes, from its time per step (ms)."""
    return {mode: EPISODES * STEPS * ms / 1e3 for mode, ms in ms_per_step.items()}


def verdict(per_mode_s: dict[str, float], estimates_s: float | None) -> list[str]:
    """The protocol's total against :data:`GOAL_S`; where it misses, the factor by which the inferred episodes'
    estimates (``estimates_s`` of the inferred episodes' total; None: the inferred mode was not timed) must
    shrink."""
    total = sum(per_mode_s.values())
    lines = [f"protocol estimate: {total / 3600:.2f} h ("
             + ", ".join(f"{m} {s / 60:.0f} min" for m, s in per_mode_s.items()) + ")"]
    goal = f"goal: the protocol within {GOAL_S / 3600:g} h"
    if estimates_s is None:
        return [*lines, f"{goal}: NOT judged (the inferred mode was not timed: --inferred-episodes 0)"]
    if total <= GOAL_S:
        return [*lines, f"{goal}: met"]
    left = GOAL_S - (total - estimates_s)
    if left <= 0:
        return [*lines, f"{goal}: NOT met, even without online estimates"]
    return [*lines, f"{goal}: NOT met; the inferred episodes' estimates must shrink {estimates_s / left:.1f}x "
                    "(window x warm_iterations / every, or the cold budget)"]


def measure(policy: Policy, horizons: Sequence[int], steps: int, repeats: int, inferred_episodes: int) -> Timed:
    """The timed runs (module docstring), yardstick first in every round."""
    env = replace(policy_env_config(policy, n_agents=AGENTS), background=())
    timed = Timed()
    core = make_traffic(env)
    try:
        with torch_threads(1):
            run_episode(core, policy, "oracle", EftConfig(), 20, 0)  # SUMO's start and the kernels' cache
            for seed in range(repeats):
                for mode, horizon in [("none", 1), *((m, h) for h in horizons for m in ("oracle", "fce"))]:
                    timed.add(mode, horizon, run_episode(core, policy, mode, replace(EftConfig(), horizon=horizon),
                                                         steps, seed), steps)
            for seed in range(inferred_episodes):
                timed.add("none", 0, run_episode(core, policy, "none", EftConfig(), STEPS, seed), STEPS)
                timed.add("inferred", 1, run_episode(core, policy, "inferred", EftConfig(), STEPS, seed), STEPS)
    finally:
        core.close()
    return timed


def report(timed: Timed, horizons: Sequence[int]) -> None:
    """Print the per-step costs, the ratios and the protocol's verdict."""
    plain = timed.runs[("none", 1)]
    print(f"plain step (mode none, 21 agents): {timed.ms_per_step('none', 1):.3f} ms")
    print("mode      H   ms/step   extra ms per agent   ratio to plain (wall)   (CPU)")
    for horizon in horizons:
        for mode in ("oracle", "fce"):
            runs = timed.runs[(mode, horizon)]
            ratio = statistics.median(r.wall / p.wall for r, p in zip(runs, plain, strict=True))
            cpu = statistics.median(r.cpu / p.cpu for r, p in zip(runs, plain, strict=True))
            ms = timed.ms_per_step(mode, horizon)
            print(f"{mode:8s} {horizon:2d}  {ms:8.3f}   {(ms - timed.ms_per_step('none', 1)) / AGENTS:18.4f}   "
                  f"{ratio:21.2f}   {cpu:5.2f}")
    per_step = {"none": timed.ms_per_step("none", 1), "oracle": timed.ms_per_step("oracle", 1),
                "fce": timed.ms_per_step("fce", 1)}
    estimates_s = None
    if ("inferred", 1) in timed.runs:
        runs, base = timed.runs[("inferred", 1)], timed.runs[("none", 0)]
        ratio = statistics.median(r.wall / p.wall for r, p in zip(runs, base, strict=True))
        in_estimates = statistics.median(r.estimates for r in runs)
        per_step["inferred"] = timed.ms_per_step("inferred", 1)
        config = EftConfig()
        print(f"inferred  1  {per_step['inferred']:8.3f}   "
              f"{(per_step['inferred'] - timed.ms_per_step('none', 0)) / AGENTS:18.4f}   {ratio:21.2f}   "
              f"(whole {STEPS}-step episodes, {in_estimates:.1f} s of each in estimates; window {config.window}, "
              f"every {config.every}, {config.warm_iterations} warm iterations)")
        estimates_s = EPISODES * in_estimates
    for line in verdict(protocol_seconds(per_step), estimates_s):
        print(line)


def main() -> None:
    parser = Parser(prog="eft_step.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=count_arg, default=500, help="steps per short run, at most 3000")
    parser.add_argument("--repeats", type=count_arg, default=3, help="rounds of short runs")
    parser.add_argument("--horizons", type=count_arg, nargs="+", default=[1, 2, 3], help="horizons H timed")
    parser.add_argument("--inferred-episodes", type=integer_at_least(0), default=1,
                        help="whole 3000-step inferred episodes timed (0: none, and no protocol verdict on them)")
    args = parser.parse_args()
    if args.steps > STEPS:
        parser.error(f"--steps: must be in [1, {STEPS}], got {args.steps}")
    if 1 not in args.horizons:
        parser.error(f"--horizons: must include 1 (the protocol's horizon), got {args.horizons}")
    policy = Policy.default()
    horizons = sorted(set(args.horizons))
    report(measure(policy, horizons, args.steps, args.repeats, args.inferred_episodes), horizons)


if __name__ == "__main__":
    main()
