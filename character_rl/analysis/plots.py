"""The accuracy run's figures as PNG files: A (likelihood contours with the optimisation paths, and the ridge
profile), B (estimate against truth per component) and C (accuracy against noise, beside the paper's Table 1)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from character_rl.analysis.landscape import PAIRS, Landscape, pair_name
from character_rl.analysis.metrics import PAPER_TABLE1
from character_rl.atomic import pyplot, save_figure
from character_rl.env.layout import CharacterSpace
from character_rl.trajectories.schema import CHARACTER_COLUMNS


def _contour_panel(ax: Any, land: Landscape, pair: tuple[int, int]) -> Any:
    """One pair's log-likelihood contours (levels at quantiles: detail near the maximum) and its paths."""
    name = pair_name(pair)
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
