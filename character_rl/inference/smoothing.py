"""State smoothing of noisy trajectories before character inference (SPEC §8, errors in variables).

The noisy observation is also the actor's input, so noise on it biases the estimate; the states behind it are
smooth in time. :func:`smooth_trajectories` estimates them per (episode, vehicle) and rebuilds the 13 continuous
observation values: the own speed as the integrated (exactly observed) acceleration plus one offset per series,
each neighbour slot by a Kalman filter and Rauch-Tung-Striebel smoother on (gap, relative speed, neighbour
acceleration), restarted where the neighbour changes (lane changes, and jumps found online and two-sided). Noise
and jerk levels are estimated from the data. Where the table names the neighbours, the scene pooling of
:mod:`~character_rl.inference.scene` supplies what it can. It also writes each slot's smoothed std, which the
estimator's observer model uses. The model in full: ``docs/inference.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from character_rl.env.layout import (
    FOLLOWER_LEFT,
    FOLLOWER_RIGHT,
    I_DP,
    I_DV,
    I_K,
    I_V,
    LEADER_LEFT,
    LEADER_RIGHT,
    LEADER_SAME,
    OBS_DIM,
)
from character_rl.env.observation import scale_observation
from character_rl.inference.scene import has_neighbours, scene_states
from character_rl.trajectories.schema import (
    OBS_PHYS_COLUMNS,
    OBS_SCALED_COLUMNS,
    SEGMENT_COLUMNS,
    SPEED_STD_COLUMN,
    STATE_STD_COLUMNS,
    WALL_COLUMNS,
    TrajectoryMeta,
)
from character_rl.trajectories.series import MAD_TO_STD, NOISE_FLOOR, Series, integrated

_SLOT_SIGN = np.where(np.isin(np.arange(6), (LEADER_LEFT, LEADER_SAME, LEADER_RIGHT)), 1.0, -1.0)
_SLOT_LEFT = np.isin(np.arange(6), (LEADER_LEFT, FOLLOWER_LEFT))
_SLOT_RIGHT = np.isin(np.arange(6), (LEADER_RIGHT, FOLLOWER_RIGHT))
_CONTINUOUS = [i for i in range(OBS_DIM) if i != I_K]  # the 13 values the smoother estimates
_CLIP_MARGIN = 3.0  # noise std between an own-speed sample and a clip bound for it to count as unclipped
_EMPTY_HALF_WIDTH = 25  # steps either side that decide whether a gap at the range means nobody ...
_SHORT_SEGMENT = 2  # ... in a segment this short or shorter
_NEEDED = ("episode", "step", "vehicle_id", *OBS_PHYS_COLUMNS, "accel_observed_mps2")


@dataclass(frozen=True)
class SmootherConfig:
    """Knobs of :func:`smooth_trajectories`.

    ``jerk_grid_mps2``: candidate std of a neighbour's change of acceleration per step (m/s^2), the likeliest per
    series is used. ``jump_sigma`` / ``online_jump_sigma``: the two-sided difference and the one-step innovation
    (Mahalanobis, in std) that start a new segment; ``jump_window``, ``jump_rounds``: the two-sided test's window
    (steps) and passes. ``noise_std``: the observation noise std in scaled units (None: estimated). ``empty_share``:
    the share of a segment's gaps at the sensing range that means nobody is in range. ``scene``: pool all vehicles'
    observations where the table names the neighbours. The defaults were chosen by measurement (``docs/notebook.md``).
    """

    jerk_grid_mps2: tuple[float, ...] = (1e-4, 1e-3, 3e-3, 0.01, 0.03, 0.1, 0.3)
    jump_sigma: float = 3.5
    online_jump_sigma: float = 5.0
    jump_window: int = 5
    jump_rounds: int = 1
    noise_std: float | None = None
    empty_share: float = 0.3
    scene: bool = True

    def __post_init__(self) -> None:
        grid = self.jerk_grid_mps2
        if not grid or not all(a > 0 for a in grid):
            raise ValueError(f"smoother.jerk_grid_mps2 needs one or more values > 0, got {grid}")
        for name in ("jump_sigma", "online_jump_sigma"):
            if not getattr(self, name) > 0:
                raise ValueError(f"smoother.{name} must be > 0, got {getattr(self, name)}")
        for name in ("jump_window", "jump_rounds"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ValueError(f"smoother.{name} must be an integer >= 1, got {value}")
        if self.noise_std is not None and not self.noise_std >= 0:
            raise ValueError(f"smoother.noise_std must be >= 0 or None, got {self.noise_std}")
        if not 0 < self.empty_share <= 1:
            raise ValueError(f"smoother.empty_share must lie in (0, 1], got {self.empty_share}")
        if not isinstance(self.scene, bool):
            raise ValueError(f"smoother.scene must be True or False, got {self.scene!r}")


# --------------------------------------------------------------------------------------------------------
# Kalman filter and RTS smoother, covariances and gains tabulated by the steps since a segment start


@dataclass(frozen=True)
class _Model:
    """``x_{t+1} = F x_t + b_{t+1} + loading w``, ``w ~ N(0, q)``; the first ``m`` components observed,
    ``y_t = x_t[:m] + e``, ``e ~ N(0, diag(r))``; a segment starts at ``[y, 0]`` with variances
    ``[r, prior]`` (``prior``: the unobserved components' variances)."""

    transition: np.ndarray  # F [n, n]
    loading: np.ndarray  # [n]
    prior: np.ndarray  # [n - m]

    def reversed(self) -> _Model:
        """The same process run backward in time: ``x_t = F^-1 x_{t+1} - F^-1 b_{t+1} - F^-1 loading w``."""
        inverse = np.linalg.inv(self.transition)
        return _Model(inverse, inverse @ self.loading, self.prior)


@dataclass(frozen=True)
class _Gains:
    """Per process-noise candidate and steps k since a segment start (the last k stands for all later
    ones): filter gain [G, K, n, m] (unused at k = 0), the covariances of the prediction that leads to k
    and of the filtered state at k [G, K, n, n], the innovation precision [G, K, m, m] and its
    log-determinant [G, K] (the innovation's, negated), and the RTS gain from k to k + 1 [G, K, n, n]."""

    gain: np.ndarray
    predicted: np.ndarray
    filtered: np.ndarray
    precision: np.ndarray
    log_det: np.ndarray
    rts: np.ndarray

    @property
    def last(self) -> int:
        return self.gain.shape[1] - 1

    def pick(self, members: slice) -> _Gains:
        """The tables of the candidates ``members`` alone."""
        return _Gains(*(getattr(self, name)[members] for name in self.__dataclass_fields__))

    def rows(self, choice: np.ndarray, since: np.ndarray | int) -> np.ndarray:
        """Rows of the flattened [G * K] tables for candidate ``choice`` [S] at ``since`` [..., S] steps."""
        return choice * (self.last + 1) + np.minimum(since, self.last)

    def flat(self, name: str) -> np.ndarray:
        """Table ``name`` with its (candidate, step) axes flattened, indexable by :meth:`rows`."""
        table = getattr(self, name)
        return table.reshape(-1, *table.shape[2:])


def _gains(models: tuple[_Model, ...], q: np.ndarray, r: np.ndarray, steps: int, rtol: float = 1e-5) -> _Gains:
    """Tabulate the covariance recursion of ``models[g]`` (one, or one per g) with process-noise variance
    ``q[g]`` [G] for ``steps`` steps, or until every filtered variance has settled to ``rtol``."""
    f = np.stack([model.transition for model in models])
    loading = np.stack([model.loading for model in models])
    f_t, m, n = np.swapaxes(f, 1, 2), len(r), f.shape[1]
    process = q[:, None, None] * loading[:, :, None] * loading[:, None, :]
    eye, noise = np.eye(n), np.diag(r)
    start = np.broadcast_to(np.diag(np.concatenate([r, models[0].prior])), process.shape)
    filtered, predicted = [start], [start]
    gain, precision, rts = [np.zeros((*q.shape, n, m))], [np.broadcast_to(np.eye(m), (*q.shape, m, m))], []
    for _ in range(1, max(steps, 2)):
        predicted.append(f @ filtered[-1] @ f_t + process)
        rts.append(filtered[-1] @ f_t @ np.linalg.inv(predicted[-1]))
        precision.append(np.linalg.inv(predicted[-1][:, :m, :m] + noise))
        gain.append(predicted[-1][:, :, :m] @ precision[-1])
        keep = eye - np.concatenate([gain[-1], np.zeros((*q.shape, n, n - m))], axis=2)  # I - K H
        filtered.append(keep @ predicted[-1] @ np.swapaxes(keep, 1, 2) + gain[-1] @ noise @ np.swapaxes(gain[-1], 1, 2))
        variance, before = (np.diagonal(p, axis1=1, axis2=2) for p in filtered[-2:][::-1])
        if np.all(np.abs(variance - before) <= rtol * variance):
            break
    rts.append(rts[-1])
    precision_table = np.stack(precision, axis=1)
    return _Gains(np.stack(gain, axis=1), np.stack(predicted, axis=1), np.stack(filtered, axis=1), precision_table,
                  -np.linalg.slogdet(precision_table)[1], np.stack(rts, axis=1))


@dataclass(frozen=True)
class _Pass:
    """A forward filter pass: filtered and predicted states [T, S, n], steps since the segment start
    [T, S], robust negative log-likelihood of the innovations per series [S] (up to constants)."""

    filtered: np.ndarray
    predicted: np.ndarray
    since: np.ndarray
    nll: np.ndarray


def _forward(model: _Model, gains: _Gains, choice: np.ndarray, y: np.ndarray, b: np.ndarray, start: np.ndarray,
             jump_d2: float, score: bool = False) -> _Pass:
    """Kalman filter over observations ``y`` [T, S, m] with inputs ``b`` [T, S, n] (``b[t]`` leads from
    t - 1 to t), forced segment starts ``start`` [T, S] and candidate ``choice`` [S] of each series; an
    innovation beyond ``jump_d2`` (squared Mahalanobis) starts a segment as well. ``score``: sum the
    robust NLL (else it stays 0)."""
    n_steps, n_series, m = y.shape
    f_t = model.transition.T
    base = gains.rows(choice, 0)  # each series' row 0 in the flattened [G * K] tables
    cap = base + gains.last
    gain, precision, log_det = (gains.flat(name) for name in ("gain", "precision", "log_det"))
    fresh_state = np.concatenate([y, np.zeros((*y.shape[:2], len(f_t) - m))], axis=-1)
    x = np.zeros((n_series, len(f_t)))
    row = base.copy()
    filtered, predicted = np.empty((n_steps, *x.shape)), np.empty((n_steps, *x.shape))
    rows, nll = np.empty((n_steps, n_series), dtype=np.intp), np.zeros(n_series)
    for t in range(n_steps):
        row = np.minimum(row + 1, cap)
        predicted[t] = x @ f_t + b[t]
        innovation = y[t] - predicted[t, :, :m]
        d2 = np.einsum("si,sij,sj->s", innovation, precision[row], innovation)
        if score:
            nll += np.where(start[t], 0.0, np.minimum(d2, jump_d2) + log_det[row])
        fresh = start[t] | (d2 > jump_d2)
        x = np.where(fresh[:, None], fresh_state[t], predicted[t] + np.einsum("sij,sj->si", gain[row], innovation))
        row = np.where(fresh, base, row)
        filtered[t], rows[t] = x, row
    since = rows - base
    return _Pass(filtered, predicted, since, nll)


def _backward(gains: _Gains, choice: np.ndarray, run: _Pass) -> tuple[np.ndarray, np.ndarray]:
    """RTS pass (candidate ``choice`` [S] of each series), by segment: smoothed states [T, S, n] from a
    forward pass, and the smoothed variances of the observed components [T, S, m]."""
    smoothed = run.filtered.copy()
    m = gains.precision.shape[-1]
    filtered, predicted, rts = (gains.flat(name) for name in ("filtered", "predicted", "rts"))
    covariance = filtered[gains.rows(choice, run.since[-1])]
    variances = np.empty((*smoothed.shape[:2], m))
    variances[-1] = np.diagonal(covariance, axis1=1, axis2=2)[:, :m]
    for t in range(len(smoothed) - 2, -1, -1):
        inside = (run.since[t + 1] != 0)[:, None]
        row = gains.rows(choice, run.since[t])
        gain = rts[row]
        correction = np.einsum("sij,sj->si", gain, smoothed[t + 1] - run.predicted[t + 1])
        smoothed[t] = np.where(inside, run.filtered[t] + correction, run.filtered[t])
        own = filtered[row]
        spread = covariance - predicted[gains.rows(choice, run.since[t + 1])]
        covariance = np.where(inside[..., None], own + gain @ spread @ np.swapaxes(gain, 1, 2), own)
        variances[t] = np.diagonal(covariance, axis1=1, axis2=2)[:, :m]
    return smoothed, variances


def _sliding_max(values: np.ndarray, half_width: int) -> np.ndarray:
    """The maximum of ``values`` [T, ...] over steps t - half_width .. t + half_width (within the array)."""
    out = values.copy()
    for shift in range(1, half_width + 1):
        np.maximum(out[shift:], values[:-shift], out=out[shift:])
        np.maximum(out[:-shift], values[shift:], out=out[:-shift])
    return out


def _two_sided_jumps(model: _Model, gains: tuple[_Gains, _Gains], choice: np.ndarray, y: np.ndarray, b: np.ndarray,
                     start: np.ndarray, run: _Pass, jump_d2: float, window: int) -> np.ndarray:
    """[T, S] bool: steps where the forward prediction from the past (``run``) and the backward filter's
    estimate from the present and future differ (squared Mahalanobis on the observed components) by more
    than ``jump_d2``, the largest within ``window`` steps either side. ``gains``: (forward, backward);
    ``choice`` [S]: each series' candidate."""
    ahead_gains, back_gains = gains
    back_start = np.concatenate([start[1:], np.ones_like(start[:1])])[::-1]
    back_input = -(b @ np.linalg.inv(model.transition).T)[::-1]
    back_input = np.concatenate([np.zeros_like(back_input[:1]), back_input[:-1]])
    back = _forward(model.reversed(), back_gains, choice, y[::-1], back_input, back_start, jump_d2)
    ahead = np.concatenate([np.zeros_like(run.since[:1]), run.since[:-1]]) + 1
    predicted = ahead_gains.flat("predicted")[ahead_gains.rows(choice, ahead)]
    filtered = back_gains.flat("filtered")[back_gains.rows(choice, back.since[::-1])]
    (a, c), (_, d) = (predicted[..., :2, :2] + filtered[..., :2, :2]).transpose(2, 3, 0, 1)
    gap, rate = (run.predicted - back.filtered[::-1]).transpose(2, 0, 1)[:2]
    d2 = np.where(start, 0.0, (d * gap**2 - 2.0 * c * gap * rate + a * rate**2) / (a * d - c * c))
    return (d2 > jump_d2) & (d2 >= _sliding_max(d2, window))


def _likeliest(model: _Model, gains: _Gains, y: np.ndarray, b: np.ndarray, start: np.ndarray,
               jump_d2: float) -> np.ndarray:
    """Per series [S], the process-noise candidate of ``gains`` (one per variance) with the best robust
    likelihood of the series' innovations."""
    n_candidates = gains.gain.shape[0]
    y_tiled, b_tiled, start_tiled = (np.tile(a, (1, n_candidates, *([1] * (a.ndim - 2)))) for a in (y, b, start))
    nll = _forward(model, gains, np.repeat(np.arange(n_candidates), y.shape[1]), y_tiled, b_tiled, start_tiled,
                   jump_d2, score=True).nll
    return nll.reshape(n_candidates, -1).argmin(axis=0)


def _smooth(model: _Model, y: np.ndarray, b: np.ndarray, start: np.ndarray, r: np.ndarray, q: np.ndarray,
            config: SmootherConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smoothed states [T, S, n], their observed components' variances [T, S, m] and steps since the
    segment start [T, S] from observations ``y``
    [T, S, m], inputs ``b`` [T, S, n] and forced segment starts ``start`` [T, S], each series with its
    likeliest process noise of ``q`` [G]."""
    jump_d2 = config.jump_sigma**2
    online_d2 = config.online_jump_sigma**2
    both = _gains((model,) * len(q) + (model.reversed(),) * len(q), np.tile(q, 2), r, len(y))
    gains = (both.pick(slice(0, len(q))), both.pick(slice(len(q), None)))
    choice = _likeliest(model, gains[0], y, b, start, online_d2)
    run = _forward(model, gains[0], choice, y, b, start, online_d2)
    for _ in range(config.jump_rounds):
        start = start | _two_sided_jumps(model, gains, choice, y, b, start, run, jump_d2, config.jump_window)
        run = _forward(model, gains[0], choice, y, b, start, online_d2)
    return (*_backward(gains[0], choice, run), run.since)


def _noise_variance(y: np.ndarray, start: np.ndarray, floor: float) -> float:
    """Observation noise variance shared by the series ``y`` [T, S] (known input removed): from the median
    absolute third difference inside segments (white noise: var = 20 var(e); a signal whose acceleration
    changes smoothly leaves almost nothing in it); at least ``floor``."""
    third = np.diff(y, n=3, axis=0)
    inside = ~(start[1:-2] | start[2:-1] | start[3:])
    if not inside.any():
        return floor
    return max(float((MAD_TO_STD * np.median(np.abs(third[inside]))) ** 2 / 20.0), floor)


# --------------------------------------------------------------------------------------------------------
# The trajectory table's checks and the smoothed states


def _check_table(df: pd.DataFrame) -> None:
    missing = [c for c in _NEEDED if c not in df.columns]
    if missing:
        raise ValueError(f"trajectories: the smoother needs column(s) {missing}")
    values = df[[*OBS_PHYS_COLUMNS, "accel_observed_mps2"]].to_numpy(dtype=np.float64)
    if not np.isfinite(values).all():
        raise ValueError("trajectories: o_* and accel_observed_mps2 must be finite for smoothing")


def _given_std(config: SmootherConfig, scale: float) -> float | None:
    """The noise std in physical units of a channel scaled by ``scale``, if ``config.noise_std`` is given."""
    return None if config.noise_std is None else config.noise_std * scale


def _smooth_speed(obs: np.ndarray, accel: np.ndarray, rows: Series, meta: TrajectoryMeta,
                  config: SmootherConfig) -> tuple[np.ndarray, np.ndarray]:
    """Own speed [T, S] (m/s): the integrated acceleration [T, S] (m/s^2) plus the offset of each series; and
    the offset's std [S] (m/s): the noise std over the root of the samples it is the mean of (the median's
    is sqrt(pi / 2) times that)."""
    integral = integrated(accel, meta.dt_s)
    residual = np.where(rows.valid, obs[..., I_V] - integral, np.nan)
    std = _given_std(config, meta.v_max_mps)
    if std is None:
        std = np.sqrt(_noise_variance(np.nan_to_num(residual), rows.first, 0.0))
    median = np.nanmedian(residual, axis=0)
    unclipped = rows.valid & (np.abs(integral + median) < meta.v_max_mps - _CLIP_MARGIN * std)
    count = unclipped.sum(axis=0)
    mean = np.where(unclipped, residual, 0.0).sum(axis=0) / np.maximum(count, 1)
    offset = np.where(count > 0, mean, median)
    lowest = np.where(rows.valid, -integral, -np.inf).max(axis=0)  # v >= 0 at every step
    highest = np.where(rows.valid, meta.v_max_mps - integral, np.inf).min(axis=0)  # v <= v_max at every step
    offset = np.where(lowest <= highest, np.clip(offset, lowest, highest), offset)
    n = np.where(count > 0, count, rows.valid.sum(axis=0) / (np.pi / 2))
    return np.maximum(integral + offset, 0.0), std / np.sqrt(np.maximum(n, 1.0))


def _slot_noise(y: np.ndarray, b: np.ndarray, start: np.ndarray, meta: TrajectoryMeta,
                config: SmootherConfig) -> np.ndarray:
    """Noise variances (m^2, (m/s)^2) of the slots' observed gaps and s * dv, [2]."""
    scales = (meta.sensing_range_m, meta.v_max_mps)
    given = [std for std in (_given_std(config, scale) for scale in scales) if std is not None]
    if given:  # config.noise_std is set, so every channel's std is given
        variances = [std**2 for std in given]
    else:
        free = y - np.cumsum(b[..., : y.shape[-1]], axis=0)
        variances = [_noise_variance(free[..., j], start, 0.0) for j in range(y.shape[-1])]
    return np.maximum(np.array(variances), (NOISE_FLOOR * np.asarray(scales)) ** 2)


def _smooth_slots(obs: np.ndarray, accel: np.ndarray, first: np.ndarray, meta: TrajectoryMeta,
                  config: SmootherConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Gaps (m), s * dv (m/s), their smoothed std [..., 2] (m, m/s) and steps since the segment start, each
    [T, S, 6], of the six neighbour slots; a lane change of the ego starts a new segment in every slot."""
    dt, n_steps = meta.dt_s, len(obs)
    lane = obs[..., I_K]
    start = first.copy()
    start[1:] |= lane[1:] != lane[:-1]
    start = np.repeat(start[..., None], 6, axis=-1).reshape(n_steps, -1)
    y = np.stack([obs[..., I_DP], obs[..., I_DV] * _SLOT_SIGN], axis=-1).reshape(n_steps, -1, 2)
    b = np.zeros((*y.shape[:-1], 3))
    b[1:] = -(_SLOT_SIGN * accel[:-1, :, None] * dt).reshape(n_steps - 1, -1, 1) * np.array([dt, 1.0, 0.0])
    model = _Model(np.array([[1.0, dt, dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]]), np.array([0.0, 0.0, 1.0]),
                   np.array([max(abs(meta.a_min_mps2), abs(meta.a_max_mps2)) ** 2]))
    r = _slot_noise(y, b, start, meta, config)
    x, variance, since = _smooth(model, y, b, start, r, np.asarray(config.jerk_grid_mps2) ** 2, config)
    shape = obs[..., I_DP].shape
    std = np.sqrt(np.maximum(variance, 0.0)).reshape(*shape, 2)
    return x[..., 0].reshape(shape), x[..., 1].reshape(shape), std, since.reshape(shape)


def _nobody_in_range(observed_gap: np.ndarray, since: np.ndarray, range_m: float, share: float) -> np.ndarray:
    """[T, ...] bool: rows whose segment (``since``: steps since its start, [T, ...]) has its observed gaps
    [T, ...] at the sensing range in at least ``share`` of its rows; in a segment of at most
    ``_SHORT_SEGMENT`` rows (an outlier that started one) the share over ``_EMPTY_HALF_WIDTH`` steps either
    side decides. A gap at the range is nobody there, and the recorder's noise clips at the range."""
    at_range = (observed_gap >= range_m * (1.0 - 1e-9)).reshape(len(since), -1)
    segment: np.ndarray = np.cumsum(since == 0, axis=0).reshape(at_range.shape)  # the stubs' reshape says 0-d
    ids = np.unique(segment + segment.max() * np.arange(segment.shape[1]), return_inverse=True)[1].reshape(
        segment.shape)
    length = np.bincount(ids.ravel())[ids]
    by_segment = np.bincount(ids.ravel(), weights=at_range.ravel())[ids] >= share * length
    total = np.cumsum(np.concatenate([np.zeros_like(at_range[:1], dtype=np.intp), at_range]), axis=0)
    steps = np.arange(len(since))
    high, low = np.minimum(steps + _EMPTY_HALF_WIDTH + 1, len(since)), np.maximum(steps - _EMPTY_HALF_WIDTH, 0)
    by_window = total[high] - total[low] >= share * (high - low)[:, None]
    return np.where(length <= _SHORT_SEGMENT, by_window, by_segment).reshape(since.shape)


def pools_scene(df: pd.DataFrame, config: SmootherConfig) -> bool:
    """Whether :func:`smooth_trajectories` takes the states of ``df`` from the scene (``config.scene`` and the
    table names the neighbours) rather than from each vehicle alone."""
    return config.scene and has_neighbours(df)


def smooth_trajectories(df: pd.DataFrame, meta: TrajectoryMeta, config: SmootherConfig | None = None) -> pd.DataFrame:
    """A copy of the trajectory table with the own speed, relative speeds and gaps (``o_*`` and ``s_*``)
    replaced by smoothed estimates (module docstring); lane index, actions and row order unchanged."""
    config = config or SmootherConfig()
    _check_table(df)
    out = df.copy()
    if df.empty:
        return out
    rows = Series.of(df)
    obs = rows.pad(df[list(OBS_PHYS_COLUMNS)].to_numpy(dtype=np.float64))
    accel = rows.pad(df["accel_observed_mps2"].to_numpy(dtype=np.float64))
    scene = scene_states(df, meta, config.noise_std) if pools_scene(df, config) else None
    gap, rate, std, since = _smooth_slots(obs, accel, rows.first, meta, config)
    segment = np.cumsum(since == 0, axis=0) - 1
    lane = obs[..., I_K, None]
    wall = (_SLOT_LEFT & (lane >= meta.n_lanes - 1)) | (_SLOT_RIGHT & (lane <= 0))
    if set(WALL_COLUMNS) <= set(df.columns):  # a network's lanes without a neighbour lane, as recorded
        right, left = (rows.pad(df[c].to_numpy(dtype=bool))[..., None] for c in WALL_COLUMNS)
        wall = wall | (_SLOT_LEFT & left) | (_SLOT_RIGHT & right)
    if scene is None:
        speed, series_std = _smooth_speed(obs, accel, rows, meta, config)
        speed_std = np.broadcast_to(series_std, speed.shape)
        empty = _nobody_in_range(obs[..., I_DP], since, meta.sensing_range_m, config.empty_share) & ~wall
    else:
        settled = rows.pad(scene.settled)
        speed, speed_std = rows.pad(scene.speed), rows.pad(scene.speed_std)
        gap = np.where(settled, rows.pad(scene.gap), gap)
        rate = np.where(settled, rows.pad(scene.dv) * _SLOT_SIGN, rate)
        pooled_std = np.stack([rows.pad(scene.gap_std), rows.pad(scene.dv_std)], axis=-1)
        std = np.where(settled[..., None], pooled_std, std)
        empty = rows.pad(scene.nobody) & ~wall
        segment = _renumbered(np.where(settled, rows.pad(scene.block), -1 - segment), rows.first)
    smoothed = obs.copy()
    smoothed[..., I_V] = speed
    smoothed[..., I_DP] = np.where(wall, 0.0, np.where(empty, meta.sensing_range_m,
                                                       np.clip(gap, 0.0, meta.sensing_range_m)))
    smoothed[..., I_DV] = np.where(wall | empty, 0.0, np.maximum(rate * _SLOT_SIGN, -speed[..., None]))
    phys = df[list(OBS_PHYS_COLUMNS)].to_numpy(dtype=np.float64, copy=True)
    rows.unpad(smoothed, phys)
    scaled = scale_observation(phys, meta.v_max_mps, meta.sensing_range_m, meta.n_lanes).astype(np.float64)
    out[[OBS_PHYS_COLUMNS[i] for i in _CONTINUOUS]] = phys[:, _CONTINUOUS]
    out[[OBS_SCALED_COLUMNS[i] for i in _CONTINUOUS]] = scaled[:, _CONTINUOUS]
    known = (wall | empty)[..., None]
    spread = np.zeros((len(df), 6, 2))
    rows.unpad(np.where(known, 0.0, std), spread)
    out[list(STATE_STD_COLUMNS)] = spread.transpose(0, 2, 1).reshape(len(df), -1)
    speed_spread = np.zeros(len(df))
    rows.unpad(speed_std, speed_spread)
    out[SPEED_STD_COLUMN] = speed_spread
    segments = np.zeros((len(df), 6), dtype=np.int64)
    rows.unpad(segment, segments)
    out[list(SEGMENT_COLUMNS)] = segments
    return out


def _renumbered(key: np.ndarray, first: np.ndarray) -> np.ndarray:
    """Per series and slot, segments numbered 0, 1, ... in time from a key [T, S, 6] that changes where a new
    segment starts; ``first`` [T, S] marks series starts and padding."""
    change = np.ones_like(key, dtype=bool)
    change[1:] = key[1:] != key[:-1]
    change |= first[..., None]
    count = np.cumsum(change, axis=0)
    return count - np.maximum.accumulate(np.where(first[..., None], count, 0), axis=0)
