"""Per-vehicle character estimates out: ``characters.csv`` and a one-screen summary (SPEC §8).

Accuracy, as SPEC §8 defines it: ``100 * (1 - mean |c_hat - c| / (c_max - c_min))`` over vehicles and
components, each component normalised by its own width of C; the MAE is reported per component beside it,
and the direction error (the angle between c_hat and c) for the scale ridge of SPEC §8.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence

import numpy as np
import pandas as pd

from character_rl.env.layout import CharacterSpace
from character_rl.inference.estimator import EstimateResult
from character_rl.inference.likelihood import poor_fit_nll
from character_rl.trajectories.schema import CHARACTER_COLUMNS

ESTIMATE_COLUMNS: tuple[str, ...] = (
    "vehicle_id",
    *CHARACTER_COLUMNS,
    *(f"{c}_se" for c in CHARACTER_COLUMNS),
    "nll_per_sample",
    "n_samples",
    "iterations",
    "converged",
    "restarts",
)
TRUTH_COLUMNS: tuple[str, ...] = (
    *(f"true_{c}" for c in CHARACTER_COLUMNS),
    *(f"abs_err_{c}" for c in CHARACTER_COLUMNS),
)
_SUMMARY_ROWS = 21  # the demo's 21 agents (the paper's |E| = 21), all on one screen


def _check_lengths(result: EstimateResult, vehicle_ids: Sequence[str], truth: np.ndarray | None) -> None:
    n = result.c_hat.shape[0]
    if len(vehicle_ids) != n:
        raise ValueError(f"vehicle_ids: need one id per estimate ({n}), got {len(vehicle_ids)}")
    if truth is not None and np.shape(truth) != (n, 3):
        raise ValueError(f"truth: need shape ({n}, 3), got {np.shape(truth)}")


def natural_order(vehicle_ids: Sequence[str]) -> np.ndarray:
    """Indices that put vehicle ids in reading order, runs of digits as numbers: agent_2 before agent_10."""
    def key(vid: str) -> list[tuple[int, int, str]]:
        return [(0, int(p), "") if p.isdigit() else (1, 0, p) for p in re.split(r"(\d+)", str(vid)) if p]

    return np.array(sorted(range(len(vehicle_ids)), key=lambda j: key(vehicle_ids[j])), dtype=np.int64)


def characters_frame(
    result: EstimateResult, vehicle_ids: Sequence[str], truth: np.ndarray | None = None
) -> pd.DataFrame:
    """The estimates as a table with :data:`ESTIMATE_COLUMNS` (and :data:`TRUTH_COLUMNS` given the truth), one
    row per vehicle in :func:`natural_order`."""
    _check_lengths(result, vehicle_ids, truth)
    frame = pd.DataFrame({"vehicle_id": [str(v) for v in vehicle_ids]})
    frame[list(CHARACTER_COLUMNS)] = result.c_hat
    frame[[f"{c}_se" for c in CHARACTER_COLUMNS]] = result.se
    frame = frame.assign(
        nll_per_sample=result.nll_per_sample,
        n_samples=result.n_samples,
        iterations=result.iterations,
        converged=result.converged,
        restarts=result.restarts,
    )
    if truth is not None:
        true = np.asarray(truth, dtype=np.float64)
        frame[[f"true_{c}" for c in CHARACTER_COLUMNS]] = true
        frame[[f"abs_err_{c}" for c in CHARACTER_COLUMNS]] = np.abs(result.c_hat - true)
    return frame.iloc[natural_order(frame["vehicle_id"].tolist())].reset_index(drop=True)


def frame_arrays(frame: pd.DataFrame, kind: str) -> np.ndarray:
    """One [V, 3] float64 array out of a characters table (:func:`characters_frame`): ``kind`` "estimate"
    (c1..c3), "se" (c1_se..c3_se) or "truth" (true_c1..true_c3)."""
    columns = {"estimate": list(CHARACTER_COLUMNS), "se": [f"{c}_se" for c in CHARACTER_COLUMNS],
               "truth": [f"true_{c}" for c in CHARACTER_COLUMNS]}[kind]
    return frame[columns].to_numpy(dtype=np.float64)


def accuracy_percent(c_hat: np.ndarray, truth: np.ndarray, space: CharacterSpace) -> float:
    """SPEC §8 accuracy in percent; rows whose truth holds NaN are left out (NaN if none is left)."""
    known = np.isfinite(truth).all(axis=1)
    if not known.any():
        return float("nan")
    width = space.high_array - space.low_array
    return float(100.0 * (1.0 - np.mean(np.abs(c_hat[known] - truth[known]) / width)))


def direction_error_deg(c_hat: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Angle (degrees) between c_hat and c per vehicle [V]; NaN where either is the zero vector or unknown."""
    norms = np.linalg.norm(c_hat, axis=1) * np.linalg.norm(truth, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cosine = np.einsum("vk,vk->v", c_hat, truth) / norms
    return np.where(norms > 0, np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))), np.nan)


