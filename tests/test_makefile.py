"""``make test``: mypy first, then pytest, whose exit status is the rule's (no test collected is a failure)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.helpers import ROOT

STUB = """#!/bin/sh
echo "$@" >> "{log}"
case "$2" in
  pytest) exit "$PYTEST_EXIT" ;;
esac
exit 0
"""


@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
@pytest.mark.parametrize(("pytest_exit", "make_fails"), [(0, False), (1, True), (5, True)],
                         ids=["passed", "failed", "no-test-collected"])
def test_make_test_runs_mypy_then_pytest_and_fails_when_pytest_does(tmp_path: Path, pytest_exit: int,
                                                                    make_fails: bool) -> None:
    """A stand-in venv whose python records its arguments and exits as pytest would (5: no test collected)."""
    venv, log = tmp_path / "venv", tmp_path / "calls.log"
    (venv / "bin").mkdir(parents=True)
    python = venv / "bin" / "python"
    python.write_text(STUB.format(log=log))
    python.chmod(0o755)
    (venv / ".installed-dev").touch()  # newer than pyproject.toml: nothing to install
    os.utime(venv / ".installed-dev", (ROOT.joinpath("pyproject.toml").stat().st_mtime + 10,) * 2)
    done = subprocess.run(["make", "-s", "-C", str(ROOT), "test", f"VENV={venv}"], capture_output=True, text=True,
                          env={**os.environ, "PYTEST_EXIT": str(pytest_exit)}, timeout=60)
    assert (done.returncode != 0) == make_fails, done
    assert log.read_text().splitlines() == ["-m mypy", "-m pytest -q"]
