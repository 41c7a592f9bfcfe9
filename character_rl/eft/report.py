"""The protocol's summary (paper Table 2 beside ours), its paired differences with their 95 % intervals, and the
figure.

Per (groups n, mode): the mean over runs of the episode reward per agent (the mean over the agents of each one's
summed reward) and its std over runs; per run the paired difference to mode ``none`` (the same draws and seeds),
and its mean with Student's t interval over the runs.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from character_rl.atomic import pyplot, save_figure

PAPER_TABLE2: dict[str, tuple[float, ...]] = {
    "EFT": (2899, 3047, 2976, 2948, 3051),
    "FCE-EFT": (2899, 2784, 2646, 2566, 2629),
}
"""The paper's Table 2 (average episode reward over all agents, mean of 10 runs) for n = 1..5 groups."""
PAPER_STEPS = 3000  # the episode length T of the paper's Table 2
BASELINE = "none"
LEVEL = 0.95  # of the intervals on the paired differences


def t_quantile(p: float, dof: int) -> float:
    """The ``p`` quantile (0.5 < p < 1) of Student's t distribution with ``dof`` >= 1 degrees of freedom: the
    density integrated by Simpson's rule (4000 intervals on [0, x]) and the equation CDF(x) = p solved by bisection;
    accurate to ~1e-6 for the quantiles an interval needs."""
    if not 0.5 < p < 1 or dof < 1:
        raise ValueError(f"t_quantile: needs 0.5 < p < 1 and dof >= 1, got p = {p}, dof = {dof}")
    log_norm = math.lgamma((dof + 1) / 2) - math.lgamma(dof / 2) - 0.5 * math.log(dof * math.pi)

    def cdf(x: float) -> float:
        t = np.linspace(0.0, x, 4001)
        f = np.exp(log_norm - (dof + 1) / 2 * np.log1p(t * t / dof))
        return 0.5 + (x / 12000) * (f[0] + f[-1] + 4 * f[1:-1:2].sum() + 2 * f[2:-1:2].sum())

    low, high = 0.0, 1.0
    while cdf(high) < p:
        low, high = high, 2 * high
    for _ in range(60):
        mid = 0.5 * (low + high)
        low, high = (mid, high) if cdf(mid) < p else (low, mid)
    return 0.5 * (low + high)


def mean_interval(values: np.ndarray, level: float = LEVEL) -> tuple[float, float, float]:
    """(mean, low, high): Student's t interval of the mean of ``values`` at ``level``; NaN bounds for fewer than
    two values."""
    values = np.asarray(values, dtype=np.float64)
    mean = float(values.mean()) if values.size else float("nan")
    if values.size < 2:
        return mean, float("nan"), float("nan")
    half = t_quantile(0.5 + level / 2, values.size - 1) * float(values.std(ddof=1)) / math.sqrt(values.size)
    return mean, mean - half, mean + half


def summarise(runs: pd.DataFrame) -> pd.DataFrame:
    """One row per (groups, mode) of the per-run rows ``runs`` (columns groups, run, mode, reward_per_agent,
    inferred_mae): the mean and std over runs, and the paired difference to ``none`` with its interval (NaN
    without ``none`` runs)."""
    base = runs[runs["mode"] == BASELINE].set_index(["groups", "run"])["reward_per_agent"]
    rows = []
    for (n, mode), part in runs.groupby(["groups", "mode"], sort=False):
        reward = part["reward_per_agent"].to_numpy(dtype=np.float64)
        keys = list(zip(part["groups"], part["run"], strict=True))
        paired = [k for k in keys if k in base.index]
        diff = part.set_index(["groups", "run"]).loc[paired, "reward_per_agent"] - base.loc[paired]
        mean_diff, low, high = mean_interval(diff.to_numpy()) if paired else (np.nan, np.nan, np.nan)
        rows.append({"groups": n, "mode": mode, "runs": len(part), "reward_mean": float(reward.mean()),
                     "reward_std": float(reward.std(ddof=1)) if len(reward) > 1 else float("nan"),
                     "diff_to_none": mean_diff, "diff_low": low, "diff_high": high,
                     "inferred_mae": float(part["inferred_mae"].mean())})
    return pd.DataFrame(rows)


