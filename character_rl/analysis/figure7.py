"""Figure 7 as the paper ran it, a reward ablation (appendix H, SPEC §9): three policies, the k-th trained on the
axis C_k = {c : c_k in [0, 2], the other two weights held at one small value (``others``, 0 on C's edge)}, each swept
along its own axis, beside the multi-character policy's sweep of the same axis (trained on all of C, the other two
weights at the same value).

Panel k shows the metric of the paper's k-th trend (mean speed against c1, gap to the follower against c2, lane
changes per vehicle-minute against c3), the mean over seeds with a band of two standard deviations. Every finished
run is kept in a job log per policy in the output folder, so an interrupted command goes on where it stopped.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import pandas as pd

from character_rl.analysis.behaviour import (
    LABELS,
    RHO_NEEDED,
    BehaviourConfig,
    panel,
    run_jobs,
    sweep_jobs,
    trends,
)
from character_rl.atomic import pyplot, save_figure, write_csv
from character_rl.cluster import check_backend, session
from character_rl.joblog import JobLog, fingerprint
from character_rl.paths import PACKAGE_DIR, output_folder
from character_rl.rl.policy import Policy
from character_rl.rl.policy_env import policy_env_config

AXIS_POLICY_DIR = PACKAGE_DIR / "assets" / "figure7"
"""The shipped axis policies: ``c1/policy.pt``, ``c2/policy.pt``, ``c3/policy.pt``, each with its provenance."""
FIGURE7_CONFIG = BehaviourConfig(seeds=tuple(range(10)))
"""The figure's sweep: 7 values of c_k in [0, 2], 10 seeds, 3000 steps (300 of warm-up)."""
MULTI = "C"  # the ``policy`` label of the multi-character policy's rows


def shipped_axis_policies() -> list[Policy]:
    """The three shipped axis policies, c1's first."""
    paths = [AXIS_POLICY_DIR / f"c{k}" / "policy.pt" for k in (1, 2, 3)]
    if missing := [str(p) for p in paths if not p.exists()]:
        raise FileNotFoundError(f"the shipped Figure 7 policies are missing ({', '.join(missing)}); train them with "
                                "runners/figure7.py, or give them with --policies")
    return [Policy.load(p) for p in paths]


@dataclass(frozen=True)
class Figure7Result:
    """All runs (``policy`` C_1, C_2, C_3 or C, ``component``, ``value``, ``seed``, the metrics), the trend per
    policy, the text to show and the files written, by name."""

    runs: pd.DataFrame
    trends: pd.DataFrame
    text: str
    files: dict[str, Path]


def run_figure7(axis_policies: Sequence[Policy], multi: Policy | None, out: str | Path,
                config: BehaviourConfig = FIGURE7_CONFIG, progress: bool = True, backend: str = "local",
                address: str | None = None) -> Figure7Result:
    """Sweep the k-th of ``axis_policies`` along c_k on its own training scenario and traffic (the other two weights
    at the axis policies' common ``others``), and ``multi`` (when given) along each axis at the same; write the
    runs, the trends and the three-panel figure into the folder ``out``. The policies are checked before anything
    is written. ``backend`` "ray": each run a Ray task (:func:`~character_rl.analysis.behaviour.run_jobs`), the
    four sweeps on one Ray session."""
    check_backend(backend, address)
    if len(axis_policies) != 3:
        raise ValueError(f"policies: need three axis policies (c1, c2, c3 in that order), got {len(axis_policies)}")
    for k, policy in enumerate(axis_policies, start=1):
        if policy.character_space.axis != k:
            raise ValueError(f"policies: the policy for c{k} must be trained on the axis C_{k} (character_space.axis"
                             f" = {k}), got {policy.character_space.describe()}")
    if len(held := {policy.character_space.others for policy in axis_policies}) > 1:
        raise ValueError(f"policies: the three axis policies must hold the other two weights at one value, got "
                         f"{sorted(held)}")
    others = held.pop()
    config = replace(config, others=others)
    sweeps = [(f"C_{k}", policy) for k, policy in enumerate(axis_policies, start=1)]
    if multi is not None:
        if multi.character_space.axis is not None:
            raise ValueError(f"policy: the multi-character policy must be trained on all of C, got "
                             f"{multi.character_space.describe()}")
        sweeps.append((MULTI, multi))
    planned = [(name, policy, policy_env_config(policy)) for name, policy in sweeps]
    jobs = [sweep_jobs(env, config) for _, _, env in planned]  # checked before anything is written
    folder = output_folder(out)
    parts, tables, logs = [], [], []
    with session(backend, address):
        for (name, policy, env), todo in zip(planned, jobs, strict=True):
            log = JobLog(folder / f".figure7_{name}.jsonl", fingerprint(policy.actor.mlp.flat, config=config,
                                                                         env=env))
            logs.append(log)
            if progress:
                print(f"{name}: {policy.character_space.describe()}" + (f", resuming after {len(log.done)} run(s)"
                                                                        if log.done else ""))
            runs = run_jobs(policy.act, env, config, todo, progress=progress, log=log, backend=backend)
            parts.append(runs.assign(policy=name))
            tables.append(trends(runs).assign(policy=name))
    runs, table = pd.concat(parts, ignore_index=True), pd.concat(tables, ignore_index=True)
    files = {"runs": folder / "figure7_runs.csv", "trends": folder / "figure7_trends.csv",
             "figure": folder / "figure7.png"}
    write_csv(runs, files["runs"])
    write_csv(table, files["trends"])
    plot_figure7(runs, files["figure"], planned[0][2].v_target_mps, others)
    for log in logs:
        log.remove()
    own = table[table.policy != MULTI]
    text = "\n".join([
        table[["policy", "component", "metric", "spearman_rho", "holds", "bands_apart", "holds_in_resamples"]]
        .to_string(index=False),
        f"{int((own.holds & own.bands_apart).sum())} of 3 axis policies hold their trend (Spearman |rho| >= "
        f"{RHO_NEEDED:g}, the paper's sign, end points' 2-std bands apart)",
    ])
    return Figure7Result(runs, table, text, files)


def plot_figure7(runs: pd.DataFrame, path: Path, v_target_mps: float, others: float = 0.0) -> None:
    """The three panels in the paper's layout: each axis policy on its own axis, the multi-character policy's
    sweep of that axis (the other two weights at ``others``) beside it."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for k, (ax, (metric, label)) in enumerate(zip(axes, LABELS.items(), strict=True), start=1):
        on_axis = runs[runs.component == k]
        panel(ax, on_axis[on_axis.policy == f"C_{k}"], metric, label, f"c{k} (the other two {others:g})",
              color="tab:blue", name=f"trained on C_{k}")
        if (multi := on_axis[on_axis.policy == MULTI]).size:
            panel(ax, multi, metric, label, f"c{k} (the other two {others:g})", color="tab:gray", name="trained on C")
        if k == 1:
            ax.axhline(v_target_mps, color="tab:orange", ls="--", label="v*")
        ax.legend(fontsize=8)
    fig.suptitle("Figure 7 as a reward ablation: each term's weight alone (mean, band = 2 std over seeds)")
    fig.tight_layout()
    save_figure(fig, path)
