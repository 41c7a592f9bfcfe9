"""The accuracy analysis (Figure 8, Table 1): hand-computed metrics, geometry of the ridge, and one tiny run."""

from __future__ import annotations

import math
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

import character_rl.analysis.accuracy as accuracy_module
from character_rl.analysis.accuracy import (
    DEFAULT_NOISE_EPISODES,
    FILES,
    AccuracyConfig,
    AccuracyResult,
    record_episodes,
    run_accuracy,
)
from character_rl.analysis.landscape import ridge_directions, segment_in_box, start_points
from character_rl.analysis.metrics import (
    PAPER_TABLE1,
    accuracy_metrics,
    binned_vs_truth,
    direction_accuracy_percent,
    direction_mae,
    format_table,
    noise_table,
)
from character_rl.env.config import EnvConfig
from character_rl.env.layout import CharacterSpace
from character_rl.inference.estimator import EstimatorConfig
from character_rl.inference.export import coverage_percent
from tests.helpers import small_policy

SPACE = CharacterSpace()
# Three vehicles: the first estimate points 45 degrees away from its truth, the other two are parallel to it.
TRUTH = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 1.0], [0.4, 1.6, 0.2]])
C_HAT = np.array([[2.0, 0.0, 0.0], [0.5, 0.5, 0.5], [0.3, 1.2, 0.15]])
SE = np.array([[0.25, 0.25, np.inf], [0.25, 0.25, 0.25], [0.1, 0.1, np.nan]])


def test_metrics_match_hand_computed_values() -> None:
    m = accuracy_metrics(C_HAT, TRUTH, SE, SPACE, weak_c2_from=1.2)
    # |errors|: (1, 1, 0), (0.5, 0.5, 0.5), (0.1, 0.4, 0.05): 4.05 in all, over 9 components of width 2.
    assert m["accuracy_pct"] == pytest.approx(100 * (1 - 4.05 / 18))
    assert m["mae"] == pytest.approx(0.45)
    assert [m["mae_c1"], m["mae_c2"], m["mae_c3"]] == pytest.approx([1.6 / 3, 1.9 / 3, 0.55 / 3])
    # Unit vectors: (1, 0, 0) vs (1, 1, 0)/sqrt 2 differ by 1 - 1/sqrt 2 + 1/sqrt 2 = 1; the others by 0.
    assert m["direction_accuracy_pct"] == pytest.approx(100 * (1 - 1 / 9))
    assert m["direction_mae"] == pytest.approx(1 / 9)  # the same errors, 9 components; C's width 1 per component
    assert m["direction_error_deg"] == pytest.approx(15.0)
    # Only the third vehicle has c2 >= 1.2.
    assert m["n_c2_high"] == 1
    assert m["accuracy_c2_high_pct"] == pytest.approx(100 * (1 - 0.55 / 6))
    assert m["mae_c2_high"] == pytest.approx(0.4)
    # Finite se: 7 components; within 2 se: the three of vehicle 2 and c1 of vehicle 3.
    assert m["coverage_2se_pct"] == pytest.approx(100 * 4 / 7)
    assert m["se_finite_pct"] == pytest.approx(100 * 7 / 9)


def test_weak_region_metrics_are_nan_when_no_truth_reaches_it() -> None:
    m = accuracy_metrics(C_HAT[:2], TRUTH[:2], SE[:2], SPACE, weak_c2_from=1.2)
    assert m["n_c2_high"] == 0
    assert math.isnan(m["accuracy_c2_high_pct"]) and math.isnan(m["mae_c2_high"])


def test_direction_width_is_two_where_the_box_straddles_zero() -> None:
    space = CharacterSpace(low=(-1.0, 0.0, 0.0), high=(1.0, 2.0, 2.0))
    # u_hat = (-1, 0, 0), u = (1, 0, 0): error 2 in c1 (width 2), 0 elsewhere -> mean 1/3.
    acc = direction_accuracy_percent(np.array([[-1.0, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0]]), space)
    assert acc == pytest.approx(100 * (1 - 1 / 3))


