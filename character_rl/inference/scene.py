"""Scene pooling: every vehicle's states from what all the vehicles of one episode observed (SPEC §8).

When a trajectory table names each slot's neighbour (``nb_*``) and holds the neighbours' own rows, each speed
and gap is observed several times over. With exact accelerations, every vehicle's speed is its integrated
acceleration plus one unknown offset per series, and every observation is linear in those offsets; weighted
least squares over all of them (rows the model cannot fit left out, the noise per kind from the residuals)
gives the offsets, their covariance and the gaps. The safety layer's cap bounds agents' leader gaps from below
and pins the gaps it held. Slots the scene cannot settle are left to :mod:`~character_rl.inference.smoothing`.
The model in full: ``docs/inference.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pandas as pd
import torch

from character_rl.env.layout import (
    FOLLOWER_LEFT,
    FOLLOWER_RIGHT,
    FOLLOWER_SAME,
    I_DP,
    I_DV,
    I_V,
    LEADER_LEFT,
    LEADER_RIGHT,
    LEADER_SAME,
)
from character_rl.env.safety import SafetyConfig
from character_rl.trajectories.schema import NEIGHBOUR_COLUMNS, OBS_PHYS_COLUMNS, TrajectoryMeta
from character_rl.trajectories.series import MAD_TO_STD, NOISE_FLOOR, Series, integrated

_MAX_PASSES = 12  # least-squares passes at most (:func:`_fitted`)
# On a lane graph a gap row further from the fit than this many noise stds is left out of the next pass: there some
# observed gaps do not move with the two cars' positions (SUMO's merge rules at a junction, side gaps across lanes
# and edges of other lengths), and kept they would bend the offsets of the block's cars. On a ring they all do.
_REJECT_STD = 4.0
_FOLLOWER = np.isin(np.arange(6), (FOLLOWER_LEFT, FOLLOWER_SAME, FOLLOWER_RIGHT))
_BESIDE = np.array([True, False, True])  # the L/S/R sides: the lanes beside the observer's
# Gaps the safety cap pins (:func:`_pinned`): a block whose agent rows sit above the gap their acceleration implies
# (by at most this many block std, with this many rows within this distance of the top) is lowered onto it; the
# rows then within that distance count as capped, observations of the gap with this std (m).
_CAP_LOWER_STD = 3.0
_CAP_CLUSTER_ROWS = 3
_CAP_CLUSTER_M = 0.02
_CAPPED_STD_M = 0.02


@dataclass(frozen=True)
class SceneStates:
    """Per table row: own speed and its std (m/s); per slot [rows, 6] the relative speed (m/s) and gap (m)
    with their stds, the block number (unique in the table; -1 where unsettled), whether the scene settled
    the slot, and whether the slot names nobody ("")."""

    speed: np.ndarray
    speed_std: np.ndarray
    dv: np.ndarray
    dv_std: np.ndarray
    gap: np.ndarray
    gap_std: np.ndarray
    block: np.ndarray
    settled: np.ndarray
    nobody: np.ndarray


def has_neighbours(df: pd.DataFrame) -> bool:
    """Whether the table names every slot's neighbour."""
    return set(NEIGHBOUR_COLUMNS) <= set(df.columns)


@dataclass(frozen=True)
class _Rows:
    """One episode's rows: series index, step, integrated acceleration ``I`` (m/s) and its integral ``Q``
    (m), per slot [n, 6] the neighbour's row in the episode (-1: none there) and whether it names nobody, and
    whether the row is on a junction's internal lane (a lane graph's table)."""

    series: np.ndarray
    step: np.ndarray
    integral: np.ndarray
    position: np.ndarray
    neighbour: np.ndarray
    nobody: np.ndarray
    junction: np.ndarray  # [n] bool: on a junction's internal lane (a lane id ":..."; never on the ring)

    @classmethod
    def of(cls, episode: pd.DataFrame, dt: float) -> _Rows:
        series = Series.of(episode)
        integral = integrated(series.pad(episode["accel_observed_mps2"].to_numpy(dtype=np.float64)), dt)
        position = np.cumsum(integral * dt, axis=0)  # x_t - x_first = dt sum_{first < tau <= t} I (I_first = 0)
        vehicle, names = pd.factorize(episode["vehicle_id"].astype(str))
        step = episode["step"].to_numpy(dtype=np.int64)
        grid = np.full((int(step.max()) + 1, len(names)), -1, dtype=np.int64)
        grid[step, vehicle] = np.arange(len(step))
        who = episode[list(NEIGHBOUR_COLUMNS)].to_numpy(dtype=object).astype(str)
        code = pd.Index(names).get_indexer(who.ravel()).reshape(who.shape)
        neighbour = np.where(code >= 0, grid[step[:, None], np.maximum(code, 0)], -1)
        junction = (episode["lane_id"].astype(str).str.startswith(":").to_numpy() if "lane_id" in episode.columns
                    else np.zeros(len(step), dtype=bool))
        return cls(series.row_series(), step, series.per_row(integral), series.per_row(position), neighbour,
                   who == "", junction)


