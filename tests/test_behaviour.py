"""Behaviour against character (Figure 7): the run summary and the trend test by hand, a real sweep along a ray."""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from character_rl.analysis.behaviour import (
    BehaviourConfig,
    plot,
    resampled_rhos,
    run_behaviour,
    run_jobs,
    spearman,
    summarise_run,
    sweep_jobs,
    trends,
)
from character_rl.env.config import EnvConfig
from character_rl.env.layout import OBS_DIM, OBS_INDEX
from character_rl.joblog import JobLog
from character_rl.rl.policy import torch_threads
from character_rl.trajectories.drive import Recording
from tests.helpers import small_policy


def recording(speed: np.ndarray, follower_gap: np.ndarray, lane: np.ndarray) -> Recording:
    """A hand-made episode of one agent and one background car; arrays are the agent's [T + 1]."""
    steps = len(speed) - 1
    obs = np.zeros((steps + 1, 2, OBS_DIM))
    obs[:, 0, OBS_INDEX["v"]] = speed
    obs[:, 0, OBS_INDEX["dp_fS"]] = follower_gap
    obs[:, 0, OBS_INDEX["k"]] = lane
    obs[:, 1] = 99.0  # the background car must not count
    return Recording(vehicle_ids=["agent_0", "bg_0"], is_agent=np.array([True, False]),
                     characters=np.array([[1.0, 0.0, 0.0], [np.nan] * 3]), v_target_mps=np.array([3.5, np.nan]),
                     obs_phys=obs, proto=np.zeros((steps, 2, 2)), dt_s=0.1)


def test_summary_of_a_hand_made_run() -> None:
    # 601 observations = 600 steps of 0.1 s = 1 vehicle-minute after a warm-up of 1 step.
    speed = np.r_[9.0, np.full(600, 3.0)]
    gap = np.r_[1.0, np.tile([10.0, 30.0, 300.0], 200)]  # 300 m = the sensing range: no follower
    lane = np.r_[0.0, np.repeat([0.0, 1.0, 0.0], 200)]  # two lane changes
    out = summarise_run(recording(speed, gap, lane), sensing_range_m=300.0, warmup_steps=1)
    assert out["speed_mps"] == pytest.approx(3.0)
    assert out["speed_error_mps"] == pytest.approx(0.5)
    assert out["follower_gap_m"] == pytest.approx(20.0)  # mean of 10 and 30; the 300 m steps are left out
    assert out["lane_changes_per_min"] == pytest.approx(2.0 * 600 / 599)  # 2 changes over 599 step pairs


def test_spearman_and_trends_by_hand() -> None:
    assert spearman([0, 1, 2, 3], [1.0, 2.0, 5.0, 9.0]) == pytest.approx(1.0)
    assert spearman([0, 1, 2, 3], [4.0, 3.0, 2.0, 1.0]) == pytest.approx(-1.0)
    assert spearman([0, 1, 2], [1.0, 3.0, 2.0]) == pytest.approx(0.5)
    assert np.isnan(spearman([0, 1, 2], [1.0, 1.0, 1.0]))
    values = [0.0, 0.5, 1.0, 1.5, 2.0]
    rows = []
    for v in values:
        rows += [{"component": 1, "value": v, "seed": 0, "speed_error_mps": 1.0 - v / 2},  # falls: holds
                 {"component": 2, "value": v, "seed": 0, "follower_gap_m": 30.0 - v},  # falls, should grow: fails
                 {"component": 3, "value": v, "seed": 0,
                  "lane_changes_per_min": [3.0, 1.0, 2.0, 0.5, 0.2][values.index(v)]}]
    table = trends(pd.DataFrame(rows)).set_index("component")
    assert table.loc[1, "holds"] and table.loc[1, "spearman_rho"] == pytest.approx(-1.0)
    assert not table.loc[2, "holds"]
    assert table.loc[3, "spearman_rho"] == pytest.approx(-0.9) and table.loc[3, "holds"]
    # one seed per value: every resampling is the sweep itself
    assert table["holds_in_resamples"].tolist() == [1.0, 0.0, 1.0]


