"""A training run's folder: its config, its provenance, its checkpoint and the checks that a resume must pass.

The folder holds ``config.json`` (the resolved config), ``metrics.csv`` (one row per episode; the same scalars in
``tensorboard/`` when TensorBoard is installed), ``checkpoint.pt`` (learner, buffer, counters, the collectors'
positions; written atomically) and, once the run is done, ``policy.pt`` and ``provenance.json``. The provenance
records the code and config of every process that ran a part of the run (its *segments*), so that the policy's
``reproduce`` line can say how to rerun it bit for bit, or why that cannot give it back.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from character_rl.atomic import atomic_output
from character_rl.config import load_config, read_json, to_dict
from character_rl.paths import output_folder
from character_rl.provenance import NO_GIT, committed_file, git_commit, git_tree_clean
from character_rl.rl.policy import RUN_CHECKPOINT, RUN_POLICY, Policy, save_atomic

CONFIG = "config.json"
METRICS = "metrics.csv"
PROVENANCE = "provenance.json"
TENSORBOARD = "tensorboard"  # the run's TensorBoard event folder
EARLIER_LAYOUT = "tag experiments-2026-12, commit dc1f3c9"  # the last code whose checkpoints have the earlier layout
CHECKPOINT_KEYS = ("td3", "buffer", "env_step", "episodes_done", "wall_s", "next_checkpoint", "updates_owed",
                   "workers", "worker_states", "at_episode_boundary", "command", "segments")


def atomic_write_text(path: Path, text: str) -> None:
    with atomic_output(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def _flat(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        out.update(_flat(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
    return out


def run_config(cls: type[Any], out: str | os.PathLike[str], file: str | os.PathLike[str] | None = None) -> Any:
    """The config (a ``cls``) the run in ``out`` last ran with (its ``config.json``), overridden key by key by the
    TOML ``file`` when given."""
    path = Path(out) / CONFIG
    if not path.exists():
        raise ValueError(f"--resume: no {CONFIG} in {out}")
    return load_config(cls, file=file, base=read_json(path, "--resume"))


def config_changes(out: str | os.PathLike[str], config: Any) -> dict[str, tuple[Any, Any]]:
    """What ``config`` changes against the run in ``out`` (dotted key -> (was, now)); empty without a
    ``config.json``. A resumed run may change what its checkpoint allows (a longer run, say; not the learner's
    ``td3`` options, the buffer's capacity or the number of workers); this says what, so that nothing changes
    silently."""
    if not (Path(out) / CONFIG).exists():
        return {}
    was, now = _flat(to_dict(run_config(type(config), out))), _flat(to_dict(config))
    return {k: (was.get(k), now.get(k)) for k in sorted(set(was) | set(now)) if was.get(k) != now.get(k)}


def reproduce_recipe(segments: list[dict[str, Any]], command: str | None) -> str:
    """How to rerun a training run bit for bit: its commit, installed, and its command (with the torch version
    and on a CPU of the capability its provenance records); or why that cannot give it back. ``segments``: one
    ``{"commit", "clean", "config", "config_file_committed", "resumed_mid_episode"}`` per process that ran a part
    of it (the first run, then each resume)."""
    first = segments[0]
    commit = first["commit"]
    if commit == NO_GIT:
        return "not from a commit alone: the code the run started from was in no git repository"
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
    if not first["config_file_committed"]:
        return (f"not from the commit alone: the command's --config file is not a committed file of {commit} "
                "(the run's config.json holds every setting)")
    if any(seg["resumed_mid_episode"] for seg in segments):
        return (f"not bit for bit: the run was resumed from a checkpoint written in the middle of an episode (a "
                f"second Ctrl-C, a failed simulation, or a periodic one with workers), whose episode was dropped; "
                f"the nearest rerun: git checkout {commit} && make install && .venv/bin/{command}")
    return f"git checkout {commit} && make install && .venv/bin/{command}"


def read_checkpoint(path: Path) -> dict[str, Any]:
    """A training checkpoint written by :meth:`RunFolder.save_checkpoint`; anything else is one clear ValueError
    (a checkpoint of an earlier layout names the version that resumes it)."""
    try:
        ckpt = torch.load(path, weights_only=False)
    except Exception as err:  # torch raises pickle, zip and runtime errors alike for a file that is not one
        raise ValueError(f"--resume: {path} is not a training checkpoint ({str(err).splitlines()[0][:80]})") from None
    if isinstance(ckpt, dict) and "td3" in ckpt and any(k not in ckpt for k in CHECKPOINT_KEYS):
        raise ValueError(f"--resume: {path} was written by a character-rl up to {EARLIER_LAYOUT}; resume it "
                         "with that version (git checkout dc1f3c9)")
    if not isinstance(ckpt, dict) or (missing := [k for k in CHECKPOINT_KEYS if k not in ckpt]):
        raise ValueError(f"--resume: {path} is not a training checkpoint (a policy file? it lacks "
                         f"{missing if isinstance(ckpt, dict) else 'everything'})")
    return ckpt


class RunFolder:
    """The folder ``out`` of one run, and the provenance of the process working in it: a new run refuses a folder
    that already holds one, a resumed run needs its checkpoint. ``command`` is the command line that started the
    run (on resume: the first one's, from the checkpoint), ``config_file`` the ``--config`` file it names."""

    def __init__(self, out: Path | str, config: Any, resume: bool, command: str | None,
                 config_file: str | os.PathLike[str] | None) -> None:
        self.made = not Path(out).exists()
        checkpoint = Path(out) / RUN_CHECKPOINT
        if resume and not checkpoint.exists():
            raise ValueError(f"--resume: no checkpoint in {out}")
        self.path = output_folder(out)
        if not resume and checkpoint.exists():
            raise ValueError(f"out: {self.path} already holds a run; pass --resume to continue it, or another --out")
        for stale in self.path.glob(f".{RUN_CHECKPOINT}.*.tmp"):  # a checkpoint write cut short by a hard kill
            stale.unlink()
        self.command = command
        # the code (as this process starts, whatever is committed meanwhile) and config of each process that runs
        # a part of this run: the first, then each resume
        self.segments: list[dict[str, Any]] = [{
            "commit": git_commit(), "clean": git_tree_clean(), "config": to_dict(config),
            "config_file_committed": config_file is None or committed_file(config_file), "resumed_mid_episode": False}]

    def read_checkpoint(self) -> dict[str, Any]:
        """The run's checkpoint; the provenance of the processes that wrote it is taken over from it."""
        ckpt = read_checkpoint(self.path / RUN_CHECKPOINT)
        self.command = ckpt["command"] or self.command
        # a checkpoint written with an episode running (a second signal, a failed simulation, workers' periodic
        # ones) resumes at the next episode: the run then departs from an uninterrupted one
        self.segments[0]["resumed_mid_episode"] = not ckpt["at_episode_boundary"]
        self.segments = ckpt["segments"] + self.segments
        return ckpt

    def save_checkpoint(self, state: dict[str, Any]) -> None:
        """Write checkpoint.pt atomically: ``state`` (:data:`CHECKPOINT_KEYS` and ``at_episode_boundary``) and the
        run's provenance."""
        save_atomic({**state, "command": self.command, "segments": self.segments}, self.path / RUN_CHECKPOINT)

    def write_config(self, config: Any) -> None:
        atomic_write_text(self.path / CONFIG, json.dumps(to_dict(config), indent=2) + "\n")

    def provenance(self) -> dict[str, Any]:
        """The code the run started from, its command and how to rerun it."""
        return {"git_commit": self.segments[0]["commit"], "command": self.command,
                "reproduce": reproduce_recipe(self.segments, self.command)}

    def save_policy(self, policy: Policy) -> Path:
        """``policy.pt`` and ``provenance.json`` (its metadata), atomically."""
        policy.save(self.path / RUN_POLICY)
        atomic_write_text(self.path / PROVENANCE, json.dumps(policy.metadata, indent=2) + "\n")
        return self.path / RUN_POLICY

    def final_metrics(self, last: int = 10) -> dict[str, float]:
        """The means over the ``last`` episodes of metrics.csv's return, reward terms and lane-change rates."""
        path = self.path / METRICS
        if not path.exists():
            return {}
        with path.open(newline="") as f:
            tail = list(csv.DictReader(f))[-last:]
        keys = ("return_per_agent", "R1_mean", "R2_mean", "R3_mean", "lane_request_rate", "lane_refused_rate")
        return {k: float(np.mean([float(r[k]) for r in tail])) for k in keys if tail and k in tail[0]}

    def remove_if_unused(self) -> None:
        """A run that never started leaves no folder behind."""
        if self.made and not any(self.path.iterdir()):
            self.path.rmdir()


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
        fields = self.fields
        new = fields is None
        if fields is None:
            fields = self.fields = list(row)
        with self.path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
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
