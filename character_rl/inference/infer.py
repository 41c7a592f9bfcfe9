"""The ``infer`` job: every vehicle's character estimated from a trajectory table, episode by episode (the
optional state smoother, then :mod:`~character_rl.inference.estimator`), into one characters table."""

from __future__ import annotations

import numpy as np
import pandas as pd

from character_rl.inference.estimator import (
    EstimatorConfig,
    Smoother,
    estimate_characters,
    samples_from_trajectories,
)
from character_rl.inference.export import characters_frame, frame_arrays, summary_table, truth_line
from character_rl.joblog import JobLog
from character_rl.rl.policy import Policy
from character_rl.trajectories.schema import TrajectoryMeta


def infer_characters(policy: Policy, df: pd.DataFrame, meta: TrajectoryMeta, config: EstimatorConfig,
                     agents_only: bool = False, progress: bool = True,
                     smoother: Smoother | None = None, log: JobLog | None = None) -> pd.DataFrame:
    """Every vehicle's estimated character, episode by episode (an `episode` column when there are several).
    With ``log``, the episodes finished before an interrupt are taken from it and each new one is added as it
    ends.

    Runs on torch's threads (one per core by default): the estimate's large matrix products use them all
    (``benchmarks/inference.py`` times it).
    """
    frames = []
    episodes = sorted(int(e) for e in pd.unique(df["episode"]))
    if not episodes:
        raise ValueError("trajectories: the table holds no rows")
    done = {} if log is None else log.done
    for i, episode in enumerate(episodes):
        label = f"episode {episode} ({i + 1} of {len(episodes)})" if len(episodes) > 1 else "the trajectories"
        if (key := JobLog.key(episode)) in done:
            frames.append(pd.DataFrame(done[key]["rows"]))
            continue
        rows = df[df["episode"] == episode]
        ids = list(pd.unique(rows.loc[rows["is_agent"], "vehicle_id"])) if agents_only else None
        if progress:
            print(f"{label}: {'smoothing the states, then ' if smoother else ''}estimating the characters")
        target = samples_from_trajectories(rows, meta, config, episode=episode, vehicle_ids=ids, smoother=smoother)
        result = estimate_characters(policy.actor, policy.character_space, target.samples, config, progress)
        truth = target.truth if np.isfinite(target.truth).any() else None
        frame = characters_frame(result, target.vehicle_ids, truth)
        if len(episodes) > 1:
            frame.insert(0, "episode", episode)
        frames.append(frame)
        done[key] = {"rows": frame.to_dict(orient="records")}
        if log is not None:
            log.add(key, done[key])
        if progress:
            print(summary_table(result, target.vehicle_ids, policy.character_space, truth, sigma=config.sigma))
    table = pd.concat(frames, ignore_index=True)
    if progress and len(episodes) > 1 and "true_c1" in table:
        c_hat, se, truth = (frame_arrays(table, kind) for kind in ("estimate", "se", "truth"))
        print(f"all {len(episodes)} episodes, {len(table)} vehicle(s): "
              f"{truth_line(c_hat, se, truth, policy.character_space)}")
    return table