def test_resampling_the_seeds_shows_how_far_a_verdict_rests_on_them() -> None:
    # Two seeds per value. The last value's seeds (0.1, 0.7) keep the falling order when the resampling draws
    # (0.1, 0.1) or one of each (mean 0.4 < 0.45), and break it when it draws (0.7, 0.7): 0.7 sits between 0.8
    # and 0.6, rho = 1 - 6 * 34 / 120 = -0.7. So 3 draws in 4 hold.
    seeds = [[1.0, 1.0], [0.8, 0.8], [0.6, 0.6], [0.45, 0.45], [0.1, 0.7]]
    rows = [{"component": k, "value": float(v), "seed": i, m: x} for v, pair in enumerate(seeds)
            for i, x in enumerate(pair)
            for k, m in ((1, "speed_error_mps"), (2, "follower_gap_m"), (3, "lane_changes_per_min"))]
    table = trends(pd.DataFrame(rows), draws=4000).set_index("component")
    assert table.loc[1, "holds"] and table.loc[1, "spearman_rho"] == pytest.approx(-1.0)
    assert table.loc[1, "holds_in_resamples"] == pytest.approx(0.75, abs=0.03)
    assert table.loc[2, "holds_in_resamples"] == 0.0  # the gap should grow; it falls in every resampling
    rhos = resampled_rhos(np.array(seeds), range(5), 4000, np.random.default_rng(1))
    assert set(np.round(rhos, 6)) == {-0.7, -1.0}
    assert (resampled_rhos(np.ones((5, 2)), range(5), 3, np.random.default_rng(0)) == 0.0).all()  # flat: no trend
    # A run without a result (NaN, e.g. no follower) is left out of its value's mean: with seed 1's last result
    # missing, the last mean is 0.1 (rho -1) whenever seed 0 is drawn at all, and a value without any result
    # (both draws seed 1) makes that draw's rho NaN.
    table = np.array(seeds)
    table[4, 1] = np.nan
    rhos = resampled_rhos(table, range(5), 4000, np.random.default_rng(2))
    assert np.mean(np.isclose(rhos, -1.0)) == pytest.approx(0.75, abs=0.03)  # both draws seed 1: no mean
    assert np.isnan(rhos[~np.isclose(rhos, -1.0)]).all()
    # trends() leaves those draws out of the share: every draw with a result at every value holds
    rows = [{"component": k, "value": float(v), "seed": i, m: x} for v, pair in enumerate(table.tolist())
            for i, x in enumerate(pair)
            for k, m in ((1, "speed_error_mps"), (2, "follower_gap_m"), (3, "lane_changes_per_min"))]
    verdict = trends(pd.DataFrame(rows), draws=4000).set_index("component").loc[1]
    assert verdict["holds_in_resamples"] == 1.0 and verdict["resamples_defined"] == pytest.approx(0.75, abs=0.03)


class _Driver:
    """A policy stand-in: one proto-action (acceleration, lane) for every agent. Counts its calls, keeps the
    scaled characters it was shown, and raises KeyboardInterrupt at call ``interrupt_at``."""

    def __init__(self, action: tuple[float, float] = (0.0, 0.0), interrupt_at: int | None = None) -> None:
        self.action, self.interrupt_at = np.array(action), interrupt_at
        self.calls = 0
        self.seen: list[np.ndarray] = []
        self.threads: set[int] = set()  # torch's thread counts while acting

    def __call__(self, x: np.ndarray) -> np.ndarray:
        self.calls += 1
        if self.calls == self.interrupt_at:
            raise KeyboardInterrupt
        self.seen.append(x[:, 14:17].copy())
        self.threads.add(torch.get_num_threads())
        return np.tile(self.action, (len(x), 1))


