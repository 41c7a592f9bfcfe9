"""Experience collection: episodes of learning agents against SUMO traffic, in-process or in worker processes.

`EpisodeRunner` drives one traffic engine (`make_traffic`: one SUMO) through episodes; characters are drawn per
agent per episode from C, and every episode's seed follows from (run seed, worker, episode), so a run replays
exactly. On a roundabout a trip's end is no crash: its last transition is stored with ``terminated`` 0 (the
learner bootstraps from its final observation) and the agent's next trip starts a new chain.
`LocalWorker` plays an `EpisodeRunner` in this process, `ProcessWorker` a `LocalWorker` in its own process
(libsumo allows one SUMO per process); their whole interface (`Worker`) is `submit(actor_state, n_steps,
random_actions)` / `result()`, `state()` / `restore(state)` for checkpoints and `close()`, small enough for a Ray
actor to stand in for it (`RayWorker`, :mod:`~character_rl.rl.ray_workers`): the trainer takes any `WorkerFactory`.
"""

from __future__ import annotations

import contextlib
import functools
import multiprocessing as mp
import signal
import traceback
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any, Protocol

import numpy as np
import torch

from character_rl.cluster import LostWorkerError
from character_rl.env.config import EnvConfig
from character_rl.env.layout import ACTION_DIM, REWARD_TERM_NAMES
from character_rl.env.network import make_traffic
from character_rl.rl.policy import ActFn
from character_rl.rl.td3 import TD3Config

CHARACTER_STREAM = 1  # tags the characters' random stream of an episode, apart from its placement's


def episode_seed(run_seed: int, worker: int, episode: int) -> int:
    """The SUMO/placement seed of one episode, derived from the run seed."""
    return int(np.random.SeedSequence([run_seed, worker, episode]).generate_state(1)[0] & 0x7FFFFFFF)


def noise_stream_key(seed: int, worker: int) -> list[int]:
    """The key of a collector's exploration-noise stream: ``[seed, 99]`` in the trainer's process (worker 0),
    ``[seed, worker, 7]`` in worker process ``worker``. The latter equals episode 7's SeedSequence key
    (:func:`episode_seed`), but that episode uses only one number drawn from it, as a seed of new streams; both
    kept so that runs repeat."""
    return [seed, 99] if worker == 0 else [seed, worker, 7]


@dataclass(frozen=True)
class Exploration:
    """How a collector explores around the actor's proto-actions (proto-action units): Gaussian noise of std
    ``sigma_acceleration`` (sigma1) and ``sigma_lane`` (sigma2)."""

    sigma_acceleration: float
    sigma_lane: float

    @classmethod
    def of(cls, config: TD3Config) -> Exploration:
        return cls(config.sigma_acceleration, config.sigma_lane)


def explore(actions: np.ndarray, exploration: Exploration, rng: np.random.Generator) -> np.ndarray:
    """The actor's proto-actions [n, 2] with :class:`Exploration`'s noise, clipped to [-1, 1]."""
    sigma = np.array([exploration.sigma_acceleration, exploration.sigma_lane])
    return np.clip(actions + rng.normal(0.0, 1.0, size=actions.shape) * sigma, -1.0, 1.0)


def collection_actions(actor: torch.nn.Module, x: np.ndarray, exploration: Exploration, rng: np.random.Generator,
                       random_actions: bool) -> np.ndarray:
    """The proto-actions [n, 2] a collector plays for policy inputs ``x`` [n, 18]: uniform in [-1, 1] during the
    warm-up (``random_actions``), else the actor's with exploration noise (:func:`explore`)."""
    if random_actions:
        return rng.uniform(-1.0, 1.0, size=(len(x), ACTION_DIM))
    with torch.no_grad():
        return explore(actor(torch.from_numpy(x)).numpy(), exploration, rng)


