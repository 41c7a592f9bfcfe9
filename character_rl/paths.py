"""Where the shipped things live (the default scenario, the pretrained policy), and output folders."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
REPO_DIR = PACKAGE_DIR.parent
DEFAULT_SCENARIO_NAME = "ring_3lane_300m"
DEFAULT_SCENARIO = REPO_DIR / "sumo_nets" / DEFAULT_SCENARIO_NAME
DEFAULT_ROUNDABOUT_NAME = "roundabout_2lane_4arm"
DEFAULT_ROUNDABOUT = REPO_DIR / "sumo_nets" / DEFAULT_ROUNDABOUT_NAME
DEFAULT_POLICY = PACKAGE_DIR / "assets" / "policy.pt"
DEFAULT_POLICIES = {"ring": DEFAULT_POLICY, "roundabout": PACKAGE_DIR / "assets" / "roundabout" / "policy.pt"}
"""The shipped policy of each world: the ring's (``Policy.default()``) and the roundabout's."""


def user_cache() -> Path:
    """This version's folder in the user's cache, ``$XDG_CACHE_HOME/character-rl/<version>`` (without
    XDG_CACHE_HOME: ``~/.cache/character-rl/<version>``), where an install outside its repo builds what it needs
    on first use; safe to delete, since whatever is missing is built again."""
    from character_rl import __version__

    root = os.environ.get("XDG_CACHE_HOME") or ""
    return (Path(root) if os.path.isabs(root) else Path.home() / ".cache") / "character-rl" / __version__


def output_folder(path: str | os.PathLike[str], field: str = "out") -> Path:
    """``path`` as a folder to write into, created if missing; a file in its place (or in place of one of its
    parents) is a ``ValueError`` naming ``field``, raised before any long work."""
    folder = Path(path)
    if blocking := next((p for p in (folder, *folder.parents) if p.exists() and not p.is_dir()), None):
        where = "" if blocking == folder else f", so the folder {folder} cannot be made"
        raise ValueError(f"{field}: {blocking} is a file{where}; give a folder")
    check_writable_folder(folder, field)
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def check_writable_folder(folder: str | os.PathLike[str], field: str = "out") -> None:
    """Files can be made in ``folder`` (or, where it is still missing, in its nearest existing parent, where it
    will be made): tried by creating and deleting an empty temporary file there, so that a read-only or virtual
    folder is a ValueError naming ``field`` before a long job, not after it. A file in the folder's place is left
    to the caller's own message."""
    existing = next(p for p in (Path(folder), *Path(folder).parents) if p.exists())  # the root always exists
    if not existing.is_dir():
        return
    try:
        fd, probe = tempfile.mkstemp(prefix=".write-check.", dir=existing)
    except OSError as exc:
        raise ValueError(f"{field}: cannot write into the folder {existing} ({exc.strerror or exc}); give a path "
                         "in a folder you can write to") from None
    os.close(fd)
    os.unlink(probe)