def test_direction_accuracy_leaves_out_zero_vectors() -> None:
    acc = direction_accuracy_percent(np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]), np.array([[1.0, 0, 0], [2, 2, 2]]),
                                     SPACE)
    assert acc == pytest.approx(100.0)
    assert math.isnan(direction_accuracy_percent(np.zeros((1, 3)), np.ones((1, 3)), SPACE))


def test_direction_mae_is_the_unit_vectors_mae_without_zero_vectors() -> None:
    # (0, 3, 4)/5 against (0, 0, 1): errors (0, 0.6, 0.2); the zero estimate has no direction and is left out.
    c_hat = np.array([[0.0, 3.0, 4.0], [0.0, 0.0, 0.0]])
    truth = np.array([[0.0, 0.0, 2.0], [1.0, 1.0, 1.0]])
    assert direction_mae(c_hat, truth) == pytest.approx(0.8 / 3)
    assert direction_mae(c_hat[::-1], truth[::-1]) == pytest.approx(0.8 / 3)
    assert direction_mae(np.array([[-1.0, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0]])) == pytest.approx(2 / 3)
    assert math.isnan(direction_mae(np.zeros((2, 3)), truth))
    table = noise_table(_estimates(truth, c_hat, noise_std=0.0, episode=0), SPACE,
                        AccuracyConfig(episodes=1, noise_episodes=1))
    assert table["direction_mae"].tolist() == pytest.approx([0.8 / 3])
    assert "dir MAE" in format_table(table, 1.2).splitlines()[0] and "0.2667" in format_table(table, 1.2)
    assert "c2>=1.5 %" in format_table(table, 1.5).splitlines()[0]
    # one episode at noise 0: no standard error and no paper value, shown as "-", not "nan"
    assert format_table(table, 1.2).splitlines()[1].split()[3:5] == ["-", "-"]
    assert "nan" not in format_table(table, 1.2)  # nor in the weak region's column, which holds no vehicle here


def test_coverage_is_nan_without_any_finite_standard_error() -> None:
    assert math.isnan(coverage_percent(np.ones((2, 3)), np.full((2, 3), np.inf)))


def _estimates(truth: np.ndarray, c_hat: np.ndarray, **columns: Any) -> pd.DataFrame:
    frame = pd.DataFrame(c_hat, columns=["c1", "c2", "c3"])
    frame[["true_c1", "true_c2", "true_c3"]] = truth
    frame[["c1_se", "c2_se", "c3_se"]] = 0.1
    return frame.assign(**columns)


def test_binned_vs_truth_gives_count_means_and_sample_std_per_bin() -> None:
    true = np.array([0.2, 0.8, 1.5, 2.0])  # 2.0 sits on the last edge: it belongs to the last bin
    est = np.array([0.4, 0.6, 1.0, 2.0])
    binned = binned_vs_truth(_estimates(np.tile(true, (3, 1)).T, np.tile(est, (3, 1)).T), SPACE, bins=2)
    c1 = binned[binned["component"] == "c1"].reset_index(drop=True)
    assert c1["n"].tolist() == [2, 2]
    assert c1[["bin_low", "bin_high"]].to_numpy().tolist() == [[0.0, 1.0], [1.0, 2.0]]
    assert c1["true_mean"].tolist() == pytest.approx([0.5, 1.75])
    assert c1["est_mean"].tolist() == pytest.approx([0.5, 1.5])
    assert c1["est_std"].tolist() == pytest.approx([math.sqrt(0.02), math.sqrt(0.5)])
    assert set(binned["component"]) == {"c1", "c2", "c3"}


def test_noise_table_uses_the_first_noise_episodes_and_the_papers_values() -> None:
    frames = [
        _estimates(TRUTH[:1], TRUTH[:1] + 0.2, noise_std=0.0, episode=0),
        _estimates(TRUTH[:1], TRUTH[:1] + 1.0, noise_std=0.0, episode=1),  # left out: noise_episodes = 1
        _estimates(TRUTH[:1], TRUTH[:1] + 0.4, noise_std=0.05, episode=0),
    ]
    table = noise_table(pd.concat(frames), SPACE, AccuracyConfig(episodes=2, noise_episodes=1))
    assert table["noise_std"].tolist() == [0.0, 0.05]
    assert table["n_vehicles"].tolist() == [1, 1]
    assert table["accuracy_pct"].tolist() == pytest.approx([90.0, 80.0])
    assert math.isnan(table["paper_accuracy_pct"][0])
    assert table["paper_accuracy_pct"][1] == PAPER_TABLE1[0.05] == 98.3


