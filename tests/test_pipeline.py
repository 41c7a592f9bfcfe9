"""The rollout -> infer pipeline through the CLI, SUMO FCD input, and every bad input's clear error."""

from __future__ import annotations

import argparse
import functools
import gzip
import inspect
import re
from dataclasses import asdict, replace
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from character_rl.analysis.accuracy import DEFAULT_NOISE_EPISODES, AccuracyConfig
from character_rl.analysis.behaviour import BehaviourConfig
from character_rl.cli import _estimator_config, _smoother_config, build_parser, main
from character_rl.demo import run_demo
from character_rl.env.config import EnvConfig
from character_rl.env.layout import CharacterSpace, policy_input
from character_rl.env.safety import SafetyConfig
from character_rl.inference.estimator import PER_VEHICLE_CAP_MARGIN_STD, EstimatorConfig
from character_rl.inference.export import accuracy_percent
from character_rl.inference.infer import InferConfig, estimator_for_states, run_infer
from character_rl.inference.smoothing import SmootherConfig
from character_rl.rl.networks import Actor
from character_rl.rl.policy import Policy
from character_rl.rl.policy_env import policy_env_config
from character_rl.scenario.ring import RingSpec, build_ring
from character_rl.scenario.roundabout import RoundaboutSpec, build_roundabout
from character_rl.trajectories.fcd import read_fcd
from character_rl.trajectories.read import read_any_trajectories
from character_rl.trajectories.rollout import RolloutSpec, read_characters_file, run_rollout
from character_rl.trajectories.schema import (
    NEIGHBOUR_COLUMNS,
    OBS_SCALED_COLUMNS,
    read_trajectories,
    write_trajectories,
)
from tests.helpers import DOCUMENTED_ESTIMATE_COLUMNS, scenario_session, small_policy

FAST = ["--iterations", "60", "--restarts", "1"]


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("policy") / "policy.pt"
    small_policy({"config": {"env": {"n_agents": 6, "episode_steps": 200}}}).save(path)
    return path


@pytest.fixture
def small_scene(monkeypatch: pytest.MonkeyPatch) -> None:
    """The commands as they are, on a small scene: 4 agents (no SUMO cars); behaviour sweeps warm up 5 steps."""
    import character_rl.analysis.behaviour as behaviour
    import character_rl.rl.policy_env as policy_env

    small_env = policy_env.policy_env_config
    monkeypatch.setattr(policy_env, "policy_env_config",
                        lambda *a, **k: replace(small_env(*a, **k), n_agents=4, background=()))
    monkeypatch.setattr(behaviour, "BehaviourConfig", functools.partial(behaviour.BehaviourConfig, warmup_steps=5))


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


def test_each_recorded_action_is_the_policys_on_the_same_rows_observation(trajectories: Path,
                                                                          policy_file: Path) -> None:
    df, meta = read_trajectories(trajectories)
    policy = Policy.load(policy_file)
    agents = df[df["is_agent"]]
    x = policy_input(agents[list(OBS_SCALED_COLUMNS)].to_numpy(), agents[["c1", "c2", "c3"]].to_numpy(),
                     agents["v_target_mps"].to_numpy(), meta.v_max_mps, policy.character_space)
    recorded = agents[["accel_proto_commanded", "lane_proto_commanded"]].to_numpy()
    np.testing.assert_allclose(policy.act(x), recorded, atol=1e-6)  # o_t and a_t on one row, not a step apart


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
    assert tuple(table.columns[:12]) == DOCUMENTED_ESTIMATE_COLUMNS
    assert {"true_c1", "abs_err_c3"} <= set(table.columns) and len(table) == 6
    assert table[["c1", "c2", "c3"]].apply(lambda c: c.between(0, 2)).all().all()
    smoothed = tmp_path / "smoothed.csv"
    assert main(["infer", "--policy", str(policy_file), "--trajectories", str(trajectories), *FAST, "--smooth",
                 "--out", str(smoothed)]) == 0
    pd.testing.assert_frame_equal(pd.read_csv(smoothed), table)  # smoothing over the scene is the default
    raw = tmp_path / "raw.csv"
    assert main(["infer", "--policy", str(policy_file), "--trajectories", str(trajectories), *FAST, "--no-smooth",
                 "--out", str(raw)]) == 0
    pd.testing.assert_frame_equal(pd.read_csv(raw)[["c1", "c2", "c3"]], table[["c1", "c2", "c3"]],
                                  atol=1e-4)  # exact states stay exact: smoothing costs nothing without noise
    alone = tmp_path / "alone.csv"
    assert main(["infer", "--policy", str(policy_file), "--trajectories", str(trajectories), *FAST, "--smooth",
                 "vehicle", "--out", str(alone)]) == 0
    assert not pd.read_csv(alone)[["c1", "c2", "c3"]].equals(pd.read_csv(smoothed)[["c1", "c2", "c3"]])


