"""Scenarios made by netconvert, their traffic, and :func:`load`: a folder as a typed scenario of its kind
(:class:`~character_rl.scenario.ring.RingScenario`, :class:`~character_rl.scenario.roundabout.RoundaboutScenario`;
another kind adds its reader to ``_KINDS``): its files, its geometry and ``check(env)``, the one test that an env
config can drive there."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from character_rl.paths import DEFAULT_SCENARIO, DEFAULT_SCENARIO_NAME, user_cache
from character_rl.scenario.files import read_scenario
from character_rl.scenario.ring import RingScenario, RingSpec, build_ring
from character_rl.scenario.roundabout import RoundaboutScenario

Scenario = RingScenario | RoundaboutScenario
_KINDS: dict[str, Callable[[Path, dict[str, str], dict[str, Any]], Scenario]] = {
    "ring": lambda root, files, params: RingScenario.read(root, files),
    "roundabout": RoundaboutScenario.read,
}


def default_scenario() -> Path:
    """The shipped default ring (``sumo_nets/`` of the repo); built once into :func:`~character_rl.paths.user_cache`
    when the package runs outside its repo (a wheel ships no scenario: netconvert makes it in a second)."""
    if (DEFAULT_SCENARIO / "scenario.json").exists():
        return DEFAULT_SCENARIO
    cache = user_cache() / DEFAULT_SCENARIO_NAME
    if not (cache / "scenario.json").exists():
        build_ring(RingSpec(), cache)
    return cache


def kind_of(path: Path | str | None = None) -> str:
    """The kind ("ring", "roundabout") of the scenario folder ``path`` (None: the shipped default ring), from its
    scenario.json alone."""
    return str(read_scenario(Path(path) if path else default_scenario())["params"].get("kind"))


def load(path: Path | str | None = None) -> Scenario:
    """The scenario of the folder ``path`` (None: the shipped default ring), read from its scenario.json; one
    ValueError when it is no scenario, or one of a kind the env cannot drive."""
    root = Path(path) if path else default_scenario()
    record = read_scenario(root)
    if (reader := _KINDS.get(kind := record["params"].get("kind"))) is None:
        raise ValueError(f"scenario: the env drives {' and '.join(_KINDS)} scenarios; {root} is a {kind}")
    return reader(root, record["files"], record["params"])