def test_accuracy_standard_error_is_over_episodes() -> None:
    # Two episodes of one vehicle each: errors 0.2 and 0.4 per component (width 2) -> 90 % and 80 %;
    # std (ddof 1) of (90, 80) is 5 sqrt 2, over sqrt 2 episodes: 5 points. One episode has no spread.
    frames = [
        _estimates(TRUTH[:1], TRUTH[:1] + 0.2, noise_std=0.01, episode=0),
        _estimates(TRUTH[:1], TRUTH[:1] + 0.4, noise_std=0.01, episode=1),
    ]
    table = noise_table(pd.concat(frames), SPACE, AccuracyConfig(episodes=2, noise_episodes=2))
    assert table["accuracy_pct"].tolist() == pytest.approx([85.0])
    assert table["accuracy_se_pct"].tolist() == pytest.approx([5.0])
    assert "+-se" in format_table(table, 1.2).splitlines()[0] and " 5.00 " in format_table(table, 1.2)
    one = noise_table(frames[0], SPACE, AccuracyConfig(episodes=1, noise_episodes=1))
    assert math.isnan(one["accuracy_se_pct"][0])


def test_segment_in_box_is_the_part_of_the_line_inside_c() -> None:
    assert segment_in_box(np.array([1.0, 0.5, 2.0]), np.array([1.0, 0.0, 0.0]), SPACE) == pytest.approx((-1.0, 1.0))
    diagonal = np.ones(3) / math.sqrt(3)
    t = segment_in_box(np.full(3, 0.5), diagonal, SPACE)
    assert t == pytest.approx((-0.5 * math.sqrt(3), 1.5 * math.sqrt(3)))


def test_ridge_directions_are_the_scale_direction_and_two_orthonormal_ones() -> None:
    c = np.array([1.2, 0.3, 0.6])
    d = ridge_directions(c)
    np.testing.assert_allclose(d[0], c / np.linalg.norm(c))
    np.testing.assert_allclose(d @ d.T, np.eye(3), atol=1e-12)
    with pytest.raises(ValueError, match="scale direction"):
        ridge_directions(np.zeros(3))


def test_start_points_are_the_inset_corners_then_random_inside() -> None:
    points = start_points(6, seed=0)
    assert points[:4].tolist() == [[0.1, 0.1], [0.9, 0.9], [0.1, 0.9], [0.9, 0.1]]
    assert points.shape == (6, 2) and np.all((points[4:] > 0.05) & (points[4:] < 0.95))
    assert start_points(2, seed=0).tolist() == [[0.1, 0.1], [0.9, 0.9]]


@pytest.mark.parametrize(
    ("changes", "field"),
    [({"noise_episodes": 11}, "noise_episodes"), ({"noise_levels": (0.0, 1.5)}, "noise_levels"),
     ({"noise_levels": (0.1, 0.1)}, "noise_levels"), ({"noise_levels": ()}, "noise_levels"),
     ({"episodes": 0}, "episodes"), ({"path_lr": 0.0}, "path_lr"), ({"contour_grid": 2}, "contour_grid"),
     ({"steps": 1000, "estimator": EstimatorConfig(window=3000)}, "steps"),
     ({"steps": 49}, "steps (--steps) = 49: every agent gives one sample per step")],
)
def test_config_names_the_bad_field(changes: dict[str, object], field: str) -> None:
    with pytest.raises(ValueError, match=re.escape(f"accuracy.{field}")):
        AccuracyConfig(**changes)


