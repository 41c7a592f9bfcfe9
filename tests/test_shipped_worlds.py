"""The shipped worlds: the scenario names "ring" and "roundabout" in place of folders, each world's shipped policy
as the default of the commands that drive it, and the shipped roundabout as its spec builds it."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pandas as pd
import pytest

from character_rl import paths
from character_rl import scenario as scenarios
from character_rl.demo import run_demo
from character_rl.env.layout import CharacterSpace
from character_rl.inference.export import accuracy_percent
from character_rl.rl.policy import Policy
from character_rl.rl.policy_env import load_policy
from character_rl.scenario import SHIPPED, default_scenario, kind_of, resolve
from character_rl.scenario.roundabout import DEFAULT_ROUNDABOUT_SPEC, build_roundabout
from character_rl.trajectories.read import world_of


def test_the_shipped_names_stand_for_the_shipped_folders(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert SHIPPED == ("ring", "roundabout")
    assert resolve(None) == resolve("ring") == paths.DEFAULT_SCENARIO
    assert resolve("roundabout") == paths.DEFAULT_ROUNDABOUT
    assert kind_of("roundabout") == "roundabout" and kind_of(None) == kind_of("ring") == "ring"
    assert resolve(tmp_path / "elsewhere") == tmp_path / "elsewhere"  # a folder is itself (load names what is wrong)
    monkeypatch.chdir(tmp_path)
    build_roundabout(DEFAULT_ROUNDABOUT_SPEC.__class__(arms=3), tmp_path / "ring")  # a user's folder named "ring"
    assert resolve("ring") == Path("ring") and kind_of("ring") == "roundabout"
    with pytest.raises(ValueError, match="scenario: the shipped scenarios are ring, roundabout; got 'highway'"):
        default_scenario("highway")


def test_the_shipped_roundabout_is_what_its_spec_builds(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Outside the checkout the default roundabout is built into the user's cache from DEFAULT_ROUNDABOUT_SPEC: the
    same files as the shipped folder, so the shipped policy meets the roads it trained on."""
    monkeypatch.setattr(scenarios, "DEFAULT_ROUNDABOUT", tmp_path / "no_checkout")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    built = default_scenario("roundabout")
    assert built.is_relative_to(tmp_path / "cache")
    for name in ("roundabout.net.xml", "roundabout.rou.xml", "roundabout.sumocfg", "roundabout.nod.xml",
                 "roundabout.edg.xml"):
        assert _content(built / name) == _content(paths.DEFAULT_ROUNDABOUT / name), name


def _content(path: Path) -> list[str]:
    """A file's lines but netconvert's "generated on <time>" stamp."""
    return [line for line in path.read_text().splitlines() if not line.startswith("<!-- generated on")]


def test_trajectories_name_their_world_without_being_read(roundabout: Path, tmp_path: Path) -> None:
    (tmp_path / "ring.csv").write_text("episode,step,vehicle_id\n")
    (tmp_path / "rb.csv").write_text("episode,step,vehicle_id,trip\n")
    assert world_of(tmp_path / "ring.csv") == "ring" and world_of(tmp_path / "rb.csv") == "roundabout"
    assert world_of(tmp_path / "fcd.xml", roundabout / "roundabout.net.xml") == "roundabout"
    assert world_of(tmp_path / "fcd.xml", paths.DEFAULT_SCENARIO / "ring.net.xml") == "ring"
    assert world_of(tmp_path / "fcd.xml", tmp_path / "alone.net.xml") == "ring"  # a ring's net may stand alone


def test_the_roundabout_demo_runs_the_pipeline_with_its_own_policy_and_draws_it(tmp_path: Path) -> None:
    """`character-rl demo --scenario roundabout`: the shipped roundabout, its shipped policy (12 agents), every agent's
    estimate beside its truth, and a GIF."""
    out = tmp_path / "demo"
    table = pd.read_csv(run_demo(out, scenario="roundabout", steps=400))
    assert set(table["vehicle_id"]) == {f"agent_{i}" for i in range(12)}
    assert sorted(p.name for p in out.iterdir()) == ["characters.csv", "roundabout.gif", "trajectories.parquet"]
    estimated = table.dropna(subset=["c1"])
    assert len(estimated) >= 10  # an agent seen for fewer than 50 samples gets no estimate
    accuracy = accuracy_percent(estimated[["c1", "c2", "c3"]].to_numpy(),
                                estimated[["true_c1", "true_c2", "true_c3"]].to_numpy(), CharacterSpace())
    assert accuracy > 85.0


def test_the_shipped_roundabout_policy_is_small_recorded_and_names_its_roads() -> None:
    path = paths.DEFAULT_POLICIES["roundabout"]
    record = json.loads((path.parent / "provenance.json").read_text())
    data = path.read_bytes()
    assert len(data) < 5 * 2**20 and record["policy_file"] == {"bytes": len(data),
                                                               "sha256": hashlib.sha256(data).hexdigest()}
    policy = Policy.default("roundabout")
    env = policy.metadata["config"]["env"]
    assert env["scenario"] == "roundabout" and env["background"] == []  # the shipped roundabout by name, its flows
    assert record["command"].startswith("character-rl train --preset quick --config runners/configs/roundabout.toml")
    assert record["config"]["env"] == env
    assert load_policy(None, "roundabout").metadata == policy.metadata  # the default of a roundabout's commands
    assert load_policy(None, None).metadata == Policy.default().metadata  # the ring's stays the default
