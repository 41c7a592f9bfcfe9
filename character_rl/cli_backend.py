"""The command line's ``--backend`` and ``--address``: where the work of ``train``, ``behaviour``, ``accuracy`` and
``infer`` runs, this machine or a Ray cluster (:mod:`character_rl.cluster`, docs/scaling.md). A part of cli.py,
which alone calls it, kept in a file of its own to keep that one short."""

from __future__ import annotations

import argparse
from typing import Any

from character_rl.cluster import BACKENDS, LostWorkerError

__all__ = ["LostWorkerError", "add_backend_options", "backend_options"]

RAY_CELLS = {
    "train": "the rollout workers (--workers of them, default 2) as Ray actors, the learner in this process",
    "behaviour": "each run of the sweep a Ray task",
    "accuracy": "each (noise level, episode) estimate a Ray task",
    "infer": "each trajectory file of a folder or a glob a Ray task",
}
"""What ``--backend ray`` spreads over the cluster, by command."""


def add_backend_options(sub: argparse._SubParsersAction) -> None:
    """Give each command of :data:`RAY_CELLS` its ``--backend`` and ``--address``."""
    for command, cells in RAY_CELLS.items():
        group = sub.choices[command].add_argument_group("where the work runs (docs/scaling.md)")
        group.add_argument("--backend", choices=BACKENDS, default="local",
                           help=f"local (the default): this machine; ray: {cells}; the same results either way")
        group.add_argument("--address", default=None,
                           help="with --backend ray: the Ray cluster to join, HOST:PORT of its head or 'auto' "
                                "(default: a Ray instance of this machine, started for the command)")


def backend_options(args: argparse.Namespace) -> dict[str, Any]:
    """The run function's ``backend`` and ``address``; ``train --workers 0 --backend ray`` (no worker to place)
    is refused naming both."""
    if args.backend == "ray" and getattr(args, "workers", None) == 0:
        raise ValueError("--workers 0: collects in this process, which leaves --backend ray nothing to place; give "
                         "--workers 1 or more (default with ray: 2)")
    return {"backend": args.backend, "address": args.address}
