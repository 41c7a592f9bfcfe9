"""Where a command's independent work runs: in this process (``local``) or on a Ray cluster (``ray``).

Ray is optional (``pip install 'character-rl[ray]'``); every command runs without it. A command that takes
``--backend ray`` splits its work into *cells* that need nothing of each other (a behaviour run, an accuracy
(noise level, episode) estimate, an ``infer`` trajectory file) and :func:`completed` runs each cell as one Ray task
of :data:`CELL_CPUS` CPU (an estimate: as many as it runs torch threads), placed by Ray wherever the cluster has
them free. The results come back as the cells end,
in any order: the commands file each one under its key in their job log (:mod:`character_rl.joblog`) as it comes,
so an interrupted command, run again, goes on after the cells it finished, and assemble the output in the cells'
own order, so that it equals the sequential run's. ``train --backend ray`` places its rollout workers as Ray
actors instead (:mod:`character_rl.rl.ray_workers`).

Without ``--address`` a command starts a Ray instance of its own on this machine (as many CPUs as the machine has)
and stops it at the end; with ``--address`` it joins the running cluster there (``auto``: the one that
``ray start`` or ``RAY_ADDRESS`` names). Where Ray is already initialised in this process (a test's, a notebook's),
that one is used and left running. docs/scaling.md: clusters of several machines.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import warnings
from collections.abc import Callable, Generator, Iterator, Sequence
from types import ModuleType
from typing import Any

BACKENDS = ("local", "ray")
RAY_REQUIREMENT = "ray>=2.60,<2.61"  # the tested range: pyproject.toml's extra "ray"
INSTALL_HINT = f"pip install 'character-rl[ray]' (or pip install '{RAY_REQUIREMENT}')"
CONNECT_TIMEOUT_S = 10.0  # how long (s) an --address may take to accept a connection before it counts as wrong
CELL_CPUS = 1  # CPUs Ray reserves for a cell's task by default: one SUMO (an estimate takes its torch threads')


class LostWorkerError(RuntimeError):
    """A worker process or Ray actor, or a Ray task's process, that died under a command (killed, its node lost):
    the command stops with this one error, after keeping what it finished (the command line prints it as one
    line)."""


def check_backend(backend: str, address: str | None) -> None:
    """Refuse, before any work, a backend not of :data:`BACKENDS`, an ``--address`` without ``--backend ray``,
    and ``--backend ray`` without Ray installed (saying how to install it)."""
    if backend not in BACKENDS:
        raise ValueError(f"--backend: must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if address is not None and backend != "ray":
        raise ValueError(f"--address: names the Ray cluster of --backend ray; give --backend ray with it (got "
                         f"--backend {backend})")
    if backend == "ray":
        import_ray()


def import_ray() -> ModuleType:
    """The ``ray`` module; without it one ValueError that says how to install it."""
    try:
        import ray
    except ImportError:
        raise ValueError(f"--backend ray: Ray is not installed; install it with {INSTALL_HINT}") from None
    return ray


@contextlib.contextmanager
def ray_session(address: str | None = None) -> Iterator[ModuleType]:
    """Ray, initialised for the block: the instance already running in this process if there is one (left
    running), else a new local one (``address`` None: this machine's CPUs) or the cluster at ``address``, stopped
    or left at the end of the block. An address where no cluster answers is a ValueError naming ``--address``."""
    ray = import_ray()
    if ray.is_initialized():
        yield ray
        return
    if address and address != "auto":
        check_reachable(address)
    options: dict[str, Any] = {"address": address} if address else {"address": "local", "num_cpus": os.cpu_count()}
    try:
        ray.init(**options, include_dashboard=False, logging_level=logging.WARNING)
    except (ConnectionError, TimeoutError, RuntimeError) as exc:
        if address is None:
            raise
        raise ValueError(f"--address {address}: no Ray cluster to join there ({exc}); start one with `ray start "
                         "--head` (docs/scaling.md) or leave out --address for a local one") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def check_reachable(address: str) -> None:
    """Refuse an ``--address`` that is not ``[ray://]HOST:PORT`` or where nothing accepts a connection within
    :data:`CONNECT_TIMEOUT_S` (Ray itself would retry for minutes)."""
    host, _, port = address.split("://", 1)[-1].rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"--address: give HOST:PORT of the Ray cluster's head (`ray start --head` prints it) or "
                         f"'auto', got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise ValueError(f"--address {address}: no Ray cluster answers there ({exc.strerror or exc}); start one "
                         "with `ray start --head` (docs/scaling.md) or leave out --address for a local one") from None


@contextlib.contextmanager
def session(backend: str, address: str | None) -> Iterator[None]:
    """:func:`ray_session` for the ``ray`` backend (so that the cells of one command share one), nothing for
    ``local``."""
    check_backend(backend, address)
    if backend == "local":
        yield
        return
    with ray_session(address):
        yield


def completed(function: Callable[..., Any], cells: Sequence[tuple[Any, ...]], shared: tuple[Any, ...] = (),
              backend: str = "local", cpus: float = CELL_CPUS) -> Generator[tuple[int, Any], None, None]:
    """``(i, function(*shared, *cells[i]))`` for every cell, each as soon as it is done: one after another in this
    process (``local``), or each cell a Ray task reserving ``cpus`` CPUs (``ray``, inside a :func:`session`), in
    the order they end.

    ``shared`` is sent to the cluster once (``ray.put``), not with every cell. A cell's bad input (ValueError,
    OSError) is raised here as it was raised there, one line for the user; any other error of a task comes with
    its traceback. When the caller stops early (an error, Ctrl-C: close the iterator, e.g. with
    ``contextlib.closing``), the cells not yet done are cancelled."""
    if backend == "local":
        for i, cell in enumerate(cells):
            yield i, function(*shared, *cell)
        return
    ray = import_ray()
    task = ray.remote(num_cpus=cpus, max_retries=0)(_warnings_kept)
    refs = [ray.put(value) for value in shared]
    pending = {task.remote(function, *refs, *cell): i for i, cell in enumerate(cells)}
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            i = pending.pop(ready[0])
            yield i, task_result(ray, ready[0])
    finally:
        for ref in pending:
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)


def _warnings_kept(function: Callable[..., Any], *args: Any) -> tuple[Any, list[tuple[type[Warning], str]]]:
    """A Ray task's body: ``function(*args)`` and the warnings it gave, to be given again in the command's process
    (where the command line shows them as its own, as for the work it runs itself)."""
    with warnings.catch_warnings(record=True) as caught:
        result = function(*args)
    return result, [(w.category, str(w.message)) for w in caught]


def task_result(ray: ModuleType, ref: Any) -> Any:
    """The result of a task of :func:`completed` (its warnings given again here), with a task's bad input
    (ValueError, OSError) raised as itself (one line) and a dead worker process as a `LostWorkerError`."""
    try:
        result, given = ray.get(ref)
        for category, message in given:
            warnings.warn(message, category, stacklevel=2)
        return result
    except ray.exceptions.RayTaskError as exc:
        if isinstance(exc.cause, ValueError | OSError):
            raise exc.cause from None
        raise
    except ray.exceptions.WorkerCrashedError as exc:
        raise LostWorkerError(f"a Ray worker process died while it ran a task: {first_line(exc)}; run the command "
                              "again to go on after the finished ones") from None


def first_line(exc: BaseException) -> str:
    """The first line of an error's message (Ray's run over many lines)."""
    return next((line.strip() for line in str(exc).splitlines() if line.strip()), type(exc).__name__)