@dataclass
class Transitions:
    """Many agents' transitions (float32 arrays) plus the statistics of the episodes that ended."""

    obs: np.ndarray
    action: np.ndarray
    terms: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray  # 1.0 where the agent crashed (not the time limit, not a roundabout trip's end)
    env_steps: int  # env steps played (of every collector, once concatenated)
    episodes: list[dict[str, float]] = field(default_factory=list)
    at_episode_boundary: bool = True  # no episode left running (of every collector, once concatenated)

    @classmethod
    def concatenate(cls, parts: list[Transitions]) -> Transitions:
        def joined(name: str) -> np.ndarray:
            return np.concatenate([getattr(p, name) for p in parts])

        return cls(joined("obs"), joined("action"), joined("terms"), joined("next_obs"), joined("terminated"),
                   env_steps=sum(p.env_steps for p in parts), episodes=[e for p in parts for e in p.episodes],
                   at_episode_boundary=all(p.at_episode_boundary for p in parts))

    def __len__(self) -> int:
        return len(self.obs)


class EpisodeStats:
    """Running sums over one episode; `summary` gives per-agent-step means, the return per agent (a sum over
    the episode), the crash count and, on a roundabout, the trips that ended at their exit (``trips_completed``;
    a trip that ends otherwise is a crash)."""

    # per agent-step: the reward, its terms, lane requests, refused requests, capped accelerations, speed (m/s)
    _MEANS = ("reward_mean", *(f"{t}_mean" for t in REWARD_TERM_NAMES), "lane_request_rate", "lane_refused_rate",
              "accel_capped_rate", "speed_mean_mps")

    def __init__(self) -> None:
        self.n = 0
        self.sums = np.zeros(len(self._MEANS))
        self.crashes = 0
        self.trips_completed = 0

    def add(self, reward: np.ndarray, terms: np.ndarray, requested: np.ndarray, refused: np.ndarray,
            capped: np.ndarray, crashed: np.ndarray, speed_mps: np.ndarray, trip_ended: np.ndarray | None) -> None:
        self.n += len(reward)
        self.crashes += int(crashed.sum())
        if trip_ended is not None:
            self.trips_completed += int((trip_ended & ~crashed).sum())
        self.sums += np.concatenate([[reward.sum()], terms.sum(axis=0),
                                     [(requested != 0).sum(), (refused & (requested != 0)).sum(), capped.sum(),
                                      speed_mps.sum()]])

    def summary(self, episode: int, steps: int, n_agents: int) -> dict[str, float]:
        means = self.sums / max(self.n, 1)
        return {"episode": episode, "episode_steps": steps, "return_per_agent": float(self.sums[0] / max(n_agents, 1)),
                **{k: float(v) for k, v in zip(self._MEANS, means, strict=True)}, "crashes": float(self.crashes),
                "trips_completed": float(self.trips_completed)}


class EpisodeRunner:
    """One SUMO simulation played episode after episode; `run` returns the transitions of ``n_steps`` steps."""

    def __init__(self, config: EnvConfig, seed: int, worker: int = 0) -> None:
        self.config = config
        self.seed = seed
        self.worker = worker
        self.core = make_traffic(config)
        self.episode = 0
        self._in_episode = False
        self._stats = EpisodeStats()
        self._inputs = np.zeros((0, config.policy_input_dim), dtype=np.float32)  # the alive agents' policy inputs

    def start_episode(self) -> None:
        """Reset SUMO with this episode's seed and draw every agent's character from C."""
        seed = episode_seed(self.seed, self.worker, self.episode)
        rng = np.random.default_rng([seed, CHARACTER_STREAM])  # not the placement's own stream (RingTraffic.reset)
        n = self.config.n_agents
        chars = self.config.character_space.sample(rng, n)
        self.core.reset(seed, chars, np.full(n, self.config.v_target_mps))
        self._inputs = self.core.policy_inputs(self.core.observations()[1])
        self._stats = EpisodeStats()
        self._in_episode = True

    def abandon_episode(self) -> None:
        """Drop the running episode (its transitions are already out); the next `run` starts the next one."""
        self.episode, self._in_episode = self.resume_episode, False

    @property
    def at_episode_boundary(self) -> bool:
        return not self._in_episode

    @property
    def resume_episode(self) -> int:
        """The episode a run resumed from here starts at: the next one while an episode runs (its SUMO state
        is not saved)."""
        return self.episode + (0 if self.at_episode_boundary else 1)

    def run(self, act: ActFn, n_steps: int) -> Transitions:
        """Play ``n_steps`` (>= 1) env steps with ``act`` (inputs [n, 18] -> proto-actions [n, 2])."""
        parts: list[tuple[np.ndarray, ...]] = []
        finished: list[dict[str, float]] = []
        for _ in range(n_steps):
            if not self._in_episode:
                self.start_episode()
            x = self._inputs
            proto = np.asarray(act(x), dtype=np.float64).reshape(len(x), ACTION_DIM)
            r = self.core.step(proto)
            parts.append((x, proto.astype(np.float32), r.terms.astype(np.float32), r.inputs,
                          r.crashed.astype(np.float32)))
            self._stats.add(r.reward, r.terms, r.lane_requested, r.lane_refused, r.accel_capped, r.crashed,
                            r.obs_phys[:, 0], None if r.world is None else r.world["trip_ended"])
            self._inputs = self.core.next_inputs(r)  # who drives next (module docstring)
            if self.core.step_count >= self.config.episode_steps or not self.core.alive.any():
                finished.append(self._stats.summary(self.episode, self.core.step_count, self.config.n_agents))
                self.episode += 1
                self._in_episode = False
        obs, action, terms, next_obs, terminated = (np.concatenate(c) for c in zip(*parts, strict=True))
        return Transitions(obs, action, terms, next_obs, terminated, env_steps=n_steps, episodes=finished,
                           at_episode_boundary=self.at_episode_boundary)

    def close(self) -> None:
        self.core.close()


