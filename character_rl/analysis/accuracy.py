"""The ``accuracy`` command: character-inference accuracy as appendix I Figure 8 (A, B) and paper Table 1 (C).

One set of noise-free rollouts feeds everything: the learning agents' characters drawn uniformly from C (the same
draws and SUMO seeds as ``record_rollouts`` with the same seed). Observation noise is then added per level by the
recorder's own model (:func:`character_rl.trajectories.table.recordings_frame`), with the same random draws at
every level, so the levels differ by the noise scale alone; each (level, episode) is estimated by
:func:`character_rl.inference.infer.infer_characters`, for the agents only. A is one agent's likelihood landscape
(:mod:`~character_rl.analysis.landscape`), B the estimates against the truth at the lowest level over all episodes,
C the metrics per level (:mod:`~character_rl.analysis.metrics`); :data:`FILES` are what it writes
(docs/inference.md says what each holds).
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from character_rl.analysis.landscape import Landscape, check_contour_agent, likelihood_landscape
from character_rl.analysis.metrics import binned_vs_truth, estimate_and_truth, format_table, metrics_of, noise_table
from character_rl.analysis.plots import plot_landscape, plot_vs_noise, plot_vs_truth
from character_rl.atomic import write_csv
from character_rl.cluster import check_backend, completed, session
from character_rl.env.config import EnvConfig
from character_rl.env.layout import CharacterSpace
from character_rl.inference.estimator import EstimatorConfig
from character_rl.inference.export import direction_error_deg
from character_rl.inference.infer import NO_ESTIMATE_COLUMN, estimator_for_states, infer_characters
from character_rl.inference.smoothing import SmootherConfig, smooth_trajectories
from character_rl.joblog import JobLog, fingerprint
from character_rl.paths import output_folder
from character_rl.rl.policy import Policy, torch_threads
from character_rl.scenario import load as load_scenario
from character_rl.trajectories.drive import Recording
from character_rl.trajectories.rollout import RolloutSpec, record_recordings
from character_rl.trajectories.schema import CHARACTER_COLUMNS, TrajectoryMeta
from character_rl.trajectories.table import recordings_frame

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
_CURVATURE_WARNING = "character inference: the curvature"
DEFAULT_NOISE_EPISODES = 3  # episodes in the noise table when AccuracyConfig.noise_episodes is None (at most all)


@dataclass(frozen=True)
class AccuracyConfig:
    """What the accuracy run does. Steps are of the env's step length (0.1 s); characters in C's units.

    The lowest of ``noise_levels`` (std on the scaled observations) is estimated on all ``episodes``
    (figure B); every level, for the table, on the first ``noise_episodes`` (None, the default: resolved on
    construction to ``min(DEFAULT_NOISE_EPISODES, episodes)``, 3 or all). ``bins``: bins of the true value per
    component in figure B. ``weak_c2_from``: the low edge of the region c2 >= 1.2 where the paper
    reports inference trouble (SPEC §1), reported apart. ``contour_agent``: which learning agent of episode 0
    figure A shows (position among the agents); ``contour_grid`` points per axis; ``path_starts`` Adam paths per
    panel of ``path_iterations`` steps, learning rate ``path_lr`` (character units) on a cosine schedule.
    ``torch_threads`` while estimating: None = as many as torch has when the run starts. ``smoother``: if set,
    every noise level's table is smoothed before the estimate (None: raw observations; docs/inference.md says
    which estimator settings go with which smoother). ``auto_cap_margin``: the estimator's ``cap_margin_std`` is
    left to the run, as ``infer`` does (:func:`~character_rl.inference.infer.estimator_for_states`: the per-vehicle
    smoother's states take a margin; False: ``estimator`` as given). ``steps`` (3000) gives every agent the
    paper's N = 3000.
    """

    episodes: int = 10
    noise_episodes: int | None = None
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
    auto_cap_margin: bool = True

    def __post_init__(self) -> None:
        if self.noise_episodes is None and isinstance(self.episodes, int | float):  # a bad one is refused below
            object.__setattr__(self, "noise_episodes", min(DEFAULT_NOISE_EPISODES, self.episodes))
        minimum = {"episodes": 1, "noise_episodes": 1, "steps": 2, "bins": 1, "contour_agent": 0,
                   "contour_grid": 3, "path_starts": 1, "path_iterations": 1, "torch_threads": 1}
        for name, low in minimum.items():
            value = getattr(self, name)
            if value is None and name == "torch_threads":
                continue
            if value is None or int(value) != value or value < low:
                raise ValueError(f"accuracy.{name} must be an integer >= {low}, got {value}")
        if self.noise_count > self.episodes:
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
    def noise_count(self) -> int:
        """``noise_episodes`` as resolved on construction."""
        assert self.noise_episodes is not None
        return self.noise_episodes

    @property
    def states_estimator(self) -> EstimatorConfig:
        """The estimator settings the run uses: ``estimator`` with the per-vehicle smoother's cap margin when
        ``smoother`` smooths each vehicle alone and ``auto_cap_margin`` is set."""
        per_vehicle = self.smoother is not None and not self.smoother.scene
        return estimator_for_states(self.estimator, per_vehicle, self.auto_cap_margin)

    @property
    def levels(self) -> tuple[float, ...]:
        """The noise levels in ascending order."""
        return tuple(sorted(self.noise_levels))


def record_episodes(policy: Policy, env: EnvConfig, config: AccuracyConfig,
                    progress: bool = True) -> tuple[list[Recording], TrajectoryMeta]:
    """Drive ``config.episodes`` noise-free episodes with random characters."""
    spec = RolloutSpec(episodes=config.episodes, steps=config.steps, seed=config.seed)
    return record_recordings(policy, env, spec, progress)


def _estimate_episode(policy: Policy, frame: pd.DataFrame, meta: TrajectoryMeta, episode: int,
                      estimator: EstimatorConfig) -> pd.DataFrame:
    """The agents' estimates of one episode (flat-curvature warnings are left to the se columns); an agent without
    one (a route-input policy's agent none of whose trips ended in the episode) is left out of the metrics."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_CURVATURE_WARNING)
        table = infer_characters(policy, frame[frame["episode"] == episode], meta, estimator, agents_only=True,
                                 progress=False)
    if NO_ESTIMATE_COLUMN not in table:
        return table
    return table[table[NO_ESTIMATE_COLUMN] == ""].drop(columns=NO_ESTIMATE_COLUMN).reset_index(drop=True)


def estimate_noise_levels(policy: Policy, recs: Sequence[Recording], meta: TrajectoryMeta, config: AccuracyConfig,
                          progress: bool = True, log: JobLog | None = None, backend: str = "local") -> pd.DataFrame:
    """One row per (noise level, episode, agent): estimate, se, truth, abs error, direction error (deg). With
    ``log``, the (level, episode) estimates finished before an interrupt are taken from it and each new one is
    added as it ends. ``backend`` "ray" (inside a :func:`character_rl.cluster.session`): each (level, episode)
    estimate a Ray task, on as many torch threads (and CPUs reserved) as this process runs them, so the very same
    estimates (``AccuracyConfig.torch_threads`` 1: tasks of one CPU)."""
    levels = config.levels
    counts = [len(recs) if i == 0 else config.noise_count for i in range(len(levels))]
    done = {} if log is None else log.done
    threads = torch.get_num_threads()  # each estimate's, here or in its Ray task, which reserves as many CPUs
    shared = (policy, meta, config.estimator, threads)
    frames: list[pd.DataFrame] = []
    with tqdm(total=sum(counts), desc="character inference", unit="episode", disable=not progress) as bar:
        for noise_std, count in zip(levels, counts, strict=True):
            keys = [JobLog.key(noise_std, episode) for episode in range(count)]
            todo = [episode for episode, key in enumerate(keys) if key not in done]
            bar.update(count - len(todo))
            if todo:
                table = recordings_frame(recs[:count], meta, noise_std, config.seed)
                if config.smoother is not None:
                    table = smooth_trajectories(table, meta, config.smoother)
                cells = [(noise_std, table[table["episode"] == episode], episode) for episode in todo]
                bar.set_postfix(noise=noise_std, refresh=False)
                with contextlib.closing(completed(estimate_cell, cells, shared, backend, threads)) as results:
                    for i, rows in results:
                        done[keys[todo[i]]] = {"rows": rows}
                        if log is not None:
                            log.add(keys[todo[i]], done[keys[todo[i]]])
                        bar.update()
            frames.extend(pd.DataFrame(done[key]["rows"]) for key in keys)
    estimates = pd.concat(frames, ignore_index=True)
    estimates["direction_error_deg"] = direction_error_deg(*estimate_and_truth(estimates))
    return estimates


def estimate_cell(policy: Policy, meta: TrajectoryMeta, estimator: EstimatorConfig, threads: int, noise_std: float,
                  frame: pd.DataFrame, episode: int) -> list[dict[Hashable, Any]]:
    """The agents' estimates of one episode's ``frame`` at noise level ``noise_std`` on ``threads`` torch threads,
    as rows (dicts) with the level and the episode in front: one cell of :func:`estimate_noise_levels`."""
    with torch_threads(threads):
        est = _estimate_episode(policy, frame, meta, episode, estimator)
    est.insert(0, "episode", episode)
    est.insert(0, "noise_std", noise_std)
    return est.to_dict(orient="records")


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


@dataclass(frozen=True)
class AccuracyResult:
    """What :func:`run_accuracy` found: ``text`` (table C as text), ``files`` (name -> path), ``table`` (rows of
    table C as dicts), ``all_episodes`` (the metrics of the lowest noise level over every episode, figure B's data)
    and ``contour_vehicle`` (figure A's)."""

    text: str
    files: dict[str, Path]
    table: list[dict[Hashable, Any]]
    all_episodes: dict[str, Any]
    contour_vehicle: str


def run_accuracy(policy: Policy, env: EnvConfig, config: AccuracyConfig | None = None,
                 out: str | Path = "accuracy", progress: bool = True, backend: str = "local",
                 address: str | None = None) -> AccuracyResult:
    """Record, estimate and write figure A, figure B and table C (module docstring) into ``out``; ``backend``
    "ray": each (noise level, episode) estimate a Ray task on the cluster at ``address`` (the same estimates)."""
    config = config or AccuracyConfig()
    config = replace(config, estimator=config.states_estimator)  # the cap margin the states take, as infer's
    check_contour_agent(config, env.n_agents)
    load_scenario(env.scenario).check(env, "--scenario")  # before the output folder is made
    check_backend(backend, address)
    out = output_folder(out)
    space = policy.character_space
    # Every finished (level, episode) estimate is kept here: run again with the same settings, an interrupted
    # run goes on after them (the recordings are replayed: the same seeds give the same episodes).
    log = JobLog(out / ".accuracy_progress.jsonl", fingerprint(policy.actor.mlp.flat, config=config, env=env))
    if log.done and progress:
        print(f"resuming: {len(log.done)} (noise level, episode) estimate(s) already done in {out}")
    with torch_threads(config.torch_threads or torch.get_num_threads()), session(backend, address):
        recs, meta = record_episodes(policy, env, config, progress)
        estimates = estimate_noise_levels(policy, recs, meta, config, progress, log, backend)
        land = likelihood_landscape(policy, recs[0], meta, config, progress)
    figure_b = estimates[estimates["noise_std"] == config.levels[0]]
    own = figure_b[(figure_b["episode"] == 0) & (figure_b["vehicle_id"] == land.vehicle_id)]
    land = replace(land, estimate=own[list(CHARACTER_COLUMNS)].to_numpy(dtype=np.float64)[0])
    table = noise_table(estimates, space, config)
    binned = binned_vs_truth(figure_b, space, config.bins)
    files = _write_outputs(out, estimates, table, binned, land, figure_b, config, space)
    log.remove()
    return AccuracyResult(
        text=format_table(table, config.weak_c2_from),
        files=files,
        table=table.to_dict(orient="records"),
        all_episodes={"noise_std": config.levels[0], "episodes": config.episodes,
                      **metrics_of(figure_b, space, config.weak_c2_from)},
        contour_vehicle=land.vehicle_id,
    )