def _mad_std(residual: np.ndarray, floor: float) -> float:
    """Robust std (median absolute deviation about 0) of ``residual``, at least ``floor``."""
    return max(float(MAD_TO_STD * np.median(np.abs(residual))), floor) if residual.size else floor


def _pairs(size: int, p: np.ndarray, q: np.ndarray, weight: np.ndarray, weighted_value: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
    """Normal equations [size, size], [size] of observations ``y ~ x (b[q] - b[p])``, given ``weight`` =
    w x^2 and ``weighted_value`` = w x y per observation."""
    flat = np.bincount(q * size + q, weight, size * size) + np.bincount(p * size + p, weight, size * size)
    flat -= np.bincount(p * size + q, weight, size * size) + np.bincount(q * size + p, weight, size * size)
    rhs = np.bincount(q, weighted_value, size) - np.bincount(p, weighted_value, size)
    return flat.reshape(size, size).astype(np.float64), rhs.astype(np.float64)  # float even with no observation


@dataclass(frozen=True)
class _Gaps:
    """The gap observations of one episode: observing row and slot, the back and front series, the step, the
    observed gap ``dp_obs`` and the drift ``Q_front - Q_back`` (m), and the block of each.

    Left out: the slots of a lane beside the observer whose leader and follower are the same car (alone in
    it, as the observer sees it). Only there can a pair stay neighbours while one passes the other, and the
    gap jump by the ring's length inside a block (in the observer's own lane nobody passes)."""

    row: np.ndarray
    slot: np.ndarray
    back: np.ndarray
    front: np.ndarray
    step: np.ndarray
    observed: np.ndarray
    drift: np.ndarray
    block: np.ndarray

    @property
    def value(self) -> np.ndarray:
        """``dp_obs - (Q_front - Q_back)`` (m): the block constant plus the offsets' drift, plus noise."""
        return self.observed - self.drift

    @classmethod
    def of(cls, rows: _Rows, obs: np.ndarray) -> _Gaps:
        who = rows.neighbour
        alone = (who[:, :3] == who[:, 3:]) & (who[:, :3] >= 0) & _BESIDE  # leader and follower at once
        row, slot = np.nonzero((who >= 0) & ~np.concatenate([alone, alone], axis=1))
        other = rows.neighbour[row, slot]
        follower = _FOLLOWER[slot]
        back, front = np.where(follower, other, row), np.where(follower, row, other)
        drift = rows.position[front] - rows.position[back]
        back, front, step = rows.series[back], rows.series[front], rows.step[row]
        order = np.lexsort((step, front, back))
        new = np.ones(len(order), dtype=bool)
        new[1:] = ((back[order][1:] != back[order][:-1]) | (front[order][1:] != front[order][:-1])
                   | (step[order][1:] > step[order][:-1] + 1))
        block = np.empty(len(order), dtype=np.int64)
        block[order] = np.cumsum(new) - 1
        return cls(row, slot, back, front, step, obs[row, I_DP.start + slot], drift, block)


@dataclass(frozen=True)
class _Speeds:
    """One episode's speed observations (m/s): own speeds of series ``series`` with the integrated
    acceleration ``I`` of each row, and per gap row the relative speed observed by series ``p`` of series
    ``q`` with ``I_q - I_p``: ``v_obs - I = b_s``, ``dv_obs - (I_q - I_p) = b_q - b_p`` (plus noise)."""

    observed: np.ndarray
    integral: np.ndarray
    series: np.ndarray
    observed_rate: np.ndarray
    relative_integral: np.ndarray
    p: np.ndarray
    q: np.ndarray

    @classmethod
    def of(cls, rows: _Rows, gaps: _Gaps, obs: np.ndarray) -> _Speeds:
        other = rows.neighbour[gaps.row, gaps.slot]
        return cls(obs[:, I_V], rows.integral, rows.series, obs[gaps.row, I_DV.start + gaps.slot],
                   rows.integral[other] - rows.integral[gaps.row], rows.series[gaps.row], rows.series[other])


@dataclass(frozen=True)
class _Fit:
    """The least squares of one pass: offsets [S] (m/s) and their covariance, per block the kept rows' count,
    mean step and mean ``dp - drift`` (m), each gap row's lever ``(t - the block's mean step) dt`` (s)."""

    b: np.ndarray
    covariance: np.ndarray
    count: np.ndarray
    mean_step: np.ndarray
    mean_value: np.ndarray
    lever: np.ndarray

    def speed(self, speeds: _Speeds) -> np.ndarray:
        return speeds.integral + self.b[speeds.series]

    def rate(self, speeds: _Speeds) -> np.ndarray:
        return speeds.relative_integral + self.b[speeds.q] - self.b[speeds.p]

    def gap(self, gaps: _Gaps) -> np.ndarray:
        """The fitted gaps (m), unclamped."""
        return gaps.drift + self.mean_value[gaps.block] + (self.b[gaps.front] - self.b[gaps.back]) * self.lever


def _least_squares(speeds: _Speeds, gaps: _Gaps, values: tuple[np.ndarray, ...], keep_gap: np.ndarray,
                   sigma: tuple[float, float], dt: float) -> _Fit:
    """One weighted least-squares pass, noise std ``sigma`` (m/s, m), over the (own speed, relative speed,
    gap) ``values``, each gap row weighted by ``keep_gap`` (0: left out; > 1: more precise than the noise);
    the block constants eliminated."""
    own, rate, gap = values
    w_v, w_g = sigma[0] ** -2, sigma[1] ** -2
    size, n_blocks = int(speeds.series.max()) + 1, int(gaps.block.max()) + 1 if len(gaps.block) else 0
    count = np.bincount(gaps.block, keep_gap, n_blocks)
    mean_step = np.bincount(gaps.block, keep_gap * gaps.step, n_blocks) / np.maximum(count, 1.0)
    value = gap - gaps.drift
    mean_value = np.bincount(gaps.block, keep_gap * value, n_blocks) / np.maximum(count, 1.0)
    lever = (gaps.step - mean_step[gaps.block]) * dt
    normal, rhs = _pairs(size, speeds.p, speeds.q, np.full(len(rate), w_v), w_v * (rate - speeds.relative_integral))
    gap_weight = w_g * keep_gap * lever
    gap_normal, gap_rhs = _pairs(size, gaps.back, gaps.front, gap_weight * lever,
                                 gap_weight * (value - mean_value[gaps.block]))
    normal += gap_normal + np.diag(np.bincount(speeds.series, None, size) * w_v)
    rhs += gap_rhs + np.bincount(speeds.series, w_v * (own - speeds.integral), size)
    normal += np.eye(size) * 1e-12 * np.trace(normal)
    covariance = np.linalg.inv(normal)
    return _Fit(covariance @ rhs, covariance, count, mean_step, mean_value, lever)


def _imputed(observed: np.ndarray, fitted: np.ndarray, sigma: float, bound: float) -> np.ndarray:
    """``observed`` with each value at a clip bound ``+-bound`` replaced by its expectation beyond the bound
    under N(fitted, sigma^2): ``mu + sigma phi(a) / Q(a)``, a = (bound - mu) / sigma (mirrored below)."""
    out = observed.copy()
    for sign in (1.0, -1.0):
        at = sign * observed >= bound * (1.0 - 1e-9)
        if at.any():
            a = (bound - sign * fitted[at]) / sigma
            log_tail = torch.special.log_ndtr(torch.from_numpy(-a)).numpy()
            out[at] = fitted[at] + sign * sigma * np.exp(-0.5 * a * a - 0.5 * np.log(2.0 * np.pi) - log_tail)
    return out


def _merged(gaps: _Gaps, fit: _Fit, dt: float, sensing_m: float) -> _Gaps:
    """``gaps`` with the blocks of one pair merged where the fit puts them at the same constant: within half
    the sensing range, where another winding of the ring would differ by its length. The same two cars are
    neighbours again and again as lane changes shuffle them (350 pairs had 4.3 blocks each in a 3000-step
    episode), and every block of a pair and winding shares one constant."""
    n_blocks = len(fit.count)
    some_row = np.zeros(n_blocks, dtype=np.int64)
    some_row[gaps.block] = np.arange(len(gaps.block))
    back, front = gaps.back[some_row], gaps.front[some_row]
    constant = fit.mean_value - (fit.b[front] - fit.b[back]) * fit.mean_step * dt
    order = np.lexsort((constant, front, back))
    alone = fit.count[order] == 0  # no kept row, no constant: merged with nothing
    new = np.ones(n_blocks, dtype=bool)
    new[1:] = ((back[order][1:] != back[order][:-1]) | (front[order][1:] != front[order][:-1])
               | (np.diff(constant[order]) > 0.5 * sensing_m) | alone[1:] | alone[:-1])
    merged = np.empty(n_blocks, dtype=np.int64)
    merged[order] = np.cumsum(new) - 1
    return replace(gaps, block=merged[gaps.block])


@dataclass(frozen=True)
class _State:
    """What one pass hands the next: the observations to fit (clipped ones imputed), the gap rows kept and
    the noise std (m/s, m)."""

    values: tuple[np.ndarray, ...]
    keep_gap: np.ndarray
    sigma: tuple[float, float]


def _passes(speeds: _Speeds, gaps: _Gaps, meta: TrajectoryMeta, state: _State, estimate_noise: bool,
            reject: bool) -> tuple[_Fit, _State]:
    """Passes of :func:`_least_squares` from ``state`` until the kept gap rows settle. After each, the noise
    std from the residuals of the unclipped rows (if ``estimate_noise``), the clipped observations replaced
    by their expectation beyond the clip bound given the fit (EM for censored observations), and the gap
    rows the fit puts above 0 (with ``reject``, those within ``_REJECT_STD`` noise stds of it)."""
    v_max, sensing = meta.v_max_mps, meta.sensing_range_m
    floors = (NOISE_FLOOR * v_max, NOISE_FLOOR * sensing)
    raw, bounds = (speeds.observed, speeds.observed_rate, gaps.observed), (v_max, v_max, sensing)
    inside = [np.abs(r) < b * (1.0 - 1e-9) for r, b in zip(raw, bounds, strict=True)]
    for attempt in range(_MAX_PASSES):
        fit = _least_squares(speeds, gaps, state.values, state.keep_gap, state.sigma, meta.dt_s)
        fitted = (fit.speed(speeds), fit.rate(speeds), fit.gap(gaps))
        sigma = state.sigma
        if estimate_noise:
            speed_residual = [(r - f)[i] for r, f, i in zip(raw[:2], fitted[:2], inside[:2], strict=True)]
            gap_residual = (raw[2] - fitted[2])[inside[2] & state.keep_gap]
            sigma = (_mad_std(np.concatenate(speed_residual), floors[0]), _mad_std(gap_residual, floors[1]))
        per_kind = (sigma[0], sigma[0], sigma[1])
        values = tuple(_imputed(r, f, s, b) for r, f, s, b in zip(raw, fitted, per_kind, bounds, strict=True))
        keep = fitted[2] > 0.0
        if reject:
            keep &= ~(inside[2] & (np.abs(raw[2] - fitted[2]) > _REJECT_STD * sigma[1]))
        settled = attempt >= 2 and np.array_equal(state.keep_gap, keep)
        state = _State(values, keep, sigma)
        if settled:
            break
    return fit, state


def _fitted(speeds: _Speeds, gaps: _Gaps, meta: TrajectoryMeta, noise_std: float | None, reject: bool
            ) -> tuple[_Fit, _Gaps, _State]:
    """:func:`_passes` from unit weights (or the given noise std, scaled units), then again with the blocks
    merged (:func:`_merged`); returns the last fit, the gap rows with their merged blocks and the last state.
    ``reject``: leave out the gap rows far from the fit (a lane graph's, :data:`_REJECT_STD`)."""
    floors = (NOISE_FLOOR * meta.v_max_mps, NOISE_FLOOR * meta.sensing_range_m)
    sigma = (1.0, 1.0) if noise_std is None else (max(noise_std * meta.v_max_mps, floors[0]),
                                                  max(noise_std * meta.sensing_range_m, floors[1]))
    state = _State((speeds.observed, speeds.observed_rate, gaps.observed), np.ones(len(gaps.observed), dtype=bool),
                   sigma)
    fit, state = _passes(speeds, gaps, meta, state, noise_std is None, reject)
    gaps = _merged(gaps, fit, meta.dt_s, meta.sensing_range_m)
    fit, state = _passes(speeds, gaps, meta, state, noise_std is None, reject)
    return fit, gaps, state


@dataclass(frozen=True)
class _CapRows:
    """The gap rows the safety cap bounds: an agent's same-lane leader, and the target lane's leader in a
    step it changed lanes, where the executed acceleration ``accel`` (m/s^2) was above the emergency braking
    (below it the cap says nothing about the gap)."""

    bounded: np.ndarray
    accel: np.ndarray
    config: SafetyConfig

    @classmethod
    def of(cls, episode: pd.DataFrame, gaps: _Gaps, meta: TrajectoryMeta) -> _CapRows | None:
        config = meta.safety_config()
        if not config.enabled:
            return None
        agent = episode["is_agent"].to_numpy(dtype=bool)[gaps.row]
        change = episode["lane_change_observed"].to_numpy()[gaps.row]
        accel = episode["accel_observed_mps2"].to_numpy(dtype=np.float64)[gaps.row]
        leader = ((gaps.slot == LEADER_SAME) | ((gaps.slot == LEADER_LEFT) & (change == 1))
                  | ((gaps.slot == LEADER_RIGHT) & (change == -1)))
        return cls(agent & leader & (accel > -config.emergency_decel_mps2 * (1.0 - 1e-9)), accel, config)

    def implied(self, fit: _Fit, speeds: _Speeds, gaps: _Gaps, keep_gap: np.ndarray, meta: TrajectoryMeta
                ) -> tuple[np.ndarray, np.ndarray]:
        """The least gap (m) each bounded row's acceleration allows under the Krauss cap of
        :mod:`~character_rl.env.safety` given the fitted speeds: ``v + a dt <= v_safe(gap)`` inverted, with
        equality where the cap held the car; and which rows give one: kept by the fit (not alongside), inside
        the sensing range (beyond it the layer sees no leader), the cap's clamps not in play."""
        c, dt = self.config, meta.dt_s
        v = fit.speed(speeds)[gaps.row]
        v_leader = np.maximum(v + fit.rate(speeds), 0.0)
        tau_b = c.reaction_time_s * c.decel_mps2
        reach = v + self.accel * dt + tau_b
        gap = (reach**2 - tau_b**2 - v_leader**2) / (2.0 * c.decel_mps2) + c.min_gap_m
        fitted = fit.gap(gaps)
        inside = (keep_gap > 0) & (fitted < meta.sensing_range_m)
        return gap, self.bounded & inside & (reach > 0.0) & (gap > c.min_gap_m)


def _pinned(fit: _Fit, gaps: _Gaps, implied: np.ndarray, bounded: np.ndarray, sigma: float
            ) -> tuple[_Fit, np.ndarray]:
    """The fit with each block's constant moved by the safety cap, and the rows then taken as capped.

    Every bounded row's gap is at least its implied gap, exactly so where the cap held the car (5 % of the
    agents' leader rows in rollouts, in long runs). A block whose fitted gaps fall below the bound somewhere is
    raised until none does (the truth satisfies every bound); one that lies above the bound by at most
    ``_CAP_LOWER_STD`` of its constant's std, with at least ``_CAP_CLUSTER_ROWS`` rows within ``_CAP_CLUSTER_M``
    (or the constant's std, if smaller) of the top (a capped run, not one near miss), is lowered onto it."""
    n_blocks = len(fit.count)
    excess = implied - fit.gap(gaps)
    top = np.full(n_blocks, -np.inf)
    np.maximum.at(top, gaps.block[bounded], excess[bounded])
    std = sigma / np.sqrt(np.maximum(fit.count, 1.0))
    within = np.minimum(_CAP_CLUSTER_M, std)[gaps.block]  # on exact data, exactly at the top
    near = bounded & (excess >= top[gaps.block] - within)
    cluster = np.bincount(gaps.block[near], minlength=n_blocks)
    lowered = (top < 0.0) & (top > -_CAP_LOWER_STD * std) & (cluster >= _CAP_CLUSTER_ROWS)
    moved = (top > 0.0) | lowered
    fit = replace(fit, mean_value=fit.mean_value + np.where(moved, top, 0.0))
    capped = bounded & moved[gaps.block] & (implied - fit.gap(gaps) >= -within)
    return fit, capped


def _cap_pinned(fit: _Fit, speeds: _Speeds, gaps: _Gaps, state: _State, caps: _CapRows, meta: TrajectoryMeta
                ) -> _Fit:
    """The fit with the gaps the safety cap pins (:func:`_pinned`): the blocks moved, then one more least
    squares with the capped rows as observations of their implied gap (std ``_CAPPED_STD_M``), which also
    tells the pair's relative speed, and the blocks moved again."""
    sigma = state.sigma[1]
    implied, bounded = caps.implied(fit, speeds, gaps, state.keep_gap, meta)
    fit, capped = _pinned(fit, gaps, implied, bounded, sigma)
    values = (*state.values[:2], np.where(capped, implied, state.values[2]))
    weight = state.keep_gap * (1.0 + (sigma / _CAPPED_STD_M) ** 2 * capped)
    fit = _least_squares(speeds, gaps, values, weight, state.sigma, meta.dt_s)
    implied, bounded = caps.implied(fit, speeds, gaps, state.keep_gap, meta)
    return _pinned(fit, gaps, implied, bounded, sigma)[0]


def _episode_states(episode: pd.DataFrame, meta: TrajectoryMeta, noise_std: float | None) -> SceneStates:
    """:class:`SceneStates` of one episode's rows (blocks numbered from 0)."""
    obs = episode[list(OBS_PHYS_COLUMNS)].to_numpy(dtype=np.float64)
    rows = _Rows.of(episode, meta.dt_s)
    gaps = _Gaps.of(rows, obs)
    speeds = _Speeds.of(rows, gaps, obs)
    fit, gaps, state = _fitted(speeds, gaps, meta, noise_std, reject=bool(rows.junction.any()))
    caps = _CapRows.of(episode, gaps, meta)
    if caps is not None:
        fit = _cap_pinned(fit, speeds, gaps, state, caps, meta)
    gap_sigma = state.sigma[1]
    variance = np.diagonal(fit.covariance)
    pair_variance = variance[speeds.p] + variance[speeds.q] - 2.0 * fit.covariance[speeds.p, speeds.q]
    speed = fit.speed(speeds)
    settled_rows = fit.count[gaps.block] > 0
    at = (gaps.row, gaps.slot)
    out = {name: np.full((len(obs), 6), np.nan) for name in ("dv", "dv_std", "gap", "gap_std")}
    out["dv"][at] = fit.rate(speeds)
    out["dv_std"][at] = np.sqrt(np.maximum(pair_variance, 0.0))
    out["gap"][at] = np.clip(fit.gap(gaps), 0.0, meta.sensing_range_m)
    out["gap_std"][at] = np.sqrt(gap_sigma**2 / np.maximum(fit.count[gaps.block], 1.0) + fit.lever**2 * pair_variance)
    settled = np.zeros((len(obs), 6), dtype=bool)
    settled[at] = settled_rows
    block = np.full((len(obs), 6), -1, dtype=np.int64)
    block[at] = np.where(settled_rows, gaps.block, -1)
    return SceneStates(speed=np.maximum(speed, 0.0), speed_std=np.sqrt(np.maximum(variance[rows.series], 0.0)),
                       block=block, settled=settled, nobody=rows.nobody, **out)


def scene_states(df: pd.DataFrame, meta: TrajectoryMeta, noise_std: float | None = None) -> SceneStates:
    """:class:`SceneStates` of every row of ``df`` (module docstring), episode by episode; ``noise_std``: the
    observation noise std in scaled units, None to estimate it per episode."""
    if not has_neighbours(df):
        raise ValueError(f"trajectories: scene pooling needs the neighbour columns {list(NEIGHBOUR_COLUMNS)}")
    episode = df["episode"].to_numpy()
    merged: dict[str, np.ndarray] = {}
    blocks = 0
    for value in pd.unique(episode):
        at = np.flatnonzero(episode == value)
        part = _episode_states(df.iloc[at], meta, noise_std)
        for name in SceneStates.__dataclass_fields__:
            values = getattr(part, name)
            if name == "block":
                values = np.where(values >= 0, values + blocks, -1)
            if name not in merged:
                merged[name] = np.empty((len(df), *values.shape[1:]), dtype=values.dtype)
            merged[name][at] = values
        blocks += int(part.block.max()) + 1 if part.block.size else 0
    return SceneStates(**merged)