def test_the_noise_table_takes_three_episodes_or_all_unless_told() -> None:
    """A library call's config needs no noise_episodes: it resolves to min(3, episodes), as the CLI's default."""
    config = AccuracyConfig(episodes=2)
    assert config.noise_episodes == 2
    assert AccuracyConfig().noise_episodes == AccuracyConfig(episodes=7).noise_episodes == DEFAULT_NOISE_EPISODES == 3
    assert replace(config, steps=100).noise_episodes == 2
    frames = [_estimates(TRUTH, C_HAT, noise_std=s, episode=e) for s in (0.0, 0.1) for e in (0, 1)]
    table = noise_table(pd.concat(frames), SPACE, config)
    assert table["episodes"].tolist() == [2, 2] and table["n_vehicles"].tolist() == [6, 6]
    recs, _ = record_episodes(small_policy(), ENV, replace(config, steps=50), progress=False)
    assert len(recs) == 2


# --------------------------------------------------------------------------------------------------------
# End to end on a tiny setting (real SUMO, a random actor)

ENV = EnvConfig(n_agents=6, episode_steps=300)
TINY = AccuracyConfig(
    episodes=2, noise_episodes=1, steps=300, noise_levels=(0.1, 0.0), contour_grid=7, path_starts=2,
    path_iterations=5, estimator=EstimatorConfig(iterations=15, restarts=1),
)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[AccuracyResult, Path]:
    out = tmp_path_factory.mktemp("accuracy")
    return run_accuracy(small_policy(), ENV, TINY, out, progress=False), out


def test_run_writes_every_file_and_nothing_else(tiny_run: tuple[AccuracyResult, Path]) -> None:
    result, out = tiny_run
    assert sorted(p.name for p in out.iterdir()) == sorted(FILES.values())
    assert {k: p.name for k, p in result.files.items()} == FILES


def test_run_tables_have_their_columns_and_rows(tiny_run: tuple[AccuracyResult, Path]) -> None:
    _, out = tiny_run
    estimates = pd.read_csv(out / FILES["estimates"])
    assert {"noise_std", "episode", "vehicle_id", "c1", "true_c1", "c1_se", "direction_error_deg"} <= set(estimates)
    # The lowest level on both episodes, the other on the first only; 6 agents each.
    assert estimates.groupby("noise_std").size().to_dict() == {0.0: 12, 0.1: 6}
    table = pd.read_csv(out / FILES["table"])
    assert table["noise_std"].tolist() == [0.0, 0.1]
    assert {"accuracy_pct", "paper_accuracy_pct", "mae_c2", "direction_accuracy_pct", "direction_mae",
            "accuracy_c2_high_pct", "coverage_2se_pct"} <= set(table)
    assert set(pd.read_csv(out / FILES["paths"])["iteration"]) == set(range(TINY.path_iterations + 1))
    assert len(pd.read_csv(out / FILES["contours"])) == 3 * TINY.contour_grid**2
    assert set(pd.read_csv(out / FILES["ridge"])["direction"]) == {"scale", "across 1", "across 2"}
    assert set(pd.read_csv(out / FILES["vs_truth"])["component"]) == {"c1", "c2", "c3"}
    # the noise level is the one the estimates were made at: the same agents, other estimates
    first = estimates[estimates["episode"] == estimates["episode"].min()].set_index(["noise_std", "vehicle_id"])
    clean, noisy = first.loc[0.0, ["c1", "c2", "c3"]], first.loc[0.1, ["c1", "c2", "c3"]]
    assert list(clean.index) == list(noisy.index) and not np.allclose(clean.to_numpy(), noisy.to_numpy())


def _spec_accuracy(rows: pd.DataFrame) -> tuple[float, float]:
    """SPEC §8 by hand from the estimates file, C = [0, 2]^3: 100 (1 - mean |c_hat - c| / 2), and the same of the
    unit vectors c/|c| over a width of 1 (C's components lie on one side of 0), over the rows with a direction."""
    est = rows[["c1", "c2", "c3"]].to_numpy()
    true = rows[["true_c1", "true_c2", "true_c3"]].to_numpy()
    norms = np.linalg.norm(est, axis=1, keepdims=True), np.linalg.norm(true, axis=1, keepdims=True)
    directed = ((norms[0] > 0) & (norms[1] > 0))[:, 0]  # the zero vector has no direction: left out
    unit_error = np.abs(est[directed] / norms[0][directed] - true[directed] / norms[1][directed])
    return 100 * (1 - np.abs(est - true).mean() / 2), 100 * (1 - unit_error.mean())


