"""Which code produced a result: the commit of this checkout, or the package's version elsewhere."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

import character_rl.provenance as provenance
from character_rl.joblog import JobLog, fingerprint
from character_rl.paths import REPO_DIR


def test_an_install_inside_another_git_repository_records_no_commit(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    (tmp_path / "site-packages").mkdir()
    monkeypatch.setattr(provenance, "REPO_DIR", tmp_path / "site-packages")
    assert provenance.git_commit() == provenance.NO_GIT and not provenance.git_tree_clean()
    assert provenance.code_version().startswith("character-rl ")  # the installed package's version instead
    if (REPO_DIR / ".git").exists():  # a checkout is its own repository
        monkeypatch.setattr(provenance, "REPO_DIR", REPO_DIR)
        assert len(provenance.git_commit()) == 40
        assert provenance.code_version().split("+")[0] == provenance.git_commit()


def test_a_job_log_of_other_code_is_started_over(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Rows of an interrupted run are not mixed with rows of another code version, even with the same settings."""
    import torch

    weights, path = torch.zeros(3), tmp_path / "log.jsonl"
    monkeypatch.setattr("character_rl.joblog.code_version", lambda: "aaa")
    JobLog(path, fingerprint(weights, steps=10)).add(JobLog.key(1), {"x": 1.0})
    assert len(JobLog(path, fingerprint(weights, steps=10)).done) == 1
    monkeypatch.setattr("character_rl.joblog.code_version", lambda: "aaa+changes")
    assert fingerprint(weights, steps=10)["code"] == "aaa+changes"
    assert JobLog(path, fingerprint(weights, steps=10)).done == {}
