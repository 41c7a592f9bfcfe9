"""Rollout workers as Ray actors: ``character-rl train --backend ray [--address ADDR]``.

A :class:`RayWorker` is a `Worker` (:mod:`character_rl.rl.collect`) whose `LocalWorker` — one SUMO, a copy of the
actor, its own exploration noise — lives in a Ray actor that reserves :data:`WORKER_CPUS` CPU, so that Ray places
the workers wherever its cluster has CPUs; the learner stays in this process. The actor plays exactly what the
`ProcessWorker` of the same number plays (the same seeds, one torch thread), so a run through Ray ends with the
weights of the same run with ``--workers N``, bit for bit, and either one resumes the other's checkpoint.

A worker whose actor dies (its process killed, its node lost) is one `LostWorkerError` at the trainer's next look
at it; the trainer checkpoints what it learnt up to the round before and stops, and ``--resume`` goes on from there.
"""

from __future__ import annotations

import contextlib
import os
import signal
from collections.abc import Iterator
from typing import Any

import torch

from character_rl.cluster import LostWorkerError, check_backend, first_line, import_ray, ray_session
from character_rl.env.config import EnvConfig
from character_rl.rl.collect import Exploration, LocalWorker, ProcessWorker, Transitions, WorkerFactory

WORKER_CPUS = 1  # CPUs Ray reserves for each worker actor: one SUMO, one torch thread
RAY_DEFAULT_WORKERS = 2  # workers of a run through Ray whose config collects in the trainer's process (workers 0)
CLOSE_TIMEOUT_S = 30.0  # how long (s) a closing worker waits for its actor to close SUMO before killing it


class _Collector:
    """The body of a worker's Ray actor, in its own Ray worker process: one `LocalWorker`.

    A `LocalWorker` that cannot be set up (a scenario SUMO refuses, say) makes every later call raise its error,
    as a worker process answers with its failure (an actor whose set-up raised would die, its error logged
    instead of raised). SIGINT is ignored, as in a worker process: the trainer decides when to stop (after the
    running episodes)."""

    def __init__(self, config: EnvConfig, seed: int, worker: int, exploration: Exploration,
                 hidden: tuple[int, ...]) -> None:
        with contextlib.suppress(ValueError):  # signals can be set from the main thread only
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        torch.set_num_threads(1)
        self._local: LocalWorker | None = None
        self._failure: Exception | None = None
        try:
            self._local = LocalWorker(config, seed, worker, exploration, hidden)
        except Exception as exc:  # raised by the next call
            self._failure = exc

    @property
    def local(self) -> LocalWorker:
        if self._local is None:
            assert self._failure is not None
            raise self._failure
        return self._local

    def collect(self, actor_state: dict[str, torch.Tensor], n_steps: int, random_actions: bool) -> Transitions:
        self.local.submit(actor_state, n_steps, random_actions)
        return self.local.result()

    def state(self) -> dict[str, Any]:
        return self.local.state()

    def restore(self, state: dict[str, Any]) -> None:
        self.local.restore(state)

    def pid(self) -> int:
        return os.getpid()

    def close(self) -> None:
        if self._local is not None:
            self._local.close()


class RayWorker:
    """A `Worker` whose `LocalWorker` runs in a Ray actor: `submit` returns at once, `result` waits for the
    transitions (Ray must be initialised: :func:`worker_factory`)."""

    def __init__(self, config: EnvConfig, seed: int, worker: int, exploration: Exploration,
                 hidden: tuple[int, ...]) -> None:
        self._ray = import_ray()
        self.worker = worker
        actor_class = self._ray.remote(num_cpus=WORKER_CPUS, max_restarts=0, max_task_retries=0)(_Collector)
        self._actor = actor_class.remote(config, seed, worker, exploration, tuple(hidden))
        self._pending: Any = None  # the running round's result

    def submit(self, actor_state: dict[str, torch.Tensor], n_steps: int, random_actions: bool = False) -> None:
        self._pending = self._actor.collect.remote(actor_state, n_steps, random_actions)  # sent at once

    def result(self) -> Transitions:
        if self._pending is None:
            raise RuntimeError("result() without a submit()")
        pending, self._pending = self._pending, None
        return self._get(pending)

    def state(self) -> dict[str, Any]:
        """Where to resume this worker (waits until the actor's simulation is set up, so a worker whose scenario
        the env cannot drive is an error here)."""
        return self._get(self._actor.state.remote())

    def restore(self, state: dict[str, Any]) -> None:
        """Continue from a :meth:`state` (of a worker with the same run seed and number)."""
        self._actor.restore.remote(state)  # a failure comes back with the next answer

    def pid(self) -> int:
        """The process id of the actor's Ray worker process (on its node)."""
        return int(self._get(self._actor.pid.remote()))

    def close(self) -> None:
        """Close the actor's SUMO and end the actor (also a dead one: nothing to do then)."""
        with contextlib.suppress(Exception):
            self._ray.get(self._actor.close.remote(), timeout=CLOSE_TIMEOUT_S)
        with contextlib.suppress(Exception):
            self._ray.kill(self._actor)

    def _get(self, ref: Any) -> Any:
        """The actor's answer; its failure, or its death, as one error (as a `ProcessWorker`'s)."""
        exceptions = self._ray.exceptions
        try:
            return self._ray.get(ref)
        except exceptions.RayTaskError as exc:
            if isinstance(exc.cause, ValueError):  # a bad input, such as a scenario SUMO refuses
                raise ValueError(f"worker {self.worker}: {exc.cause}") from None
            raise RuntimeError(f"worker {self.worker}: {exc.cause!r}\nthe worker's traceback:\n{exc}") from None
        except exceptions.RayActorError as exc:
            raise LostWorkerError(f"worker {self.worker}: its Ray actor died ({first_line(exc)})") from None


@contextlib.contextmanager
def worker_factory(backend: str, address: str | None, workers: int) -> Iterator[WorkerFactory]:
    """The factory of a run's ``workers`` collectors: `ProcessWorker` (``local``) or `RayWorker` (``ray``, Ray
    initialised for the block; refused before anything starts when the cluster has fewer CPUs than the workers
    reserve, since Ray would wait for them forever)."""
    check_backend(backend, address)
    if backend == "local":
        yield ProcessWorker
        return
    with ray_session(address) as ray:
        cpus = ray.cluster_resources().get("CPU", 0.0)
        if workers * WORKER_CPUS > cpus:
            raise ValueError(f"--workers {workers}: each Ray worker reserves {WORKER_CPUS} CPU and the Ray cluster "
                             f"has {cpus:g}; give --workers {int(cpus // WORKER_CPUS)} or fewer, or add nodes")
        yield RayWorker