def test_sweep_along_a_ray_drives_real_sumo_with_scaled_characters(default_scenario: Path, tmp_path: Path) -> None:
    env = replace(EnvConfig(), n_agents=4)
    config = BehaviourConfig(values=(0.0, 0.5, 1.0, 1.5, 2.0), seeds=(0, 1, 2), steps=30, warmup_steps=5)
    act = _Driver()
    with torch_threads(2):
        runs = run_jobs(act, env, config, sweep_jobs(env, config, (1.0, 0.5, 0.0)), progress=False)
        assert act.threads == {1} and torch.get_num_threads() == 2  # the policy acts on one thread, then given back
    assert sorted(runs["value"]) == sorted(list(config.values) * 3)  # every value, 3 seeds each
    np.testing.assert_allclose(runs[["c1", "c2", "c3"]].to_numpy(), np.outer(runs["value"], [1.0, 0.5, 0.0]))
    assert np.all(np.isfinite(runs["speed_mps"])) and np.all(runs["lane_changes_per_min"] == 0.0)
    # The policy saw each run's character, scaled to [-1, 1] (C = [0, 2]^3): value 1 -> (0, -0.5, -1).
    scaled = np.unique(np.concatenate(act.seen).round(6), axis=0)
    assert [0.0, -0.5, -1.0] in scaled.tolist() and len(scaled) == len(config.values)
    plot(runs, tmp_path / "along.png", env.v_target_mps, direction=(1.0, 0.5, 0.0))
    assert (tmp_path / "along.png").stat().st_size > 10_000
    with pytest.raises(ValueError, match="direction"):
        sweep_jobs(env, config, (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="inside C"):  # 2 x 1.5 = 3 > 2
        sweep_jobs(env, config, (1.5, 0.0, 0.0))


def test_a_sweep_with_the_other_weights_inside_c_gives_them_to_every_run(default_scenario: Path) -> None:
    env = replace(EnvConfig(), n_agents=3)
    config = BehaviourConfig(values=(0.0, 0.5, 1.0, 1.5, 2.0), seeds=(0, 1, 2), steps=12, warmup_steps=2,
                             others=0.5)
    jobs = sweep_jobs(env, config)
    chars = {(labels["component"], labels["value"]): c.tolist() for labels, c, _ in jobs}
    assert chars[(1, 2.0)] == [2.0, 0.5, 0.5] and chars[(3, 0.0)] == [0.5, 0.5, 0.0]
    act = _Driver()
    runs = run_jobs(act, env, config, sweep_jobs(env, config), progress=False)
    assert len(runs) == 3 * 5 * 3 and set(runs["component"]) == {1, 2, 3}
    # c2 = 1.5 with c1 = c3 = 0.5, scaled to [-1, 1] on C = [0, 2]^3: (-0.5, 0.5, -0.5)
    assert [-0.5, 0.5, -0.5] in np.unique(np.concatenate(act.seen).round(6), axis=0).tolist()
    with pytest.raises(ValueError, match=r"^others: .* inside C"):
        sweep_jobs(env, replace(config, others=2.5))
    with pytest.raises(ValueError, match=r"^others: a sweep along a direction sets every component"):
        sweep_jobs(env, config, (1.0, 1.0, 1.0))


def test_the_axis_sweeps_drive_their_common_zero_character_once_per_seed(default_scenario: Path) -> None:
    env = replace(EnvConfig(), n_agents=3)
    config = BehaviourConfig(values=(0.0, 0.5, 1.0, 1.5, 2.0), seeds=(0, 1, 2), steps=12, warmup_steps=2)
    act = _Driver((0.2, 0.0))
    runs = run_jobs(act, env, config, sweep_jobs(env, config), progress=False)
    assert len(runs) == 3 * 5 * 3 and act.calls == (3 * 5 * 3 - 2 * 3) * 12  # c = 0: once per seed, not per axis

    def zero_rows(k: int) -> pd.DataFrame:
        rows = runs[(runs["value"] == 0.0) & (runs["component"] == k)]
        return rows.drop(columns="component").sort_values("seed").reset_index(drop=True)

    for k in (2, 3):  # the rows of c = 0 in every axis's sweep are the one episode's
        pd.testing.assert_frame_equal(zero_rows(k), zero_rows(1))


def test_the_sweep_needs_five_distinct_values() -> None:
    with pytest.raises(ValueError, match=r"at least 5 distinct values of c_k, got \[0.0, 1.0\]"):
        BehaviourConfig(values=(0.0, 1.0, 1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match=r"seeds: need at least 3 distinct seeds per value .*, got 2"):
        BehaviourConfig(seeds=(0, 1, 1))


def test_an_interrupted_sweep_resumes_after_its_finished_runs(default_scenario: Path, tmp_path: Path) -> None:
    env = replace(EnvConfig(), n_agents=3)
    config = BehaviourConfig(values=(0.0, 0.5, 1.0, 1.5, 2.0), seeds=(0, 1, 2), steps=20, warmup_steps=5)
    act = _Driver((0.3, 0.0), interrupt_at=4 * 20 + 3)  # in the fifth run
    path, fingerprint = tmp_path / "progress.jsonl", {"test": 1}
    jobs = sweep_jobs(env, config, (1.0, 0.0, 0.0))
    with pytest.raises(KeyboardInterrupt):
        run_jobs(act, env, config, jobs, progress=False, log=JobLog(path, fingerprint))
    log = JobLog(path, fingerprint)
    assert len(log.done) == 4
    act.calls, act.interrupt_at = 0, None
    resumed = run_jobs(act, env, config, jobs, progress=False, log=log)
    assert act.calls == 11 * 20  # only the 11 runs left were driven
    straight = run_jobs(act, env, config, jobs, progress=False)
    pd.testing.assert_frame_equal(resumed, straight)


def test_the_behaviour_job_is_a_library_call_that_checks_the_sweep_before_writing(default_scenario: Path,
                                                                                  tmp_path: Path) -> None:
    policy, env = small_policy(), replace(EnvConfig(), n_agents=3)
    config = BehaviourConfig(values=(0.0, 0.5, 1.0, 1.5, 2.0), seeds=(0, 1, 2), steps=12, warmup_steps=2)
    with pytest.raises(ValueError, match="inside C"):  # 2 x 1.5 = 3 > 2
        run_behaviour(policy, env, config, (1.5, 0.0, 0.0), tmp_path / "refused", progress=False)
    assert not (tmp_path / "refused").exists()
    out = tmp_path / "b"
    result = run_behaviour(policy, env, config, None, out, progress=False)
    assert [p.name for p in result.files.values()] == ["behaviour_runs.csv", "behaviour_trends.csv", "behaviour.png"]
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in result.files.values())  # no log left
    assert len(result.runs) == len(pd.read_csv(result.files["runs"])) == 3 * 5 * 3
    assert re.search(r"^[0-3] of 3 trends hold \(.*, as in Figure 7\)$", result.text, flags=re.M), result.text
    along = run_behaviour(policy, env, config, (1.0, 0.5, 0.0), out, progress=False)
    assert [p.name for p in along.files.values()] == ["behaviour_along_runs.csv", "behaviour_along.png"]
    assert len(along.runs) == 5 * 3 and "speed_mps" in along.text


def test_a_job_log_keeps_whole_lines_of_its_own_run_only(tmp_path: Path) -> None:
    path = tmp_path / "log.jsonl"
    log = JobLog(path, {"run": "a"})
    log.add(JobLog.key(1), {"x": 1.5})
    log.add(JobLog.key(2), {"x": float("nan")})
    with path.open("a") as f:
        f.write('{"key": "[3]", "row": {"x"')  # an append cut short
    again = JobLog(path, {"run": "a"})
    assert list(again.done) == [JobLog.key(1), JobLog.key(2)] and np.isnan(again.done[JobLog.key(2)]["x"])
    assert JobLog(path, {"run": "b"}).done == {}  # other settings: started over
    assert JobLog(path, {"run": "a"}).done == {}
    JobLog(path, {"run": "a"}).remove()
    assert not path.exists()
