"""Durable progress of a long command: finished jobs survive an interrupt, and the command resumes after them.

A job log is a text file of JSON lines: the first is the run's *fingerprint* (everything its results depend on:
settings, env, policy weights, the code's version), each further line one finished job ``{"key": ..., "row":
{...}}``, appended and flushed to disk as soon as the job ends. A log whose fingerprint differs from the run's is
started over (its jobs belong to other settings); a last line cut short by the interrupt is dropped.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import torch

from character_rl.atomic import atomic_output
from character_rl.config import to_dict
from character_rl.provenance import code_version


def fingerprint(weights: torch.Tensor, **settings: Any) -> dict[str, Any]:
    """A run's fingerprint: a short SHA-256 of the policy's ``weights`` (``policy``), the code
    (:func:`~character_rl.provenance.code_version`: another commit, or changes to it, start the log over) and
    every setting as plain data (dataclasses as nested dicts)."""
    digest = hashlib.sha256(weights.detach().numpy().tobytes()).hexdigest()[:16]
    return {"policy": digest, "code": code_version(), **{name: to_dict(value) for name, value in settings.items()}}


class JobLog:
    """Finished jobs of one run, by key, kept in ``path`` (see the module docstring)."""

    def __init__(self, path: str | os.PathLike[str], fingerprint: dict[str, Any]) -> None:
        self.path = Path(path)
        self._fingerprint = json.dumps(fingerprint, sort_keys=True)
        self.done: dict[str, dict[str, Any]] = {}
        if self.path.exists():
            lines = self.path.read_text(encoding="utf-8").splitlines()
            if lines and lines[0] == self._fingerprint:
                for line in lines[1:]:
                    try:
                        record = json.loads(line)
                    except json.JSONDecodeError:  # cut short by the interrupt: that job runs again
                        break
                    self.done[record["key"]] = record["row"]
        with atomic_output(self.path) as tmp:  # the fingerprint and the jobs kept, nothing else
            tmp.write_text("".join(f"{line}\n" for line in (self._fingerprint, *self._records())), encoding="utf-8")

    @staticmethod
    def key(*parts: Any) -> str:
        """The key of a job from its defining values."""
        return json.dumps(parts, sort_keys=True)

    def _records(self) -> list[str]:
        return [json.dumps({"key": k, "row": row}) for k, row in self.done.items()]

    def add(self, key: str, row: dict[str, Any]) -> None:
        """Record a finished job, on disk before returning."""
        self.done[key] = row
        with self.path.open("a", encoding="utf-8") as f:
            f.write(json.dumps({"key": key, "row": row}) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def remove(self) -> None:
        """Delete the log once the command's own outputs are written."""
        self.path.unlink(missing_ok=True)
