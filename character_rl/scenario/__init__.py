"""Scenarios made by netconvert, their traffic, and :func:`load`: a folder as a typed scenario of its kind (today
:class:`~character_rl.scenario.ring.RingScenario`; another kind adds its reader to ``_KINDS``): its files, its
geometry and ``check(env)``, the one test that an env config can drive there."""

from __future__ import annotations

import os
from pathlib import Path

from character_rl.paths import DEFAULT_SCENARIO, DEFAULT_SCENARIO_NAME
from character_rl.scenario.files import read_scenario
from character_rl.scenario.ring import RingScenario, RingSpec, build_ring

_KINDS = {"ring": RingScenario.read}


def default_scenario() -> Path:
    """The shipped default ring; built once into the user cache when the package runs outside its repo."""
    if (DEFAULT_SCENARIO / "scenario.json").exists():
        return DEFAULT_SCENARIO
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "character-rl" / DEFAULT_SCENARIO_NAME
    if not (cache / "scenario.json").exists():
        build_ring(RingSpec(), cache)
    return cache


def load(path: Path | str | None = None) -> RingScenario:
    """The scenario of the folder ``path`` (None: the shipped default ring), read from its scenario.json; one
    ValueError when it is no scenario, or one of a kind the env cannot drive."""
    root = Path(path) if path else default_scenario()
    record = read_scenario(root)
    if (reader := _KINDS.get(kind := record["params"].get("kind"))) is None:
        raise ValueError(f"scenario: the env drives ring scenarios; {root} is a {kind} (generated to run in SUMO "
                         "with its own traffic, not driven by learning agents)")
    return reader(root, record["files"])