def test_an_interrupted_infer_goes_on_after_its_finished_episodes(policy_file: Path, tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    import character_rl.inference.infer as infer

    table = tmp_path / "two.parquet"
    assert main(["rollout", "--policy", str(policy_file), "--agents", "4", "--episodes", "2", "--steps", "80",
                 "--seed", "2", "--out", str(table)]) == 0
    straight, out = tmp_path / "straight.csv", tmp_path / "characters.csv"
    base = ["infer", "--policy", str(policy_file), "--trajectories", str(table), *FAST, "--out"]
    assert main([*base, str(straight)]) == 0
    estimate, calls = infer.estimate_characters, []

    def counted(*args: object, **kwargs: object) -> object:
        calls.append(1)
        if len(calls) == 2:  # Ctrl-C in the second episode
            raise KeyboardInterrupt
        return estimate(*args, **kwargs)

    monkeypatch.setattr(infer, "estimate_characters", counted)
    assert main([*base, str(out)]) == 130 and not out.exists()
    assert capsys.readouterr().err.endswith(
        "interrupted; the estimated episodes are kept: run the same command again to go on\n")
    log = tmp_path / ".characters.csv.progress.jsonl"
    assert len(log.read_text().splitlines()) == 2  # the fingerprint and episode 0
    calls[:] = [1, 1]  # no more interrupts
    assert main([*base, str(out)]) == 0 and len(calls) == 3  # only episode 1 was estimated again
    pd.testing.assert_frame_equal(pd.read_csv(out), pd.read_csv(straight))
    assert set(pd.read_csv(out)["episode"]) == {0, 1} and not log.exists()


@pytest.mark.filterwarnings("ignore:character inference. the curvature")  # 80 steps: flat fits
def test_rollout_and_infer_are_library_calls(policy_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    import character_rl.inference.infer as infer

    policy = Policy.load(policy_file)
    chars = tmp_path / "chars.csv"
    chars.write_text("vehicle_id,c1,c2,c3,v_target\nme,1,1,1,3.5\n")
    with pytest.raises(ValueError, match=r"^--agents: a characters file sets the learning agents"):
        run_rollout(policy, RolloutSpec(characters_file=str(chars)), tmp_path / "refused.parquet", agents=3)
    path = run_rollout(policy, RolloutSpec(steps=80, seed=4), tmp_path / "t.parquet", agents=3, progress=False)
    df, _ = read_trajectories(path)
    assert df.loc[df["is_agent"], "vehicle_id"].nunique() == 3
    margins, estimate = [], infer.infer_characters

    def seen(*args: Any, **kwargs: Any) -> pd.DataFrame:
        margins.append(args[3].cap_margin_std)  # args: policy, df, meta, config
        return estimate(*args, **kwargs)

    monkeypatch.setattr(infer, "infer_characters", seen)
    config = InferConfig(path, tmp_path / "c.csv", estimator=EstimatorConfig(iterations=60, restarts=1),
                         smoother=SmootherConfig(scene=False))
    result = run_infer(policy, config, progress=False)
    assert result.path == tmp_path / "c.csv" and len(pd.read_csv(result.path)) == len(result.table)
    assert set(result.table["vehicle_id"]) == set(df["vehicle_id"])
    run_infer(policy, replace(config, auto_cap_margin=False), progress=False)
    run_infer(policy, replace(config, smoother=SmootherConfig()), progress=False)  # pooled over the scene
    assert margins == [PER_VEHICLE_CAP_MARGIN_STD, 0.0, 0.0]
    assert capsys.readouterr().out == "" and sorted(p.name for p in tmp_path.iterdir()) == [
        "c.csv", "chars.csv", "t.parquet"]  # no progress log left


def sumo_fcd(scenario: Path, out: Path, steps: int, step_length_s: float = 0.1) -> tuple[Path, Path]:
    """(FCD file, net) of a real SUMO run of ``steps`` steps on ``scenario``."""
    with scenario_session(scenario, step_length_s=step_length_s, extra_args=["--fcd-output", str(out)]) as sim:
        for _ in range(steps):
            sim.step()
    return out, sim.net_file


@pytest.fixture(scope="module")
def fcd_run(default_scenario: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return sumo_fcd(default_scenario, tmp_path_factory.mktemp("fcd") / "fcd.xml", 150)


def test_fcd_from_a_real_sumo_run_gives_every_vehicle_an_estimate(fcd_run: tuple[Path, Path], policy_file: Path,
                                                                   tmp_path: Path) -> None:
    fcd, net = fcd_run
    df, meta = read_fcd(fcd, net)
    assert df["vehicle_id"].nunique() == 21 and meta.source == "fcd"
    first_time = float(fcd.read_text().split('<timestep time="', 1)[1].split('"', 1)[0])
    assert df["time_s"].min() == pytest.approx(first_time)  # SUMO's clock, not steps x dt from 0
    packed = tmp_path / "fcd.xml.gz"
    packed.write_bytes(gzip.compress(fcd.read_bytes()))
    pd.testing.assert_frame_equal(read_fcd(packed, net)[0], df)
    shouting = tmp_path / "FCD.XML.GZ"
    shouting.write_bytes(packed.read_bytes())
    pd.testing.assert_frame_equal(read_fcd(shouting, net)[0], df)
    faster = build_ring(RingSpec(speed_limit_mps=13.9), tmp_path / "fast_ring")
    with pytest.raises(ValueError, match=r"speed limit of 13.9 m/s, but the policy was trained with v_max = 10 m/s"):
        read_fcd(fcd, next(faster.glob("*.net.xml")))
    no_speed = tmp_path / "no_speed.xml"
    no_speed.write_text(re.sub(r' speed="[^"]*"', "", fcd.read_text()))
    with pytest.raises(ValueError, match=r"lacks the attribute\(s\) \['speed'\]"):
        read_fcd(no_speed, net)
    assert set(df["nb_lS"]) <= {*df["vehicle_id"], ""} and (df["nb_lS"] != "").any()
    out = tmp_path / "characters.csv"
    assert main(["infer", "--policy", str(policy_file), "--trajectories", str(fcd), "--net", str(net), *FAST,
                 "--out", str(out)]) == 0
    table = pd.read_csv(out)
    assert sorted(table["vehicle_id"]) == sorted(df["vehicle_id"].unique())  # every FCD vehicle, once
    assert np.isfinite(table["nll_per_sample"]).all()
    # a sample per FCD time step but the last, whose acceleration would need the next one
    assert (table["n_samples"] == fcd.read_text().count("<timestep ") - 1).all()


def test_fcd_input_is_observed_through_the_policys_training_env(fcd_run: tuple[Path, Path]) -> None:
    fcd, net = fcd_run
    space = CharacterSpace(low=(0.0, 0.0, 0.0), high=(3.0, 3.0, 3.0))
    env = {"step_length_s": 0.1, "v_target_mps": 4.0, "safety": {"reaction_time_s": 1.5},
           "reward": {"a_min_mps2": -2.0, "a_max_mps2": 2.0}, "character_space": {"low": [0, 0, 0], "high": [3, 3, 3]}}
    df, meta = read_any_trajectories(fcd, net, policy=Policy(Actor((8,)), space, {"config": {"env": env}}))
    assert meta.safety is not None and meta.safety["reaction_time_s"] == 1.5
    assert (meta.a_min_mps2, meta.a_max_mps2, meta.character_space) == (-2.0, 2.0, space)
    assert (df["v_target_mps"] == 4.0).all()
    assert (read_any_trajectories(fcd, net, v_target_mps=3.0, policy=Policy(Actor((8,)), space))[0]["v_target_mps"]
            == 3.0).all()
    _, plain = read_any_trajectories(fcd, net, policy=Policy(Actor((8,)), space))  # no metadata: the defaults
    assert plain.safety == asdict(SafetyConfig()) and (plain.a_min_mps2, plain.a_max_mps2) == (-1.0, 1.0)
    assert plain.character_space == space


def test_an_fcd_file_with_another_step_length_than_the_policys_is_refused(
        default_scenario: Path, policy_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fcd, net = sumo_fcd(default_scenario, tmp_path / "fcd_1s.xml", 5, step_length_s=1.0)
    out = tmp_path / "characters.csv"
    _expect_error(capsys, ["infer", "--policy", str(policy_file), "--trajectories", str(fcd), "--net", str(net),
                           "--out", str(out)], out, "has time steps of 1 s, but the policy was trained with steps of "
                                                    "0.1 s (its config.env.step_length_s)")


def _first_vehicle_with(fcd: Path, tmp_path: Path, attribute: str, value: str) -> tuple[Path, str, str]:
    """A copy of ``fcd`` whose first vehicle has ``attribute="value"``; (its path, that time, that vehicle's id)."""
    text = fcd.read_text()
    first = re.search(rf'<timestep time="([^"]+)">\s*<vehicle id="([^"]+)"[^>]*? {attribute}="[^"]*"', text)
    assert first is not None
    bad = tmp_path / "bad.xml"
    bad.write_text(text[:first.start()] + re.sub(rf' {attribute}="[^"]*"', f' {attribute}="{value}"',
                                                  text[first.start():first.end()]) + text[first.end():])
    return bad, first.group(1), first.group(2)


@pytest.mark.parametrize(("attribute", "value"), [("speed", "nan"), ("pos", "abc"), ("speed", "inf")])
def test_a_non_numeric_fcd_value_names_the_file_the_vehicle_and_the_time(fcd_run: tuple[Path, Path], tmp_path: Path,
                                                                          attribute: str, value: str) -> None:
    fcd, net = fcd_run
    bad, time, vehicle = _first_vehicle_with(fcd, tmp_path, attribute, value)
    with pytest.raises(ValueError) as info:
        read_fcd(bad, net)
    assert str(info.value) == (f"fcd: {bad}: vehicle {vehicle!r} at time {time}: {attribute} is "
                               f"{value!r}; it must be a finite number")


@pytest.mark.parametrize(("attribute", "value", "needle"), [
    ("lane", "e0_x", r"lane 'e0_x' is not '<edge>_<index>' with an integer index"),
    ("lane", "e0_5", r"lane 'e0_5': the index must be in 0..2 \(the ring has 3 lanes\)"),
    ("speed", "25", r"speed 25 m/s must be in \[0, v_max = 10\]; .* speedFactor=\"1\" speedDev=\"0\""),
    ("speed", "-1", r"speed -1 m/s must be in \[0, v_max = 10\]"),
])
def test_an_fcd_lane_or_speed_off_the_ring_names_the_vehicle_and_the_time(fcd_run: tuple[Path, Path], tmp_path: Path,
                                                                          attribute: str, value: str,
                                                                          needle: str) -> None:
    fcd, net = fcd_run
    bad, time, vehicle = _first_vehicle_with(fcd, tmp_path, attribute, value)
    with pytest.raises(ValueError, match=rf"^fcd: .*bad.xml: vehicle {re.escape(repr(vehicle))} at time "
                                         rf"({re.escape(time)}|{float(time):g}): .*{needle}"):
        read_fcd(bad, net)


def test_an_fcd_jump_over_two_lanes_in_one_step_is_read_as_one_lane_with_a_warning(fcd_run: tuple[Path, Path],
                                                                                 tmp_path: Path) -> None:
    fcd, net = fcd_run
    text = fcd.read_text()
    steps = [m.start() for m in re.finditer("<timestep ", text)]
    middle = text[steps[50]:steps[51]]
    outer = re.search(r'lane="(e\d+)_0"', middle)
    assert outer is not None
    jumped = tmp_path / "jump.xml"  # one car on lane 0 seen on lane 2 for one step: +2, then -2
    jumped.write_text(text[:steps[50]] + middle.replace(outer.group(0), f'lane="{outer.group(1)}_2"', 1)
                      + text[steps[51]:])
    with pytest.warns(UserWarning, match=r"2 step\(s\) of .*jump.xml change two or more lanes at once"):
        df, _ = read_fcd(jumped, net)
    assert df["lane_change_observed"].abs().max() == 1


def _expect_error(capsys: pytest.CaptureFixture[str], argv: list[str], out: Path, needle: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err, err
    assert not out.exists()
    assert not out.with_name(f".{out.name}.progress.jsonl").exists()  # infer's job log: not left behind either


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
    wrong.write_text(wrong.read_text().replace('"schema_version": 2', '"schema_version": 99', 1))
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
    # a trajectory shorter than the window asked for
    _expect_error(capsys, [*base, "--window", "500", "--trajectories", str(trajectories)], out,
                  "trajectory shorter than the window: estimator.window (--window) = 500 samples per vehicle, but 6 "
                  "of 6 target vehicle(s) have fewer (")
    # a table recorded with another time step than the policy's
    coarse = tmp_path / "coarse.parquet"
    write_trajectories(df, replace(meta, dt_s=1.0), coarse)
    _expect_error(capsys, [*base, "--trajectories", str(coarse)], out,
                  "has time steps of 1 s, but the policy was trained with steps of 0.1 s")
    # a table with another speed scale and acceleration bounds than the policy's
    rescaled = tmp_path / "rescaled.parquet"
    write_trajectories(df, replace(meta, v_max_mps=15.0, a_max_mps2=3.0), rescaled)
    _expect_error(capsys, [*base, "--trajectories", str(rescaled)], out,
                  "has meta.v_max_mps = 15 (the policy's: 10), meta.a_max_mps2 = 3 (the policy's: 1); the policy's "
                  "inputs and actions are scaled by these")
    # FCD-only options with a trajectory table
    for option in (["--net", "ring.net.xml"], ["--target-velocity", "4"]):
        _expect_error(capsys, [*base, *option, "--trajectories", str(trajectories)], out,
                      f"{option[0]}: only for SUMO FCD input")
    # an FCD file of a ring run read with a roundabout's net
    roundabout = build_roundabout(RoundaboutSpec(), tmp_path / "rb")
    fcd = tmp_path / "fcd.xml"
    car = '<vehicle id="a" lane="e0_0" pos="{}" speed="1.0"/>'
    fcd.write_text(f'<fcd-export><timestep time="0.0">{car.format(1.0)}</timestep>'
                   f'<timestep time="0.1">{car.format(1.1)}</timestep></fcd-export>\n')
    _expect_error(capsys, [*base, "--trajectories", str(fcd), "--net", str(roundabout / "roundabout.net.xml")], out,
                  "vehicles on lane(s) ['e0_0'] that are not part of")
    # a policy file that is not one
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a policy")
    _expect_error(capsys, ["infer", "--policy", str(junk), "--trajectories", str(trajectories), "--out", str(out)],
                  out, "policy")


def test_options_that_would_be_ignored_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    chars = tmp_path / "chars.csv"
    chars.write_text("vehicle_id,c1,c2,c3,v_target\nme,1,1,1,3.5\n")
    out = tmp_path / "t.parquet"
    assert main(["rollout", "--characters", str(chars), "--agents", "5", "--out", str(out)]) == 2
    assert "--agents: a characters file sets the learning agents" in capsys.readouterr().err
    assert main(["accuracy", "--episodes", "2", "--noise-episodes", "5", "--out", str(tmp_path / "acc")]) == 2
    assert "accuracy.noise_episodes (5) must not exceed episodes (2)" in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "acc").exists()


def test_infer_checks_its_output_path_before_any_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for out, needle in ((tmp_path, "is a folder; give a file name ending in .csv"),
                        (tmp_path / "characters.parquet", "suffix must be one of ('.csv',)")):
        assert main(["infer", "--trajectories", str(tmp_path / "missing.parquet"), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert needle in err and len(err.splitlines()) == 1, err  # before reading the (missing) trajectories


def test_the_policy_env_keeps_the_traffic_mix_but_not_training_devices() -> None:
    trained = {"n_agents": 6, "observation_noise_std": 0.01,
               "background": [{"count": 2, "lanes": [0]}]}
    policy = Policy(Actor((8,)), CharacterSpace(), {"config": {"env": trained}})
    env = policy_env_config(policy, n_agents=4)
    assert env.n_agents == 4 and len(env.background) == 1 and env.background[0].count == 2
    assert env.observation_noise_std == 0.0


def test_estimator_options_reach_the_estimator_config() -> None:
    args = build_parser().parse_args(["infer", "--trajectories", "t.parquet", "--out", "c.csv", "--start-grid", "0",
                                      "--cap-margin-std", "3", "--restarts", "2"])
    config = _estimator_config(args)
    assert (config.start_grid, config.cap_margin_std, config.restarts) == (0, 3.0, 2)
    assert _estimator_config(build_parser().parse_args(["infer", "--trajectories", "t", "--out", "c"])).start_grid == 4


@pytest.mark.parametrize("command", [["infer", "--trajectories", "t"], ["accuracy"]])
def test_smoothing_over_the_scene_is_the_default_and_no_smooth_turns_it_off(
        command: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    def smoother(*options: str) -> SmootherConfig | None:
        return _smoother_config(build_parser().parse_args([*command, "--out", "c.csv", *options]))

    assert smoother() == smoother("--smooth") == smoother("--smooth", "scene") == SmootherConfig(scene=True)
    assert smoother("--smooth", "vehicle") == SmootherConfig(scene=False)
    assert smoother("--no-smooth") is None
    for both in (["--no-smooth", "--smooth"], ["--smooth", "--no-smooth"]):
        with pytest.raises(SystemExit):
            smoother(*both)
        assert "not allowed with argument" in capsys.readouterr().err


def test_the_per_vehicle_smoothers_states_take_the_cap_margin_unless_one_is_given() -> None:
    plain = build_parser().parse_args(["infer", "--trajectories", "t", "--out", "c", "--smooth", "vehicle"])
    assert _estimator_config(plain).cap_margin_std == 0.0  # the CLI passes what was given; the job decides
    assert estimator_for_states(_estimator_config(plain), True).cap_margin_std == PER_VEHICLE_CAP_MARGIN_STD
    assert estimator_for_states(EstimatorConfig(cap_margin_std=1.0), True, auto_cap_margin=False).cap_margin_std == 1.0
    # accuracy decides it as infer does: the per-vehicle smoother's states take the margin unless one is given
    vehicle = SmootherConfig(scene=False)
    assert AccuracyConfig(smoother=vehicle).states_estimator.cap_margin_std == PER_VEHICLE_CAP_MARGIN_STD
    for config in (AccuracyConfig(), AccuracyConfig(smoother=SmootherConfig()),
                   AccuracyConfig(smoother=vehicle, estimator=EstimatorConfig(cap_margin_std=1.0),
                                  auto_cap_margin=False)):
        assert config.states_estimator == config.estimator


def _option_help(command: str, option: str) -> str:
    """The --help text of ``command``'s ``option``."""
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    return next(a.help for a in sub._actions if option in a.option_strings and a.help)


def test_the_commands_help_names_their_configs_defaults() -> None:
    """Options left out take their config's default (the parser's is None), which --help names."""
    behaviour, rollout, accuracy = BehaviourConfig(), RolloutSpec(), AccuracyConfig()
    demo = {k: p.default for k, p in inspect.signature(run_demo).parameters.items()}

    def fractions(values: tuple[float, ...]) -> str:
        return " ".join(str(Fraction(v).limit_denominator(10)) for v in values)

    assert behaviour.seeds == tuple(range(len(behaviour.seeds)))  # what --seeds N gives
    assert behaviour.others is None  # the policy's own: CharacterSpace.others of its space
    expected = {
        ("behaviour", "--values"): f"(default {fractions(behaviour.values)})",
        ("behaviour", "--seeds"): f"(default {len(behaviour.seeds)})",
        ("behaviour", "--steps"): f"the {behaviour.warmup_steps} warm-up steps left out of the measures "
                                  f"(default {behaviour.steps})",
        ("behaviour", "--others"): f"(default: {CharacterSpace().others:g} for a policy of all of C",
        ("rollout", "--episodes"): f"(default {rollout.episodes})",
        ("rollout", "--steps"): f"(default {rollout.steps})",
        ("rollout", "--noise"): f"(default {rollout.noise_std:g})",
        ("rollout", "--seed"): f"(default {rollout.seed})",
        ("accuracy", "--episodes"): f"(default {accuracy.episodes})",
        ("accuracy", "--noise-episodes"): f"(default {DEFAULT_NOISE_EPISODES}, at most --episodes)",
        ("accuracy", "--steps"): f"(default {accuracy.steps}:",
        ("accuracy", "--noise"): f"(default {' '.join(f'{s:g}' for s in accuracy.noise_levels)})",
        ("accuracy", "--seed"): f"(default {accuracy.seed})",
        ("demo", "--seed"): f"(default {demo['seed']})",
        ("demo", "--steps"): f"(default {demo['steps']})",
    }
    for (command, option), text in expected.items():
        assert text in _option_help(command, option), (command, option)
    for command, option in expected:  # left to the config
        assert getattr(build_parser().parse_args([command, "--out", "o"]), option[2:].replace("-", "_")) is None


def test_the_subcommand_and_the_command_line_are_apart() -> None:
    args = build_parser().parse_args(["demo", "--steps", "60"])
    assert args.subcommand == "demo" and "command" not in vars(args)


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
        ("agent_0,1.0,0.5,0.5,3.5\nagent_0,1.0,0.5,0.5,3.5\n", "vehicle_id 'agent_0' appears more than once"),
        (",1.0,0.5,0.5,3.5\n", "row 2 has no vehicle_id"),
        ("agent_0,1.0,0.5,0.5,3.5\na1,1,1\n", r"row 3 \(vehicle 'a1'\) has no value for \['c3', 'v_target'\]"),
        ("bg_0,1.0,0.5,0.5,3.5\n", "'bg_0': names starting with 'bg_'"),
        ("agent_0,abc,0.5,0.5,3.5\n", "column 'c1' of .* must hold numbers, got 'abc'"),
        ("agent_0,1.0,0.5,0.5,3.5\nagent_1,3.0,0.5,0.5,3.5\n", r"c1..c3 must lie in C.*; vehicle 'agent_1' has "
                                                               r"\[3.0, 0.5, 0.5\]"),
        ("agent_0,1.0,0.5,0.5,-1\n", r"v_target must lie in \(0, .*; vehicle 'agent_0' has -1.0"),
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


def test_the_demo_recovers_the_21_agents_characters_with_the_shipped_policy(tmp_path: Path) -> None:
    table = pd.read_csv(run_demo(tmp_path / "demo", steps=400))
    assert len(table) == 21 and set(table["vehicle_id"]) == {f"agent_{i}" for i in range(21)}
    assert (tmp_path / "demo" / "trajectories.parquet").exists()
    estimates, truth = table[["c1", "c2", "c3"]].to_numpy(), table[["true_c1", "true_c2", "true_c3"]].to_numpy()
    assert accuracy_percent(estimates, truth, CharacterSpace()) > 90.0  # 96.7 % when written


def test_an_empty_characters_file_and_a_demo_too_short_to_infer_are_named(tmp_path: Path) -> None:
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(ValueError, match="characters: cannot read"):
        read_characters_file(tmp_path / "empty.csv", EnvConfig())
    (tmp_path / "header.csv").write_text("vehicle_id,c1,c2,c3,v_target\n")
    with pytest.raises(ValueError, match=r"header\.csv has no rows"):
        read_characters_file(tmp_path / "header.csv", EnvConfig())
    with pytest.raises(ValueError, match=r"steps: the demo .* needs at least 50 steps, got 5"):
        run_demo(tmp_path / "demo", steps=5)
    assert not (tmp_path / "demo").exists()


def test_the_estimator_options_help_names_estimatorconfigs_defaults() -> None:
    from character_rl.cli import _ESTIMATOR_HELP, _ESTIMATOR_OPTIONS
    from character_rl.inference.estimator import MAX_START_GRID, EstimatorConfig

    defaults = EstimatorConfig()
    for name, _ in _ESTIMATOR_OPTIONS:
        value = getattr(defaults, name)
        if value is not None:  # window: None, described in words
            assert re.search(rf"\(default {value:g}\b", _ESTIMATOR_HELP[name]), name
    assert f"at most {MAX_START_GRID}" in _ESTIMATOR_HELP["start_grid"]
    assert f"{PER_VEHICLE_CAP_MARGIN_STD:g} when the per-vehicle smoother" in _ESTIMATOR_HELP["cap_margin_std"]


def test_infer_on_several_episodes_labels_each_summary_and_pools_them(trajectories: Path, policy_file: Path,
                                                                       tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    df, meta = read_trajectories(trajectories)
    two = tmp_path / "two.parquet"
    write_trajectories(pd.concat([df, df.assign(episode=1)], ignore_index=True), meta, two)
    out = tmp_path / "c.csv"
    assert main(["infer", "--policy", str(policy_file), "--trajectories", str(two), "--iterations", "20",
                 "--restarts", "1", "--start-grid", "0", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    printed = captured.out
    # The flat-curvature notice (5 of 6 vehicles here) is one line for the user, without a source line.
    assert "warning: character inference: the curvature of" in captured.err
    assert "estimate_characters(" not in captured.err
    assert "episode 0 (1 of 2)" in printed and "episode 1 (2 of 2)" in printed
    pooled = re.search(r"all 2 episodes, 12 vehicle\(s\): accuracy ([\d.]+) %", printed)
    assert pooled is not None
    table = pd.read_csv(out)
    # The two episodes are the same trajectories, so the pooled accuracy is each episode's.
    per_episode = re.findall(r"^accuracy ([\d.]+) %", printed, flags=re.M)
    assert per_episode == [pooled.group(1)] * 2 and len(table) == 12


@pytest.mark.parametrize("command", ["accuracy", "behaviour", "demo"])
def test_an_output_folder_that_is_a_file_is_one_clear_error(command: str, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    blocking = tmp_path / "traj.csv"
    blocking.write_text("keep me")
    for out in (blocking, blocking / "inside"):
        assert main([command, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"error: out: {blocking} is a file") and err.endswith("give a folder"), err
        assert "\n" not in err
    assert blocking.read_text() == "keep me"


@pytest.mark.usefixtures("small_scene")
def test_the_behaviour_command_writes_its_figure_and_says_how_many_trends_hold(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "b"
    assert main(["behaviour", "--values", "0", "0.5", "1", "1.5", "2", "--steps", "40", "--others", "0.5",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    held = re.search(r"^([0-3]) of 3 trends hold \(Spearman \|rho\| >= 0.9, the paper's sign; the other two "
                     r"weights at 0.5\)$", printed, flags=re.M)
    assert held is not None, printed
    table = pd.read_csv(out / "behaviour_trends.csv")
    assert int(held.group(1)) == int(table["holds"].sum()) and len(table) == 3  # the line tells the table's count
    runs = pd.read_csv(out / "behaviour_runs.csv")
    assert len(runs) == 3 * 5 * 3 and set(runs["seed"]) == {0, 1, 2}
    for _, trend in table.iterrows():  # each verdict is the sweep means' Spearman rho against the paper's sign
        means = runs[runs["component"] == trend["component"]].groupby("value")[trend["metric"]
                    if trend["metric"] != "speed_error_mps" else "speed_mps"].mean()
        if trend["metric"] == "speed_error_mps":
            means = (means - 3.5).abs()
        rho = means.rank().corr(pd.Series(means.index, index=means.index).rank())
        assert trend["spearman_rho"] == pytest.approx(rho, nan_ok=True)  # NaN: a metric without spread
        # (5 points: one pair out of order gives exactly 0.9, up to rounding)
        assert trend["holds"] == (abs(rho) >= 0.9 - 1e-9 and np.sign(rho) == trend["expected_sign"])
    assert (out / "behaviour.png").stat().st_size > 10_000 and not (out / ".behaviour_progress.jsonl").exists()


@pytest.mark.parametrize(("options", "needle"), [
    (["--values", "0", "1", "2", "3", "4"], "values: c_k = value (the other two at 0) must lie inside C"),
    (["--along", "1", "1", "1", "--values", "0", "0.5", "1", "2", "3"], "direction: value * direction must stay"),
])
def test_a_sweep_outside_c_is_refused_before_anything_is_written(options: list[str], needle: str, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    _expect_error(capsys, ["behaviour", *options, "--out", str(tmp_path / "b")], tmp_path / "b", needle)


def test_a_missing_fcd_or_net_file_names_which(fcd_run: tuple[Path, Path], tmp_path: Path) -> None:
    fcd, net = fcd_run
    with pytest.raises(ValueError, match=r"^net \(--net\): file not found"):
        read_fcd(fcd, tmp_path / "missing.net.xml")
    with pytest.raises(ValueError, match=r"^fcd: file not found"):
        read_fcd(tmp_path / "missing.xml", net)


def test_rollout_with_a_characters_file_drives_its_rows_in_every_episode(policy_file: Path, tmp_path: Path) -> None:
    rows = {"alice": (0.2, 1.5, 0.7, 3.0), "bob": (1.8, 0.1, 1.1, 4.5), "carol": (1.0, 1.0, 0.0, 2.5)}
    chars = tmp_path / "characters.csv"
    chars.write_text("vehicle_id,c1,c2,c3,v_target\n" + "".join(f"{v},{','.join(map(str, r))}\n"
                                                                 for v, r in rows.items()))
    out = tmp_path / "t.parquet"
    assert main(["rollout", "--policy", str(policy_file), "--characters", str(chars), "--episodes", "2",
                 "--steps", "50", "--seed", "4", "--out", str(out)]) == 0
    df, meta = read_trajectories(out)
    assert sorted(df["episode"].unique()) == [0, 1]
    policy = Policy.load(policy_file)
    for _, episode in df.groupby("episode"):
        agents = episode[episode["is_agent"]]
        assert set(agents["vehicle_id"]) == set(rows) and set(episode["vehicle_id"]) == set(rows)  # 3 agents only
        assert agents.groupby("vehicle_id").size().to_dict() == dict.fromkeys(rows, 50)
        for vehicle, (c1, c2, c3, v_target) in rows.items():
            mine = agents[agents["vehicle_id"] == vehicle]
            assert (mine[["c1", "c2", "c3", "v_target_mps"]].to_numpy() == [c1, c2, c3, v_target]).all()
        # and the policy drove with them: each action is its answer to that row's c and v*
        x = policy_input(agents[list(OBS_SCALED_COLUMNS)].to_numpy(), agents[["c1", "c2", "c3"]].to_numpy(),
                         agents["v_target_mps"].to_numpy(), meta.v_max_mps, policy.character_space)
        np.testing.assert_allclose(policy.act(x), agents[["accel_proto_commanded", "lane_proto_commanded"]],
                                   atol=1e-6)


def test_rollout_drives_a_two_lane_ring_built_in_a_folder(policy_file: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    scenario = build_ring(RingSpec(lanes=2, vehicles=4), tmp_path / "ring2")
    out = tmp_path / "t.csv"
    assert main(["rollout", "--policy", str(policy_file), "--scenario", str(scenario), "--agents", "4",
                 "--steps", "50", "--out", str(out)]) == 0
    assert f"trajectories written to {out}" in capsys.readouterr().out
    df, meta = read_trajectories(out)
    assert meta.n_lanes == 2 and Path(meta.scenario) == scenario
    assert df["vehicle_id"].nunique() == 4 and len(df) == 4 * 50
    assert set(df["o_k"]) <= {0, 1}
    inner, outer = df[df["o_k"] == 1], df[df["o_k"] == 0]
    assert len(inner) and len(outer)
    # on two lanes, left of lane 1 is a wall (gap 0, dv 0) as right of lane 0 is: on three it would be a lane
    assert (inner[["o_dp_lL", "o_dp_fL", "o_dv_lL", "o_dv_fL"]] == 0).all().all()
    assert (outer[["o_dp_lR", "o_dp_fR", "o_dv_lR", "o_dv_fR"]] == 0).all().all()


BEHAVIOUR_ALONG_COLUMNS = ["value", "c1", "c2", "c3", "seed", "speed_mps", "speed_error_mps", "follower_gap_m",
                           "lane_changes_per_min"]


@pytest.mark.usefixtures("small_scene")
def test_the_behaviour_command_along_a_ray_writes_its_runs_and_figure(tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "b"
    assert main(["behaviour", "--along", "1", "0.5", "0", "--values", "0", "0.5", "1", "1.5", "2", "--steps", "30",
                 "--out", str(out)]) == 0
    runs = pd.read_csv(out / "behaviour_along_runs.csv")
    assert list(runs.columns) == BEHAVIOUR_ALONG_COLUMNS
    assert len(runs) == 5 * 3 and sorted(runs["value"]) == sorted([0, 0.5, 1, 1.5, 2] * 3)
    assert set(runs["seed"]) == {0, 1, 2}
    np.testing.assert_allclose(runs[["c1", "c2", "c3"]].to_numpy(), np.outer(runs["value"], [1.0, 0.5, 0.0]))
    assert np.isfinite(runs["speed_mps"]).all()
    assert (out / "behaviour_along.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in out.iterdir()) == ["behaviour_along.png", "behaviour_along_runs.csv"]  # no log
    assert f"wrote {out / 'behaviour_along_runs.csv'}, {out / 'behaviour_along.png'}" in capsys.readouterr().out


@pytest.mark.parametrize(("options", "needle"), [
    (["--seeds", "2"], "error: --seeds: need at least 3 distinct seeds per value (Figure 7's spread), got 2"),
    (["--values", "0", "1", "1", "2"], "error: --values: need at least 5 distinct values of c_k, got [0.0, 1.0, 2.0]"),
    (["--steps", "300"], "error: --steps: must exceed the warm-up of 300 steps (behaviour.warmup_steps), got 300"),
])
def test_the_behaviour_command_refuses_a_sweep_too_small_naming_the_flag(
        options: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _expect_error(capsys, ["behaviour", *options, "--out", str(tmp_path / "b")], tmp_path / "b", needle)


def test_a_seed_count_below_one_is_refused_naming_what_was_typed(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["behaviour", "--seeds", "-1", "--out", "unused"])
    assert "error: argument --seeds: must be an integer >= 1, got -1" in capsys.readouterr().err


ACCURACY_FILES = ["accuracy_contours.csv", "accuracy_contours.png", "accuracy_estimates.csv", "accuracy_paths.csv",
                  "accuracy_ridge.csv", "accuracy_table.csv", "accuracy_vs_noise.png", "accuracy_vs_truth.csv",
                  "accuracy_vs_truth.png"]


@pytest.mark.usefixtures("small_scene")
def test_the_accuracy_command_writes_every_table_and_figure(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    import character_rl.analysis.accuracy as accuracy

    # small figure A: a 7 x 7 grid per panel and two 5-step paths
    monkeypatch.setattr(accuracy, "AccuracyConfig", functools.partial(accuracy.AccuracyConfig, contour_grid=7,
                                                                      path_starts=2, path_iterations=5))
    out = tmp_path / "acc"
    assert main(["accuracy", "--episodes", "1", "--steps", "60", "--noise", "0", *FAST, "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ACCURACY_FILES  # and the progress log is gone
    estimates = pd.read_csv(out / "accuracy_estimates.csv")
    assert {"noise_std", "episode", "vehicle_id", "c1", "c2", "c3", "c1_se", "true_c1", "true_c2", "true_c3",
            "direction_error_deg"} <= set(estimates.columns)
    assert sorted(estimates["vehicle_id"]) == [f"agent_{i}" for i in range(4)]
    assert (estimates["noise_std"] == 0).all() and (estimates["episode"] == 0).all()
    assert CharacterSpace().contains(estimates[["true_c1", "true_c2", "true_c3"]].to_numpy()).all()
    table = pd.read_csv(out / "accuracy_table.csv")
    assert table["noise_std"].tolist() == [0.0] and table["n_vehicles"].tolist() == [4]
    errors = estimates[["c1", "c2", "c3"]].to_numpy() - estimates[["true_c1", "true_c2", "true_c3"]].to_numpy()
    assert table["accuracy_pct"].iloc[0] == pytest.approx(100 * (1 - np.abs(errors).mean() / 2))  # SPEC §8, C [0, 2]^3
    assert len(pd.read_csv(out / "accuracy_contours.csv")) == 3 * 7 * 7
    assert set(pd.read_csv(out / "accuracy_paths.csv")["iteration"]) == set(range(6))
    assert "wrote " in capsys.readouterr().out


@pytest.fixture(scope="module")
def unfit_rings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Rings the shipped policy's traffic does not fit: too few lanes, another speed limit, too short."""
    folder = tmp_path_factory.mktemp("unfit")
    specs = {"lanes": RingSpec(lanes=2, vehicles=4), "speed": RingSpec(speed_limit_mps=12.0, vehicles=4),
             "length": RingSpec(length_m=40.0, vehicles=4)}
    return {name: build_ring(spec, folder / name) for name, spec in specs.items()}


UNFIT_NEEDLES = {
    "lanes": "has 2 lane(s), 0..1; the policy was trained with background traffic on lane 2 (background[1].lanes = "
             "[1, 2], 5 SUMO car(s), in its config.env): drive it on a ring with at least 3 lanes (character-rl "
             "scenario ring --lanes 3), or use a policy trained without background traffic there",
    "speed": "has a speed limit of 12 m/s, but the policy was trained with v_max = 10 m/s (its config.env.v_max_mps, "
             "the scale of its speed inputs and the cap of every speed); build the ring with character-rl scenario "
             "ring --speed-limit 10",
    "length": "cannot hold {agents} learning agent(s) beside the policy's 9 SUMO car(s) (vehicles: a 40 m ring with 3 "
              "lane(s) holds at most 12 vehicles (8.5 m each)",
}


@pytest.mark.parametrize(("command", "unfit"), [
    ("demo", "lanes"), ("rollout", "lanes"), ("behaviour", "lanes"), ("accuracy", "lanes"), ("demo", "speed"),
    ("demo", "length"), ("rollout", "length"), ("accuracy", "length"),
])
def test_a_scenario_the_policys_traffic_does_not_fit_is_refused_before_any_output(
        command: str, unfit: str, unfit_rings: dict[str, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    ring = unfit_rings[unfit]
    out = tmp_path / ("t.parquet" if command == "rollout" else "out")
    options = {"demo": ["--steps", "60"], "rollout": ["--steps", "60"], "behaviour": ["--steps", "400"],
               "accuracy": ["--episodes", "1", "--steps", "60"]}[command]
    assert main([command, "--scenario", str(ring), *options, "--out", str(out)]) == 2
    printed = capsys.readouterr()
    needle = UNFIT_NEEDLES[unfit].format(agents=12 if command == "accuracy" else 21)  # the policy's own; the default
    assert printed.err.startswith(f"error: --scenario: {ring} {needle}"), printed.err
    assert printed.err.count("\n") == 1, printed.err
    assert printed.out == "" and not out.exists()  # nothing driven (demo's "1/3 driving ..."), no empty folder


def test_a_characters_files_few_agents_may_drive_a_ring_too_short_for_the_default_count(
        unfit_rings: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    chars = tmp_path / "chars.csv"
    chars.write_text("vehicle_id,c1,c2,c3,v_target\nme,1,1,1,3\nyou,0,1,2,3\n")  # 2 + 9 SUMO cars fit on 40 m
    out = tmp_path / "t.csv"
    assert main(["rollout", "--characters", str(chars), "--scenario", str(unfit_rings["length"]), "--steps", "20",
                 "--out", str(out)]) == 0, capsys.readouterr().err
    assert set(read_trajectories(out)[0].query("is_agent")["vehicle_id"]) == {"me", "you"}


def test_infer_refuses_a_target_velocity_above_the_policys_v_max_as_a_characters_file_does(
        fcd_run: tuple[Path, Path], policy_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fcd, net = fcd_run
    out = tmp_path / "characters.csv"
    rule = "v_target must lie in (0, 10.0] m/s (up to the policy's v_max_mps)"
    for speed in ("50", "0"):
        _expect_error(capsys, ["infer", "--policy", str(policy_file), "--trajectories", str(fcd), "--net", str(net),
                               "--target-velocity", speed, "--out", str(out)], out,
                      f"error: target velocity (--target-velocity): {rule}; got {float(speed)}\n")
    chars = tmp_path / "chars.csv"
    chars.write_text("vehicle_id,c1,c2,c3,v_target\nme,1,1,1,50\n")
    with pytest.raises(ValueError, match=re.escape(f"characters: {rule}; vehicle 'me' has 50.0")):
        read_characters_file(chars, EnvConfig())


def test_a_trajectory_file_of_another_kind_is_named_by_its_suffix_before_the_fcd_only_options(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not trajectories")
    out = tmp_path / "characters.csv"
    for fcd_only in (["--net", "ring.net.xml"], ["--target-velocity", "4"], []):
        _expect_error(capsys, ["infer", "--trajectories", str(bad), *fcd_only, "--out", str(out)], out,
                      f"error: trajectories: {bad} must be a trajectory table (.parquet, .csv) or SUMO FCD output "
                      "(.xml, .xml.gz); got suffix '.pt'\n")


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc, a folder that takes no files")
@pytest.mark.parametrize(("command", "out", "field"), [
    (["rollout", "--steps", "20"], "/proc/t.parquet", "out: /proc/t.parquet"),
    (["infer", "--trajectories", "missing.parquet"], "/proc/c.csv", "out: /proc/c.csv"),
    (["demo", "--steps", "60"], "/proc/demo", "out"),
    (["accuracy", "--episodes", "1", "--steps", "60"], "/proc/acc", "out"),
])
def test_an_output_in_a_folder_that_takes_no_files_is_one_error_before_any_work(
        command: list[str], out: str, field: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*command, "--out", out]) == 2
    err = capsys.readouterr().err  # one line: no progress bar of a drive before it
    assert re.fullmatch(rf"error: {re.escape(field)}: cannot write into the folder /proc \([^)]+\); give a path in a "
                        r"folder you can write to\n", err), err
