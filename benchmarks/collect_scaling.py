"""Collection throughput: the agent-steps per second that 1 and 2 rollout workers collect, for each way of running
them, in one run; the efficiency of 2 workers against 1; and the step time of the subprocess env against the
in-process one.

Collection is what the trainer's round does (``Trainer._collect``): every worker gets the actor's weights, plays
``--chunk`` env steps (``worker_chunk_steps``) with the actor and its exploration noise, and hands back its
transitions; the round ends when every worker has. The env is the quick preset's (the shipped ring with SUMO
cars, its learning agents); the actor a fresh [64, 64] one. A rate is agent-steps (transitions: every env step
gives one per driving agent) collected over the wall time of ``--rounds`` rounds. The three ways, each a
`Worker` (``character_rl.rl.collect``):

- ``process``: worker processes, ``train --workers N`` (``ProcessWorker``);
- ``ray``: Ray actors, ``train --backend ray`` (``RayWorker``), on a Ray instance of this machine that the script
  starts (as many CPUs as the machine has);
- ``subprocess-env``: workers in this process whose engines run in child processes (the env backend
  ``subprocess``, ``character_rl.env.remote``), each driven from a thread of its own, so that their SUMO steps run
  at once while this process runs the actors, the noise and the transitions (Python's one interpreter lock).

Each way starts its two workers once; "1 worker" is the first of them alone, so that starting SUMO, loading the
kernels and the first reset (one warm-up round) count in neither rate. The machine's speed drifts, so the ways
and the worker counts take turns, ``--repeats`` times, and the medians are printed; efficiency = rate(2) /
(2 x rate(1)), 1 for perfect scaling. On a 2-core machine two workers have a core each only when nothing else
runs (the trainer's learner would take one).

Last, the step overhead of the subprocess env: benchmarks/env_step.py's own measurement (``--backend
subprocess``): ``RoundaboutParallelEnv`` with ``backend="subprocess"`` against ``backend="libsumo"`` in this
process, the same seeds and random actions, stepping in turn, ``env.step`` timed alone; the median ratio of the
step times (goal: at most 1.5).
Run: .venv/bin/python benchmarks/collect_scaling.py [--chunk 50] [--rounds 4] [--repeats 3] [--env-steps 500]
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from types import ModuleType

import numpy as np
import torch

from character_rl.cli import Parser, count_arg
from character_rl.cluster import ray_session
from character_rl.config import load_config
from character_rl.env.config import EnvConfig
from character_rl.env.remote import RemoteTraffic
from character_rl.rl.collect import Exploration, LocalWorker, ProcessWorker, Transitions, Worker, WorkerFactory
from character_rl.rl.networks import Actor
from character_rl.rl.ray_workers import RayWorker
from character_rl.rl.train import TrainConfig

SEED = 0
WORKER_COUNTS = (1, 2)
GOAL_SUBPROCESS_RATIO = 1.5  # env_step.py's: a subprocess env's step at most this many times the in-process one's


class _RingEngineInChild(RemoteTraffic):
    """The ring's engine in a child process, with the ``alive`` flags `EpisodeRunner` reads: on the ring the
    agents alive are the ones driving, which the child reports with every step (no message more)."""

    @property
    def alive(self) -> np.ndarray:
        return np.isin(self.agent_ids, self.agent_ids_driving())


class SubprocessEnvWorker(LocalWorker):
    """A `Worker` in this process whose engine runs in a child process; `submit` starts the round in a thread of its
    own, `result` waits for it."""

    def __init__(self, config: EnvConfig, seed: int, worker: int, exploration: Exploration,
                 hidden: tuple[int, ...]) -> None:
        super().__init__(config, seed, worker, exploration, hidden)
        self.runner.core.close()  # built in this process (its SUMO never started): the child's instead
        self.runner.core = _RingEngineInChild(config)  # type: ignore[assignment]
        self._thread = ThreadPoolExecutor(max_workers=1)
        self._round: Future[Transitions] | None = None

    def submit(self, actor_state: dict[str, torch.Tensor], n_steps: int, random_actions: bool = False) -> None:
        super().submit(actor_state, n_steps, random_actions)
        self._round = self._thread.submit(super().result)

    def result(self) -> Transitions:
        if self._round is None:
            raise RuntimeError("result() without a submit()")
        round_, self._round = self._round, None
        return round_.result()

    def close(self) -> None:
        self._thread.shutdown()
        super().close()


BACKENDS: dict[str, WorkerFactory] = {"process": ProcessWorker, "ray": RayWorker,
                                      "subprocess-env": SubprocessEnvWorker}


def collection_round(workers: Sequence[Worker], actor_state: dict[str, torch.Tensor], steps: int) -> int:
    """One round, as the trainer's: every worker plays ``steps`` env steps at once; the agent-steps collected."""
    for worker in workers:
        worker.submit(actor_state, steps)
    return sum(len(worker.result()) for worker in workers)


def rate(workers: Sequence[Worker], actor_state: dict[str, torch.Tensor], steps: int, rounds: int,
         clock: Callable[[], float] = time.perf_counter) -> float:
    """Agent-steps per second over ``rounds`` rounds of ``steps`` env steps each."""
    start, collected = clock(), 0
    for _ in range(rounds):
        collected += collection_round(workers, actor_state, steps)
    return collected / (clock() - start)


