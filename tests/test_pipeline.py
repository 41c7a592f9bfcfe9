"""The rollout -> infer pipeline through the CLI, SUMO FCD input, and every bad input's clear error."""

from __future__ import annotations

import gzip
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from character_rl.cli import _estimator_config, build_parser, main
from character_rl.demo import run_demo
from character_rl.env.core import EnvConfig
from character_rl.env.layout import CharacterSpace
from character_rl.inference.estimator import PER_VEHICLE_CAP_MARGIN_STD
from character_rl.inference.fcd import read_fcd
from character_rl.inference.schema import NEIGHBOUR_COLUMNS, read_trajectories, write_trajectories
from character_rl.pipeline import policy_env_config, read_characters_file
from character_rl.rl.networks import Actor
from character_rl.rl.policy import Policy
from character_rl.scenario.files import read_scenario
from character_rl.scenario.roundabout import RoundaboutSpec, build_roundabout
from character_rl.sim.session import SumoSession

ESTIMATE_COLUMNS = ["vehicle_id", "c1", "c2", "c3", "c1_se", "c2_se", "c3_se", "nll_per_sample", "n_samples",
                    "iterations", "converged", "restarts"]
FAST = ["--iterations", "60", "--restarts", "1"]


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    actor = Actor((16, 16), generator=torch.Generator().manual_seed(0))
    path = tmp_path_factory.mktemp("policy") / "policy.pt"
    Policy(actor, CharacterSpace(), {"config": {"env": {"n_agents": 6, "episode_steps": 200}}}).save(path)
    return path