class Worker(Protocol):
    """What the learner needs of a collector: start running steps with given actor weights (or uniformly random
    actions, the learner's warm-up) and later take their transitions (so that all workers run at once, like a Ray
    actor's ``.remote`` call and ``ray.get``); say where it stands, for a checkpoint; start again from there;
    stop."""

    def submit(self, actor_state: dict[str, torch.Tensor], n_steps: int, random_actions: bool = False) -> None: ...

    def result(self) -> Transitions: ...

    def state(self) -> dict[str, Any]: ...

    def restore(self, state: dict[str, Any]) -> None: ...

    def close(self) -> None: ...


class WorkerFactory(Protocol):
    """Makes worker number ``worker`` (1, 2, ...) of a run: its env, run seed, exploration and the actor's
    hidden widths."""

    def __call__(self, config: EnvConfig, seed: int, worker: int, exploration: Exploration,
                 hidden: tuple[int, ...]) -> Worker: ...


class LocalWorker:
    """A `Worker` in this process: one `EpisodeRunner`, a copy of the actor and its own exploration noise.

    `ProcessWorker` runs one in a child process (libsumo allows one SUMO per process); a Ray actor would wrap
    one the same way. `submit` plays nothing until `result` is asked for.
    """

    def __init__(self, config: EnvConfig, seed: int, worker: int, exploration: Exploration,
                 hidden: tuple[int, ...]) -> None:
        from character_rl.rl.networks import Actor

        self.runner = EpisodeRunner(config, seed, worker)
        self.actor = Actor(hidden, input_dim=config.policy_input_dim)
        self.exploration = exploration
        self.rng = np.random.default_rng(noise_stream_key(seed, worker))
        self._job: tuple[int, bool] | None = None

    def submit(self, actor_state: dict[str, torch.Tensor], n_steps: int, random_actions: bool = False) -> None:
        self.actor.load_state_dict(actor_state)
        self._job = (n_steps, random_actions)

    def result(self) -> Transitions:
        if self._job is None:
            raise RuntimeError("result() without a submit()")
        (n_steps, random_actions), self._job = self._job, None
        act = functools.partial(collection_actions, self.actor, exploration=self.exploration, rng=self.rng,
                                random_actions=random_actions)
        return self.runner.run(act, n_steps)

    def state(self) -> dict[str, Any]:
        """The episode to resume at (``EpisodeRunner.resume_episode``) and the exploration noise's generator
        state."""
        return {"episode": self.runner.resume_episode, "rng": self.rng.bit_generator.state}

    def restore(self, state: dict[str, Any]) -> None:
        """Continue from a :meth:`state` (of a worker with the same run seed and number)."""
        self.runner.abandon_episode()
        self.runner.episode, self.rng.bit_generator.state = state["episode"], state["rng"]

    def close(self) -> None:
        self.runner.close()


