"""Accuracy metrics of character estimates against the truth: paper Table 1 (table C) and figure B's bins.

Accuracy (SPEC §8) is ``100 (1 - mean |c_hat - c| / (c_max - c_min))`` over vehicles and components, the MAE in
character units (:mod:`character_rl.inference.export` computes both for the infer summary too). The direction
``u = c / |c|`` gets the same: its MAE ``mean |u_hat - u|`` over vehicles and components, its accuracy by the same
formula with the width of the components' range (1 where C lies on one side of 0 in that component, else 2), and
the mean angle between ``c_hat`` and ``c`` (degrees); a vehicle whose c or c_hat is the zero vector has no
direction and is left out of the three. The standard errors' calibration is the share of components, among those
with a finite se, whose truth lies within +-2 se of the estimate.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from character_rl.env.layout import CharacterSpace
from character_rl.inference.export import accuracy_percent, coverage_percent, direction_error_deg, frame_arrays
from character_rl.trajectories.schema import CHARACTER_COLUMNS

if TYPE_CHECKING:
    from character_rl.analysis.accuracy import AccuracyConfig

PAPER_TABLE1: dict[float, float] = {0.01: 99.6, 0.05: 98.3, 0.1: 91.8, 0.2: 81.1, 0.3: 69.5}
"""The paper's Table 1: inference accuracy (%) against the observation-noise std."""