def efficiency(one: float, two: float) -> float:
    """How far 2 workers' rate ``two`` reaches twice 1 worker's ``one``: 1 for perfect scaling."""
    return two / (2.0 * one)


def measure(env: EnvConfig, chunk: int, rounds: int, repeats: int) -> dict[tuple[str, int], list[float]]:
    """Agent-steps/s of every way and worker count, ``repeats`` times, taking turns (module docstring)."""
    exploration, hidden = Exploration(0.1, 0.6), (64, 64)
    actor_state = Actor(hidden).state_dict()
    pairs: dict[str, list[Worker]] = {}
    try:
        for name, factory in BACKENDS.items():
            pairs[name] = [factory(env, SEED, w, exploration, hidden) for w in (1, 2)]
        for workers in pairs.values():
            collection_round(workers, actor_state, 2)  # SUMO started, kernels loaded, the first reset
        rates: dict[tuple[str, int], list[float]] = {(n, k): [] for n in BACKENDS for k in WORKER_COUNTS}
        for repeat in range(repeats):
            for name, workers in pairs.items():
                for count in WORKER_COUNTS:
                    rates[(name, count)].append(rate(workers[:count], actor_state, chunk, rounds))
            print(f"run {repeat}: " + "   ".join(f"{n} x{k} {v[-1]:6.0f}" for (n, k), v in rates.items()), flush=True)
        return rates
    finally:
        for workers in pairs.values():
            for worker in workers:
                worker.close()


def env_step_module() -> ModuleType:
    """benchmarks/env_step.py as a module (its subprocess-overhead measurement is reused, not copied)."""
    if (module := sys.modules.get("env_step")) is not None:
        return module
    spec = importlib.util.spec_from_file_location("env_step", Path(__file__).with_name("env_step.py"))
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["env_step"] = module  # where dataclasses look up the module's names
    spec.loader.exec_module(module)
    return module


def subprocess_step_ratio(steps: int, repeats: int) -> tuple[float, float, float, bool]:
    """env_step.py's lockstep runs of the default env, subprocess against libsumo in this process: the median
    step times (us, in-process and subprocess), their median ratio, and whether the two gave the same
    observations at every step."""
    env_step = env_step_module()
    with tempfile.TemporaryDirectory(prefix="collect_scaling_") as folder:
        envs = [env_step.make_env("ring", Path(folder), backend) for backend in ("libsumo", "subprocess")]
        try:
            for env in envs:
                env_step.first_calls(env)
            runs, identical = [], True
            for seed in range(repeats):
                (here, child), same = env_step.lockstep(envs, steps, seed)
                runs.append((here.wall, child.wall))
                identical &= same
        finally:
            for env in envs:
                env.close()
    here_us, child_us = (statistics.median(1e6 * r[k] / steps for r in runs) for k in (0, 1))
    return here_us, child_us, statistics.median(c / h for h, c in runs), identical


def report(rates: dict[tuple[str, int], list[float]], env: EnvConfig, chunk: int, rounds: int) -> None:
    """The median rates and every way's efficiency of 2 workers against 1."""
    print(f"collection: quick preset's env ({env.n_agents} agents, {sum(g.count for g in env.background)} SUMO cars), "
          f"rounds of {chunk} env steps per worker, {rounds} rounds per rate, medians of the runs")
    print(f"{'backend':16s} {'1 worker':>12s} {'2 workers':>12s} {'efficiency':>11s}")
    for name in BACKENDS:
        one, two = (statistics.median(rates[(name, k)]) for k in WORKER_COUNTS)
        print(f"{name:16s} {one:8.0f} a/s {two:8.0f} a/s {efficiency(one, two):11.2f}")
    print("a/s: agent-steps per second; efficiency: 2 workers' rate / (2 x 1 worker's), 1 = perfect scaling")


def main() -> None:
    parser = Parser(prog="collect_scaling.py", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--chunk", type=count_arg, default=50, help="env steps per worker per round")
    parser.add_argument("--rounds", type=count_arg, default=4, help="rounds per measured rate")
    parser.add_argument("--repeats", type=count_arg, default=3, help="turns of every way and worker count")
    parser.add_argument("--env-steps", type=count_arg, default=500,
                        help="steps per run of the subprocess env's step overhead, at most one episode (3000)")
    args = parser.parse_args()
    if args.env_steps > EnvConfig().episode_steps:
        parser.error(f"--env-steps: must be in [1, {EnvConfig().episode_steps}], got {args.env_steps}")
    env = load_config(TrainConfig, preset="quick").env
    torch.set_num_threads(1)  # as the trainer's workers: one thread each
    with ray_session():
        rates = measure(env, args.chunk, args.rounds, args.repeats)
    report(rates, env, args.chunk, args.rounds)
    here_us, child_us, ratio, identical = subprocess_step_ratio(args.env_steps, args.repeats)
    print(f"env step, the default ring env: in-process (libsumo) {here_us:5.0f} us, subprocess {child_us:5.0f} us "
          f"(+{child_us - here_us:.0f} us), ratio {ratio:.2f} (median of {args.repeats} runs, {args.env_steps} steps)")
    verdict = "met" if ratio <= GOAL_SUBPROCESS_RATIO else "NOT met"
    print(f"goal: subprocess / in-process <= {GOAL_SUBPROCESS_RATIO:g} (median wall-time ratio): "
          f"{verdict if identical else 'NOT judged (the two did different work)'}")


if __name__ == "__main__":
    main()
