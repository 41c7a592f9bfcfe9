"""Behaviour against character (appendix H, Figure 7): sweep each c_k with the other two at ``others`` (0, as in
Figure 7, by default), or c = value * d along a ray d through C.

For every component k, value and seed, all learning agents get that c (e.g. value * e_k) and drive one episode
with the policy; after a warm-up the run is summarised by the agents' mean speed (m/s), mean gap to the
same-lane follower (m, over steps that have a follower within the sensing range), and executed lane changes
per vehicle-minute. The figure shows the mean over seeds with a band of two standard deviations.
"""

from __future__ import annotations

import contextlib
import functools
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from character_rl.analysis.trips import TRIP_METRICS, RoundaboutEdges, trip_metrics
from character_rl.atomic import pyplot, save_figure, write_csv
from character_rl.cluster import check_backend, completed, session
from character_rl.env.config import EnvConfig
from character_rl.env.core import RingTraffic
from character_rl.env.layout import OBS_INDEX, CharacterSpace
from character_rl.env.network import make_traffic
from character_rl.joblog import JobLog, fingerprint
from character_rl.paths import output_folder
from character_rl.rl.policy import ActFn, Policy
from character_rl.scenario import load as load_scenario
from character_rl.scenario.roundabout import RoundaboutScenario
from character_rl.trajectories.drive import Recording, drive

Job = tuple[dict[str, float], np.ndarray, int]
"""One run of a sweep: its labels, the character c [3] every learning agent gets, the seed."""

LABELS = {"speed_mps": "mean speed (m/s)", "follower_gap_m": "gap to follower (m)",
          "lane_changes_per_min": "lane changes / vehicle-minute"}
"""Figure 7's three metrics, in panel order, with their axis labels."""
METRICS = tuple(LABELS)
TRENDS = {1: ("speed_error_mps", -1), 2: ("follower_gap_m", +1), 3: ("lane_changes_per_min", -1)}
"""The paper's trend per component: (metric, expected sign of its Spearman correlation with c_k)."""
RHO_NEEDED = 0.9  # |Spearman rho| a trend needs; compared with a rounding tolerance
MIN_SEEDS = 3  # seeds per sweep value, at least: a spread needs several (Figure 7 shows one)


@dataclass(frozen=True)
class BehaviourConfig:
    """The sweep: values of c_k, seeds, episode length and warm-up (env steps), and the value ``others``
    of the other two components while c_k is swept (None: the policy's own, :meth:`held`; Figure 7's 0 is an edge
    of C where the reward leaves much undetermined; a positive value probes the learnt trade-off inside C)."""

    values: tuple[float, ...] = (0.0, 1 / 3, 2 / 3, 1.0, 4 / 3, 5 / 3, 2.0)
    seeds: tuple[int, ...] = (0, 1, 2)
    steps: int = 3000
    warmup_steps: int = 300
    others: float | None = None

    def held(self, space: CharacterSpace) -> float:
        """The other two components' value in a sweep of a policy trained on ``space``: ``others``, or by default
        the value an axis space holds them at (0 on the full box)."""
        return space.others if self.others is None else self.others

    def __post_init__(self) -> None:
        if len(set(self.values)) < 5:
            raise ValueError(f"values: need at least 5 distinct values of c_k, got {sorted(set(self.values))}")
        if len(set(self.seeds)) < MIN_SEEDS:
            raise ValueError(f"seeds: need at least {MIN_SEEDS} distinct seeds per value (Figure 7's spread), "
                             f"got {len(set(self.seeds))}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps: must be >= 0, got {self.warmup_steps}")
        if self.warmup_steps >= self.steps:
            raise ValueError(f"steps: must exceed the warm-up of {self.warmup_steps} steps (behaviour.warmup_steps), "
                             f"got {self.steps}")


