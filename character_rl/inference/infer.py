"""The ``infer`` job: every vehicle's character estimated from a trajectory table, episode by episode (the
optional state smoother, then :mod:`~character_rl.inference.estimator`), into one characters table."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd

from character_rl.atomic import write_csv
from character_rl.cluster import check_backend
from character_rl.inference.estimator import PER_VEHICLE_CAP_MARGIN_STD, EstimatorConfig, estimate_characters
from character_rl.inference.export import characters_frame, frame_arrays, natural_order, summary_table, truth_line
from character_rl.inference.samples import Smoother, TargetSamples, samples_from_trajectories
from character_rl.inference.smoothing import SmootherConfig, pools_scene, smooth_trajectories
from character_rl.joblog import JobLog, fingerprint
from character_rl.rl.policy import Policy
from character_rl.trajectories.read import read_any_trajectories, world_of
from character_rl.trajectories.schema import TrajectoryMeta, check_output_path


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
        target = samples_from_trajectories(rows, meta, config, episode=episode, vehicle_ids=ids, smoother=smoother,
                                           route_inputs=policy.route_inputs)
        result = estimate_characters(policy.actor, policy.character_space, target.samples, config, progress)
        truth = target.truth if np.isfinite(target.truth).any() else None
        frame = _with_world(characters_frame(result, target.vehicle_ids, truth), rows, target)
        if progress:
            _print_left_out(target, config)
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


NO_ESTIMATE_COLUMN = "no_estimate"
"""Why a vehicle of a characters table has no estimate (its c and se NaN); the column is there only when one has
none, and empty for the others."""
_TOO_SHORT = "fewer than estimator.min_samples samples"
_NO_ROUTE = "no path seen to its exit: route inputs unknown"


def _with_world(frame: pd.DataFrame, rows: pd.DataFrame, target: TargetSamples) -> pd.DataFrame:
    """``frame`` with a row for each vehicle left out (NaN estimates, its samples, the reason in
    :data:`NO_ESTIMATE_COLUMN`) and, for a table with trips, each vehicle's number of trips (its estimate pools
    them: one driver, one character)."""
    left_out = {v: (n, _TOO_SHORT) for v, n in target.too_short.items()}
    left_out.update(dict.fromkeys(target.no_route, (0, _NO_ROUTE)))
    if left_out:
        short = pd.DataFrame({"vehicle_id": list(left_out), "n_samples": [n for n, _ in left_out.values()],
                              "converged": False})
        frame = pd.concat([frame.assign(**{NO_ESTIMATE_COLUMN: ""}),
                           short.assign(**{NO_ESTIMATE_COLUMN: [why for _, why in left_out.values()]})],
                          ignore_index=True)
        frame[["iterations", "restarts"]] = frame[["iterations", "restarts"]].astype("Int64")  # blank: none
        frame = frame.iloc[natural_order(frame["vehicle_id"].tolist())].reset_index(drop=True)
    if "trip" in rows.columns and (rows["trip"] > 0).any():
        trips = rows.groupby("vehicle_id")["trip"].nunique()
        frame.insert(1, "trips", trips.reindex(frame["vehicle_id"]).fillna(0).astype(int).to_numpy())
    return frame


def _print_left_out(target: TargetSamples, config: EstimatorConfig) -> None:
    """A note on each kind of vehicle left without an estimate, naming the first of them."""
    if target.too_short:
        print(f"note: {len(target.too_short)} vehicle(s) with fewer than estimator.min_samples = "
              f"{config.min_samples} samples get no estimate (NaN): "
              f"{_named([f'{v}: {n}' for v, n in target.too_short.items()])}")
    if target.no_route:
        print(f"note: {len(target.no_route)} vehicle(s) not seen to the exit of any of their paths (still driving "
              "when the recording ended) get no estimate (NaN): the policy's route inputs are unknown for them: "
              f"{_named(target.no_route)}")


def _named(items: list[str], shown: int = 5) -> str:
    """The first ``shown`` of ``items`` (vehicles, as text), then how many more."""
    return ", ".join(items[:shown]) + (f" and {len(items) - shown} more" if len(items) > shown else "")


def estimator_for_states(config: EstimatorConfig, per_vehicle_states: bool,
                         auto_cap_margin: bool = True) -> EstimatorConfig:
    """``config`` for states of the per-vehicle smoother (``per_vehicle_states``), whose uncertain cap takes the
    margin :data:`PER_VEHICLE_CAP_MARGIN_STD` unless ``auto_cap_margin`` is False (a margin chosen by the user)."""
    if per_vehicle_states and auto_cap_margin:
        return replace(config, cap_margin_std=PER_VEHICLE_CAP_MARGIN_STD)
    return config


@dataclass(frozen=True)
class InferConfig:
    """An ``infer`` job: the trajectory file (a table, .parquet/.csv, or SUMO FCD output, .xml, with its ``net`` and
    the v* assumed for every vehicle, ``target_velocity``; None: the policy's) or a folder or a glob of such files
    (:mod:`~character_rl.inference.many`), the output CSV, the estimator's
    settings and the state smoother (None: the observations as they are). ``auto_cap_margin``: the estimator's
    ``cap_margin_std`` is left to the job (:func:`estimator_for_states`)."""

    trajectories: str | Path
    out: str | Path
    net: str | Path | None = None
    target_velocity: float | None = None
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    smoother: SmootherConfig | None = field(default_factory=SmootherConfig)
    auto_cap_margin: bool = True


@dataclass(frozen=True)
class InferResult:
    """The characters table :func:`run_infer` wrote, and where."""

    table: pd.DataFrame
    path: Path


def run_infer(policy: Policy | None, config: InferConfig, progress: bool = True, backend: str = "local",
              address: str | None = None) -> InferResult:
    """The ``infer`` job: read ``config.trajectories``, estimate every vehicle's character with ``policy`` (None:
    the shipped policy of the trajectories' world) and write the table to ``config.out`` (checked before any
    work). Every finished episode is kept in a log beside ``out`` until the table is written: an interrupted run,
    started again the same way, goes on after them.

    ``config.trajectories`` may also be a folder or a glob of trajectory files: then each file is one cell, run
    one after another or, with ``backend`` "ray", each a Ray task on the cluster at ``address``, and the table
    has a ``source`` column (:mod:`~character_rl.inference.many`)."""
    from character_rl.inference.many import is_many, run_infer_many

    check_output_path(config.out, suffixes=(".csv",))
    check_backend(backend, address)
    if is_many(config.trajectories):
        return run_infer_many(policy, config, progress, backend, address)
    policy = policy or Policy.default(world_of(config.trajectories, config.net))
    df, meta, smoother, estimator = read_for_inference(policy, config, config.trajectories, progress)
    out, source = Path(config.out), Path(config.trajectories)
    stat = source.stat()
    log = JobLog(out.with_name(f".{out.name}.progress.jsonl"),
                 fingerprint(policy.actor.mlp.flat, estimator=estimator, smoother=config.smoother,
                             trajectories=[str(source.resolve()), stat.st_size, stat.st_mtime_ns],
                             net=None if config.net is None else str(config.net),
                             target_velocity=config.target_velocity))
    if log.done and progress:
        print(f"resuming: {len(log.done)} episode(s) already estimated")
    try:
        table = infer_characters(policy, df, meta, estimator, progress=progress, smoother=smoother, log=log)
    except ValueError:
        if not log.done:  # refused input (nothing estimated): no log left behind
            log.remove()
        raise
    path = write_csv(table, out)
    log.remove()
    return InferResult(table, path)


def read_for_inference(policy: Policy, config: InferConfig, path: str | Path, progress: bool = False
                       ) -> tuple[pd.DataFrame, TrajectoryMeta, Smoother | None, EstimatorConfig]:
    """The trajectory file ``path`` read for ``policy`` (with ``config.net`` and ``config.target_velocity``), the
    state smoother ``config`` asks for and the estimator settings its states take (:func:`estimator_for_states`)."""
    df, meta = read_any_trajectories(path, net=config.net, v_target_mps=config.target_velocity, policy=policy)
    smoother, per_vehicle = None, False
    if config.smoother is not None:
        per_vehicle = not pools_scene(df, config.smoother)
        if config.smoother.scene and per_vehicle and progress:
            print("note: the trajectories do not name the neighbours (nb_* columns): each vehicle is smoothed alone, "
                  "and its capped accelerations get the per-vehicle cap margin (docs/inference.md)")
        smoother = functools.partial(smooth_trajectories, config=config.smoother)
    return df, meta, smoother, estimator_for_states(config.estimator, per_vehicle, config.auto_cap_margin)
