"""Shared fixtures: the shipped default scenario and small scenarios built in temporary folders."""

from __future__ import annotations

from pathlib import Path

import pytest

from character_rl.paths import DEFAULT_SCENARIO


@pytest.fixture(scope="session")
def default_scenario() -> Path:
    assert (DEFAULT_SCENARIO / "scenario.json").exists(), "the shipped default scenario is missing"
    return DEFAULT_SCENARIO