def summarise_run(rec: Recording, sensing_range_m: float, warmup_steps: int) -> dict[str, float]:
    """The learning agents' behaviour in one recorded episode after its first ``warmup_steps`` steps: mean speed
    (m/s), its distance |mean speed - v*| (m/s, the c1 trend's metric), mean gap to the follower (m, over the
    steps that have one in sensing range) and lane changes per vehicle-minute (of the learning agents)."""
    obs = rec.obs_phys[warmup_steps:, rec.is_agent]
    speed = obs[..., OBS_INDEX["v"]]
    gap = obs[..., OBS_INDEX["dp_fS"]]
    has_follower = np.isfinite(gap) & (gap < sensing_range_m)
    changes = _own_lane_changes(rec, warmup_steps)
    agent_minutes = np.isfinite(changes).sum() * rec.dt_s / 60.0
    v_target = float(np.nanmean(rec.v_target_mps[rec.is_agent]))
    mean_speed = float(np.nanmean(speed))
    return {
        "speed_mps": mean_speed,
        "speed_error_mps": abs(mean_speed - v_target),
        "follower_gap_m": float(gap[has_follower].mean()) if has_follower.any() else float("nan"),
        "lane_changes_per_min": float(np.nansum(changes) / max(agent_minutes, 1e-9)),
    }


def _own_lane_changes(rec: Recording, warmup_steps: int) -> np.ndarray:
    """|lane change| of the learning agents from each step after the warm-up to the next [T', agents], NaN where an
    agent is absent at either: the recorded lane changes less SUMO's route changes (a roundabout's), or, in a
    recording without them, the lane index's difference."""
    lane = rec.obs_phys[warmup_steps:, rec.is_agent, OBS_INDEX["k"]]
    if rec.lane_change is None:
        return np.abs(np.diff(lane, axis=0))
    own = np.abs(rec.lane_change[warmup_steps:, rec.is_agent]).astype(np.float64)
    if rec.lane_by_world is not None:
        own[rec.lane_by_world[warmup_steps:, rec.is_agent]] = 0.0
    return np.where(np.isfinite(lane[:-1]) & np.isfinite(lane[1:]), own, np.nan)


def run_jobs(act: ActFn, env: EnvConfig, config: BehaviourConfig, jobs: list[Job], progress: bool = True,
             log: JobLog | None = None, backend: str = "local", address: str | None = None) -> pd.DataFrame:
    """One row per job ``(labels, c [3], seed)``: the labels and the summary of one episode in which every
    learning agent has the character c. Jobs already in ``log`` are taken from it, new ones added to it as their
    episode ends; jobs with the same character and seed (the axis sweeps' common c = 0) share one episode, which
    would come out the same. ``backend``: the episodes one after another on one SUMO in this process ("local"),
    or each a Ray task on the cluster at ``address`` ("ray", :mod:`character_rl.cluster`): the same rows."""
    env = replace(env, episode_steps=config.steps)
    done = {} if log is None else log.done
    keys = [JobLog.key(labels, seed) for labels, _, seed in jobs]
    episodes: dict[tuple[tuple[float, ...], int], list[int]] = {}  # (c, seed) -> the jobs to do it serves
    for i, (key, (_, c, seed)) in enumerate(zip(keys, jobs, strict=True)):
        if key not in done:
            episodes.setdefault((tuple(float(x) for x in c), seed), []).append(i)
    if episodes:
        cells, served = [(np.asarray(c), seed) for c, seed in episodes], list(episodes.values())
        with session(backend, address), tqdm(desc="behaviour sweep", unit="run", disable=not progress,
                                              initial=len(jobs) - sum(map(len, episodes.values())),
                                              total=len(jobs)) as bar:
            core = make_traffic(env) if backend == "local" else None  # one SUMO for every episode, reset each
            try:
                summary = drive_summary if core is None else functools.partial(drive_summary, core=core)
                with contextlib.closing(completed(summary, cells, (act, env, config), backend)) as results:
                    for cell, row in results:
                        for i in served[cell]:
                            labels, _, seed = jobs[i]
                            done[keys[i]] = {**labels, "seed": seed, **row}
                            if log is not None:
                                log.add(keys[i], done[keys[i]])
                            bar.update()
            finally:
                if core is not None:
                    core.close()
    return pd.DataFrame([done[key] for key in keys])


