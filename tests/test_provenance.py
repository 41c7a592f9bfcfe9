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


def _repository(root: Path) -> None:
    """A git repository at ``root`` with one committed package file and one committed config."""
    (root / "character_rl").mkdir()
    (root / "character_rl" / "a.py").write_text("x = 1\n")
    (root / "cfg.toml").write_text("seed = 0\n")
    for cmd in (["init", "-q"], ["add", "."], ["-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c"]):
        subprocess.run(["git", "-C", str(root), *cmd], check=True)


def test_each_set_of_uncommitted_changes_is_its_own_code_version(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """Two different edits of one commit are two versions (a job log of one is not resumed by the other)."""
    _repository(tmp_path)
    monkeypatch.setattr(provenance, "REPO_DIR", tmp_path)
    commit = provenance.git_commit()
    assert provenance.code_version() == commit
    source = tmp_path / "character_rl" / "a.py"
    source.write_text("x = 2\n")
    edit_a = provenance.code_version()
    source.write_text("x = 3\n")
    edit_b = provenance.code_version()
    assert edit_a.startswith(f"{commit}+changes-") and edit_b.startswith(f"{commit}+changes-") and edit_a != edit_b
    assert provenance.code_version() == edit_b  # the same changes, the same version
    source.write_text("x = 1\n")
    (tmp_path / "character_rl" / "new.py").write_text("y = 1\n")  # an untracked file counts, by its content
    untracked = provenance.code_version()
    assert untracked not in (commit, edit_a, edit_b)
    (tmp_path / "character_rl" / "new.py").write_text("y = 2\n")
    assert provenance.code_version() not in (untracked, commit)


def test_a_committed_file_is_one_committed_unchanged_and_named_alike_from_the_top(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    repo = tmp_path / "repo"
    repo.mkdir()
    _repository(repo)
    monkeypatch.setattr(provenance, "REPO_DIR", repo)
    monkeypatch.chdir(repo)
    assert provenance.committed_file("cfg.toml")
    assert provenance.committed_file(repo / "cfg.toml")
    (repo / "other.toml").write_text("seed = 1\n")
    assert not provenance.committed_file("other.toml")  # untracked
    assert not provenance.committed_file("missing.toml")
    (repo / "cfg.toml").write_text("seed = 2\n")
    assert not provenance.committed_file("cfg.toml")  # changed since the commit
    (repo / "cfg.toml").write_text("seed = 0\n")
    monkeypatch.chdir(repo / "character_rl")
    assert not provenance.committed_file("../cfg.toml")  # from the top, ../cfg.toml is another path
    (tmp_path / "outside.toml").write_text("seed = 0\n")
    assert not provenance.committed_file(tmp_path / "outside.toml")  # a file, but not of the repository
