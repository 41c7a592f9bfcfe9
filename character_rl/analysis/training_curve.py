"""The training curve of a run: metrics.csv (one row per episode) as a four-panel PNG."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from character_rl.atomic import pyplot, save_figure
from character_rl.rl.run_folder import METRICS

TRAINING_CURVE = "training_curve.png"  # a run folder's metrics.csv as a figure

PANELS = (
    ("return_per_agent", "return per agent and episode"),
    ("R1_mean", "mean R1 (speed)"),
    ("R2_mean", "mean R2 (follower gap)"),
    ("lane_request_rate", "lane-change requests per step"),
)


def plot_training_curve(metrics_csv: Path | str, out_png: Path | str, window: int = 20) -> Path:
    """Plot every panel against env steps, raw (faint) and as a rolling mean over ``window`` episodes; the PNG
    is written atomically."""
    plt = pyplot()

    df = pd.read_csv(metrics_csv)
    if df.empty:
        raise ValueError(f"metrics: {metrics_csv} has no episodes yet")
    fig, axes = plt.subplots(1, len(PANELS), figsize=(16, 3.6))
    for ax, (column, label) in zip(axes, PANELS, strict=True):
        ax.plot(df["env_step"], df[column], color="tab:blue", alpha=0.25)
        ax.plot(df["env_step"], df[column].rolling(window, min_periods=1).mean(), color="tab:blue")
        ax.set_xlabel("env steps")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, out_png, dpi=110)
    return Path(out_png)


def plot_run_curve(run: Path | str) -> Path | None:
    """The training curve of the run folder ``run`` (``training_curve.png`` beside its metrics.csv), or None while
    no episode has ended."""
    metrics = Path(run) / METRICS
    if not metrics.exists() or metrics.stat().st_size == 0 or pd.read_csv(metrics).empty:
        return None
    return plot_training_curve(metrics, Path(run) / TRAINING_CURVE)