def estimate_and_truth(estimates: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """The estimates and the truths [n, 3] of a characters table, as :func:`frame_arrays` gives them."""
    return frame_arrays(estimates, "estimate"), frame_arrays(estimates, "truth")


def unit_vectors(c: np.ndarray) -> np.ndarray:
    """``c / |c|`` per row of ``c`` [n, 3]; NaN rows for the zero vector."""
    norm = np.linalg.norm(c, axis=1, keepdims=True)
    return np.where(norm > 0, c / np.where(norm > 0, norm, 1.0), np.nan)


def direction_errors(c_hat: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``|c_hat/|c_hat| - c/|c||`` per component [m, 3], over the m rows where both vectors are known and not
    zero (the zero vector has no direction: its rows are left out)."""
    u_hat, u = unit_vectors(np.asarray(c_hat, dtype=np.float64)), unit_vectors(np.asarray(truth, dtype=np.float64))
    known = np.isfinite(u_hat).all(axis=1) & np.isfinite(u).all(axis=1)
    return np.abs(u_hat[known] - u[known])


def direction_mae(c_hat: np.ndarray, truth: np.ndarray) -> float:
    """MAE of the unit vectors c/|c| over rows and components (:func:`direction_errors`); NaN if no row has one."""
    err = direction_errors(c_hat, truth)
    return float(err.mean()) if err.size else float("nan")


def direction_accuracy_percent(c_hat: np.ndarray, truth: np.ndarray, space: CharacterSpace) -> float:
    """SPEC §8 accuracy of the unit vectors c/|c|: each component's error (:func:`direction_errors`) over the
    width of its range (1 where C's component lies on one side of 0, else 2); NaN if no row has a direction."""
    err = direction_errors(c_hat, truth)
    if not err.size:
        return float("nan")
    width = np.where((space.low_array >= 0) | (space.high_array <= 0), 1.0, 2.0)
    return float(100.0 * (1.0 - np.mean(err / width)))


def _mean(values: np.ndarray) -> float:
    """Mean of the finite values; NaN if there are none."""
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else float("nan")


def accuracy_metrics(c_hat: np.ndarray, truth: np.ndarray, se: np.ndarray, space: CharacterSpace,
                     weak_c2_from: float) -> dict[str, float]:
    """Accuracy (%) and MAE for c and its direction, the weak region c2 >= ``weak_c2_from`` alone, and the
    +-2 se calibration of estimates ``c_hat`` [n, 3] with standard errors ``se`` against ``truth``."""
    err = np.abs(c_hat - truth)
    high = truth[:, 1] >= weak_c2_from
    return {
        "n_vehicles": len(truth),
        "accuracy_pct": accuracy_percent(c_hat, truth, space),
        "mae": _mean(err.ravel()),
        **{f"mae_{name}": _mean(err[:, k]) for k, name in enumerate(CHARACTER_COLUMNS)},
        "direction_accuracy_pct": direction_accuracy_percent(c_hat, truth, space),
        "direction_mae": direction_mae(c_hat, truth),
        "direction_error_deg": _mean(direction_error_deg(c_hat, truth)),
        "n_c2_high": int(high.sum()),
        "accuracy_c2_high_pct": accuracy_percent(c_hat[high], truth[high], space),
        "mae_c2_high": _mean(err[high, 1]),
        "coverage_2se_pct": coverage_percent(err, se),
        "se_finite_pct": float(100.0 * np.isfinite(se).mean()) if se.size else float("nan"),
    }


def metrics_of(estimates: pd.DataFrame, space: CharacterSpace, weak_c2_from: float) -> dict[str, float]:
    return accuracy_metrics(*estimate_and_truth(estimates), frame_arrays(estimates, "se"), space, weak_c2_from)


def episode_standard_error(estimates: pd.DataFrame, space: CharacterSpace) -> float:
    """Standard error (percentage points) of the accuracy: the std (ddof 1) of the per-episode accuracies
    over sqrt(episodes). Episodes, not vehicles, are the independent draws: the vehicles of one episode share
    its traffic and its own-speed noise level. NaN with fewer than two episodes."""
    per_episode = [accuracy_percent(*estimate_and_truth(group), space) for _, group in estimates.groupby("episode")]
    if len(per_episode) < 2:
        return float("nan")
    return float(np.std(per_episode, ddof=1) / math.sqrt(len(per_episode)))


def noise_table(estimates: pd.DataFrame, space: CharacterSpace, config: AccuracyConfig) -> pd.DataFrame:
    """Table C: one row per noise level over the first ``noise_episodes`` episodes, with the paper's value and
    the accuracy's standard error over episodes (``accuracy_se_pct``)."""
    subset = estimates[estimates["episode"] < config.noise_episodes]
    rows = [
        {"noise_std": s, "episodes": config.noise_episodes, "paper_accuracy_pct": PAPER_TABLE1.get(s, float("nan")),
         **metrics_of(group, space, config.weak_c2_from), "accuracy_se_pct": episode_standard_error(group, space)}
        for s, group in subset.groupby("noise_std", sort=True)
    ]
    return pd.DataFrame(rows)


def binned_vs_truth(estimates: pd.DataFrame, space: CharacterSpace, bins: int) -> pd.DataFrame:
    """Figure B: per component and bin of the true value (``bins`` equal bins of C), the count, the mean
    true value, the mean and std (ddof 1; NaN for one estimate) of the estimates."""
    frames = []
    for k, name in enumerate(CHARACTER_COLUMNS):
        edges = np.linspace(space.low[k], space.high[k], bins + 1)
        true = estimates[f"true_{name}"].to_numpy(dtype=np.float64)
        which = np.clip(np.searchsorted(edges, true, side="right") - 1, 0, bins - 1)
        stats = (pd.DataFrame({"bin": which, "true": true, "est": estimates[name].to_numpy(dtype=np.float64)})
                 .groupby("bin").agg(n=("est", "size"), true_mean=("true", "mean"), est_mean=("est", "mean"),
                                     est_std=("est", "std")).reset_index())
        stats.insert(0, "component", name)
        stats.insert(2, "bin_low", edges[stats["bin"]])
        stats.insert(3, "bin_high", edges[stats["bin"] + 1])
        frames.append(stats)
    return pd.concat(frames, ignore_index=True)


def format_table(table: pd.DataFrame, weak_c2_from: float) -> str:
    """Table C as text: accuracy for c and its direction, paper's value, MAE of c (all, per component) and of
    the direction, the weak region c2 >= ``weak_c2_from`` and calibration; "-" where there is no value (the
    paper has none, one episode gives no standard error, no vehicle lies in the weak region...)."""
    weak = f"c2>={weak_c2_from:g} %"
    lines = [f"{'noise':>6} {'n':>4} {'acc %':>7} {'+-se':>5} {'paper %':>8} {'dir %':>7} {'angle':>6} {'MAE':>6} "
             f"{'c1':>6} {'c2':>6} {'c3':>6} {'dir MAE':>7} {weak:>10} {'in 2se %':>9}"]

    def cell(value: Any, width: int, digits: int) -> str:  # "-" where there is no value (NaN)
        return f"{'-':>{width}}" if math.isnan(value) else f"{value:>{width}.{digits}f}"

    for r in table.itertuples():
        lines.append(f"{r.noise_std:>6.2f} {r.n_vehicles:>4d} {r.accuracy_pct:>7.2f} {cell(r.accuracy_se_pct, 5, 2)} "
                     f"{cell(r.paper_accuracy_pct, 8, 1)} "
                     f"{r.direction_accuracy_pct:>7.2f} {r.direction_error_deg:>6.2f} {r.mae:>6.3f} {r.mae_c1:>6.3f} "
                     f"{r.mae_c2:>6.3f} {r.mae_c3:>6.3f} {cell(r.direction_mae, 7, 4)} "
                     f"{cell(r.accuracy_c2_high_pct, 10, 2)} {cell(r.coverage_2se_pct, 9, 1)}")
    return "\n".join(lines)
