"""``infer`` over many trajectory files: a folder or a glob of them into one characters table with a ``source``
column (the file each row's vehicle comes from, as listed).

Each file is one cell (:mod:`character_rl.cluster`): read, smoothed and estimated on its own with the same settings
(:func:`infer_file`), one after another in this process or each as a Ray task (``--backend ray``), on as many torch
threads as this process runs them (the task reserves as many CPUs; ``OMP_NUM_THREADS=1`` makes it one of each), so
both give the same rows. The table lists the files in their sorted order,
each file's rows as ``infer`` on that file alone gives them (with an ``episode`` column where a file holds several
episodes; empty for the others). Every finished file is kept in a job log beside ``--out`` until the table is
written, so an interrupted run, started again the same way (on either backend), goes on after them.
"""

from __future__ import annotations

import contextlib
import glob
from collections.abc import Hashable
from dataclasses import replace
from pathlib import Path
from typing import Any

import pandas as pd
import torch
from tqdm import tqdm

from character_rl.atomic import write_csv
from character_rl.cluster import completed, session
from character_rl.inference.infer import InferConfig, InferResult, infer_characters, read_for_inference
from character_rl.joblog import JobLog, fingerprint
from character_rl.rl.policy import Policy, torch_threads
from character_rl.trajectories.read import world_of

FOLDER_SUFFIXES = (".parquet", ".csv", ".xml", ".xml.gz")
"""The files of a folder that ``infer`` reads: trajectory tables and SUMO FCD output (hidden files left out)."""
GLOB_CHARACTERS = "*?["


def is_many(trajectories: str | Path) -> bool:
    """Whether ``--trajectories`` names many files: a folder, or a glob pattern (``*``, ``?``, ``[...]``)."""
    return Path(trajectories).is_dir() or _is_glob(trajectories)


def _is_glob(trajectories: str | Path) -> bool:
    return any(ch in str(trajectories) for ch in GLOB_CHARACTERS)


def trajectory_sources(trajectories: str | Path, out: str | Path | None = None) -> list[Path]:
    """The files ``--trajectories`` names, sorted: a folder's trajectory files (:data:`FOLDER_SUFFIXES`), a glob's
    matches, or the one file; never ``out`` (a table written into the same folder). None found is a ValueError
    naming ``--trajectories``."""
    spec = Path(trajectories)
    if spec.is_dir():
        found = [p for p in spec.iterdir() if p.is_file() and not p.name.startswith(".")
                 and p.name.lower().endswith(FOLDER_SUFFIXES)]
        what = f"the folder {spec} holds no trajectory file ({', '.join(FOLDER_SUFFIXES)})"
    elif _is_glob(trajectories):
        found = [p for p in map(Path, glob.glob(str(trajectories))) if p.is_file()]
        what = f"no file matches {str(trajectories)!r}"
    else:
        return [spec]
    skip = None if out is None else Path(out).resolve()
    sources = sorted((p for p in found if p.resolve() != skip), key=str)
    if not sources:
        raise ValueError(f"--trajectories: {what}")
    return sources


def infer_file(policy: Policy, config: InferConfig, threads: int, source: str, path: str
               ) -> list[dict[Hashable, Any]]:
    """One cell: every vehicle's estimate from the trajectory file at ``path`` (``config``'s settings, ``threads``
    torch threads), as rows (dicts) with ``source`` (the file as listed) in front."""
    with torch_threads(threads):
        df, meta, smoother, estimator = read_for_inference(policy, config, path)
        table = infer_characters(policy, df, meta, estimator, progress=False, smoother=smoother)
    table.insert(0, "source", source)
    return table.to_dict(orient="records")


def run_infer_many(policy: Policy | None, config: InferConfig, progress: bool = True, backend: str = "local",
                   address: str | None = None) -> InferResult:
    """``infer`` on every file of :func:`trajectory_sources` (module docstring) with ``policy`` (None: the shipped
    policy of the first file's world) into the one table ``config.out``."""
    sources = trajectory_sources(config.trajectories, config.out)
    policy = policy or Policy.default(world_of(sources[0], config.net))
    out = Path(config.out)
    files = [[str(p.resolve()), p.stat().st_size, p.stat().st_mtime_ns] for p in sources]
    log = JobLog(out.with_name(f".{out.name}.progress.jsonl"),
                 fingerprint(policy.actor.mlp.flat, estimator=config.estimator, smoother=config.smoother,
                             auto_cap_margin=config.auto_cap_margin, trajectories=files,
                             net=None if config.net is None else str(config.net),
                             target_velocity=config.target_velocity))
    keys = [JobLog.key(str(p)) for p in sources]
    todo = [i for i, key in enumerate(keys) if key not in log.done]
    if log.done and progress:
        print(f"resuming: {len(sources) - len(todo)} of {len(sources)} file(s) already estimated")
    threads = torch.get_num_threads()  # each file's, here or in its Ray task, which reserves as many CPUs
    shared = (policy, replace(config, net=None if config.net is None else str(Path(config.net).resolve())), threads)
    with session(backend, address), tqdm(total=len(sources), initial=len(sources) - len(todo), desc="infer",
                                         unit="file", disable=not progress) as bar:
        cells = [(str(sources[i]), str(sources[i].resolve())) for i in todo]  # a Ray worker's folder may be another
        with contextlib.closing(completed(infer_file, cells, shared, backend, threads)) as results:
            for j, rows in results:
                log.add(keys[todo[j]], {"rows": rows})
                bar.update()
    table = pd.concat([pd.DataFrame(log.done[key]["rows"]) for key in keys], ignore_index=True)
    path = write_csv(table, out)
    log.remove()
    return InferResult(table, path)
