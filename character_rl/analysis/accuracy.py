"""Character-inference accuracy: appendix I Figure 8 (A contours, B estimate vs truth) and paper Table 1.

One set of rollouts feeds everything: ``episodes`` episodes of ``steps`` steps with the learning agents'
characters drawn uniformly from C (the same draws and SUMO seeds as ``record_rollouts`` with the same seed),
recorded once without noise. Observation noise is then added per level by the recorder's own model
(:func:`character_rl.inference.record.recordings_frame`: Gaussian noise of std ``noise_std`` on the scaled
observations, observed actions from the true motion), with the same random draws at every level, so the
levels differ by the noise scale alone. Each (level, episode) is estimated by
:func:`character_rl.pipeline.infer_characters` with ``AccuracyConfig.estimator``, for the agents only.

* A (``accuracy_contours.png``, ``accuracy_contours.csv``, ``accuracy_paths.csv``, ``accuracy_ridge.csv``):
  the log-likelihood per sample of one target vehicle (noise-free) over each pair of components, the third
  fixed at its true value, with Adam paths of the same objective (SPEC §8 NLL) inside that plane from
  several starting points; a fourth panel shows the profile along the scale ray ``alpha * c`` through the
  truth against two directions across it: the scale ridge of SPEC §8.
* B (``accuracy_vs_truth.png``, ``accuracy_vs_truth.csv``): estimate against truth per component at the lowest
  noise level over all episodes, binned by the true value: bin mean with +-3 std bars, the identity line.
* C (``accuracy_table.csv``, ``accuracy_vs_noise.png``): per noise level, over the first ``noise_episodes``
  episodes, the metrics of :func:`accuracy_metrics` beside the paper's Table 1.
  ``accuracy_estimates.csv`` holds every estimate behind B and C.

Metrics. Accuracy (SPEC §8) ``100 (1 - mean |c_hat - c| / (c_max - c_min))`` over vehicles and components;
MAE in character units. The direction ``u = c / |c|`` gets the same: its MAE ``mean |u_hat - u|`` over vehicles
and components, its accuracy by the same formula with the width of the components' range (1 where C lies on one
side of 0 in that component, else 2; so for C = [0, 2]^3 the direction MAE is 1 - accuracy / 100), and the mean
angle between ``c_hat`` and ``c`` (degrees). A vehicle whose c or c_hat is the zero vector has no direction and
is left out of the three. The standard errors' calibration is the share of components, among those
with a finite se, whose truth lies within +-2 se of the estimate.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from character_rl.atomic import pyplot, save_figure
from character_rl.env.core import EnvConfig
from character_rl.env.layout import CharacterSpace
from character_rl.inference.estimator import EstimatorConfig, TargetSamples, samples_from_trajectories
from character_rl.inference.export import accuracy_percent, coverage_percent, direction_error_deg, frame_arrays
from character_rl.inference.likelihood import negative_log_likelihood
from character_rl.inference.record import recordings_frame
from character_rl.inference.schema import CHARACTER_COLUMNS, TrajectoryMeta
from character_rl.inference.smoothing import SmootherConfig, smooth_trajectories
from character_rl.joblog import JobLog, fingerprint
from character_rl.paths import output_folder
from character_rl.pipeline import (
    RolloutSpec,
    check_scenario_fits,
    infer_characters,
    record_recordings,
    write_csv,
)
from character_rl.rl.policy import Policy, torch_threads
from character_rl.rl.rollout import Recording

PAPER_TABLE1: dict[float, float] = {0.01: 99.6, 0.05: 98.3, 0.1: 91.8, 0.2: 81.1, 0.3: 69.5}
"""The paper's Table 1: inference accuracy (%) against the observation-noise std."""
PAIRS: tuple[tuple[int, int], ...] = ((0, 1), (0, 2), (1, 2))
RIDGE_DIRECTIONS: tuple[str, ...] = ("scale", "across 1", "across 2")
FILES: dict[str, str] = {
    "estimates": "accuracy_estimates.csv",
    "table": "accuracy_table.csv",
    "vs_truth": "accuracy_vs_truth.csv",
    "contours": "accuracy_contours.csv",
    "paths": "accuracy_paths.csv",
    "ridge": "accuracy_ridge.csv",
    "contours_png": "accuracy_contours.png",
    "vs_truth_png": "accuracy_vs_truth.png",
    "vs_noise_png": "accuracy_vs_noise.png",
}
_GRID_ROWS_PER_CHUNK = 1 << 17  # (character x sample) rows per forward pass of the contour grid
_CURVATURE_WARNING = "character inference: the curvature"


