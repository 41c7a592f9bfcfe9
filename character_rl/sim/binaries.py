"""Where SUMO's programs live: found through the installed `sumo` package, so no SUMO_HOME is needed."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path


def sumo_home() -> Path:
    """SUMO's home folder: the installed `eclipse-sumo` package (or SUMO_HOME when that package is absent)."""
    try:
        import sumo  # the eclipse-sumo wheel
    except ImportError as exc:  # pragma: no cover - eclipse-sumo is a hard dependency
        env = os.environ.get("SUMO_HOME")
        if env:
            return Path(env)
        raise RuntimeError("SUMO is not installed: pip install eclipse-sumo==1.28.0") from exc
    return Path(sumo.SUMO_HOME)


def sumo_binary(name: str) -> str:
    """Absolute path of one of SUMO's programs (`sumo`, `sumo-gui`, `netconvert`, ...)."""
    path = sumo_home() / "bin" / name
    if not path.exists():
        raise RuntimeError(f"SUMO program {name!r} not found at {path}; reinstall eclipse-sumo")
    return str(path)


def sumo_version() -> str:
    """SUMO's version string, e.g. '1.28.0'."""
    out = subprocess.run([sumo_binary("sumo"), "--version"], capture_output=True, text=True, check=True).stdout
    first = out.splitlines()[0]  # "Eclipse SUMO sumo Version 1.28.0"
    return first.rsplit(" ", 1)[-1]


def run_netconvert(args: list[str], cwd: Path) -> None:
    """Run netconvert with ``args`` in ``cwd``; raise RuntimeError with its messages when it fails."""
    proc = subprocess.run([sumo_binary("netconvert"), *args], cwd=cwd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"netconvert failed ({proc.returncode}):\n{proc.stderr.strip()}")