def test_run_accuracies_are_the_spec_formula_of_the_estimates_it_wrote(tiny_run: tuple[AccuracyResult, Path]) -> None:
    """Table C's row of a noise level holds the accuracy of that level's estimates over the first noise_episodes
    episodes, Figure B's over every episode of the lowest level (their values computed here from the file)."""
    result, out = tiny_run
    estimates = pd.read_csv(out / FILES["estimates"])
    for row in result.table:
        level = estimates[(estimates["noise_std"] == row["noise_std"]) & (estimates["episode"] < TINY.noise_episodes)]
        assert row["n_vehicles"] == len(level) == 6
        assert (row["accuracy_pct"], row["direction_accuracy_pct"]) == pytest.approx(_spec_accuracy(level), abs=1e-9)
    lowest = estimates[estimates["noise_std"] == 0.0]
    assert result.all_episodes["accuracy_pct"] == pytest.approx(_spec_accuracy(lowest)[0], abs=1e-9)
    assert result.all_episodes["n_vehicles"] == 12
    assert result.contour_vehicle == "agent_0"
    assert "paper %" in result.text


def test_recorded_episodes_give_every_agent_every_step_and_fresh_characters_in_c() -> None:
    config = AccuracyConfig(episodes=2, noise_episodes=1, steps=50, seed=3)
    recs, meta = record_episodes(small_policy(), ENV, config, progress=False)
    assert len(recs) == 2 and meta.n_lanes == 3 and meta.dt_s == pytest.approx(0.1)
    drawn = []
    for rec in recs:
        agents = rec.is_agent
        assert sorted(np.asarray(rec.vehicle_ids)[agents]) == sorted(f"agent_{i}" for i in range(6))
        assert rec.obs_phys.shape[:2] == (51, len(rec.vehicle_ids)) and rec.proto.shape[0] == 50
        assert np.isfinite(rec.obs_phys[:, agents]).all() and np.isfinite(rec.proto[:, agents]).all()  # 50 each
        chars = rec.characters[agents]
        assert SPACE.contains(chars).all() and len(np.unique(chars, axis=0)) == 6  # uniform in C: all distinct
        assert (rec.v_target_mps[agents] == 3.5).all()  # random characters keep the env's v*
        drawn.append(chars)
    assert not np.isin(drawn[0], drawn[1]).any()  # each episode draws its own
    again, _ = record_episodes(small_policy(), ENV, config, progress=False)
    for first, second in zip(recs, again, strict=True):  # the seed fixes them
        np.testing.assert_array_equal(first.characters, second.characters)
    other, _ = record_episodes(small_policy(), ENV, replace(config, seed=4), progress=False)
    assert not np.isin(other[0].characters[other[0].is_agent], drawn[0]).any()


def test_contour_agent_beyond_the_agents_is_refused_before_any_work(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"accuracy\.contour_agent"):
        run_accuracy(small_policy(), ENV, AccuracyConfig(contour_agent=6), tmp_path, progress=False)


def test_an_interrupted_run_resumes_after_its_finished_estimates(tiny_run: tuple[AccuracyResult, Path],
                                                                 tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                                                 ) -> None:
    estimate = accuracy_module._estimate_episode
    calls = []

    def interrupted(*args: Any, **kwargs: Any) -> pd.DataFrame:
        calls.append(args[3])  # the episode
        if len(calls) == 2:
            raise KeyboardInterrupt
        return estimate(*args, **kwargs)

    monkeypatch.setattr(accuracy_module, "_estimate_episode", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_accuracy(small_policy(), ENV, TINY, tmp_path, progress=False)
    assert (tmp_path / ".accuracy_progress.jsonl").exists()  # the first estimate is kept
    calls.clear()
    monkeypatch.setattr(accuracy_module, "_estimate_episode", lambda *a, **k: calls.append(a[3]) or estimate(*a, **k))
    run_accuracy(small_policy(), ENV, TINY, tmp_path, progress=False)
    assert len(calls) == 2  # of 3 estimates (1 episode at noise 0.1, 2 at 0), only the 2 not yet done
    _, straight = tiny_run
    name = FILES["estimates"]
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / name), pd.read_csv(straight / name))
    assert not (tmp_path / ".accuracy_progress.jsonl").exists()
