"""The training command: multi-character TD3 against SUMO traffic, with progress, metrics, checkpoints, resume.

A run folder holds ``config.json`` (the resolved config), ``metrics.csv`` (one row per episode; the same scalars in
``tensorboard/`` when TensorBoard is installed: ``tensorboard --logdir runs``), ``checkpoint.pt`` (learner,
optimiser, replay buffer, counters, the actor's weight average if one is kept; written atomically),
``training_curve.png`` (metrics.csv's return, R1, R2 and lane-change requests against env steps, drawn when the run
ends or stops), and at the end ``policy.pt`` + ``provenance.json``. Checkpoints are taken after every
``checkpoint_every`` env steps (in-process at the next episode boundary; with workers, whose episodes need not end
together, at the next round, so a run resumed after a hard kill starts each worker's next episode), at the end, on
SIGINT/SIGTERM, and when the simulation fails (SUMO's error, a worker process that dies: what was learnt up to the
failed step or round is kept). A resumed run continues from the last checkpoint; when that checkpoint sits on an
episode boundary the resumed run is bit-identical to an uninterrupted one. So the first SIGINT/SIGTERM lets the
running episode finish and stops there; a second one stops at once, and that episode's transitions are kept but it
is not played to its end on resume. With workers the stop waits until every worker is between episodes, which they
reach together when ``worker_chunk_steps`` divides ``episode_steps`` (the presets: 50 into 1000 and 3000) and no
episode ends early (every agent crashed); else it comes after one episode length and cuts the workers' running
episodes."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import platform
import shutil
import signal
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from character_rl.analysis.training_curve import plot_training_curve
from character_rl.atomic import atomic_output
from character_rl.config import load_config, to_dict
from character_rl.env.core import EnvConfig
from character_rl.paths import output_folder
from character_rl.provenance import NO_GIT, committed_file, git_commit, git_tree_clean
from character_rl.rl.collect import (
    EpisodeRunner,
    Exploration,
    ProcessWorker,
    Transitions,
    Worker,
    WorkerFactory,
    collection_actions,
)
from character_rl.rl.policy import RUN_CHECKPOINT, RUN_POLICY, Policy, save_atomic
from character_rl.rl.replay import ReplayBuffer
from character_rl.rl.td3 import TD3, TD3Config, check_same_config
from character_rl.sim.binaries import sumo_version

METRICS = "metrics.csv"
TRAINING_CURVE = "training_curve.png"  # metrics.csv as a figure, drawn when a run ends or stops
TENSORBOARD = "tensorboard"  # the run's TensorBoard event folder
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
    average_actor_from: int | None = None  # env step; the saved policy = mean actor weights over updates after it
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
        if self.average_actor_from is not None and not 0 <= self.average_actor_from < self.total_env_steps:
            raise ValueError(f"average_actor_from: must be in [0, total_env_steps = {self.total_env_steps}), "
                             f"got {self.average_actor_from}")


def _atomic_write_text(path: Path, text: str) -> None:
    with atomic_output(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def _flat(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        out.update(_flat(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
    return out


def run_config(out: str | os.PathLike[str], file: str | os.PathLike[str] | None = None) -> TrainConfig:
    """The config the run in ``out`` last ran with (its ``config.json``), overridden key by key by the TOML
    ``file`` when given."""
    path = Path(out) / "config.json"
    if not path.exists():
        raise ValueError(f"--resume: no config.json in {out}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise ValueError(f"--resume: {path} is not valid JSON ({err})") from None
    return load_config(TrainConfig, file=file, base=data)


def config_changes(out: str | os.PathLike[str], config: TrainConfig) -> dict[str, tuple[Any, Any]]:
    """What ``config`` changes against the run in ``out`` (dotted key -> (was, now)); empty without a
    ``config.json``. A resumed run may change what its checkpoint allows (a longer run, say; not the learner's
    ``td3`` options, the buffer's capacity or the number of workers); this says what, so that nothing changes
    silently."""
    if not (Path(out) / "config.json").exists():
        return {}
    was, now = _flat(to_dict(run_config(out))), _flat(to_dict(config))
    return {k: (was.get(k), now.get(k)) for k in sorted(set(was) | set(now)) if was.get(k) != now.get(k)}


UNRECORDED = "unrecorded"  # the commit of a run part that a checkpoint from before segment records ran


def reproduce_recipe(segments: list[dict[str, Any]], command: str | None) -> str:
    """How to rerun a training run bit for bit: its commit, installed, and its command (with the torch version
    and on a CPU of the capability its provenance records); or why that cannot give it back. ``segments``: one
    ``{"commit", "clean", "config", "config_file_committed", "resumed_mid_episode"}`` per process that ran a part
    of it (the first run, then each resume; the last two keys may be missing from older runs)."""
    first = segments[0]
    commit = first["commit"]
    if commit == NO_GIT:
        return "not from a commit alone: the code the run started from was in no git repository"
    if commit == UNRECORDED:
        return "not from a commit alone: the run was resumed from a checkpoint that did not record its code"
    if (dirty := next((seg for seg in segments if not seg["clean"]), None)) is not None:
        part = "started" if dirty is first else "was resumed"
        return f"not from a commit alone: the run {part} from {dirty['commit']} with uncommitted changes"
    if command is None:
        return f"not from a command alone: the run was started from Python, at {commit}"
    if any(seg["commit"] != commit for seg in segments):
        return (f"not from one commit: the run started from {commit} and was resumed from "
                f"{', '.join(sorted({seg['commit'] for seg in segments[1:]} - {commit}))}")
    if any(seg["config"] != first["config"] for seg in segments):
        return f"not from one command: the run was resumed with another config (its config.json), at {commit}"
    if not first.get("config_file_committed", True):
        return (f"not from the commit alone: the command's --config file is not a committed file of {commit} "
                "(the run's config.json holds every setting)")
    if any(seg.get("resumed_mid_episode", False) for seg in segments):
        return (f"not bit for bit: the run was resumed from a checkpoint written in the middle of an episode (a "
                f"second Ctrl-C, a failed simulation, or a periodic one with workers), whose episode was dropped; "
                f"the nearest rerun: git checkout {commit} && make install && .venv/bin/{command}")
    return f"git checkout {commit} && make install && .venv/bin/{command}"


_CHECKPOINT_KEYS = ("td3", "buffer", "rng", "env_step", "episodes_done", "wall_s", "next_checkpoint",
                    "updates_owed", "runner_episode")


def _read_checkpoint(path: Path) -> dict[str, Any]:
    """A training checkpoint written by :meth:`Trainer.checkpoint`; anything else is one clear ValueError."""
    try:
        ckpt = torch.load(path, weights_only=False)
    except Exception as err:  # torch raises pickle, zip and runtime errors alike for a file that is not one
        raise ValueError(f"--resume: {path} is not a training checkpoint ({str(err).splitlines()[0][:80]})") from None
    if not isinstance(ckpt, dict) or (missing := [k for k in _CHECKPOINT_KEYS if k not in ckpt]):
        raise ValueError(f"--resume: {path} is not a training checkpoint (a policy file? it lacks "
                         f"{missing if isinstance(ckpt, dict) else 'everything'})")
    return ckpt


class MetricsLog:
    """metrics.csv, one row per episode, and the same numbers as TensorBoard scalars (``tensorboard/`` beside
    it, x = env step) when TensorBoard is installed; on resume, rows and events past the checkpoint (and a row
    left unfinished) are dropped. Rows are appended as episodes end, not written atomically: a log. Its
    ``episode`` counts the episodes of the collector that played it (with workers, each worker counts its own);
    the ``*_rate`` columns are per agent-step (``lane_refused_rate``: refused requests per agent-step)."""

    def __init__(self, path: Path, keep_until_step: int | None) -> None:
        self.path = path
        self.fields: list[str] | None = None
        self.tensorboard = _tensorboard_writer(path.parent / TENSORBOARD, keep_until_step)
        rows: list[dict[str, str]] = []
        if keep_until_step is not None and path.exists():
            text = path.read_text(encoding="utf-8")
            text = text[: text.rfind("\n") + 1]  # a last row that a hard kill cut short is not a row
            rows = [r for r in csv.DictReader(io.StringIO(text, newline="")) if float(r["env_step"]) <= keep_until_step]
        if rows:
            self.fields = list(rows[0])
            with atomic_output(self.path) as tmp, tmp.open("w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=self.fields)
                w.writeheader()
                w.writerows(rows)
        elif path.exists():
            path.unlink()

    def write(self, row: dict[str, float]) -> None:
        new = self.fields is None
        if new:
            self.fields = list(row)
        with self.path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)
        if self.tensorboard is not None:
            for key, value in row.items():
                if key != "env_step" and np.isfinite(value):
                    self.tensorboard.add_scalar(f"train/{key}", value, int(row["env_step"]))

    def close(self) -> None:
        if self.tensorboard is not None:
            self.tensorboard.close()


def _tensorboard_writer(log_dir: Path, keep_until_step: int | None) -> Any:
    """A TensorBoard SummaryWriter for ``log_dir`` (events after ``keep_until_step`` purged), or None when
    TensorBoard is not installed (``pip install 'character-rl[tensorboard]'``)."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    except Exception as exc:  # a broken install (protobuf, say) must not stop a training run
        warnings.warn(f"TensorBoard is installed but cannot be loaded ({exc}); metrics go to the CSV only",
                      stacklevel=2)
        return None
    if keep_until_step is None:
        shutil.rmtree(log_dir, ignore_errors=True)  # a fresh run: events of an earlier one in this folder go
    purge = None if keep_until_step is None else keep_until_step + 1
    return SummaryWriter(str(log_dir), purge_step=purge)


class Trainer:
    """One training run in ``out``; `run()` trains until ``total_env_steps`` or an interrupt."""

    def __init__(self, config: TrainConfig, out: Path | str, resume: bool = False, progress: bool = True,
                 worker_factory: WorkerFactory = ProcessWorker, command: str | None = None,
                 config_file: str | os.PathLike[str] | None = None) -> None:
        """``worker_factory`` makes the ``config.workers`` collectors (default: SUMO processes); ``command``, the
        command line that started the run, goes into the policy's provenance (on resume: the first one's), and
        ``config_file``, the ``--config`` file it names, tells whether that command reruns from the commit."""
        self.config = config
        made_out = not Path(out).exists()
        ckpt_path = Path(out) / RUN_CHECKPOINT
        if resume and not ckpt_path.exists():
            raise ValueError(f"--resume: no checkpoint in {out}")
        self.out = output_folder(out)
        self.progress = progress
        if not resume and ckpt_path.exists():
            raise ValueError(f"out: {self.out} already holds a run; pass --resume to continue it, or another --out")
        for stale in self.out.glob(f".{RUN_CHECKPOINT}.*.tmp"):  # a checkpoint write cut short by a hard kill
            stale.unlink()
        self.td3 = TD3(config.td3, config.env.character_space, seed=config.seed)
        self.exploration = Exploration.of(config.td3)  # the collectors' noise
        self.rng = np.random.default_rng([config.seed, 99])  # 99: the in-process collector's stream tag
        self.env_step = 0
        self.episodes_done = 0
        self.wall_s = 0.0
        self.next_checkpoint = config.checkpoint_every
        self.last_update: dict[str, float] = {}
        self._updates_owed = 0.0
        self.actor_average: torch.Tensor | None = None  # running mean of the actor's flat weights
        self.n_averaged = 0
        self._stop_from: int | None = None  # env step at which a stop was asked for (a signal, the time limit)
        self._signals = 0  # SIGINT/SIGTERM received: 1 = stop at the episode's end, 2 = stop now
        self._announced = False
        self.stop_signal: int | None = None  # the last signal received, if any
        self._checkpointed_at = -1  # the env step of the last checkpoint this process wrote
        # the code (as this process starts, whatever is committed meanwhile) and config of each process that runs
        # a part of this run: the first, then each resume
        self._segments = [{"commit": git_commit(), "clean": git_tree_clean(), "config": to_dict(config),
                           "config_file_committed": config_file is None or committed_file(config_file),
                           "resumed_mid_episode": False}]
        self._at_episode_boundary = True  # every collector, after the last round
        self.command = command
        ckpt = _read_checkpoint(ckpt_path) if resume else {}
        states = self._check_resumable(ckpt) if resume else [None] * config.workers
        # The simulation's set-up before the buffer: a scenario the env cannot drive (its files, lanes, room for
        # the cars) fails before hundreds of MiB are taken. SUMO itself starts with the first episode.
        self.runner: EpisodeRunner | None = None
        self.workers: list[Worker] = []
        self._worker_states: list[dict[str, Any]] = []
        self._threads_before = torch.get_num_threads()  # given back by close()
        torch.set_num_threads(config.torch_threads)
        try:
            self._start_collectors(worker_factory)
            need = ReplayBuffer.memory_bytes(config.buffer_capacity)
            print(f"replay buffer: {config.buffer_capacity:,} transitions, {need / 2**20:,.0f} MiB")
            self.buffer = ReplayBuffer(config.buffer_capacity, seed=config.seed)
            if resume:
                self._restore(ckpt, states)
        except BaseException:
            self._close_collectors()
            torch.set_num_threads(self._threads_before)
            if made_out and not any(self.out.iterdir()):  # a run that never started leaves no folder behind
                self.out.rmdir()
            raise
        if not (resume and self.finished):  # a complete run keeps the config it ran with
            _atomic_write_text(self.out / "config.json", json.dumps(to_dict(config), indent=2) + "\n")
        self.metrics = MetricsLog(self.out / METRICS, self.env_step if resume else None)

    def _check_resumable(self, ckpt: dict[str, Any]) -> list[dict[str, Any]]:
        """The workers' states of a checkpoint this run's config can resume (same worker count, learner options
        and buffer capacity: refused before SUMO starts and the buffer is taken)."""
        config = self.config
        states = ckpt.get("worker_states") or []
        if len(states) != config.workers:
            raise ValueError(f"workers: the checkpoint was written with {len(states)} worker(s); resume with "
                             f"--workers {len(states)}, got {config.workers}")
        check_same_config(ckpt["td3"], config.td3)
        ReplayBuffer.check_capacity(ckpt["buffer"], config.buffer_capacity, "buffer_capacity")
        return states

    def _start_collectors(self, worker_factory: WorkerFactory) -> None:
        """The in-process collector, or ``config.workers`` worker processes and their positions."""
        config = self.config
        if config.workers == 0:
            self.runner = EpisodeRunner(config.env, config.seed)
        for w in range(config.workers):
            self.workers.append(worker_factory(config.env, config.seed, w + 1, self.exploration,
                                               tuple(config.td3.hidden)))
        # each worker's position after the last round absorbed (for checkpoints, also when one has died); asking
        # for it waits until its simulation is set up, so a scenario it cannot drive fails here
        self._worker_states = [worker.state() for worker in self.workers]

    def _restore(self, ckpt: dict[str, Any], worker_states: list[dict[str, Any]]) -> None:
        """Take the learner, buffer, counters and collectors' positions from a checkpoint."""
        self.td3.load_state_dict(ckpt["td3"])
        self.buffer.load_state_dict(ckpt["buffer"])
        self.rng.bit_generator.state = ckpt["rng"]
        self.env_step, self.episodes_done = ckpt["env_step"], ckpt["episodes_done"]
        self.wall_s, self.next_checkpoint = ckpt["wall_s"], ckpt["next_checkpoint"]
        self._updates_owed = ckpt["updates_owed"]
        self.command = ckpt.get("command") or self.command
        # a checkpoint from before segments were kept: what ran first is unknown
        before = ckpt.get("segments") or [{"commit": UNRECORDED, "clean": False, "config": None}]
        # a checkpoint written with an episode running (a second signal, a failed simulation, workers' periodic
        # ones) resumes at the next episode: the run then departs from an uninterrupted one
        self._segments[0]["resumed_mid_episode"] = not ckpt.get("at_episode_boundary", True)
        self._segments = before + self._segments
        self.actor_average, self.n_averaged = ckpt.get("actor_average"), ckpt.get("n_averaged", 0)
        if self.n_averaged and ckpt.get("average_actor_from") != self.config.average_actor_from:
            raise ValueError(f"average_actor_from: the checkpoint averaged the actor from env step "
                             f"{ckpt.get('average_actor_from')}; resume with that value, got "
                             f"{self.config.average_actor_from}")
        if self.runner is not None:
            self.runner.episode = ckpt["runner_episode"]
        for worker, state in zip(self.workers, worker_states, strict=True):
            worker.restore(state)
        # a worker process answers after its restore: one that failed in it fails here
        self._worker_states = [worker.state() for worker in self.workers]
        self._checkpointed_at = self.env_step
        print(f"resumed {self.out} at env step {self.env_step:,} (episode {self.episodes_done})")

    # ---- acting -----------------------------------------------------------------------------------------
    @property
    def _warming_up(self) -> bool:
        """Whether collection still plays uniformly random actions (the first ``random_env_steps``)."""
        return self.env_step < self.config.random_env_steps

    def _act(self, x: np.ndarray) -> np.ndarray:
        return collection_actions(self.td3.actor, x, self.exploration, self.rng, self._warming_up)

    # ---- learning ---------------------------------------------------------------------------------------
    def _learn(self, env_steps: int) -> None:
        self.td3.relabel_share = self._character_share
        if len(self.buffer) < self.config.learning_starts:
            return
        self._updates_owed += env_steps * self.config.updates_per_env_step
        n = int(self._updates_owed)
        self._updates_owed -= n
        start = self.config.average_actor_from
        for _ in range(n):
            # updated in place: a critic-only update keeps the last actor update's actor_loss
            self.last_update.update(self.td3.update(self.buffer.sample(self.config.td3.batch_size)))
            if start is not None and self.env_step > start:
                self._average_actor()

    @property
    def _character_share(self) -> float:
        """The curriculum's share of C (about its centre) that characters are drawn from now, by the run's env step."""
        return self.config.env.character_space.curriculum_share(self.env_step)

    def _average_actor(self) -> None:
        """Fold the actor's current weights into their running mean (stochastic weight averaging), kept in
        float64: over 10^5-10^7 updates a float32 mean would round its 1/n-sized steps away."""
        flat = self.td3.actor.mlp.flat.detach().double()
        self.n_averaged += 1
        if self.actor_average is None:
            self.actor_average = flat
        else:
            self.actor_average.add_(flat - self.actor_average, alpha=1.0 / self.n_averaged)

    def _absorb(self, tr: Transitions, env_steps: int, bar: tqdm | None) -> None:
        self.buffer.add_batch(tr.obs, tr.action, tr.terms, tr.next_obs, tr.terminated)
        self.env_step += env_steps
        for ep in tr.episodes:
            self.episodes_done += 1
            learner = {k: float(self.last_update.get(k, float("nan"))) for k in LEARNER_METRICS}
            row = {"env_step": self.env_step, "wall_s": round(self.wall_s, 2), **ep, **learner,
                   "updates": self.td3.n_updates}
            self.metrics.write(row)
            if bar is not None:
                bar.set_postfix(ep=self.episodes_done, ret=f"{ep['return_per_agent']:.1f}",
                                v=f"{ep['speed_mean_mps']:.2f}", lc=f"{ep['lane_request_rate']:.2f}",
                                refresh=False)  # drawn by the update below
        if bar is not None:
            bar.update(env_steps)

    # ---- checkpoints ------------------------------------------------------------------------------------
    def checkpoint(self) -> None:
        """Write checkpoint.pt atomically (learner, buffer, counters)."""
        # where the in-process collector resumes (the next episode if one is running); it plays on here
        runner_episode = 0 if self.runner is None else self.runner.resume_episode
        save_atomic({
            "td3": self.td3.state_dict(), "buffer": self.buffer.state_dict(), "rng": self.rng.bit_generator.state,
            "env_step": self.env_step, "episodes_done": self.episodes_done, "wall_s": self.wall_s,
            "next_checkpoint": self.next_checkpoint, "updates_owed": self._updates_owed,
            "runner_episode": runner_episode, "actor_average": self.actor_average, "n_averaged": self.n_averaged,
            "average_actor_from": self.config.average_actor_from,
            "worker_states": self._worker_states, "command": self.command, "segments": self._segments,
            "at_episode_boundary": self._at_episode_boundary,
        }, self.out / RUN_CHECKPOINT)
        self._checkpointed_at = self.env_step

    def _handle_signal(self, signum: int, frame: FrameType | None) -> None:
        """Only flags (the loop reports them): a signal may arrive while the progress bar is being written."""
        self.stop_signal = signum
        self._signals += 1
        if self._stop_from is None:
            self._stop_from = self.env_step

    @property
    def _stop_due(self) -> bool:
        """With workers, whose episodes need not end together: each has played an episode length since the
        stop was asked for (``_stop_from`` set)."""
        played = (self.env_step - (self._stop_from or 0)) / max(1, len(self.workers))
        return self.runner is None and played >= self.config.env.episode_steps

    # ---- the loop ---------------------------------------------------------------------------------------
    def run(self) -> Policy:
        """Train to the end (or until SIGINT/SIGTERM, after a checkpoint); return the policy so far."""
        old = {s: signal.signal(s, self._handle_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        total = self.config.total_env_steps
        bar = tqdm(total=total, initial=self.env_step, unit="step", desc="train", disable=not self.progress,
                   smoothing=0.05)
        try:
            while self.env_step < total and self._signals < 2:
                t0 = time.perf_counter()
                tr, steps = self._collect()
                self._at_episode_boundary = tr.at_episode_boundary
                self._absorb(tr, steps, bar)
                self._learn(steps)
                self.wall_s += time.perf_counter() - t0
                # workers' episodes need not end together: their periodic checkpoints take any round
                if self.env_step >= self.next_checkpoint and (tr.at_episode_boundary or self.runner is None):
                    self.next_checkpoint += self.config.checkpoint_every
                    self.checkpoint()
                if self._out_of_time and self._stop_from is None:
                    self._stop_from = self.env_step
                if self._signals and not self._announced:
                    self._announced = True
                    tqdm.write(f"{signal.Signals(self.stop_signal).name}: stopping at the end of the running "
                               "episode, so that --resume continues exactly; send it again to stop now",
                               file=sys.stderr)
                if self._stop_from is not None and (tr.at_episode_boundary or self._stop_due):
                    break
            if self._checkpointed_at != self.env_step:  # not written again when the periodic one just was
                self.checkpoint()
        finally:
            bar.close()
            for s, handler in old.items():
                signal.signal(s, handler)
        policy = self.policy()
        if self.episodes_done:
            plot_training_curve(self.out / METRICS, self.out / TRAINING_CURVE)
        if self.finished:
            policy.save(self.out / RUN_POLICY)
            _atomic_write_text(self.out / "provenance.json", json.dumps(policy.metadata, indent=2) + "\n")
            print(f"trained {self.env_step:,} env steps ({self.episodes_done} episodes, {self.td3.n_updates:,} "
                  f"updates) in {self.wall_s / 60:.1f} min; policy: {self.out / RUN_POLICY}")
        else:
            print(f"stopped at env step {self.env_step:,}; continue with --resume")
        return policy

    @property
    def finished(self) -> bool:
        """The run is done: all its env steps, or its wall-time limit (then the policy is saved)."""
        return self.env_step >= self.config.total_env_steps or self._out_of_time

    @property
    def _out_of_time(self) -> bool:
        limit = self.config.max_wall_minutes
        return limit is not None and self.wall_s >= 60.0 * limit

    def _collect(self) -> tuple[Transitions, int]:
        """One env step in-process, or one round of the workers; the transitions and the env steps played.

        When the simulation fails (SUMO's error, a worker process that dies), what was absorbed before it is
        checkpointed first, so that ``--resume`` loses only this step or round (each collector starts its next
        episode, as after a hard kill)."""
        try:
            if self.runner is not None:
                self.runner.character_share = self._character_share
                return self.runner.run(self._act, 1), 1
            return self._collect_from_workers()
        except Exception:
            if self.env_step > 0 and self._checkpointed_at != self.env_step:
                self._at_episode_boundary = False  # the failed step's episode is dropped
                self.checkpoint()
                tqdm.write(f"the simulation failed at env step {self.env_step:,}; the run up to there is "
                           f"checkpointed in {self.out}: --resume continues it", file=sys.stderr)
            raise

    def _collect_from_workers(self) -> tuple[Transitions, int]:
        """One round: every worker plays ``worker_chunk_steps`` env steps with the current actor."""
        n_steps = self.config.worker_chunk_steps
        state = self.td3.actor.state_dict()
        for w in self.workers:
            w.submit(state, n_steps, self._warming_up, self._character_share)
        parts = [w.result() for w in self.workers]
        self._worker_states = [w.state() for w in self.workers]
        return Transitions.concatenate(parts), n_steps * len(self.workers)

    def policy(self) -> Policy:
        """The current actor (or, with ``average_actor_from``, its mean weights) as a Policy with provenance."""
        meta = {
            "config": to_dict(self.config),
            "seed": self.config.seed,
            "env_steps": self.env_step,
            "episodes": self.episodes_done,
            "wall_s": round(self.wall_s, 1),
            "v_max_mps": self.config.env.v_max_mps,
            "versions": {"sumo": sumo_version(), "python": platform.python_version()},  # beside from_td3's
            "git_commit": self._segments[0]["commit"],  # the code the run started from
            "command": self.command,
            "reproduce": reproduce_recipe(self._segments, self.command),
            # torch's kernels differ by the CPU's vector width, and so does the rounding: a run repeats bit for
            # bit only where torch runs the same ones (docs/results.md)
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "trained_on": f"{os.cpu_count()} CPU cores, {self.config.torch_threads} torch thread(s), "
                          f"{self.config.workers} worker process(es)",
            "final_metrics": self._final_metrics(),
        }
        if self.config.average_actor_from is not None:  # updates 0: no update came after it, the last weights
            meta["actor_average"] = {"from_env_step": self.config.average_actor_from, "updates": self.n_averaged}
        return Policy.from_td3(self.td3, meta, actor_flat=self.actor_average)

    def _final_metrics(self) -> dict[str, float]:
        path = self.out / METRICS
        if not path.exists():
            return {}
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
        tail = rows[-10:]
        keys = ("return_per_agent", "R1_mean", "R2_mean", "R3_mean", "lane_request_rate", "lane_refused_rate")
        return {k: float(np.mean([float(r[k]) for r in tail])) for k in keys if tail and k in tail[0]}

    def close(self) -> None:
        """Stop the simulations, flush the metrics and give back torch's thread count."""
        self._close_collectors()
        self.metrics.close()
        torch.set_num_threads(self._threads_before)

    def _close_collectors(self) -> None:
        if self.runner is not None:
            self.runner.close()
        for w in self.workers:
            w.close()

