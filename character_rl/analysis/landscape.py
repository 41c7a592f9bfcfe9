"""Figure A's data: the log-likelihood landscape of one target vehicle's character (the SPEC §8 NLL per sample).

Over each pair of components, the third fixed at its true value: the log-likelihood on a grid, and Adam paths of
the same objective inside that plane from several starting points. Along the scale ray ``alpha * c`` through the
truth, against two directions across it: the profile that shows the scale ridge of SPEC §8.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from character_rl.env.layout import CharacterSpace
from character_rl.inference.estimator import EstimatorConfig
from character_rl.inference.likelihood import negative_log_likelihood
from character_rl.inference.samples import TargetSamples, samples_from_trajectories
from character_rl.rl.policy import Policy
from character_rl.trajectories.drive import Recording
from character_rl.trajectories.schema import CHARACTER_COLUMNS, TrajectoryMeta
from character_rl.trajectories.table import recordings_frame

if TYPE_CHECKING:
    from character_rl.analysis.accuracy import AccuracyConfig

PAIRS: tuple[tuple[int, int], ...] = ((0, 1), (0, 2), (1, 2))
RIDGE_DIRECTIONS: tuple[str, ...] = ("scale", "across 1", "across 2")
_GRID_ROWS_PER_CHUNK = 1 << 17  # (character x sample) rows per forward pass of the contour grid


def pair_name(pair: tuple[int, int]) -> str:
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
        frames.append(pd.DataFrame({"pair": pair_name((a, b)), "x": x.ravel(), "y": y.ravel(),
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
        "pair": np.array([pair_name(pair) for pair in PAIRS])[p.ravel()], "start": s.ravel(),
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


def check_contour_agent(config: AccuracyConfig, n_agents: int) -> None:
    if config.contour_agent >= n_agents:
        raise ValueError(f"accuracy.contour_agent must be < the number of learning agents ({n_agents}), "
                         f"got {config.contour_agent}")


def likelihood_landscape(policy: Policy, rec: Recording, meta: TrajectoryMeta, config: AccuracyConfig,
                         progress: bool = True) -> Landscape:
    """Figure A's data for learning agent ``config.contour_agent`` of the noise-free recording ``rec``."""
    agents = [v for v, is_agent in zip(rec.vehicle_ids, rec.is_agent, strict=True) if is_agent]
    check_contour_agent(config, len(agents))
    vehicle = agents[config.contour_agent]
    target = samples_from_trajectories(recordings_frame([rec], meta), meta, config.estimator, episode=0,
                                       vehicle_ids=[vehicle], route_inputs=policy.route_inputs)
    return Landscape(vehicle, target.truth[0], likelihood_grid(policy, target, config),
                     optimisation_paths(policy, target, config, progress), ridge_profile(policy, target, config))