@pytest.fixture(scope="module")
def trajectories(policy_file: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("traj") / "traj.parquet"
    assert main(["rollout", "--policy", str(policy_file), "--agents", "6", "--steps", "200", "--seed", "1",
                 "--out", str(out)]) == 0
    return out


def test_rollout_records_every_vehicle_with_the_truth(trajectories: Path) -> None:
    df, meta = read_trajectories(trajectories)
    assert df["vehicle_id"].nunique() == 6 and len(df) == 6 * 200
    assert df[["c1", "c2", "c3"]].notna().all().all()
    assert meta.dt_s == pytest.approx(0.1) and meta.n_lanes == 3


def test_rollout_names_every_slots_neighbour(trajectories: Path) -> None:
    df, _ = read_trajectories(trajectories)
    speed = df.set_index(["step", "vehicle_id"])["o_v"]
    for column in NEIGHBOUR_COLUMNS:
        seen = df[df[column] != ""]
        theirs = speed.reindex(pd.MultiIndex.from_arrays([seen["step"], seen[column]])).to_numpy()
        assert np.isfinite(theirs).mean() > 0.99
        np.testing.assert_allclose((theirs - seen["o_v"])[np.isfinite(theirs)],
                                   seen[f"o_dv_{column[3:]}"][np.isfinite(theirs)], atol=1e-9)
    outer = df[df["o_k"] == 0]
    assert len(outer) and (outer[["nb_lR", "nb_fR"]] == "").all().all()  # walls name nobody


def test_infer_writes_one_row_per_vehicle_with_truth_and_errors(trajectories: Path, policy_file: Path,
                                                                 tmp_path: Path) -> None:
    out = tmp_path / "characters.csv"
    assert main(["infer", "--policy", str(policy_file), "--trajectories", str(trajectories), *FAST,
                 "--out", str(out)]) == 0
    table = pd.read_csv(out)
    assert list(table.columns[:12]) == ESTIMATE_COLUMNS
    assert {"true_c1", "abs_err_c3"} <= set(table.columns) and len(table) == 6
    assert table[["c1", "c2", "c3"]].apply(lambda c: c.between(0, 2)).all().all()
    smoothed = tmp_path / "smoothed.csv"
    assert main(["infer", "--policy", str(policy_file), "--trajectories", str(trajectories), *FAST, "--smooth",
                 "--out", str(smoothed)]) == 0
    assert len(pd.read_csv(smoothed)) == 6
    alone = tmp_path / "alone.csv"
    assert main(["infer", "--policy", str(policy_file), "--trajectories", str(trajectories), *FAST, "--smooth",
                 "vehicle", "--out", str(alone)]) == 0
    assert not pd.read_csv(alone)[["c1", "c2", "c3"]].equals(pd.read_csv(smoothed)[["c1", "c2", "c3"]])


def test_fcd_from_a_real_sumo_run_gives_every_vehicle_an_estimate(default_scenario: Path, policy_file: Path,
                                                                   tmp_path: Path) -> None:
    files = read_scenario(default_scenario)["files"]
    fcd = tmp_path / "fcd.xml"
    with SumoSession(default_scenario / files["net"],
                     [default_scenario / files["routes"], default_scenario / files["vehicles"]],
                     extra_args=["--fcd-output", str(fcd)]) as sim:
        for _ in range(150):
            sim.step()
    df, meta = read_fcd(fcd, default_scenario / files["net"])
    assert df["vehicle_id"].nunique() == 21 and meta.source == "fcd"
    first_time = float(fcd.read_text().split('<timestep time="', 1)[1].split('"', 1)[0])
    assert df["time_s"].min() == pytest.approx(first_time)  # SUMO's clock, not steps x dt from 0
    packed = tmp_path / "fcd.xml.gz"
    packed.write_bytes(gzip.compress(fcd.read_bytes()))
    pd.testing.assert_frame_equal(read_fcd(packed, default_scenario / files["net"])[0], df)
    no_speed = tmp_path / "no_speed.xml"
    no_speed.write_text(re.sub(r' speed="[^"]*"', "", fcd.read_text()))
    with pytest.raises(ValueError, match=r"lacks the attribute\(s\) \['speed'\]"):
        read_fcd(no_speed, default_scenario / files["net"])
    assert set(df["nb_lS"]) <= {*df["vehicle_id"], ""} and (df["nb_lS"] != "").any()
    out = tmp_path / "characters.csv"
    assert main(["infer", "--policy", str(policy_file), "--trajectories", str(fcd), "--net",
                 str(default_scenario / files["net"]), *FAST, "--out", str(out)]) == 0
    assert len(pd.read_csv(out)) == 21


def _expect_error(capsys: pytest.CaptureFixture[str], argv: list[str], out: Path, needle: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err, err
    assert not out.exists()


def test_bad_inputs_give_clear_errors_and_no_csv(trajectories: Path, policy_file: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str],
                                                 default_scenario: Path) -> None:
    out = tmp_path / "characters.csv"
    base = ["infer", "--policy", str(policy_file), *FAST, "--out", str(out)]
    df, meta = read_trajectories(trajectories)
    # a missing column
    broken = tmp_path / "missing.csv"
    write_trajectories(df, meta, broken)
    text = broken.read_text().splitlines()
    header = text[1].split(",")
    drop = header.index("o_dp_fS")
    broken.write_text("\n".join([text[0], *(",".join(c for i, c in enumerate(row.split(",")) if i != drop)
                                            for row in text[1:])]) + "\n")
    _expect_error(capsys, [*base, "--trajectories", str(broken)], out, "o_dp_fS")
    # a wrong schema version
    wrong = tmp_path / "wrong.csv"
    write_trajectories(df, meta, wrong)
    wrong.write_text(wrong.read_text().replace('"schema_version": 1', '"schema_version": 99', 1))
    _expect_error(capsys, [*base, "--trajectories", str(wrong)], out, "schema_version")
    # NaN values
    nan = tmp_path / "nan.csv"
    bad = df.copy()
    bad.loc[3, "o_v"] = np.nan
    bad.to_csv(nan, index=False)
    nan.write_text(wrong.read_text().splitlines()[0].replace("99", "1") + "\n" + nan.read_text())
    _expect_error(capsys, [*base, "--trajectories", str(nan)], out, "NaN")
    # no rows at all
    empty = tmp_path / "empty.csv"
    write_trajectories(df.iloc[:0], meta, empty)
    _expect_error(capsys, [*base, "--trajectories", str(empty)], out, "the table holds no rows")
    # a trajectory shorter than the estimator needs
    short = tmp_path / "short.parquet"
    write_trajectories(df[df["step"] < 20], meta, short)
    _expect_error(capsys, [*base, "--trajectories", str(short)], out, "too short")
    # an FCD file from a network that is not a ring
    roundabout = build_roundabout(RoundaboutSpec(), tmp_path / "rb")
    fcd = tmp_path / "fcd.xml"
    fcd.write_text('<fcd-export><timestep time="0.0"/><timestep time="0.1"/></fcd-export>\n')
    _expect_error(capsys, [*base, "--trajectories", str(fcd), "--net", str(roundabout / "roundabout.net.xml")], out,
                  "not a ring")
    # a policy file that is not one
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a policy")
    _expect_error(capsys, ["infer", "--policy", str(junk), "--trajectories", str(trajectories), "--out", str(out)],
                  out, "policy")


def test_the_policy_env_keeps_the_traffic_mix_but_not_training_devices() -> None:
    trained = {"n_agents": 6, "observation_noise_std": 0.01, "character_space": {"edge_share": 0.3},
               "background": [{"count": 2, "lanes": [0]}]}
    policy = Policy(Actor((8,)), CharacterSpace(), {"config": {"env": trained}})
    env = policy_env_config(policy, n_agents=4)
    assert env.n_agents == 4 and len(env.background) == 1 and env.background[0].count == 2
    assert env.observation_noise_std == 0.0 and env.character_space.edge_share == 0.0


def test_estimator_options_reach_the_estimator_config() -> None:
    args = build_parser().parse_args(["infer", "--trajectories", "t.parquet", "--out", "c.csv", "--start-grid", "0",
                                      "--cap-margin-std", "3", "--restarts", "2"])
    config = _estimator_config(args)
    assert (config.start_grid, config.cap_margin_std, config.restarts) == (0, 3.0, 2)
    assert _estimator_config(build_parser().parse_args(["infer", "--trajectories", "t", "--out", "c"])).start_grid == 4


def test_the_per_vehicle_smoothers_states_take_the_cap_margin_unless_one_is_given() -> None:
    plain = build_parser().parse_args(["infer", "--trajectories", "t", "--out", "c", "--smooth", "vehicle"])
    assert _estimator_config(plain).cap_margin_std == 0.0  # scene-pooled (or exact) states: the cap as computed
    assert _estimator_config(plain, per_vehicle_states=True).cap_margin_std == PER_VEHICLE_CAP_MARGIN_STD
    assert _estimator_config(build_parser().parse_args(
        ["infer", "--trajectories", "t", "--out", "c", "--cap-margin-std", "1"]), per_vehicle_states=True
    ).cap_margin_std == 1.0


def test_rollout_checks_its_output_path_before_driving(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "base.csv").write_text("")
    for out, needle in ((tmp_path / "r.txt", "suffix must be one of"),
                        (tmp_path / "base.csv" / "x.csv", "is a file, so")):
        assert main(["rollout", "--steps", "100000", "--out", str(out)]) == 2  # at once, not after 10^5 steps
        assert needle in capsys.readouterr().err


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        ("agent_0,1.0,0.5,0.5,3.5\nagent_1,1.0,0.5,0.5,3.5\n", None),
        ("agent_0,1.0,0.5,0.5,3.5\nagent_0,1.0,0.5,0.5,3.5\n", "distinct, non-empty vehicle_id"),
        (",1.0,0.5,0.5,3.5\n", "distinct, non-empty vehicle_id"),
        ("bg_0,1.0,0.5,0.5,3.5\n", "'bg_0': names starting with 'bg_'"),
        ("agent_0,abc,0.5,0.5,3.5\n", "column 'c1' of .* must hold numbers, got 'abc'"),
        ("agent_0,3.0,0.5,0.5,3.5\n", r"c1..c3 must lie in C"),
        ("agent_0,1.0,0.5,0.5,-1\n", r"v_target must lie in \(0, "),
    ],
)
def test_a_characters_file_is_checked_before_driving(tmp_path: Path, rows: str, message: str | None) -> None:
    path = tmp_path / "characters.csv"
    path.write_text("vehicle_id,c1,c2,c3,v_target\n" + rows)
    env = EnvConfig()
    if message is None:
        ids, chars, v = read_characters_file(path, env)
        assert ids == ["agent_0", "agent_1"] and chars.shape == (2, 3) and v.tolist() == [3.5, 3.5]
    else:
        with pytest.raises(ValueError, match=message):
            read_characters_file(path, env)


def test_an_empty_characters_file_and_a_demo_too_short_to_infer_are_named(tmp_path: Path) -> None:
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(ValueError, match="characters: cannot read"):
        read_characters_file(tmp_path / "empty.csv", EnvConfig())
    with pytest.raises(ValueError, match=r"steps: the demo .* needs at least 51 steps, got 5"):
        run_demo(tmp_path / "demo", steps=5)
    assert not (tmp_path / "demo").exists()
