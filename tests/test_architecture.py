"""The shape of the house (docs/architecture.md): imports follow the data flow, modules stay readable."""

from __future__ import annotations

import ast
from pathlib import Path

from tests.helpers import ROOT

PACKAGE = ROOT / "character_rl"
LAYERS = ("sim", "scenario", "env", "rl", "trajectories", "inference", "analysis", "eft")
"""The data flow, upstream first: a package imports only from itself and the packages before it."""
# every layer may use them; they use no layer
UTILITIES = {"config", "atomic", "joblog", "provenance", "paths", "cluster"}


def _imports(path: Path) -> list[str]:
    """Every ``character_rl.*`` module that ``path`` imports (also inside functions and TYPE_CHECKING blocks)."""
    names: list[str] = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.append(node.module)
        elif isinstance(node, ast.Import):
            names.extend(alias.name for alias in node.names)
    return [n for n in names if n.split(".")[0] == "character_rl"]


def _rank(module: str) -> int | None:
    """Where ``character_rl.<part>...`` sits in :data:`LAYERS` (-1: a utility, or the package itself for its
    ``__version__``; None: the commands on top)."""
    part = module.split(".")[1] if "." in module else ""
    if part in UTILITIES or module == "character_rl":
        return -1
    return LAYERS.index(part) if part in LAYERS else None


def test_no_module_imports_from_a_layer_downstream_of_its_own() -> None:
    upward = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        own = _rank("character_rl." + ".".join(parts))
        if own is None:  # cli.py, demo.py, the package's __init__: the commands may use every layer
            continue
        for module in _imports(path):
            theirs = _rank(module)
            if theirs is None or theirs > own or (own == -1 and theirs >= 0):
                upward.append(f"{path.relative_to(ROOT)} imports {module}")
    assert upward == []


def test_no_module_is_longer_than_500_lines() -> None:
    long = {str(p.relative_to(ROOT)): n for p in PACKAGE.rglob("*.py") if (n := len(p.read_text().splitlines())) > 500}
    assert long == {}
