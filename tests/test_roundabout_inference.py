"""Rollouts and character inference on the roundabout: recorded trips, the observer model at the truth, the
``infer`` table (one row per vehicle id), SUMO FCD of a plain roundabout run.

The scenario is ``character-rl scenario roundabout --lanes 2 --arms 4 --demand 300``; the shipped policy drives 6
agents among its flows for 700 steps (the first trips end from about step 300 on).
"""

from __future__ import annotations

import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from character_rl.cli import main
from character_rl.inference.estimator import EstimatorConfig
from character_rl.inference.likelihood import continuous_nll, discrete_nll, proto_actions
from character_rl.inference.samples import samples_from_trajectories
from character_rl.rl.policy import Policy
from character_rl.sim.binaries import sumo_binary
from character_rl.trajectories.schema import WORLD_COLUMNS, read_trajectories
from tests.helpers import record_rollout

STEPS = 1200  # the shipped roundabout policy ends its agents' first trips after ~900 steps
FAST = ["--iterations", "40", "--restarts", "1", "--start-grid", "0"]


@pytest.fixture(scope="module")
def rb(roundabout: Path) -> Path:
    return roundabout


@pytest.fixture(scope="module")
def recorded(roundabout: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_rollout(roundabout, tmp_path_factory.mktemp("traj") / "rb.parquet", 6, STEPS, 2)


def test_a_roundabout_rollout_records_trips_lanes_and_the_worlds_rules(recorded: Path) -> None:
    df, meta = read_trajectories(recorded)
    assert meta.schema_version == 2 and meta.n_lanes == 2 and set(WORLD_COLUMNS) <= set(df.columns)
    agents, flows = df[df["is_agent"]], df[~df["is_agent"]]
    assert agents["vehicle_id"].nunique() == 6 and flows["vehicle_id"].nunique() > 10
    assert (agents["trip"] >= 1).all() and (flows["trip"] == 0).all()
    assert agents.groupby("vehicle_id")["trip"].nunique().max() >= 2  # some agent started a second trip
    for _, rows in agents.groupby("vehicle_id"):  # no row joins one trip's end to the next trip's start
        new_trip = np.diff(rows["trip"].to_numpy()) != 0
        assert (np.diff(rows["step"].to_numpy())[new_trip] >= 2).all()
    edges = df["lane_id"].str.replace(r"_[^_]*$", "", regex=True)
    assert edges.str.startswith("in").any() and edges.str.startswith("out").any() and edges.str.startswith(":").any()
    one_lane = edges.str.startswith(("in", "out", ":"))  # one-lane arms and junction lanes: walls on both sides
    assert df.loc[edges.str.startswith(("in", "out")), ["wall_right", "wall_left"]].all().all()
    assert not df.loc[~one_lane, ["wall_right", "wall_left"]].all(axis=1).any()  # the ring's lanes have a side
    assert agents["accel_held"].any() and not flows["accel_held"].any()  # agents yield at the entries


def test_the_observer_model_explains_every_agent_step_at_the_true_character(recorded: Path) -> None:
    """What the recorder wrote and what the estimator models mean the same: with exact states, at the true
    characters, no agent sample is missed by more than 2.5 sigma and every lane change is consistent (a step held
    by SUMO's right of way is censored, a change closed by a lane rule counts as refused)."""
    df, meta = read_trajectories(recorded)
    policy = Policy.default("roundabout")  # the policy the rollout drove with, its world's
    agents = sorted(df.loc[df["is_agent"], "vehicle_id"].unique())
    target = samples_from_trajectories(df, meta, EstimatorConfig(), vehicle_ids=agents)
    s = target.samples
    with torch.no_grad():
        mu, lane = proto_actions(policy.actor, torch.tensor(target.truth, dtype=torch.float32), s,
                                 policy.character_space)
        nll, lane_nll = continuous_nll(mu, s, 0.3), discrete_nll(lane, s)
    worst = 0.5 * np.log(2 * np.pi * 0.3**2) + 0.5 * 2.5**2
    assert s.mask.sum() > 6 * (STEPS - 300)
    assert float(nll[s.mask].max()) < worst
    assert float(lane_nll[s.mask].max()) == 0.0


def test_infer_on_a_roundabout_table_gives_one_row_per_vehicle_with_its_trips(recorded: Path, tmp_path: Path) -> None:
    out = tmp_path / "characters.csv"
    assert main(["infer", "--trajectories", str(recorded), *FAST, "--out", str(out)]) == 0
    table = pd.read_csv(out, dtype={"vehicle_id": str})
    df, _ = read_trajectories(recorded)
    assert sorted(table["vehicle_id"]) == sorted(df["vehicle_id"].unique())
    agents = table[table["vehicle_id"].str.startswith("agent_")]
    trips = df[df["is_agent"]].groupby("vehicle_id")["trip"].nunique()
    assert (agents.set_index("vehicle_id")["trips"] == trips).all()
    short = table[table["n_samples"] < EstimatorConfig().min_samples]
    assert short[["c1", "c2", "c3"]].isna().all().all()  # a flow seen for a few steps: a row, no estimate
    assert table.loc[table["n_samples"] >= EstimatorConfig().min_samples, ["c1", "c2", "c3"]].notna().all().all()


def _fcd(rb: Path, out: Path, seconds: int) -> Path:
    subprocess.run([sumo_binary("sumo"), "-c", str(rb / "roundabout.sumocfg"), "--end", str(seconds),
                    "--fcd-output", str(out), "--no-step-log"], check=True, capture_output=True, timeout=120)
    return out


def test_fcd_of_a_plain_sumo_roundabout_run_gives_one_row_per_vehicle(rb: Path, tmp_path: Path) -> None:
    fcd = _fcd(rb, tmp_path / "fcd.xml", 120)
    out = tmp_path / "characters.csv"
    assert main(["infer", "--trajectories", str(fcd), "--net", str(rb / "roundabout.net.xml"), *FAST,
                 "--out", str(out)]) == 0
    seen = {v.get("id") for v in ET.parse(fcd).iter("vehicle")}
    table = pd.read_csv(out, dtype={"vehicle_id": str})
    assert len(table) == len(seen) and set(table["vehicle_id"]) == seen


def test_an_fcd_of_another_net_is_one_error_and_no_file(rb: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    fcd = _fcd(rb, tmp_path / "fcd.xml", 30)
    fcd.write_text(fcd.read_text().replace('lane="in0_0"', 'lane="elsewhere_0"'))
    out = tmp_path / "characters.csv"
    assert main(["infer", "--trajectories", str(fcd), "--net", str(rb / "roundabout.net.xml"), "--out",
                 str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'elsewhere_0'" in err[0] and "another net" in err[0]
    assert not out.exists()
