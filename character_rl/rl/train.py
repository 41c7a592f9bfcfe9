"""The training command: multi-character TD3 against SUMO traffic, with progress, metrics, checkpoints, resume.

:meth:`Trainer.run` is the whole algorithm in one loop: the collectors play a round with the current actor, the
transitions go into the replay buffer, the learner makes its updates, and a checkpoint is written when due. The
collectors are `Worker`s: one `LocalWorker` in this process (``workers = 0``, one env step a round) or
``workers`` processes (``worker_chunk_steps`` each a round), or as many Ray actors (``run_train(backend="ray")``,
:mod:`~character_rl.rl.ray_workers`: the same run). The run's files are :class:`RunFolder`'s.

Checkpoints are due every ``checkpoint_every`` env steps, at the end, on SIGINT/SIGTERM and when the simulation
fails (what was learnt up to the failed round is kept). A checkpoint, like a stop, waits until every collector is
between episodes (then a resumed run is bit-identical to an uninterrupted one), but at most one episode length
per collector (workers whose episodes do not end together). A second signal stops at once.
"""

from __future__ import annotations

import math
import os
import platform
import signal
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import FrameType
from typing import Any

import torch
from tqdm import tqdm

from character_rl.config import load_config, to_dict
from character_rl.env.config import EnvConfig
from character_rl.rl.collect import Exploration, LocalWorker, ProcessWorker, Transitions, Worker, WorkerFactory
from character_rl.rl.policy import RUN_POLICY, Policy
from character_rl.rl.ray_workers import RAY_DEFAULT_WORKERS, worker_factory
from character_rl.rl.replay import ReplayBuffer
from character_rl.rl.run_folder import METRICS, MetricsLog, RunFolder, config_changes, run_config
from character_rl.rl.td3 import TD3, TD3Config, check_same_config
from character_rl.sim.binaries import sumo_version