@dataclass(frozen=True)
class WorkerFailure:
    """A worker process's answer when it failed: the error's message, whether it was a ValueError (a bad input,
    such as a scenario SUMO refuses: one line for the user) and otherwise the traceback (a bug, to be read)."""

    message: str
    bad_input: bool
    traceback: str = ""


def _worker_main(conn: Connection, config: EnvConfig, seed: int, worker: int, exploration: Exploration,
                 hidden: tuple[int, ...]) -> None:
    """A worker process serving one `LocalWorker`: ``("collect", actor_state, n_steps, random_actions)`` is
    answered with Transitions, ``("state",)`` with its state, ``("restore", state)``
    restores; None stops.
    Once anything fails (SUMO refusing the scenario, say), every later message is answered with a
    `WorkerFailure` until the trainer stops the worker.

    SIGINT and SIGTERM are ignored: a terminal's Ctrl-C reaches the whole process group, and the trainer, which
    gets it too, decides when to stop (after the running episodes) and then stops its workers."""
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)
    torch.set_num_threads(1)
    local: LocalWorker | None = None
    try:
        local = LocalWorker(config, seed, worker, exploration, hidden)
        while (msg := conn.recv()) is not None:
            if msg[0] == "collect":
                local.submit(*msg[1:])
                conn.send(local.result())
            elif msg[0] == "state":
                conn.send(local.state())
            else:  # "restore"
                local.restore(msg[1])
    except Exception as exc:  # handed to the trainer, which raises it
        bad_input = isinstance(exc, ValueError)
        failure = WorkerFailure(f"worker {worker}: {exc}", bad_input, "" if bad_input else traceback.format_exc())
        with contextlib.suppress(EOFError, OSError):
            conn.send(failure)
            while conn.recv() is not None:
                conn.send(failure)
    finally:
        if local is not None:
            local.close()
        conn.close()


class ProcessWorker:
    """A `LocalWorker` in a child process: `submit` returns at once, `result` waits for the transitions."""

    def __init__(self, config: EnvConfig, seed: int, worker: int, exploration: Exploration,
                 hidden: tuple[int, ...]) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_worker_main, args=(child, config, seed, worker, exploration, tuple(hidden)),
                                 daemon=True)
        self._proc.start()
        child.close()

    def submit(self, actor_state: dict[str, torch.Tensor], n_steps: int, random_actions: bool = False) -> None:
        self._send(("collect", {k: v.detach().clone() for k, v in actor_state.items()}, n_steps, random_actions))

    def _send(self, message: tuple[Any, ...]) -> None:
        try:
            self._conn.send(message)
        except OSError:  # BrokenPipeError: the process is gone
            raise self._died() from None

    def _died(self) -> RuntimeError:
        self._proc.join(timeout=5)
        return LostWorkerError(f"a worker process died (exit code {self._proc.exitcode})")

    def _receive(self) -> Any:
        """The worker's next answer; its failure, or its death, as one error."""
        try:
            answer = self._conn.recv()
        except (EOFError, OSError):
            raise self._died() from None
        if isinstance(answer, WorkerFailure):
            if answer.bad_input:
                raise ValueError(answer.message)
            raise RuntimeError(f"{answer.message}\nthe worker's traceback:\n{answer.traceback}")
        return answer

    def result(self) -> Transitions:
        return self._receive()

    def state(self) -> dict[str, Any]:
        """Where to resume this worker: the episode number and the exploration generator's state (waits until
        its simulation is set up, so a worker whose scenario the env cannot drive is an error here)."""
        self._send(("state",))
        return self._receive()

    def restore(self, state: dict[str, Any]) -> None:
        """Continue from a :meth:`state` (of a worker with the same run seed and number)."""
        self._send(("restore", state))

    def close(self) -> None:
        with contextlib.suppress(BrokenPipeError, OSError):
            self._conn.send(None)
        self._proc.join(timeout=10)
        if self._proc.is_alive():
            self._proc.kill()