def _paper(n: int, name: str) -> str:
    figures = PAPER_TABLE2[name]
    return f"{figures[n - 1]:.0f}" if 1 <= n <= len(figures) else "-"


def markdown(summary: pd.DataFrame, modes: tuple[str, ...], steps: int) -> str:
    """Two Table-2-style tables: the reward per agent over episodes of ``steps`` (mean ± std over runs) per mode
    beside the paper's EFT and FCE-EFT (T = 3000), then the paired difference to ``none`` with its 95 % interval."""
    cell = summary.set_index(["groups", "mode"])
    groups = sorted(summary["groups"].unique())
    head = ["n", *modes, "paper EFT", "paper FCE-EFT"]
    scale = "" if steps == PAPER_STEPS else f" (the paper's over {PAPER_STEPS}: not comparable)"
    lines = [f"Episode reward per agent, T = {steps} steps, mean ± std over runs{scale}:", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for n in groups:
        ours = [f"{cell.loc[(n, m), 'reward_mean']:.0f} ± {cell.loc[(n, m), 'reward_std']:.0f}"
                if (n, m) in cell.index else "-" for m in modes]
        lines.append("| " + " | ".join([str(n), *ours, _paper(n, "EFT"), _paper(n, "FCE-EFT")]) + " |")
    others = [m for m in modes if m != BASELINE]
    if BASELINE in modes and others:
        lines += ["", f"Paired difference to `{BASELINE}` (same draws and seeds), mean [{LEVEL:.0%} interval]:", "",
                  "| n | " + " | ".join(others) + " |", "|" + "---|" * (len(others) + 1)]
        for n in groups:
            diffs = [_difference(cell, n, m) for m in others]
            lines.append("| " + " | ".join([str(n), *diffs]) + " |")
    return "\n".join(lines) + "\n"


def _difference(cell: pd.DataFrame, n: int, mode: str) -> str:
    if (n, mode) not in cell.index:
        return "-"
    mean, low, high = cell.loc[(n, mode), ["diff_to_none", "diff_low", "diff_high"]].to_numpy(dtype=np.float64)
    return f"{mean:+.1f} [{low:+.1f}, {high:+.1f}]"


def plot(summary: pd.DataFrame, path: Path, steps: int) -> None:
    """Left: reward per agent over episodes of ``steps`` against n per mode (bars: std over runs), with the paper's
    EFT and FCE-EFT dashed when ``steps`` is its T; right: the paired difference to ``none`` with its 95 %
    interval."""
    plt = pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    for i, (mode, part) in enumerate(summary.groupby("mode", sort=False)):
        part = part.sort_values("groups")
        shift = 0.06 * (i - 1.5)
        left.errorbar(part["groups"] + shift, part["reward_mean"], yerr=part["reward_std"], fmt="o-", capsize=3,
                      color=f"C{i}", label=mode)
        if mode != BASELINE and part["diff_to_none"].notna().any():
            err = np.vstack([part["diff_to_none"] - part["diff_low"], part["diff_high"] - part["diff_to_none"]])
            right.errorbar(part["groups"] + shift, part["diff_to_none"], yerr=err, fmt="o", capsize=3,
                           color=f"C{i}", label=mode)
    for name, style in (("EFT", "k--"), ("FCE-EFT", "k:")):
        n = np.arange(1, len(PAPER_TABLE2[name]) + 1)
        if steps == PAPER_STEPS:
            left.plot(n, PAPER_TABLE2[name], style, label=f"paper {name}")
    left.set(xlabel="groups n", ylabel="episode reward per agent",
             title=f"reward, T = {steps} (bars: std over runs)")
    right.axhline(0.0, color="grey", lw=0.8)
    right.set(xlabel="groups n", ylabel=f"difference to {BASELINE}",
              title=f"paired difference ({LEVEL:.0%} interval)")
    for ax in (left, right):
        ax.set_xticks(sorted(summary["groups"].unique()))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
