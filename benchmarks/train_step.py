"""Gradient updates per second of the multi-character TD3 learner on one torch thread (``--threads``).

Each timed update is a full learner step: sample a batch from a filled replay buffer, then ``TD3.update``
(critics every step, actor and soft target updates every ``policy_delay`` steps), for the plain learner, with
character relabelling, with the decomposed critic, and with both. The machine is shared with other work, so
every variant is timed in many short rounds, interleaved across the variants; the best round (the learner's
own speed) and the median round are reported, and, as a yardstick measured in the same rounds, the textbook
autograd TD3 update (:class:`~character_rl.rl.td3_reference.ReferenceTD3`: the same algorithm with autograd and
torch.optim.Adam, which the tests hold the learner equal to). Goal (SPEC
§7): >= 1000 updates/s at batch 512, i.e. 3x the straightforward update SPEC timed at 3.1 ms; both are
printed, the rate and the ratio to this run's yardstick (which the host's speed of the day cancels out of).

The products alone: every ``torch.bmm`` of the plain learner's updates is recorded (over ``policy_delay``
updates, so one actor step) with the learner's own operand and output tensors, and the sequence is replayed
by itself: no sampling, no element-wise work, no Adam, but the same layouts (transposed weights, a broadcast
input) and the same memory, so the same caches. Their time is a floor on this learner's update with this
machine's BLAS, so it bounds the rate it can reach here; printed beside the goal. The replay runs twice: through
torch (MKL) and through numpy (OpenBLAS, on as many threads), since on some CPUs (AMD's) one library's kernels
are much faster than the other's. (Fresh contiguous operands
would not do: MKL takes the [2, 512, 65] x [2, 65, 1] head product 4-8x slower contiguous than in the
learner's layout.) Then the same products timed where they really run, inside real updates (each ``torch.bmm``
call's own wall time, summed): what the update would reach if everything else in it cost nothing.

Last, a real training run of ``--train-steps`` env steps with the quick preset (SUMO traffic, collection and
learning in one process) gives agent-steps per second and gradient updates per second end to end.

Run: .venv/bin/python benchmarks/train_step.py [--updates 100] [--rounds 15] [--train-steps 2000] [--threads 1]
"""

from __future__ import annotations

import os
import sys

# numpy's BLAS (OpenBLAS) reads its thread count once, as numpy loads: run as a script, give it the learner's
# (--threads N or --threads=N, default 1) before anything imports numpy, so that the products replayed through it
# run on as many threads as torch's.
if __name__ == "__main__":
    _given = [v for k, v in zip(sys.argv, [*sys.argv[1:], ""], strict=True) if k == "--threads"]
    _given += [a.split("=", 1)[1] for a in sys.argv if a.startswith("--threads=")]
    os.environ.setdefault("OPENBLAS_NUM_THREADS", (_given or ["1"])[-1])

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch

from character_rl.cli import Parser, count_arg, integer_at_least
from character_rl.env.layout import ACTION_DIM, N_REWARD_TERMS, POLICY_INPUT_DIM, CharacterSpace
from character_rl.rl.replay import Batch, ReplayBuffer
from character_rl.rl.td3 import TD3, TD3Config
from character_rl.rl.td3_reference import ReferenceTD3

GOAL_UPDATES_PER_S = 1000.0
GOAL_RATIO = 3.0  # the same goal as a speed-up over the straightforward update (SPEC §7: 3.1 ms -> 1000/s)
GOAL_BATCH = 512
YARDSTICK = "textbook autograd (yardstick)"
VARIANTS: dict[str, dict[str, object]] = {
    "plain": {},
    "relabelled (70 %)": {"relabel_fraction": 0.7},
    "decomposed": {"decomposed_critic": True},
    "relabelled + decomposed": {"relabel_fraction": 0.7, "decomposed_critic": True},
}


def filled_buffer(rows: int, seed: int = 0) -> ReplayBuffer:
    """A buffer of ``rows`` random transitions (the learner's speed does not depend on their values)."""
    rng = np.random.default_rng(seed)
    buffer = ReplayBuffer(rows, seed=seed)
    buffer.add_batch(
        rng.uniform(-1, 1, (rows, POLICY_INPUT_DIM)),
        rng.uniform(-1, 1, (rows, ACTION_DIM)),
        rng.normal(size=(rows, N_REWARD_TERMS)),
        rng.uniform(-1, 1, (rows, POLICY_INPUT_DIM)),
        rng.random(rows) < 0.001,
    )
    return buffer


