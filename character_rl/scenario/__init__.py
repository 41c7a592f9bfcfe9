"""Scenarios made by netconvert, their traffic, and :func:`load`: a folder as a typed scenario of its kind
(:class:`~character_rl.scenario.ring.RingScenario`, :class:`~character_rl.scenario.roundabout.RoundaboutScenario`;
another kind adds its reader to ``_KINDS``): its files, its geometry and ``check(env)``, the one test that an env
config can drive there."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from character_rl.paths import (
    DEFAULT_ROUNDABOUT,
    DEFAULT_ROUNDABOUT_NAME,
    DEFAULT_SCENARIO,
    DEFAULT_SCENARIO_NAME,
    user_cache,
)
from character_rl.scenario.files import read_scenario
from character_rl.scenario.ring import RingScenario, RingSpec, build_ring
from character_rl.scenario.roundabout import DEFAULT_ROUNDABOUT_SPEC, RoundaboutScenario, build_roundabout

Scenario = RingScenario | RoundaboutScenario
_KINDS: dict[str, Callable[[Path, dict[str, str], dict[str, Any]], Scenario]] = {
    "ring": lambda root, files, params: RingScenario.read(root, files),
    "roundabout": RoundaboutScenario.read,
}
SHIPPED = ("ring", "roundabout")
"""Names of the shipped default scenarios, which every ``scenario`` field and ``--scenario`` option accepts in place
of a folder: the paper's ring (also the default when none is given) and a 2-lane, 4-arm roundabout."""


def default_scenario(name: str = "ring") -> Path:
    """The shipped default scenario ``name`` (``sumo_nets/`` of the repo); built once into
    :func:`~character_rl.paths.user_cache` when the package runs outside its repo (a wheel ships no scenario:
    netconvert makes it in a second)."""
    shipped: dict[str, tuple[Path, str, Callable[[Path], Path]]] = {  # folder, cache name, how to build it
        "ring": (DEFAULT_SCENARIO, DEFAULT_SCENARIO_NAME, lambda out: build_ring(RingSpec(), out)),
        "roundabout": (DEFAULT_ROUNDABOUT, DEFAULT_ROUNDABOUT_NAME,
                       lambda out: build_roundabout(DEFAULT_ROUNDABOUT_SPEC, out)),
    }
    if (entry := shipped.get(name)) is None:
        raise ValueError(f"scenario: the shipped scenarios are {', '.join(SHIPPED)}; got {name!r}")
    folder, cached, build = entry
    if (folder / "scenario.json").exists():
        return folder
    cache = user_cache() / cached
    if not (cache / "scenario.json").exists():
        build(cache)
    return cache


def resolve(path: Path | str | None = None) -> Path:
    """The folder of a ``scenario`` field or option: None is the shipped ring, a shipped name (:data:`SHIPPED`)
    that is not a scenario folder here is that shipped scenario, anything else the folder itself."""
    if not path:  # None or ""
        return default_scenario()
    if str(path) in SHIPPED and not (Path(path) / "scenario.json").exists():
        return default_scenario(str(path))
    return Path(path)


def kind_of(path: Path | str | None = None) -> str:
    """The kind ("ring", "roundabout") of the scenario folder ``path`` (None: the shipped default ring; a shipped
    name: that scenario), from its scenario.json alone."""
    return str(read_scenario(resolve(path))["params"].get("kind"))


def load(path: Path | str | None = None) -> Scenario:
    """The scenario of the folder ``path`` (None: the shipped default ring; a shipped name: that scenario), read
    from its scenario.json; one ValueError when it is no scenario, or one of a kind the env cannot drive."""
    root = resolve(path)
    record = read_scenario(root)
    if (reader := _KINDS.get(kind := record["params"].get("kind"))) is None:
        raise ValueError(f"scenario: the env drives {' and '.join(_KINDS)} scenarios; {root} is a {kind}")
    return reader(root, record["files"], record["params"])