def drive_summary(act: ActFn, env: EnvConfig, config: BehaviourConfig, c: np.ndarray, seed: int,
                  core: RingTraffic | None = None) -> dict[str, float]:
    """One run of a sweep: every learning agent with the character ``c`` [3] drives one episode of
    ``env.episode_steps`` from ``seed``, summarised by :func:`summarise_run` (and, on a roundabout, the trip
    metrics). ``core``: an open engine of ``env`` to drive (else one is made and closed: a Ray task's)."""
    own = core is None
    core = core or make_traffic(env)
    try:
        rec = drive(env, act, np.tile(c, (env.n_agents, 1)), np.full(env.n_agents, env.v_target_mps), seed,
                    config.steps, core=core)
        summary = summarise_run(rec, core.sensing_range_m, config.warmup_steps)
        if isinstance(core.scenario, RoundaboutScenario):  # and the roundabout's own two
            edges = RoundaboutEdges.of(core.scenario)
            summary |= trip_metrics(rec, edges, core.sensing_range_m, config.warmup_steps)
        return summary
    finally:
        if own:
            core.close()


def sweep_jobs(env: EnvConfig, config: BehaviourConfig, direction: Sequence[float] | None = None) -> list[Job]:
    """The runs of a sweep, checked against C before anything runs: each c_k at every value with the other two
    at ``config.others`` (labels ``component``, ``value``), or, with ``direction``, c = value * direction
    (labels ``value``, c1-c3), for every seed.

    Along a ray the reward changes only by its scale, R(alpha c) = alpha (c . R_terms) + r_fail, so the
    best behaviour changes only as much as the weight of r_fail relative to the rest does (SPEC §8).
    """
    space = env.character_space
    c_range, others = space.describe(), config.held(space)
    if direction is None:
        components = (1, 2, 3) if space.axis is None else (space.axis,)  # a policy on an axis knows only it

        def character(k: int, v: float) -> np.ndarray:
            return np.where(np.arange(1, 4) == k, v, others)

        def inside(v: float) -> bool:
            return bool(space.contains(np.array([character(k, v) for k in components])).all())

        if not inside(others):
            raise ValueError(f"others: the other two components' value must lie inside {c_range}, got {others}")
        if bad := [v for v in config.values if not inside(v)]:
            raise ValueError(f"values: c_k = value (the other two at {others:g}) must lie inside {c_range} "
                             f"for k = 1, 2, 3; these do not: {bad}")
        return [({"component": k, "value": v}, character(k, v), s)
                for k in components for v in config.values for s in config.seeds]
    if config.others not in (None, 0.0):
        raise ValueError(f"others: a sweep along a direction sets every component; got others = {config.others}")
    d = np.asarray(direction, dtype=np.float64)
    if d.shape != (3,) or not np.all(np.isfinite(d)) or not d.any():
        raise ValueError(f"direction: need 3 finite weights, not all 0, got {list(direction)}")
    chars = np.outer(config.values, d)
    if not space.contains(chars).all():
        raise ValueError(f"direction: value * direction must stay inside {c_range}; "
                         f"{list(direction)} x {max(config.values, key=abs):g} does not")
    return [({"value": v, "c1": c[0], "c2": c[1], "c3": c[2]}, c, s)
            for v, c in zip(config.values, chars, strict=True) for s in config.seeds]


@dataclass(frozen=True)
class BehaviourResult:
    """What :func:`run_behaviour` found: every run's summary, the text to show (the means per value; for the axis
    sweeps also the trend table and how many trends hold) and the files written, by name."""

    runs: pd.DataFrame
    text: str
    files: dict[str, Path]


