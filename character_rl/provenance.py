"""Which code produced a result: the git commit of this checkout and whether it has changes, or the installed
package's version when the package is not a git checkout of its own."""

from __future__ import annotations

import hashlib
import os
import subprocess
from importlib import metadata
from pathlib import Path

from character_rl.paths import REPO_DIR

NO_GIT = "unknown"  # the commit of code that is in no git repository
_CODE_PATHS = ("character_rl", "runners", "pyproject.toml")  # what a result's code is: the package, configs, deps


def _git(*args: str) -> str | None:
    """Standard output of ``git args`` in this repository (read-only: no optional locks), or None on failure."""
    try:
        out = subprocess.run(["git", "--no-optional-locks", "-C", str(REPO_DIR), *args], capture_output=True,
                             text=True)
    except OSError:
        return None
    return out.stdout if out.returncode == 0 else None


def _own_repository() -> bool:
    """Whether the package's folder is the top of a git repository (not an install inside someone else's)."""
    top = (_git("rev-parse", "--show-toplevel") or "").strip()
    return bool(top) and Path(top).resolve() == Path(REPO_DIR).resolve()


def git_commit() -> str:
    """The repository's current commit, or ``NO_GIT``."""
    return ((_git("rev-parse", "HEAD") or "").strip() or NO_GIT) if _own_repository() else NO_GIT


def git_tree_clean() -> bool:
    """Whether the package, the configs and pyproject.toml are as committed, with no untracked file among them
    (False too when git cannot tell)."""
    status = _git("status", "--porcelain", "--", *_CODE_PATHS)
    return _own_repository() and status == ""


def committed_file(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` names the same file from the repository's top as from here, and that file is committed
    and unchanged (so that a command naming it runs the same after ``git checkout`` of this commit)."""
    given, top = Path(path), Path(REPO_DIR).resolve()
    resolved = given.resolve()
    if not (_own_repository() and resolved.is_relative_to(top) and (top / given).resolve() == resolved
            and given.is_file()):
        return False
    relative = str(resolved.relative_to(top))
    return _git("ls-files", "--error-unmatch", "--", relative) is not None and _git(
        "status", "--porcelain", "--", relative) == ""


def _changes_digest() -> str:
    """A short SHA-256 of the uncommitted changes to the code: the diff against HEAD (binary files included) and
    every untracked file's name and bytes."""
    digest = hashlib.sha256((_git("diff", "HEAD", "--binary", "--", *_CODE_PATHS) or "").encode())
    for name in (_git("ls-files", "--others", "--exclude-standard", "--", *_CODE_PATHS) or "").splitlines():
        digest.update(name.encode() + b"\0" + (Path(REPO_DIR) / name).read_bytes())
    return digest.hexdigest()[:12]


def code_version() -> str:
    """The code as one string: ``<commit>``, or ``<commit>+changes-<digest>`` with uncommitted changes (other
    changes, another string), in this repository; else ``character-rl <version>`` (the installed package's)."""
    commit = git_commit()
    if commit != NO_GIT:
        return commit if git_tree_clean() else f"{commit}+changes-{_changes_digest()}"
    try:
        return f"character-rl {metadata.version('character-rl')}"
    except metadata.PackageNotFoundError:
        return NO_GIT
