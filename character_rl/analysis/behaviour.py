"""Behaviour against character (appendix H, Figure 7): sweep each c_k with the other two at 0.

For every component k, value and seed, all learning agents get c = value * e_k and drive one episode with
the policy; after a warm-up the run is summarised by the agents' mean speed (m/s), mean gap to the
same-lane follower (m, over steps that have a follower within the sensing range), and executed lane changes
per vehicle-minute. The figure shows the mean over seeds with a band of two standard deviations.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from character_rl.env.core import EnvConfig, RingTraffic
from character_rl.env.layout import OBS_INDEX
from character_rl.rl.rollout import ActFn, Recording, drive

METRICS = ("speed_mps", "follower_gap_m", "lane_changes_per_min")
TRENDS = {1: ("speed_error_mps", -1), 2: ("follower_gap_m", +1), 3: ("lane_changes_per_min", -1)}
"""The paper's trend per component: (metric, expected sign of its Spearman correlation with c_k)."""


@dataclass(frozen=True)
class BehaviourConfig:
    """The sweep: values of c_k, seeds, episode length and warm-up (steps of 0.1 s)."""

    values: tuple[float, ...] = (0.0, 1 / 3, 2 / 3, 1.0, 4 / 3, 5 / 3, 2.0)
    seeds: tuple[int, ...] = (0, 1, 2)
    steps: int = 3000
    warmup_steps: int = 300

    def __post_init__(self) -> None:
        if len(self.values) < 5:
            raise ValueError(f"values: need at least 5 values of c_k, got {len(self.values)}")
        if len(self.seeds) < 1:
            raise ValueError("seeds: need at least one seed")
        if not 0 <= self.warmup_steps < self.steps:
            raise ValueError(f"warmup_steps: must be in [0, steps={self.steps}), got {self.warmup_steps}")


def summarise_run(rec: Recording, sensing_range_m: float, warmup_steps: int) -> dict[str, float]:
    """Mean speed, follower gap and lane-change rate of the agents in one recorded episode."""
    obs = rec.obs_phys[warmup_steps:, rec.is_agent]
    speed = obs[..., OBS_INDEX["v"]]
    gap = obs[..., OBS_INDEX["dp_fS"]]
    has_follower = np.isfinite(gap) & (gap < sensing_range_m)
    lane = obs[..., OBS_INDEX["k"]]
    changes = np.abs(np.diff(lane, axis=0))
    agent_minutes = np.isfinite(changes).sum() * rec.dt_s / 60.0
    v_target = float(np.nanmean(rec.v_target_mps[rec.is_agent]))
    mean_speed = float(np.nanmean(speed))
    return {
        "speed_mps": mean_speed,
        "speed_error_mps": abs(mean_speed - v_target),
        "follower_gap_m": float(gap[has_follower].mean()) if has_follower.any() else float("nan"),
        "lane_changes_per_min": float(np.nansum(changes) / max(agent_minutes, 1e-9)),
    }


def sweep(act: ActFn, env: EnvConfig, config: BehaviourConfig, progress: bool = True) -> pd.DataFrame:
    """One row per (component, value, seed) with the run's summary."""
    env = replace(env, episode_steps=config.steps)
    core = RingTraffic(env)
    rows = []
    jobs = [(k, v, s) for k in (1, 2, 3) for v in config.values for s in config.seeds]
    try:
        for k, value, seed in tqdm(jobs, desc="behaviour sweep", unit="run", disable=not progress):
            c = np.zeros(3)
            c[k - 1] = value
            chars = np.tile(c, (env.n_agents, 1))
            rec = drive(env, act, chars, np.full(env.n_agents, env.v_target_mps), seed, config.steps, core=core)
            rows.append({"component": k, "value": value, "seed": seed,
                         **summarise_run(rec, core.sensing_range_m, config.warmup_steps)})
    finally:
        core.close()
    return pd.DataFrame(rows)


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rank correlation (average ranks for ties)."""
    rx, ry = pd.Series(x).rank().to_numpy(), pd.Series(y).rank().to_numpy()
    if rx.std() == 0 or ry.std() == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def trends(runs: pd.DataFrame) -> pd.DataFrame:
    """Per component: the trend's metric, Spearman rho of the sweep means against c_k, and whether it holds."""
    out = []
    for k, (metric, sign) in TRENDS.items():
        means = runs[runs.component == k].groupby("value")[metric].mean()
        rho = spearman(means.index.to_list(), means.to_list())
        out.append({"component": k, "metric": metric, "expected_sign": sign, "spearman_rho": rho,
                    "holds": bool(np.isfinite(rho) and sign * rho >= 0.9)})
    return pd.DataFrame(out)


def plot(runs: pd.DataFrame, path: Path, v_target_mps: float) -> None:
    """The three-panel figure: mean over seeds with a band of two standard deviations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(1, "speed_mps", "mean speed (m/s)"), (2, "follower_gap_m", "gap to follower (m)"),
              (3, "lane_changes_per_min", "lane changes / vehicle-minute")]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (k, metric, label) in zip(axes, panels, strict=True):
        g = runs[runs.component == k].groupby("value")[metric]
        mean, std = g.mean(), g.std().fillna(0.0)
        ax.plot(mean.index, mean.values, "o-", color="tab:blue")
        ax.fill_between(mean.index, mean - 2 * std, mean + 2 * std, color="tab:blue", alpha=0.2)
        others = [f"c{j}" for j in (1, 2, 3) if j != k]
        ax.set_xlabel(f"c{k} ({others[0]} = {others[1]} = 0)")
        ax.set_ylabel(label)
        if k == 1:
            ax.axhline(v_target_mps, color="tab:orange", ls="--", label="v*")
            ax.legend()
        ax.grid(alpha=0.3)
    fig.suptitle("Behaviour against character (mean, band = 2 std over seeds)")
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(path)