def run_behaviour(policy: Policy, env: EnvConfig, config: BehaviourConfig, along: Sequence[float] | None,
                  out: str | Path, progress: bool = True, backend: str = "local",
                  address: str | None = None) -> BehaviourResult:
    """The ``behaviour`` job: drive the sweep of :func:`sweep_jobs` (each c_k, or along the ray ``along``) with
    ``policy`` in ``env`` and write the runs, the trends (axis sweeps) and the figure into the folder ``out``;
    ``backend`` "ray" drives each run as a Ray task (:func:`run_jobs`).

    The sweep and the scenario are checked before anything is written. Every finished run is kept in a log in
    ``out`` until the outputs are written: an interrupted sweep, run again with the same arguments (on either
    backend), goes on after it.
    """
    jobs = sweep_jobs(env, config, along)  # checked against C before anything is written
    load_scenario(env.scenario).check(env, "--scenario")
    check_backend(backend, address)
    folder = output_folder(out)
    log = JobLog(folder / ".behaviour_progress.jsonl",
                 fingerprint(policy.actor.mlp.flat, config=config, env=env, along=along))
    if log.done and progress:
        print(f"resuming: {len(log.done)} run(s) already done in {folder}")
    runs = run_jobs(policy.act, env, config, jobs, progress=progress, log=log, backend=backend, address=address)
    if along is not None:
        files = {"runs": folder / "behaviour_along_runs.csv", "figure": folder / "behaviour_along.png"}
        write_csv(runs, files["runs"])
        plot(runs, files["figure"], env.v_target_mps, direction=along)
        log.remove()
        return BehaviourResult(runs, runs.groupby("value")[_shown(runs)].agg(["mean", "std"]).round(3).to_string(),
                               files)
    files = {"runs": folder / "behaviour_runs.csv", "trends": folder / "behaviour_trends.csv",
             "figure": folder / "behaviour.png"}
    write_csv(runs, files["runs"])
    table = trends(runs)
    write_csv(table, files["trends"])
    others = config.held(env.character_space)
    plot(runs, files["figure"], env.v_target_mps, others=others)
    log.remove()
    where = f"the other two weights at {others:g}" + (", as in Figure 7" if others == 0 else "")
    text = "\n".join([
        runs.groupby(["component", "value"])[_shown(runs)].mean().round(3).to_string(),
        table.to_string(index=False),
        f"{int(table['holds'].sum())} of {len(table)} {'trends hold' if len(table) > 1 else 'trend holds'} "
        f"(Spearman |rho| >= {RHO_NEEDED:g}, the paper's sign; {where})",
    ])
    return BehaviourResult(runs, text, files)


def _shown(runs: pd.DataFrame) -> list[str]:
    """The metrics the printed tables show: Figure 7's three, and on a roundabout :data:`TRIP_METRICS`."""
    return [*METRICS, *(m for m in TRIP_METRICS if m in runs.columns)]