def updates_per_second(
    updates: dict[tuple[str, int], Callable[[Batch], object]], buffer: ReplayBuffer, n_updates: int, rounds: int
) -> dict[tuple[str, int], tuple[float, float]]:
    """(best, median) over ``rounds`` of the rate (updates/s) of sample + update for every ``(name, batch size)``.

    The rounds are interleaved (round r of every learner, then round r + 1), so that the host's drifting speed
    hits all of them alike and their ratios hold even when the rates do not."""
    for (_, batch), update in updates.items():
        for _ in range(200):  # warm-up: buffers allocated, caches and allocator settled
            update(buffer.sample(batch))
    rates: dict[tuple[str, int], list[float]] = {key: [] for key in updates}
    for _ in range(rounds):
        for (name, batch), update in updates.items():
            start = time.perf_counter()
            for _ in range(n_updates):
                update(buffer.sample(batch))
            rates[(name, batch)].append(n_updates / (time.perf_counter() - start))
    return {key: (max(r), float(np.median(r))) for key, r in rates.items()}


Product = tuple[torch.Tensor, torch.Tensor, "torch.Tensor | None"]


class WatchedProducts:
    """While active (``with``), every ``torch.bmm``: its operands and output buffer (None where bmm allocates;
    the caller's own tensors, so that a replay reads the same memory) when ``keep``, and their summed wall time."""

    def __init__(self, keep: bool = True) -> None:
        self.keep = keep
        self.products: list[Product] = []
        self.seconds = 0.0

    def __enter__(self) -> WatchedProducts:
        real = self._real = torch.bmm

        def watched(a: torch.Tensor, b: torch.Tensor, *, out: torch.Tensor | None = None) -> torch.Tensor:
            start = time.perf_counter()
            result = real(a, b, out=out)
            self.seconds += time.perf_counter() - start
            if self.keep:
                self.products.append((a, b, out))
            return result

        torch.bmm = watched  # type: ignore[assignment]
        return self

    def __exit__(self, *exc: object) -> None:
        torch.bmm = self._real


def learner_products(learner: TD3, buffer: ReplayBuffer, batch_size: int) -> list[Product]:
    """Every ``torch.bmm`` of ``policy_delay`` updates of ``learner`` (one actor step), on its own tensors."""
    with WatchedProducts() as watch:
        for _ in range(learner.config.policy_delay):
            learner.update(buffer.sample(batch_size))
    return watch.products


def products_in_updates(learner: TD3, buffer: ReplayBuffer, batch_size: int, n_updates: int, rounds: int) -> float:
    """Best rate over ``rounds`` (updates/s) that the products allow as they run inside ``n_updates`` real updates
    (sample + update; only the products' own wall time counted): what the update would reach if everything
    else in it cost nothing."""
    best = 0.0
    for _ in range(rounds):
        with WatchedProducts(keep=False) as watch:
            for _ in range(n_updates):
                learner.update(buffer.sample(batch_size))
        best = max(best, n_updates / watch.seconds)
    return best


BLAS_LIBRARIES = ("torch", "numpy")


