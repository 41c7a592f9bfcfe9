"""Where an env's SUMO runs: the values of ``EnvConfig.backend`` and who holds this process's one libsumo.

libsumo allows one simulation per process. An engine that will run libsumo here claims it when it is built (its
SUMO starts only at the first reset) and gives it back when it closes or is garbage-collected, so that
``backend="auto"`` knows at construction whether libsumo is free here: an env built while another engine holds it
runs its engine in a child process instead (:mod:`character_rl.env.remote`).
"""

from __future__ import annotations

import weakref

from character_rl.sim.session import libsumo_in_use

BACKENDS = ("auto", "libsumo", "traci", "subprocess")
"""``auto``: libsumo in this process when it is free here, else in a child process; ``libsumo``: in this process
(fast, one per process); ``traci``: SUMO as a program of its own, over a socket (slower, any number, sumo-gui);
``subprocess``: the whole engine (libsumo and the observation, safety and reward kernels) in a child process."""

_claims: weakref.WeakSet[object] = weakref.WeakSet()  # the engines in this process that run (or will run) libsumo


def libsumo_free() -> bool:
    """Whether an engine built now could run libsumo in this process: no engine holds it and no simulation runs."""
    return not _claims and not libsumo_in_use()


def in_process_backend(backend: str, gui: bool, claimant: object) -> str:
    """The SumoSession backend of an engine built in this process from ``EnvConfig.backend`` (``auto`` is libsumo
    here: the envs pick a child process before they build an engine here); ``claimant`` holds libsumo when that is
    it, until :func:`release_libsumo`."""
    if gui:
        return "traci"  # only TraCI opens sumo-gui
    if backend == "subprocess":
        raise ValueError("backend: 'subprocess' runs the engine in a child process, which the envs "
                         "(RoundaboutParallelEnv, RoundaboutEnv, make_vec) build; an engine built directly runs in "
                         "this process: use one of 'auto', 'libsumo', 'traci'")
    resolved = "libsumo" if backend == "auto" else backend
    if resolved == "libsumo":
        _claims.add(claimant)
    return resolved


def release_libsumo(claimant: object) -> None:
    """``claimant`` no longer runs libsumo here (it closed); safe to call twice."""
    _claims.discard(claimant)