@dataclass(frozen=True)
class AccuracyConfig:
    """What the accuracy run does. Steps are of the env's step length (0.1 s); characters in C's units.

    The lowest of ``noise_levels`` (std on the scaled observations) is estimated on all ``episodes``
    (figure B); every level, for the table, on the first ``noise_episodes``. ``bins``: bins of the true
    value per component in figure B. ``weak_c2_from``: the low edge of the region c2 >= 1.2 where the paper
    reports inference trouble (SPEC §1), reported apart. ``contour_agent``: which learning agent of episode 0
    figure A shows (position among the agents); ``contour_grid`` points per axis; ``path_starts`` Adam paths per
    panel of ``path_iterations`` steps, learning rate ``path_lr`` (character units) on a cosine schedule.
    ``torch_threads`` while estimating: None = as many as torch has when the run starts.
    ``smoother``: if set, every noise level's table goes through
    :func:`character_rl.inference.smoothing.smooth_trajectories` before the estimate (None: raw observations);
    the recordings name the neighbours, so with ``SmootherConfig(scene=True)`` (the default) the states are
    pooled over the scene (:mod:`character_rl.inference.scene`). With ``SmootherConfig(scene=False)`` give the
    estimator ``cap_margin_std = PER_VEHICLE_CAP_MARGIN_STD`` (:mod:`~character_rl.inference.estimator`), as
    ``character-rl accuracy --smooth vehicle`` does.

    ``steps`` (3000) gives every agent the paper's N = 3000 samples (appendix C.2).

    Cost: the estimator's time grows with agents x ``steps`` x (``episodes`` + ``noise_episodes`` x the
    other levels). With ``episodes = noise_episodes = 6`` and the scene-pooled smoother, 11 minutes for a policy
    with 12 learning agents (+ 9 background cars) on 2 threads (2026-12-17).
    """

    episodes: int = 10
    noise_episodes: int = 3
    steps: int = 3000
    noise_levels: tuple[float, ...] = (0.0, 0.01, 0.05, 0.1, 0.2, 0.3)
    bins: int = 8
    weak_c2_from: float = 1.2
    contour_agent: int = 0
    contour_grid: int = 41
    path_starts: int = 4
    path_iterations: int = 300
    path_lr: float = 0.05
    torch_threads: int | None = None
    seed: int = 0
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    smoother: SmootherConfig | None = None

    def __post_init__(self) -> None:
        minimum = {"episodes": 1, "noise_episodes": 1, "steps": 2, "bins": 1, "contour_agent": 0,
                   "contour_grid": 3, "path_starts": 1, "path_iterations": 1, "torch_threads": 1}
        for name, low in minimum.items():
            value = getattr(self, name)
            if value is None and name == "torch_threads":
                continue
            if int(value) != value or value < low:
                raise ValueError(f"accuracy.{name} must be an integer >= {low}, got {value}")
        if self.noise_episodes > self.episodes:
            raise ValueError(f"accuracy.noise_episodes ({self.noise_episodes}) must not exceed episodes "
                             f"({self.episodes})")
        levels = self.noise_levels
        if not levels or len(set(levels)) != len(levels) or not all(0 <= s <= 1 for s in levels):
            raise ValueError(f"accuracy.noise_levels must be distinct values in [0, 1], got {levels}")
        if not self.path_lr > 0:
            raise ValueError(f"accuracy.path_lr must be > 0, got {self.path_lr}")
        if self.steps < (need := self.estimator.min_samples):
            raise ValueError(f"accuracy.steps (--steps) = {self.steps}: every agent gives one sample per step and the "
                             f"estimator needs at least {need} per vehicle; give --steps {need} or more")
        if (window := self.estimator.window) is not None and window > self.steps:
            raise ValueError(f"estimator.window (--window) = {window} exceeds accuracy.steps ({self.steps}), the "
                             f"samples each agent gives: give --window {self.steps} or less, or leave it out")

    @property
    def levels(self) -> tuple[float, ...]:
        """The noise levels in ascending order."""
        return tuple(sorted(self.noise_levels))