def _format_row(values: Sequence[object]) -> str:
    return " ".join(f"{v:>8.3f}" if isinstance(v, float) else f"{v!s:>8}" for v in values)


def summary_table(
    result: EstimateResult,
    vehicle_ids: Sequence[str],
    space: CharacterSpace,
    truth: np.ndarray | None = None,
    max_rows: int = _SUMMARY_ROWS,
    sigma: float | None = None,
) -> str:
    """A one-screen text table: estimates (and the truth when known) per vehicle, then accuracy and MAE; with
    the estimator's ``sigma``, the vehicles whose NLL per sample says the policy explains them at no character
    (:func:`~character_rl.inference.likelihood.poor_fit_nll`)."""
    _check_lengths(result, vehicle_ids, truth)
    header = ["vehicle", "c1", "c2", "c3", "se1", "se2", "se3"]
    if truth is not None:
        header += ["true1", "true2", "true3"]
    lines = [_format_row(header)]
    for j in natural_order(vehicle_ids)[:max_rows]:
        true = [] if truth is None else [float(x) for x in truth[j]]
        lines.append(_format_row([str(vehicle_ids[j])[:8], *map(float, result.c_hat[j]), *map(float, result.se[j]),
                                  *true]))
    if len(vehicle_ids) > max_rows:
        lines.append(f"... {len(vehicle_ids) - max_rows} more vehicle(s)")
    n_bad = int((~result.hessian_ok).sum())
    lines.append(
        f"{len(vehicle_ids)} vehicle(s), converged {int(result.converged.sum())}, "
        f"mean NLL/sample {np.mean(result.nll_per_sample):.4f}, {n_bad} with a singular curvature (se = inf where "
        "the likelihood is flat or not curved upwards: a ridge)"
    )
    threshold = None if sigma is None else poor_fit_nll(sigma)
    if threshold is not None and (poor := result.nll_per_sample > threshold).any():
        names = ", ".join(str(v) for v in np.asarray(vehicle_ids, dtype=object)[poor][:5])
        more = f" and {int(poor.sum()) - 5} more" if poor.sum() > 5 else ""
        lines.append(
            f"poor fit: {int(poor.sum())} vehicle(s) ({names}{more}) with NLL/sample > {threshold:.2f}, "
            "missed by more than 2 sigma on average: the policy drives like them at no c, so their c is only the "
            "nearest character"
        )
    if truth is not None:
        lines.append(truth_line(result.c_hat, result.se, np.asarray(truth, dtype=np.float64), space))
    return "\n".join(lines)


def coverage_percent(abs_err: np.ndarray, se: np.ndarray, k: float = 2.0) -> float:
    """Share (%) of the components with a finite se whose error is at most ``k`` se; NaN if none has one."""
    finite = np.isfinite(se)
    return float(100.0 * np.mean(abs_err[finite] <= k * se[finite])) if finite.any() else float("nan")


def truth_line(c_hat: np.ndarray, se: np.ndarray, truth: np.ndarray, space: CharacterSpace) -> str:
    """Accuracy, MAE per component, direction error and +-2 se coverage of estimates ``c_hat`` [V, 3] with
    standard errors ``se`` [V, 3] over the vehicles with a known ``truth`` [V, 3]."""
    known = np.isfinite(truth).all(axis=1)
    if not known.any():
        return "truth unknown for every vehicle"
    err = np.abs(c_hat[known] - truth[known])
    mae = err.mean(axis=0)
    angles = direction_error_deg(c_hat[known], truth[known])
    angle = float(np.nanmean(angles)) if np.isfinite(angles).any() else float("nan")
    covered = coverage_percent(err, se[known])
    return (
        f"accuracy {accuracy_percent(c_hat, truth, space):.2f} %   "
        f"MAE c1 {mae[0]:.3f}  c2 {mae[1]:.3f}  c3 {mae[2]:.3f}   direction error {angle:.2f} deg   "
        f"truth within 2 se {'-' if math.isnan(covered) else f'{covered:.0f}'} % (of the finite se)"
    )