LEARNER_METRICS = ("critic_loss", "actor_loss", "q_mean")  # the latest (actor) update's, NaN before any


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs; ``env`` and ``td3`` hold their own defaults."""

    env: EnvConfig = field(default_factory=EnvConfig)
    td3: TD3Config = field(default_factory=TD3Config)
    total_env_steps: int = 3500 * 3000  # paper: K = 3500 episodes of T = 3000 steps
    buffer_capacity: int = 4_000_000
    learning_starts: int = 10_000  # transitions in the buffer before the first update
    random_env_steps: int = 0  # env steps of uniform random actions at the start
    updates_per_env_step: float = 1.0  # gradient updates per env step (each env step = n_agents transitions)
    checkpoint_every: int = 50_000  # env steps
    workers: int = 0  # 0 = collect in this process; N = N SUMO worker processes
    worker_chunk_steps: int = 50  # env steps a worker plays per round
    torch_threads: int = 1
    max_wall_minutes: float | None = None  # stop (and save the policy) at the first episode end after this
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("total_env_steps", "buffer_capacity", "checkpoint_every", "worker_chunk_steps", "torch_threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        for name in ("learning_starts", "random_env_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        most = min(self.buffer_capacity, self.total_env_steps * self.env.n_agents)  # transitions ever held
        if self.learning_starts > most:
            raise ValueError(f"learning_starts: must be at most {most:,} (the transitions the buffer can "
                             f"hold and the run collects: min(buffer_capacity, total_env_steps x n_agents)), so "
                             f"that the run learns at all; got {self.learning_starts:,}")
        if self.max_wall_minutes is not None and not self.max_wall_minutes > 0:
            raise ValueError(f"max_wall_minutes: must be > 0 (or left out), got {self.max_wall_minutes}")
        if self.workers < 0:
            raise ValueError(f"workers: must be >= 0, got {self.workers}")
        if self.seed < 0:
            raise ValueError(f"seed: must be an integer >= 0, got {self.seed}")
        if self.env.seed != 0:
            raise ValueError(f"env.seed: training seeds every episode from the run's seed (the top-level seed), so "
                             f"env.seed has no effect there; leave it out, got {self.env.seed}")
        if not 0 <= self.updates_per_env_step < math.inf:
            raise ValueError(f"updates_per_env_step: must be a finite number >= 0, got {self.updates_per_env_step}")

    @property
    def round_steps(self) -> int:
        """Env steps each collector plays per round: one in-process, ``worker_chunk_steps`` in a worker."""
        return 1 if self.workers == 0 else self.worker_chunk_steps


class Trainer:
    """One training run in ``out``; `run()` trains until ``total_env_steps``, the time limit or an interrupt."""

    def __init__(self, config: TrainConfig, out: Path | str, resume: bool = False, progress: bool = True,
                 worker_factory: WorkerFactory = ProcessWorker, command: str | None = None,
                 config_file: str | os.PathLike[str] | None = None) -> None:
        """``worker_factory`` makes the ``config.workers`` worker processes' collectors; ``command``, the command
        line that started the run, goes into the policy's provenance, and ``config_file``, the ``--config`` file it
        names, tells whether that command reruns from the commit."""
        self.config, self.progress = config, progress
        self.folder = RunFolder(out, config, resume, command, config_file)
        self.out = self.folder.path
        self.td3 = TD3(config.td3, config.env.character_space, seed=config.seed, input_dim=config.env.policy_input_dim)
        self.env_step = self.episodes_done = 0
        self.wall_s = 0.0
        self.next_checkpoint = config.checkpoint_every
        self.last_update: dict[str, float] = {}
        self._updates_owed = 0.0
        self._stop_from: int | None = None  # env step at which a stop was asked for (a signal, the time limit)
        self._signals = 0  # SIGINT/SIGTERM received: 1 = stop between episodes, 2 = stop now
        self._announced = False
        self.stop_signal: int | None = None  # the last signal received, if any
        self._checkpointed_at = -1  # the env step of the last checkpoint this process wrote
        self._at_episode_boundary = True  # every collector, after the last round
        ckpt = self._resumable(self.folder.read_checkpoint()) if resume else None
        self.collectors: list[Worker] = []
        self._threads_before = torch.get_num_threads()  # given back by close()
        torch.set_num_threads(config.torch_threads)
        try:
            # the simulations' set-up before the buffer: a scenario the env cannot drive fails before hundreds of
            # MiB are taken (SUMO itself starts with the first episode)
            self._start_collectors(worker_factory)
            dim = config.env.policy_input_dim
            print(f"replay buffer: {config.buffer_capacity:,} transitions, "
                  f"{ReplayBuffer.memory_bytes(config.buffer_capacity, dim) / 2**20:,.0f} MiB")
            self.buffer = ReplayBuffer(config.buffer_capacity, seed=config.seed, input_dim=dim)
            if ckpt is not None:
                self._restore(ckpt)
        except BaseException:
            self._close_collectors()
            torch.set_num_threads(self._threads_before)
            self.folder.remove_if_unused()
            raise
        if not (resume and self.finished):  # a complete run keeps the config it ran with
            self.folder.write_config(config)
        self.metrics = MetricsLog(self.out / METRICS, self.env_step if resume else None)

    def _resumable(self, ckpt: dict[str, Any]) -> dict[str, Any]:
        """``ckpt`` when this run's config can resume it (same collectors, learner options and buffer capacity:
        refused before SUMO starts and the buffer is taken)."""
        if ckpt["workers"] != self.config.workers:
            raise ValueError(f"workers: the checkpoint was written with {ckpt['workers']} worker(s); resume with "
                             f"--workers {ckpt['workers']}, got {self.config.workers}")
        check_same_config(ckpt["td3"], self.config.td3)
        ReplayBuffer.check_capacity(ckpt["buffer"], self.config.buffer_capacity, "buffer_capacity")
        return ckpt

    def _start_collectors(self, worker_factory: WorkerFactory) -> None:
        """The in-process collector (worker 0), or ``config.workers`` worker processes (workers 1, 2, ...)."""
        config, hidden = self.config, tuple(self.config.td3.hidden)
        exploration = Exploration.of(config.td3)
        if config.workers == 0:
            self.collectors = [LocalWorker(config.env, config.seed, 0, exploration, hidden)]
        else:
            self.collectors = [worker_factory(config.env, config.seed, w, exploration, hidden)
                               for w in range(1, config.workers + 1)]
        # each collector's position after the last round absorbed (for checkpoints, also when one has died); a
        # worker process answers once its simulation is set up, so a scenario it cannot drive fails here
        self._collector_states = [c.state() for c in self.collectors]

    def _restore(self, ckpt: dict[str, Any]) -> None:
        """Take the learner, buffer, counters and collectors' positions from a checkpoint."""
        self.td3.load_state_dict(ckpt["td3"])
        self.buffer.load_state_dict(ckpt["buffer"])
        self.env_step, self.episodes_done = ckpt["env_step"], ckpt["episodes_done"]
        self.wall_s, self.next_checkpoint = ckpt["wall_s"], ckpt["next_checkpoint"]
        self._updates_owed = ckpt["updates_owed"]
        for collector, state in zip(self.collectors, ckpt["worker_states"], strict=True):
            collector.restore(state)
        self._collector_states = [c.state() for c in self.collectors]  # a worker that failed to restore fails here
        self._checkpointed_at = self.env_step
        print(f"resumed {self.out} at env step {self.env_step:,} (episode {self.episodes_done})")

    # ---- the loop ---------------------------------------------------------------------------------------
    def run(self) -> Policy:
        """Train to the end (or until SIGINT/SIGTERM, after a checkpoint); return the policy so far."""
        old = {s: signal.signal(s, self._handle_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        bar = tqdm(total=self.config.total_env_steps, initial=self.env_step, unit="step", desc="train",
                   disable=not self.progress, smoothing=0.05)
        try:
            while self.env_step < self.config.total_env_steps and self._signals < 2:
                start = time.perf_counter()
                transitions = self._collect()
                self._absorb(transitions, bar)
                self._learn(transitions.env_steps)
                self.wall_s += time.perf_counter() - start
                if self.env_step >= self.next_checkpoint and self._may_pause(since=self.next_checkpoint):
                    self.next_checkpoint += self.config.checkpoint_every
                    self.checkpoint()
                if self._out_of_time and self._stop_from is None:
                    self._stop_from = self.env_step
                self._announce_signal()
                if self._stop_from is not None and self._may_pause(since=self._stop_from):
                    break
            if self._checkpointed_at != self.env_step:  # not written again when the periodic one just was
                self.checkpoint()
        finally:
            bar.close()
            for s, handler in old.items():
                signal.signal(s, handler)
        policy = self.policy()
        if self.finished:
            self.folder.save_policy(policy)
            print(f"trained {self.env_step:,} env steps ({self.episodes_done} episodes, {self.td3.n_updates:,} "
                  f"updates) in {self.wall_s / 60:.1f} min; policy: {self.out / RUN_POLICY}")
        else:
            print(f"stopped at env step {self.env_step:,}; continue with --resume")
        return policy

    def _collect(self) -> Transitions:
        """One round: every collector plays ``round_steps`` env steps with the current actor (uniformly random
        actions during the warm-up).

        When the simulation fails (SUMO's error, a worker process that dies), what was absorbed before it is
        checkpointed first, so that ``--resume`` loses only this round (each collector starts its next episode,
        as after a hard kill)."""
        actor_state = self.td3.actor.state_dict()
        warming_up = self.env_step < self.config.random_env_steps
        try:
            for collector in self.collectors:
                collector.submit(actor_state, self.config.round_steps, warming_up)
            parts = [collector.result() for collector in self.collectors]
            self._collector_states = [collector.state() for collector in self.collectors]
        except Exception:
            if self.env_step > 0 and self._checkpointed_at != self.env_step:
                self._at_episode_boundary = False  # the failed round's episodes are dropped
                self.checkpoint()
                tqdm.write(f"the simulation failed at env step {self.env_step:,}; the run up to there is "
                           f"checkpointed in {self.out}: --resume continues it", file=sys.stderr)
            raise
        return Transitions.concatenate(parts)

    def _absorb(self, transitions: Transitions, bar: tqdm) -> None:
        """Store the round's transitions, count its env steps and log the episodes that ended in it."""
        self.buffer.add_batch(transitions.obs, transitions.action, transitions.terms, transitions.next_obs,
                              transitions.terminated)
        self.env_step += transitions.env_steps
        self._at_episode_boundary = transitions.at_episode_boundary
        for episode in transitions.episodes:
            self.episodes_done += 1
            learner = {k: float(self.last_update.get(k, float("nan"))) for k in LEARNER_METRICS}
            self.metrics.write({"env_step": self.env_step, "wall_s": round(self.wall_s, 2), **episode, **learner,
                                "updates": self.td3.n_updates})
            bar.set_postfix(ep=self.episodes_done, ret=f"{episode['return_per_agent']:.1f}",
                            v=f"{episode['speed_mean_mps']:.2f}", lc=f"{episode['lane_request_rate']:.2f}",
                            refresh=False)  # drawn by the update below
        bar.update(transitions.env_steps)

    def _learn(self, env_steps: int) -> None:
        """``updates_per_env_step`` gradient updates per env step played, once the buffer holds
        ``learning_starts`` transitions (a fractional rate carries its remainder to the next round)."""
        if len(self.buffer) < self.config.learning_starts:
            return
        self._updates_owed += env_steps * self.config.updates_per_env_step
        n = int(self._updates_owed)
        self._updates_owed -= n
        for _ in range(n):
            # updated in place: a critic-only update keeps the last actor update's actor_loss
            self.last_update.update(self.td3.update(self.buffer.sample(self.config.td3.batch_size)))

    def _may_pause(self, since: int) -> bool:
        """Whether a checkpoint or a stop due since env step ``since`` can be taken now: every collector is
        between episodes, or each has played an episode length since (their episodes need not end together)."""
        played = (self.env_step - since) / len(self.collectors)
        return self._at_episode_boundary or played >= self.config.env.episode_steps

    # ---- checkpoints, signals, the policy ---------------------------------------------------------------
    def checkpoint(self) -> None:
        """Write checkpoint.pt atomically (learner, buffer, counters, the collectors' positions)."""
        self.folder.save_checkpoint({
            "td3": self.td3.state_dict(), "buffer": self.buffer.state_dict(), "env_step": self.env_step,
            "episodes_done": self.episodes_done, "wall_s": self.wall_s, "next_checkpoint": self.next_checkpoint,
            "updates_owed": self._updates_owed, "workers": self.config.workers,
            "worker_states": self._collector_states, "at_episode_boundary": self._at_episode_boundary,
        })
        self._checkpointed_at = self.env_step

    def _handle_signal(self, signum: int, frame: FrameType | None) -> None:
        """Only flags (the loop acts on them): a signal may arrive while the progress bar is being written."""
        self.stop_signal = signum
        self._signals += 1
        if self._stop_from is None:
            self._stop_from = self.env_step

    def _announce_signal(self) -> None:
        """Say once, between rounds, that a signal came and what happens next."""
        if self._signals and not self._announced:
            self._announced = True
            tqdm.write(f"{signal.Signals(self.stop_signal or signal.SIGINT).name}: stopping at the end of the "
                       "running episode, so that --resume continues exactly; send it again to stop now",
                       file=sys.stderr)

    @property
    def finished(self) -> bool:
        """The run is done: all its env steps, or its wall-time limit (then the policy is saved)."""
        return self.env_step >= self.config.total_env_steps or self._out_of_time

    @property
    def _out_of_time(self) -> bool:
        limit = self.config.max_wall_minutes
        return limit is not None and self.wall_s >= 60.0 * limit

    def policy(self) -> Policy:
        """The current actor as a Policy with the run's provenance."""
        meta = {
            "config": to_dict(self.config),
            "seed": self.config.seed,
            "env_steps": self.env_step,
            "episodes": self.episodes_done,
            "wall_s": round(self.wall_s, 1),
            "v_max_mps": self.config.env.v_max_mps,
            "versions": {"sumo": sumo_version(), "python": platform.python_version()},  # beside from_td3's
            **self.folder.provenance(),
            # torch's kernels differ by the CPU's vector width, and so does the rounding: a run repeats bit for
            # bit only where torch runs the same ones
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "trained_on": f"{os.cpu_count()} CPU cores, {self.config.torch_threads} torch thread(s), "
                          f"{self.config.workers} worker process(es)",
            "final_metrics": self.folder.final_metrics(),
        }
        return Policy.from_td3(self.td3, meta)

    def close(self) -> None:
        """Stop the simulations, flush the metrics and give back torch's thread count."""
        self._close_collectors()
        self.metrics.close()
        torch.set_num_threads(self._threads_before)

    def _close_collectors(self) -> None:
        for collector in self.collectors:
            collector.close()


def train_config(preset: str | None, config_file: str | None, out: str | Path, resume: bool,
                 **overrides: Any) -> TrainConfig:
    """The config a ``train`` command runs with: on ``resume`` without a ``preset``, the run's own config.json;
    else the preset (default ``quick``); ``config_file``'s keys over either, then ``overrides`` (None: not given).
    A resume that changes the run's config says what it changes."""
    if resume and preset is None:
        config: TrainConfig = run_config(TrainConfig, out, file=config_file)
    else:
        config = load_config(TrainConfig, preset=preset or "quick", file=config_file)
    config = replace(config, **{k: v for k, v in overrides.items() if v is not None})
    if resume and (changes := config_changes(out, config)):
        print("resuming with changes against the run's config.json: "
              + ", ".join(f"{k} {was!r} -> {now!r}" for k, (was, now) in changes.items()))
    return config


@dataclass(frozen=True)
class TrainOutcome:
    """How a ``train`` command ended: the run done (``finished``) or stopped by ``stop_signal``."""

    finished: bool
    stop_signal: int | None


def run_train(config: TrainConfig, out: str | Path, resume: bool = False, command: str | None = None,
              config_file: str | None = None, progress: bool = True, backend: str = "local",
              address: str | None = None) -> TrainOutcome:
    """The ``train`` command: train (or resume) the run in ``out`` to its end, an interrupt or its time limit.
    ``backend``: where the ``config.workers`` workers run, "local" (processes of this machine) or "ray" (Ray actors
    of the cluster at ``address``, a local one without it: :mod:`~character_rl.rl.ray_workers`; a config that
    collects in this process, ``workers = 0``, gets ``RAY_DEFAULT_WORKERS`` there)."""
    if backend == "ray" and config.workers == 0:
        config = replace(config, workers=RAY_DEFAULT_WORKERS)
    with worker_factory(backend, address, config.workers) as factory:
        trainer = Trainer(config, out, resume=resume, progress=progress, worker_factory=factory, command=command,
                          config_file=config_file)
        return _train_to_the_end(trainer, config)


def _train_to_the_end(trainer: Trainer, config: TrainConfig) -> TrainOutcome:
    """Run ``trainer`` unless its run is already done (then say how it trains on); close it."""
    try:
        if not trainer.finished:
            trainer.run()
        elif trainer.env_step >= config.total_env_steps:
            print(f"the run is complete at {trainer.env_step:,} env steps (total_env_steps); to train on, resume "
                  "with a --config that raises total_env_steps")
        else:
            print(f"the run reached its time limit (max_wall_minutes = {config.max_wall_minutes:g}); to train on, "
                  "resume with a --config that raises max_wall_minutes")
    finally:
        trainer.close()
    return TrainOutcome(trainer.finished, trainer.stop_signal)