# --------------------------------------------------------------------------------------------------------
# Rollouts and estimates


def record_episodes(policy: Policy, env: EnvConfig, config: AccuracyConfig,
                    progress: bool = True) -> tuple[list[Recording], TrajectoryMeta]:
    """Drive ``config.episodes`` noise-free episodes with random characters."""
    spec = RolloutSpec(episodes=config.episodes, steps=config.steps, seed=config.seed)
    return record_recordings(policy, env, spec, progress)


def _estimate_episode(policy: Policy, frame: pd.DataFrame, meta: TrajectoryMeta, episode: int,
                      estimator: EstimatorConfig) -> pd.DataFrame:
    """The agents' estimates of one episode (flat-curvature warnings are left to the se columns)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_CURVATURE_WARNING)
        return infer_characters(policy, frame[frame["episode"] == episode], meta, estimator, agents_only=True,
                                progress=False)


def estimate_noise_levels(policy: Policy, recs: Sequence[Recording], meta: TrajectoryMeta, config: AccuracyConfig,
                          progress: bool = True, log: JobLog | None = None) -> pd.DataFrame:
    """One row per (noise level, episode, agent): estimate, se, truth, abs error, direction error (deg). With
    ``log``, the (level, episode) estimates finished before an interrupt are taken from it and each new one is
    added as it ends."""
    levels = config.levels
    counts = [len(recs) if i == 0 else config.noise_episodes for i in range(len(levels))]
    done = {} if log is None else log.done
    frames = []
    with tqdm(total=sum(counts), desc="character inference", unit="episode", disable=not progress) as bar:
        for noise_std, count in zip(levels, counts, strict=True):
            keys = [JobLog.key(noise_std, episode) for episode in range(count)]
            if any(key not in done for key in keys):
                table = recordings_frame(recs[:count], meta, noise_std, config.seed)
                if config.smoother is not None:
                    table = smooth_trajectories(table, meta, config.smoother)
            for episode, key in enumerate(keys):
                if key not in done:
                    bar.set_postfix(noise=noise_std, episode=episode, refresh=False)
                    est = _estimate_episode(policy, table, meta, episode, config.estimator)
                    est.insert(0, "episode", episode)
                    est.insert(0, "noise_std", noise_std)
                    done[key] = {"rows": est.to_dict(orient="records")}
                    if log is not None:
                        log.add(key, done[key])
                frames.append(pd.DataFrame(done[key]["rows"]))
                bar.update()
    estimates = pd.concat(frames, ignore_index=True)
    estimates["direction_error_deg"] = direction_error_deg(*_estimate_and_truth(estimates))
    return estimates


def _estimate_and_truth(estimates: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    return frame_arrays(estimates, "estimate"), frame_arrays(estimates, "truth")


# --------------------------------------------------------------------------------------------------------
# Metrics (table C, figure B)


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


def _metrics_of(estimates: pd.DataFrame, space: CharacterSpace, weak_c2_from: float) -> dict[str, float]:
    return accuracy_metrics(*_estimate_and_truth(estimates), frame_arrays(estimates, "se"), space, weak_c2_from)


def episode_standard_error(estimates: pd.DataFrame, space: CharacterSpace) -> float:
    """Standard error (percentage points) of the accuracy: the std (ddof 1) of the per-episode accuracies
    over sqrt(episodes). Episodes, not vehicles, are the independent draws: the vehicles of one episode share
    its traffic and its own-speed noise level. NaN with fewer than two episodes."""
    per_episode = [accuracy_percent(*_estimate_and_truth(group), space) for _, group in estimates.groupby("episode")]
    if len(per_episode) < 2:
        return float("nan")
    return float(np.std(per_episode, ddof=1) / math.sqrt(len(per_episode)))


def noise_table(estimates: pd.DataFrame, space: CharacterSpace, config: AccuracyConfig) -> pd.DataFrame:
    """Table C: one row per noise level over the first ``noise_episodes`` episodes, with the paper's value and
    the accuracy's standard error over episodes (``accuracy_se_pct``)."""
    subset = estimates[estimates["episode"] < config.noise_episodes]
    rows = [
        {"noise_std": s, "episodes": config.noise_episodes, "paper_accuracy_pct": PAPER_TABLE1.get(s, float("nan")),
         **_metrics_of(group, space, config.weak_c2_from), "accuracy_se_pct": episode_standard_error(group, space)}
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


# --------------------------------------------------------------------------------------------------------
# Figure A: the likelihood landscape of one target


def _pair_name(pair: tuple[int, int]) -> str:
    return f"{CHARACTER_COLUMNS[pair[0]]}-{CHARACTER_COLUMNS[pair[1]]}"


def nll_per_sample(policy: Policy, c: np.ndarray, target: TargetSamples, estimator: EstimatorConfig) -> np.ndarray:
    """The SPEC §8 NLL per sample of the (single) target vehicle at each character of ``c`` [M, 3], [M]."""
    n = int(target.samples.n_samples[0])
    chunk = max(1, _GRID_ROWS_PER_CHUNK // target.samples.mask.shape[1])
    out = []
    with torch.no_grad():
        for start in range(0, len(c), chunk):
            block = torch.tensor(c[start : start + chunk], dtype=torch.float32).unsqueeze(-2)  # [m, 1, 3]
            nll = negative_log_likelihood(policy.actor, block, target.samples, policy.character_space,
                                          estimator.sigma, estimator.cap_tol)
            out.append(nll[:, 0].numpy() / n)
    return np.concatenate(out).astype(np.float64)


def likelihood_grid(policy: Policy, target: TargetSamples, config: AccuracyConfig) -> pd.DataFrame:
    """Log-likelihood per sample on a grid over each pair of components (the third at its truth), long."""
    space, truth = policy.character_space, target.truth[0]
    frames = []
    for a, b in PAIRS:
        x, y = np.meshgrid(np.linspace(space.low[a], space.high[a], config.contour_grid),
                           np.linspace(space.low[b], space.high[b], config.contour_grid))
        c = np.tile(truth, (x.size, 1))
        c[:, a], c[:, b] = x.ravel(), y.ravel()
        ll = -nll_per_sample(policy, c, target, config.estimator)
        frames.append(pd.DataFrame({"pair": _pair_name((a, b)), "x": x.ravel(), "y": y.ravel(),
                                    "log_likelihood_per_sample": ll}))
    return pd.concat(frames, ignore_index=True)


def start_points(n: int, seed: int) -> np.ndarray:
    """``n`` starting points [n, 2] as fractions of C's width in a pair's plane: four inset corners first,
    then uniform random ones."""
    corners = np.array([[0.1, 0.1], [0.9, 0.9], [0.1, 0.9], [0.9, 0.1]])
    extra = np.random.default_rng(seed).uniform(0.05, 0.95, size=(max(0, n - len(corners)), 2))
    return np.concatenate([corners, extra])[:n]


def optimisation_paths(policy: Policy, target: TargetSamples, config: AccuracyConfig,
                       progress: bool = True) -> pd.DataFrame:
    """Adam on the SPEC §8 NLL inside each pair's plane (the third component at its truth) from
    :func:`start_points`, all paths at once; one row per (pair, start, iteration) with the point and its
    log-likelihood per sample. Points are kept inside C by clamping after each step."""
    space = policy.character_space
    index = torch.tensor(PAIRS).unsqueeze(1).expand(len(PAIRS), config.path_starts, 2)
    low, high = (torch.as_tensor(bound, dtype=torch.float32)[index] for bound in (space.low, space.high))
    free = (low + torch.as_tensor(start_points(config.path_starts, config.seed), dtype=torch.float32) * (high - low))
    free.requires_grad_(True)
    base = torch.as_tensor(target.truth[0], dtype=torch.float32).expand(*index.shape[:2], 3)
    optimizer = torch.optim.Adam([free], lr=config.path_lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=config.path_iterations)
    points, nlls = [], []
    n = target.samples.n_samples[0].to(torch.float32)
    for step in tqdm(range(config.path_iterations + 1), desc="likelihood paths", unit="it", disable=not progress):
        nll = negative_log_likelihood(policy.actor, base.scatter(-1, index, free).unsqueeze(-2), target.samples,
                                      space, config.estimator.sigma, config.estimator.cap_tol)[..., 0]
        points.append(free.detach().clone())
        nlls.append(nll.detach() / n)
        if step == config.path_iterations:
            break
        optimizer.zero_grad(set_to_none=True)
        nll.sum().backward()
        optimizer.step()
        schedule.step()
        with torch.no_grad():
            free.copy_(torch.minimum(torch.maximum(free, low), high))
    return _paths_frame(torch.stack(points).numpy(), torch.stack(nlls).numpy())


def _paths_frame(points: np.ndarray, nlls: np.ndarray) -> pd.DataFrame:
    """Long table from points [T, P, S, 2] and NLLs per sample [T, P, S]."""
    t, p, s = np.meshgrid(*(np.arange(k) for k in nlls.shape), indexing="ij")
    return pd.DataFrame({
        "pair": np.array([_pair_name(pair) for pair in PAIRS])[p.ravel()], "start": s.ravel(),
        "iteration": t.ravel(), "x": points[..., 0].ravel(), "y": points[..., 1].ravel(),
        "log_likelihood_per_sample": -nlls.ravel().astype(np.float64),
    })


def ridge_directions(c: np.ndarray) -> np.ndarray:
    """Rows: the scale direction c/|c| and two unit directions orthogonal to it and to each other, [3, 3]."""
    norm = float(np.linalg.norm(c))
    if norm == 0:
        raise ValueError("contour target: c = 0 has no scale direction")
    q, _ = np.linalg.qr(np.column_stack([c / norm, np.eye(3)]))
    return np.vstack([c / norm, q[:, 1], q[:, 2]])


def segment_in_box(c: np.ndarray, d: np.ndarray, space: CharacterSpace) -> tuple[float, float]:
    """The range (t_low, t_high) of t for which ``c + t d`` stays inside C (``c`` inside C)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        to_low, to_high = (space.low_array - c) / d, (space.high_array - c) / d
    lower = np.where(d > 0, to_low, np.where(d < 0, to_high, -np.inf))
    upper = np.where(d > 0, to_high, np.where(d < 0, to_low, np.inf))
    return float(lower.max()), float(upper.min())


def ridge_profile(policy: Policy, target: TargetSamples, config: AccuracyConfig) -> pd.DataFrame:
    """Log-likelihood per sample along the scale ray through the truth and two directions across it, over
    the part of each line inside C; ``t`` is the signed distance from the truth in character units."""
    truth = target.truth[0]
    frames = []
    for name, d in zip(RIDGE_DIRECTIONS, ridge_directions(truth), strict=True):
        t = np.linspace(*segment_in_box(truth, d, policy.character_space), config.contour_grid)
        frame = pd.DataFrame(truth + t[:, None] * d, columns=list(CHARACTER_COLUMNS))
        frame.insert(0, "t", t)
        frame.insert(0, "direction", name)
        frames.append(frame)
    ridge = pd.concat(frames, ignore_index=True)
    c = ridge[list(CHARACTER_COLUMNS)].to_numpy()
    ridge["log_likelihood_per_sample"] = -nll_per_sample(policy, c, target, config.estimator)
    return ridge


@dataclass(frozen=True)
class Landscape:
    """Figure A's data for one target vehicle: grid, paths, ridge profile, the truth [3] and, once known,
    the estimator's estimate [3] from all three components at once."""

    vehicle_id: str
    truth: np.ndarray
    grid: pd.DataFrame
    paths: pd.DataFrame
    ridge: pd.DataFrame
    estimate: np.ndarray | None = None


def _check_contour_agent(config: AccuracyConfig, n_agents: int) -> None:
    if config.contour_agent >= n_agents:
        raise ValueError(f"accuracy.contour_agent must be < the number of learning agents ({n_agents}), "
                         f"got {config.contour_agent}")


def likelihood_landscape(policy: Policy, rec: Recording, meta: TrajectoryMeta, config: AccuracyConfig,
                         progress: bool = True) -> Landscape:
    """Figure A's data for learning agent ``config.contour_agent`` of the noise-free recording ``rec``."""
    agents = [v for v, is_agent in zip(rec.vehicle_ids, rec.is_agent, strict=True) if is_agent]
    _check_contour_agent(config, len(agents))
    vehicle = agents[config.contour_agent]
    target = samples_from_trajectories(recordings_frame([rec], meta), meta, config.estimator, episode=0,
                                       vehicle_ids=[vehicle])
    return Landscape(vehicle, target.truth[0], likelihood_grid(policy, target, config),
                     optimisation_paths(policy, target, config, progress), ridge_profile(policy, target, config))


# --------------------------------------------------------------------------------------------------------
# Figures


def _contour_panel(ax: Any, land: Landscape, pair: tuple[int, int]) -> Any:
    """One pair's log-likelihood contours (levels at quantiles: detail near the maximum) and its paths."""
    name = _pair_name(pair)
    grid = land.grid[land.grid["pair"] == name]
    size = int(np.sqrt(len(grid)))
    x, y, ll = (grid[k].to_numpy().reshape(size, size) for k in ("x", "y", "log_likelihood_per_sample"))
    levels = np.unique(np.quantile(ll, np.linspace(0.0, 1.0, 25)))
    filled = ax.contourf(x, y, ll, levels=levels, cmap="viridis")
    for _, path in land.paths[land.paths["pair"] == name].groupby("start"):
        ax.plot(path["x"], path["y"], color="white", lw=1.2)
        ax.plot(*path[["x", "y"]].iloc[0], "kD", ms=7, label="initial")
        ax.plot(*path[["x", "y"]].iloc[-1], "D", color="red", mec="k", ms=6, zorder=4, label="estimate (path end)")
    a, b = land.truth[pair[0]], land.truth[pair[1]]
    reach = min(x.max() / a if a > 0 else np.inf, y.max() / b if b > 0 else np.inf)
    ax.plot([0.0, reach * a], [0.0, reach * b], "--", color="white", lw=0.8, label="scale line (truth's ratio)")
    ax.plot(a, b, "*", color="yellow", mec="k", ms=16, zorder=3, label="truth")
    fixed = ({0, 1, 2} - set(pair)).pop()
    ax.set_xlabel(CHARACTER_COLUMNS[pair[0]])
    ax.set_ylabel(CHARACTER_COLUMNS[pair[1]])
    ax.set_title(f"{name} ({CHARACTER_COLUMNS[fixed]} = {land.truth[fixed]:.2f}, its truth)")
    return filled


def plot_landscape(land: Landscape, path: Path) -> None:
    """Figure A: three contour panels with the paths (and the estimator's own estimate, projected), and the
    ridge profile."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 4, figsize=(21, 4.8))
    for ax, pair in zip(axes[:3], PAIRS, strict=True):
        fig.colorbar(_contour_panel(ax, land, pair), ax=ax, label="log-likelihood / sample")
        if land.estimate is not None:
            ax.plot(land.estimate[pair[0]], land.estimate[pair[1]], "P", color="red", mec="w", ms=9, zorder=5,
                    label="estimator (3D), projected")
    handles, labels = axes[0].get_legend_handles_labels()
    unique = dict(zip(labels, handles, strict=True))
    axes[0].legend(unique.values(), unique.keys(), loc="lower left", fontsize=8)
    for name, line in land.ridge.groupby("direction", sort=False):
        axes[3].plot(line["t"], line["log_likelihood_per_sample"], label=name)
    axes[3].axvline(0.0, color="k", ls=":", label="truth")
    axes[3].set_xlabel("distance from the truth along the direction (character units)")
    axes[3].set_ylabel("log-likelihood / sample")
    axes[3].set_title("scale ridge: along alpha*c vs across")
    axes[3].legend(fontsize=8)
    c = ", ".join(f"{v:.2f}" for v in land.truth)
    fig.suptitle(f"Log-likelihood of the character of {land.vehicle_id} (true c = ({c})), noise-free; "
                 "paths: Adam inside each plane")
    fig.tight_layout()
    save_figure(fig, path)


def plot_vs_truth(binned: pd.DataFrame, estimates: pd.DataFrame, space: CharacterSpace, path: Path,
                  weak_c2_from: float) -> None:
    """Figure B: estimate vs truth per component, bin means with +-3 std bars, the identity line."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.4))
    for k, (ax, name) in enumerate(zip(axes, CHARACTER_COLUMNS, strict=True)):
        ax.plot(estimates[f"true_{name}"], estimates[name], ".", color="tab:blue", alpha=0.2, ms=4)
        rows = binned[binned["component"] == name]
        ax.errorbar(rows["true_mean"], rows["est_mean"], yerr=3.0 * rows["est_std"].fillna(0.0), fmt="o",
                    color="tab:blue", capsize=3, label="bin mean +-3 std")
        ax.plot([space.low[k], space.high[k]], [space.low[k], space.high[k]], color="tab:orange", label="identity")
        if name == "c2":
            ax.axvline(weak_c2_from, color="grey", ls=":", label=f"c2 = {weak_c2_from} (paper's weak region)")
        mae = np.mean(np.abs(estimates[name] - estimates[f"true_{name}"]))
        width = space.high[k] - space.low[k]
        ax.set_ylim(space.low[k] - 0.5 * width, space.high[k] + 0.5 * width)
        ax.set(xlabel=f"true {name}", ylabel=f"estimated {name}", title=f"{name}: MAE {mae:.3f}")
        ax.legend(fontsize=8, loc="upper left")
        ax.grid(alpha=0.3)
    n_runs = estimates["episode"].nunique()
    noise = ", ".join(f"{v:g}" for v in sorted(pd.unique(estimates["noise_std"])))
    episodes = f"{n_runs} episode{'' if n_runs == 1 else 's'}"
    fig.suptitle(f"Estimated vs true character, {len(estimates)} agents in {episodes}, "
                 f"observation noise std {noise}")
    fig.tight_layout()
    save_figure(fig, path)


def plot_vs_noise(table: pd.DataFrame, path: Path) -> None:
    """Table C as a figure: our accuracy for c and its direction against the paper's Table 1."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.errorbar(table["noise_std"], table["accuracy_pct"], yerr=2 * table["accuracy_se_pct"], fmt="o-", capsize=3,
                label="ours: c (±2 se over episodes)")
    ax.plot(table["noise_std"], table["direction_accuracy_pct"], "s--", color="tab:green",
            label="ours: direction c/|c|")
    ax.plot(list(PAPER_TABLE1), list(PAPER_TABLE1.values()), "^-", color="k", label="paper, Table 1")
    ax.set(xlabel="observation noise std (scaled units)", ylabel="accuracy (%)", title="Inference accuracy vs noise")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)


# --------------------------------------------------------------------------------------------------------
# The job


def format_table(table: pd.DataFrame, weak_c2_from: float) -> str:
    """Table C as text: accuracy for c and its direction, paper's value, MAE of c (all, per component) and of
    the direction, the weak region c2 >= ``weak_c2_from`` and calibration; "-" where there is no value (the
    paper has none, one episode gives no standard error, no vehicle lies in the weak region...)."""
    weak = f"c2>={weak_c2_from:g} %"
    lines = [f"{'noise':>6} {'n':>4} {'acc %':>7} {'+-se':>5} {'paper %':>8} {'dir %':>7} {'angle':>6} {'MAE':>6} "
             f"{'c1':>6} {'c2':>6} {'c3':>6} {'dir MAE':>7} {weak:>10} {'in 2se %':>9}"]

    def cell(value: float, width: int, digits: int) -> str:  # "-" where there is no value (NaN)
        return f"{'-':>{width}}" if math.isnan(value) else f"{value:>{width}.{digits}f}"

    for r in table.itertuples():
        lines.append(f"{r.noise_std:>6.2f} {r.n_vehicles:>4d} {r.accuracy_pct:>7.2f} {cell(r.accuracy_se_pct, 5, 2)} "
                     f"{cell(r.paper_accuracy_pct, 8, 1)} "
                     f"{r.direction_accuracy_pct:>7.2f} {r.direction_error_deg:>6.2f} {r.mae:>6.3f} {r.mae_c1:>6.3f} "
                     f"{r.mae_c2:>6.3f} {r.mae_c3:>6.3f} {cell(r.direction_mae, 7, 4)} "
                     f"{cell(r.accuracy_c2_high_pct, 10, 2)} {cell(r.coverage_2se_pct, 9, 1)}")
    return "\n".join(lines)


def _write_outputs(out: Path, estimates: pd.DataFrame, table: pd.DataFrame, binned: pd.DataFrame,
                   land: Landscape, figure_b: pd.DataFrame, config: AccuracyConfig,
                   space: CharacterSpace) -> dict[str, Path]:
    files = {key: out / name for key, name in FILES.items()}
    for key, frame in (("estimates", estimates), ("table", table), ("vs_truth", binned), ("contours", land.grid),
                       ("paths", land.paths), ("ridge", land.ridge)):
        write_csv(frame, files[key])
    plot_landscape(land, files["contours_png"])
    plot_vs_truth(binned, figure_b, space, files["vs_truth_png"], config.weak_c2_from)
    plot_vs_noise(table, files["vs_noise_png"])
    return files


def run_accuracy(policy: Policy, env: EnvConfig, config: AccuracyConfig | None = None,
                 out: str | Path = "accuracy", progress: bool = True) -> dict[str, Any]:
    """Record, estimate and write figure A, figure B and table C (module docstring) into ``out``.

    Returns ``files`` (name -> path), ``table`` (rows of table C as dicts), ``all_episodes`` (the metrics
    of the lowest noise level over every episode, figure B's data), ``contour_vehicle`` and ``text`` (table C
    as text).
    """
    config = config or AccuracyConfig()
    _check_contour_agent(config, env.n_agents)
    check_scenario_fits(env)  # before the output folder is made
    out = output_folder(out)
    space = policy.character_space
    # Every finished (level, episode) estimate is kept here: run again with the same settings, an interrupted
    # run goes on after them (the recordings are replayed: the same seeds give the same episodes).
    log = JobLog(out / ".accuracy_progress.jsonl", fingerprint(policy.actor.mlp.flat, config=config, env=env))
    if log.done and progress:
        print(f"resuming: {len(log.done)} (noise level, episode) estimate(s) already done in {out}")
    with torch_threads(config.torch_threads or torch.get_num_threads()):
        recs, meta = record_episodes(policy, env, config, progress)
        estimates = estimate_noise_levels(policy, recs, meta, config, progress, log)
        land = likelihood_landscape(policy, recs[0], meta, config, progress)
    figure_b = estimates[estimates["noise_std"] == config.levels[0]]
    own = figure_b[(figure_b["episode"] == 0) & (figure_b["vehicle_id"] == land.vehicle_id)]
    land = replace(land, estimate=own[list(CHARACTER_COLUMNS)].to_numpy(dtype=np.float64)[0])
    table = noise_table(estimates, space, config)
    binned = binned_vs_truth(figure_b, space, config.bins)
    files = _write_outputs(out, estimates, table, binned, land, figure_b, config, space)
    log.remove()
    return {
        "files": files,
        "table": table.to_dict(orient="records"),
        "all_episodes": {"noise_std": config.levels[0], "episodes": config.episodes,
                         **_metrics_of(figure_b, space, config.weak_c2_from)},
        "contour_vehicle": land.vehicle_id,
        "text": format_table(table, config.weak_c2_from),
    }