def numpy_products(products: list[Product]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The products as numpy arrays on the same memory (views, strides kept), an output for each."""
    return [(a.numpy(), b.numpy(), np.empty((a.shape[0], a.shape[1], b.shape[2]), np.float32) if out is None
             else out.numpy()) for a, b, out in products]


def products_per_second(products: list[Product], n_updates: int, rounds: int) -> dict[str, float]:
    """Best rate over ``rounds`` (updates/s) of replaying only the products ``products`` of ``n_updates``
    updates (``learner_products``), in order, 100 times per round, per BLAS library: ``torch`` (``torch.bmm``,
    MKL in the x86 wheels) and ``numpy`` (``numpy.matmul`` on the same memory: OpenBLAS, another library's
    kernels for the same products); the two alternate round by round, so that the host's drift hits both."""
    arrays = numpy_products(products)

    def through_torch() -> None:
        for a, b, out in products:
            torch.bmm(a, b, out=out)

    def through_numpy() -> None:
        for a, b, out in arrays:
            np.matmul(a, b, out=out)

    replays = dict(zip(BLAS_LIBRARIES, (through_torch, through_numpy), strict=True))
    best = dict.fromkeys(BLAS_LIBRARIES, 0.0)
    for _ in range(rounds):
        for blas, replay in replays.items():
            start = time.perf_counter()
            for _ in range(100):
                replay()
            best[blas] = max(best[blas], 100 * n_updates / (time.perf_counter() - start))
    return best


def training_throughput(env_steps: int) -> tuple[float, float, int]:
    """(agent-steps/s, gradient updates/s, agents) of a real training run with the quick preset (SUMO + learner)."""
    import tempfile
    from dataclasses import replace

    from character_rl.config import load_config
    from character_rl.rl.train import TrainConfig, Trainer

    config = load_config(TrainConfig, preset="quick")
    config = replace(config, total_env_steps=env_steps, learning_starts=0, random_env_steps=0,
                     checkpoint_every=10 * env_steps, buffer_capacity=max(50_000, 30 * env_steps))
    with tempfile.TemporaryDirectory() as out:
        trainer = Trainer(config, out, progress=False)
        try:
            trainer.run()
        finally:
            trainer.close()
        wall = trainer.wall_s
    return env_steps * config.env.n_agents / wall, trainer.td3.n_updates / wall, config.env.n_agents


def main() -> None:
    parser = Parser(prog="train_step.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--updates", type=count_arg, default=100, help="updates per timed round")
    parser.add_argument("--rounds", type=count_arg, default=15)
    parser.add_argument("--buffer-rows", type=count_arg, default=200_000,
                        help=f"transitions in the buffer sampled from, at least the batch of {GOAL_BATCH}")
    parser.add_argument("--train-steps", type=integer_at_least(0), default=2000,
                        help="env steps of the end-to-end training run (0 skips it)")
    parser.add_argument("--threads", type=count_arg, default=1,
                        help="torch threads (default 1: in training the other core runs SUMO)")
    args = parser.parse_args()
    if args.buffer_rows < GOAL_BATCH:
        parser.error(f"--buffer-rows: need at least {GOAL_BATCH} (the largest batch), got {args.buffer_rows}")
    torch.set_num_threads(args.threads)
    buffer = filled_buffer(args.buffer_rows)
    print(f"TD3 learner, {args.threads} torch thread(s) (numpy's BLAS: OPENBLAS_NUM_THREADS = "
          f"{os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}), hidden (64, 64), buffer of {args.buffer_rows} "
          "transitions")
    print(f"{'variant':30s} {'batch':>5s} {'best/s':>8s} {'ms':>7s} {'median/s':>9s}")
    learners: dict[tuple[str, int], Callable[[Batch], object]] = {}
    for name, overrides in {YARDSTICK: None, **VARIANTS}.items():
        for batch in (GOAL_BATCH, 128):
            config = TD3Config(batch_size=batch, **(overrides or {}))  # type: ignore[arg-type]
            space = CharacterSpace()
            learner = TD3(config, space, seed=0) if overrides is not None else ReferenceTD3.new(config, space)
            learners[(name, batch)] = learner.update
    measured = updates_per_second(learners, buffer, args.updates, args.rounds)
    for (name, batch), (best, median) in measured.items():
        print(f"{name:30s} {batch:5d} {best:8.0f} {1e3 / best:7.3f} {median:9.0f}")
    yardstick = measured[(YARDSTICK, GOAL_BATCH)][0]
    goal_rates = [measured[(name, GOAL_BATCH)][0] for name in VARIANTS]
    plain = TD3(TD3Config(batch_size=GOAL_BATCH), CharacterSpace(), seed=0)
    products = learner_products(plain, buffer, GOAL_BATCH)
    fma = sum(a.numel() * b.shape[2] for a, b, _ in products) / plain.config.policy_delay
    bounds = products_per_second(products, plain.config.policy_delay, args.rounds)
    for blas, rate in bounds.items():
        print(f"{f'products alone ({blas} BLAS)':30s} {GOAL_BATCH:5d} {rate:8.0f} {1e3 / rate:7.3f}"
              f"   ({len(products)} products per {plain.config.policy_delay} updates, {fma / 1e6:.1f} M multiply-adds"
              f" per update: {fma * rate / 1e9:.1f} G/s)")
    inside = products_in_updates(plain, buffer, GOAL_BATCH, args.updates, args.rounds)
    print(f"{'products inside the update':30s} {GOAL_BATCH:5d} {inside:8.0f} {1e3 / inside:7.3f}"
          "   (their own time in real updates of the plain learner: its rate if all else cost nothing)")
    bound = max(bounds.values())
    met = all(rate >= GOAL_UPDATES_PER_S for rate in goal_rates)
    print(
        f"goal: >= {GOAL_UPDATES_PER_S:.0f} updates/s at batch {GOAL_BATCH} (best round, every variant): "
        f"{'met' if met else 'NOT met'} (slowest variant {min(goal_rates):.0f}/s); the products alone allow at most "
        f"{bound:.0f}/s on this machine, with the faster of the two BLAS libraries, and {inside:.0f}/s as they run "
        "inside the update"
    )
    # The goal as SPEC §7 derives it, 3x a straightforward update, against the yardstick of this very run: a
    # ratio the host's speed of the day cancels out of.
    plain_ratio, slowest_ratio = goal_rates[0] / yardstick, min(goal_rates) / yardstick
    print(f"against the textbook update of this run: plain {plain_ratio:.1f}x, slowest variant {slowest_ratio:.1f}x "
          f"(goal >= {GOAL_RATIO:.0f}x: {'met' if slowest_ratio >= GOAL_RATIO else 'NOT met'})")
    if args.train_steps <= 0:
        return
    agent_steps, updates, agents = training_throughput(args.train_steps)
    print(f"training (quick preset, {agents} agents + SUMO traffic, in-process): {agent_steps:.0f} agent-steps/s, "
          f"{updates:.0f} gradient updates/s")


if __name__ == "__main__":
    main()