def _rank_correlations(x: Sequence[float], ys: np.ndarray) -> np.ndarray:
    """Spearman's rank correlation of ``x`` [n] with each row of ``ys`` [rows, n] (average ranks for ties; NaN
    entries are ranked NaN): [rows], NaN where ``x`` or a row has no spread."""
    rx = pd.Series(list(x)).rank().to_numpy()
    ry = pd.DataFrame(ys).rank(axis=1).to_numpy()
    rc, xc = ry - ry.mean(axis=1, keepdims=True), rx - rx.mean()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # 0 / 0 where there is no spread: NaN
        return (rc @ xc) / np.sqrt((rc**2).sum(axis=1) * (xc**2).sum())


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rank correlation (average ranks for ties)."""
    return float(_rank_correlations(x, np.asarray([y], dtype=np.float64))[0])


def resampled_rhos(table: np.ndarray, values: Sequence[float], draws: int, rng: np.random.Generator) -> np.ndarray:
    """Spearman rho of the sweep means against ``values`` for ``draws`` resamplings of the seeds.

    ``table`` is [value, seed]: one run's result per cell, NaN where a run gave none (e.g. no follower) or
    was not run. The seeds are resampled with replacement as whole columns, since a sweep runs the same seeds
    (the same traffic) at every value; a value's mean skips NaN. Returns [draws]: 0 where a resampling's means
    are all equal (no trend), NaN where a value has no result (no rho to speak of).
    """
    table = np.asarray(table, dtype=np.float64)
    picked = table[:, rng.integers(0, table.shape[1], size=(draws, table.shape[1]))]  # [value, draw, seed]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a value whose drawn seeds are all NaN: mean NaN
        means = np.nanmean(picked, axis=2).T  # [draw, value]
    complete = np.isfinite(means).all(axis=1)
    return np.where(complete, np.nan_to_num(_rank_correlations(values, means), nan=0.0), np.nan)


def trends(runs: pd.DataFrame, draws: int = 2000, seed: int = 0) -> pd.DataFrame:
    """Per component: the trend's metric, Spearman rho of the sweep means against c_k, whether it holds, and
    in what share of ``draws`` resamplings of the seeds (:func:`resampled_rhos`) it would hold: how far the
    verdict rests on the seeds drawn (near 50 % when rho sits near the threshold either side). That share is
    over the resamplings with a result at every value (``resamples_defined``, their share of all ``draws``; 1
    unless some runs gave none, e.g. no follower), NaN when none has. ``bands_apart``: the end points' bands of
    two standard deviations over seeds (at the smallest and largest c_k) do not overlap. Only the components the
    runs sweep get a row (a policy trained on an axis sweeps that one)."""
    rng = np.random.default_rng(seed)
    out = []
    for k, (metric, sign) in TRENDS.items():
        sweep_k = runs[runs.component == k]
        if sweep_k.empty:
            continue
        means = sweep_k.groupby("value")[metric].mean()
        rho = spearman(means.index.to_list(), means.to_list())
        table = sweep_k.pivot_table(index="value", columns="seed", values=metric, aggfunc="mean", dropna=False)
        table = table.reindex(means.index)
        rhos = resampled_rhos(table.to_numpy(), means.index.to_list(), draws, rng)
        defined = rhos[np.isfinite(rhos)]
        out.append({"component": k, "metric": metric, "expected_sign": sign, "spearman_rho": rho,
                    "holds": bool(np.isfinite(rho) and sign * rho >= RHO_NEEDED - 1e-9),
                    "holds_in_resamples": float((sign * defined >= RHO_NEEDED - 1e-9).mean()) if len(defined)
                    else float("nan"),
                    "resamples_defined": len(defined) / draws,
                    "bands_apart": _bands_apart(sweep_k.groupby("value")[metric])})
    return pd.DataFrame(out)


def _bands_apart(by_value: Any) -> bool:
    """Whether the mean +- 2 std bands over seeds at the first and the last value are disjoint."""
    mean, std = by_value.mean(), by_value.std().fillna(0.0)
    low, high = mean.iloc[[0, -1]] - 2 * std.iloc[[0, -1]], mean.iloc[[0, -1]] + 2 * std.iloc[[0, -1]]
    return bool(low.iloc[1] > high.iloc[0] or low.iloc[0] > high.iloc[1])


def panel(ax: Any, runs: pd.DataFrame, metric: str, label: str, xlabel: str, color: str = "tab:blue",
          name: str | None = None) -> None:
    """Mean of ``metric`` over seeds against ``value``, with a band of two standard deviations (cut at 0: every
    metric is >= 0); ``name`` labels the line in a legend."""
    g = runs.groupby("value")[metric]
    mean, std = g.mean(), g.std().fillna(0.0)
    ax.plot(mean.index, mean.values, "o-", color=color, label=name)
    ax.fill_between(mean.index, (mean - 2 * std).clip(lower=0.0), mean + 2 * std, color=color, alpha=0.2)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(label)
    ax.grid(alpha=0.3)


def plot(runs: pd.DataFrame, path: Path, v_target_mps: float, direction: Sequence[float] | None = None,
         others: float = 0.0) -> None:
    """The three-panel figure, mean over seeds with a band of two standard deviations: each metric against
    its own c_k (the runs of :func:`sweep_jobs` without a direction, the other two components at ``others``), or
    every metric against the value along ``direction`` (the runs of :func:`sweep_jobs` along it)."""
    plt = pyplot()

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for k, (ax, (metric, label)) in enumerate(zip(axes, LABELS.items(), strict=True), start=1):
        if direction is None:
            names = [f"c{j}" for j in (1, 2, 3) if j != k]
            panel(ax, runs[runs.component == k], metric, label, f"c{k} ({names[0]} = {names[1]} = {others:g})")
        else:
            panel(ax, runs, metric, label, f"alpha (c = alpha * ({', '.join(f'{d:g}' for d in direction)}))")
        if k == 1:
            ax.axhline(v_target_mps, color="tab:orange", ls="--", label="v*")
            ax.legend()
    fig.suptitle("Behaviour against character (mean, band = 2 std over seeds)")
    fig.tight_layout()
    save_figure(fig, path)
