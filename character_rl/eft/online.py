"""Online character inference (SPEC §10): a sliding window of every vehicle's observation-action pairs, and the
characters of the vehicles the inferring agents have seen, re-estimated every K steps.

Observations are shared between vehicles, as in the authors' setup: the observer reads each vehicle's own
six-neighbour observation (the env's, in physical units) rather than rebuilding it from its own sensors, and its
observed actions (speed difference / dt, the lane change the world reports between its lanes), as a trajectory
recording has them. One pooled observer serves all inferring agents: a vehicle seen by any of them is estimated
once, for all of them, and every estimate of a step is one batched call. The observer model is the estimator's
(:mod:`character_rl.inference.likelihood`: the safety layer's cap and lane feasibility, the world's lane rules,
SUMO's hold on an agent censored, its route lane changes left out).

Vehicles come and go (a roundabout's flows, an agent's trips): a vehicle gets a column when it first appears; a
vehicle that leaves the road loses its column, its window and its estimate, except a learning agent, whose id
comes back for its next trip: its window and estimate are kept, each trip a series of its own (no pair joins one
trip's end to the next trip's start), its estimate pooling them, as the recorded inference does (one driver, one
character).

The window becomes the estimator's samples by the recorder's own code: a
:class:`~character_rl.trajectories.drive.Recording` of the window (lane changes by
:func:`~character_rl.trajectories.drive.lane_changes`, trips by :class:`~character_rl.trajectories.drive.
TripNumbers`), then :func:`~character_rl.trajectories.table.recording_frame` and
:func:`~character_rl.inference.samples.samples_from_trajectories`. A vehicle's first estimate is
:func:`~character_rl.inference.estimator.estimate_characters` with ``EftConfig.estimator``'s budget; the later ones
start from the last estimate: ``EftConfig.warm_iterations`` Adam steps on the estimator's own objective
(:class:`~character_rl.inference.fast_nll.ActorNLL`), the best point kept, the character held inside C (the
estimator has no warm start of its own).
"""

from __future__ import annotations

import heapq
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch

from character_rl.eft.config import EftConfig
from character_rl.env.layout import ACTION_DIM, OBS_DIM
from character_rl.inference.estimator import estimate_characters
from character_rl.inference.fast_nll import ActorNLL
from character_rl.inference.likelihood import InferenceSamples
from character_rl.inference.samples import TargetSamples, policy_rows, samples_from_trajectories
from character_rl.rl.policy import Policy
from character_rl.trajectories.drive import Recording, lane_changes
from character_rl.trajectories.schema import TrajectoryMeta
from character_rl.trajectories.table import recording_frame

_CURVATURE_WARNING = "character inference: the curvature"  # standard errors are not used online

# The window's arrays: (kind, trailing shape, dtype, fill); a snapshot's [window + 1, C, ...], a step's [window, C, ...]
_WINDOW: dict[str, tuple[str, tuple[int, ...], type, object]] = {
    "obs": ("snapshot", (OBS_DIM,), np.float64, np.nan),
    "trip": ("snapshot", (), np.int64, 0),
    "lane": ("snapshot", (), np.int64, 0),  # codes into the observer's lane ids, 0: absent
    "lane_closed": ("step", (2,), np.bool_, False),
    "accel_held": ("step", (), np.bool_, False),
    "lane_by_world": ("step", (), np.bool_, False),
}


@dataclass(frozen=True)
class WorldRules:
    """What the world's rules did in one step to the vehicles ``ids`` the env drove in it (its agents, in the step's
    rows): ``lane_closed`` [n, 2] a change to the right / left refused by a rule besides the safety layer's gap
    check (:meth:`RingTraffic.lane_closed`), ``accel_held`` [n] SUMO realised less than the applied acceleration
    and ``lane_by_world`` [n] SUMO changed the lane for the route (:meth:`RingTraffic.world_flags`)."""

    ids: Sequence[str]
    lane_closed: np.ndarray
    accel_held: np.ndarray
    lane_by_world: np.ndarray


class OnlineInference:
    """The pooled observer of one episode (module docstring): :meth:`reset`, then :meth:`record` after the reset
    and after every step, :meth:`see` the vehicles the inferring agents observe, :meth:`update` when :attr:`due`.
    ``lane_change_between(lane id before, lane id after)`` (the env's, -1 / 0 / +1): a vehicle's lane change
    between two snapshots, from the lanes :meth:`record` is given (None: the lane index difference, as on a ring)."""

    def __init__(self, policy: Policy, meta: TrajectoryMeta, config: EftConfig,
                 lane_change_between: Callable[[str, str], int] | None = None) -> None:
        self.policy, self.meta, self.config = policy, meta, config
        self.between = lane_change_between
        self.estimates: dict[str, np.ndarray] = {}  # vehicle id -> its latest character estimate [3]
        self.estimated_at: dict[str, int] = {}  # vehicle id -> the transitions recorded when it was made
        self.reset([], np.zeros((0, 3)), np.zeros(0), np.nan)

    def reset(self, agents: Sequence[str], truth: np.ndarray, v_target_mps: np.ndarray,
              v_target_default_mps: float) -> None:
        """A new episode whose learning agents are ``agents`` (their true characters [n, 3] go only into the
        recording's columns, never into an estimate; their ``v_target_mps`` [n] is known to the observer); every other
        vehicle, also one that appears later, has no character (NaN) and v* ``v_target_default_mps`` (m/s)."""
        self._agents = {a: i for i, a in enumerate(agents)}
        self._agent_truth = np.asarray(truth, dtype=np.float64).reshape(len(self._agents), 3)
        self._agent_v = np.asarray(v_target_mps, dtype=np.float64).reshape(len(self._agents))
        self._v_default = float(v_target_default_mps)
        self._owner: list[str | None] = []  # column -> its vehicle (None: free)
        self._column: dict[str, int] = {}
        self._free: list[int] = []  # a heap: the lowest free column is taken first
        self._lane_ids, self._lane_code = [""], {"": 0}
        self._arrays = {name: self._new(name, 16) for name in _WINDOW}
        self._is_agent, self._truth, self._v_target = np.zeros(16, bool), np.full((16, 3), np.nan), np.zeros(16)
        self._snapshots = 0
        self._seen: set[str] = set()
        self.estimates, self.estimated_at = {}, {}

    def _new(self, name: str, width: int) -> np.ndarray:
        kind, shape, dtype, fill = _WINDOW[name]
        rows = self.config.window + (1 if kind == "snapshot" else 0)
        return np.full((rows, width, *shape), fill, dtype=dtype)

    @property
    def transitions(self) -> int:
        """Steps recorded since the reset."""
        return max(self._snapshots - 1, 0)

    @property
    def tracked(self) -> list[str]:
        """The vehicles with a window now, in column order."""
        return [v for v in self._owner if v is not None]

    def record(self, ids: list[str], obs_phys: np.ndarray, lanes: Sequence[str] | None = None,
               trips: np.ndarray | None = None, rules: WorldRules | None = None) -> None:
        """The physical observations [N, 14] of the vehicles ``ids`` on the road after the reset or a step, their
        lane ids ``lanes`` [N] (needed with ``lane_change_between``) and trip numbers ``trips`` [N]
        (:class:`~character_rl.trajectories.drive.TripNumbers`; default 0: no trips), and for a step what the
        world's ``rules`` did in it; a vehicle missing from ``ids`` is off the road (NaN), and dropped unless it is
        a learning agent (module docstring)."""
        if self.between is not None and lanes is None:
            raise ValueError("lanes: the observer reads lane changes between lanes (lane_change_between): give the "
                             "lane of every vehicle")
        cols = self._columns(ids)
        a, window = self._arrays, self.config.window
        slot = self._snapshots % (window + 1)
        for name in ("obs", "trip", "lane"):
            a[name][slot] = _WINDOW[name][3]
        a["obs"][slot, cols] = obs_phys
        if trips is not None:
            a["trip"][slot, cols] = trips
        if lanes is not None:
            a["lane"][slot, cols] = [self._lane_code.setdefault(lane, len(self._lane_code)) for lane in lanes]
            self._lane_ids.extend(list(self._lane_code)[len(self._lane_ids):])
        if self._snapshots > 0:
            step = (self._snapshots - 1) % window
            for name in ("lane_closed", "accel_held", "lane_by_world"):
                a[name][step] = False
            if rules is not None:
                row = {v: i for i, v in enumerate(rules.ids) if v in self._column}
                if row:
                    at = np.array([self._column[v] for v in row], dtype=np.int64)
                    rows = np.fromiter(row.values(), dtype=np.int64, count=len(row))
                    for name in ("lane_closed", "accel_held", "lane_by_world"):
                        a[name][step, at] = getattr(rules, name)[rows]
        self._snapshots += 1
        self._drop_absent(cols)

    def _columns(self, ids: list[str]) -> np.ndarray:
        """The columns of ``ids``; a new vehicle takes the lowest free one (the window grows when none is)."""
        for vid in ids:
            if vid in self._column:
                continue
            if self._free:
                col = heapq.heappop(self._free)
                self._owner[col] = vid
            else:
                col = len(self._owner)
                self._owner.append(vid)
                if col >= len(self._is_agent):
                    self._grow(2 * col)
            self._column[vid] = col
            agent = self._agents.get(vid)
            self._is_agent[col] = agent is not None
            self._truth[col] = np.nan if agent is None else self._agent_truth[agent]
            self._v_target[col] = self._v_default if agent is None else self._agent_v[agent]
        return np.array([self._column[v] for v in ids], dtype=np.int64)

    def _grow(self, width: int) -> None:
        old = len(self._is_agent)
        for name, array in self._arrays.items():
            self._arrays[name] = grown = self._new(name, width)
            grown[:, :old] = array
        self._is_agent = np.concatenate([self._is_agent, np.zeros(width - old, bool)])
        self._truth = np.concatenate([self._truth, np.full((width - old, 3), np.nan)])
        self._v_target = np.concatenate([self._v_target, np.zeros(width - old)])

    def _drop_absent(self, cols: np.ndarray) -> None:
        """Free the columns of the vehicles off the road now that are no learning agents: window and estimate."""
        present = np.zeros(len(self._owner), dtype=bool)
        present[cols] = True
        for col in np.flatnonzero(~present).tolist():
            vid = self._owner[col]
            if vid is None or vid in self._agents:
                continue
            for name, array in self._arrays.items():
                array[:, col] = _WINDOW[name][3]
            self._owner[col] = None
            heapq.heappush(self._free, col)
            del self._column[vid]
            self._seen.discard(vid)
            self.estimates.pop(vid, None)
            self.estimated_at.pop(vid, None)

    def see(self, ids: Iterable[str]) -> None:
        """Vehicles an inferring agent observed (in one of its six neighbour slots); they are estimated from now on."""
        self._seen.update(ids)

    @property
    def due(self) -> bool:
        """Whether this step is a re-estimation step (every ``EftConfig.every`` transitions)."""
        return self.transitions > 0 and self.transitions % self.config.every == 0

    def recording(self) -> Recording:
        """The window as a recording: its last (up to ``window`` + 1) snapshots, in time order, a vehicle per column
        (a free column's id is "" and it holds no observation)."""
        window, n = self.config.window, len(self._owner)
        snaps = np.arange(max(0, self._snapshots - window - 1), self._snapshots)
        snap, step = snaps % (window + 1), snaps[:-1] % window
        a = {name: array[snap if _WINDOW[name][0] == "snapshot" else step, :n] for name, array in self._arrays.items()}
        lane_change = None if self.between is None else lane_changes(a["lane"], self._lane_ids, self.between)
        return Recording(vehicle_ids=[v or "" for v in self._owner], is_agent=self._is_agent[:n],
                         characters=self._truth[:n], v_target_mps=self._v_target[:n], obs_phys=a["obs"],
                         proto=np.full((len(step), n, ACTION_DIM), np.nan), dt_s=self.meta.dt_s,  # not observed
                         trip=a["trip"], lane_change=lane_change, lane_closed=a["lane_closed"],
                         accel_held=a["accel_held"], lane_by_world=a["lane_by_world"])

    def frame(self) -> pd.DataFrame:
        """The window as trajectory rows (:func:`~character_rl.trajectories.table.recording_frame`; ``step`` counts
        from the window's first snapshot)."""
        return recording_frame(self.recording(), 0, self.meta)

    def targets(self, frame: pd.DataFrame) -> list[str]:
        """The seen vehicles with at least ``estimator.min_samples`` of the estimator's rows in the window's
        ``frame`` (:meth:`frame`), in column order."""
        counts = policy_rows(frame)["vehicle_id"].value_counts()
        low = self.config.estimator.min_samples
        return [v for v in self.tracked if v in self._seen and counts.get(v, 0) >= low]

    def samples(self, vehicle_ids: Sequence[str], frame: pd.DataFrame | None = None) -> TargetSamples:
        """The estimator's samples of ``vehicle_ids`` from the window (``frame``: :meth:`frame`, made if None)."""
        frame = self.frame() if frame is None else frame
        return samples_from_trajectories(frame, self.meta, self.config.estimator, vehicle_ids=vehicle_ids)

    def update(self) -> list[str]:
        """Re-estimate every target (:meth:`targets`): the new ones cold, the others warm-started; returns them."""
        frame = self.frame()
        targets = self.targets(frame)
        if not targets:
            return []
        cold = [v for v in targets if v not in self.estimates]
        warm = [v for v in targets if v in self.estimates]
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=_CURVATURE_WARNING)
            for ids, estimate in ((cold, self._cold), (warm, self._warm)):
                if ids:
                    for vid, c in zip(ids, estimate(self.samples(ids, frame).samples, ids), strict=True):
                        self.estimates[vid], self.estimated_at[vid] = c, self.transitions
        return targets

    def _cold(self, samples: InferenceSamples, ids: list[str]) -> np.ndarray:
        """First estimates [V, 3] by the batched estimator."""
        result = estimate_characters(self.policy.actor, self.policy.character_space, samples, self.config.estimator,
                                     progress=False)
        return result.c_hat

    def _warm(self, samples: InferenceSamples, ids: list[str]) -> np.ndarray:
        """Estimates [V, 3] warm-started from the last ones."""
        start = np.array([self.estimates[v] for v in ids])
        return warm_start(self.policy, samples, start, self.config)

    def characters(self, ids: list[str]) -> np.ndarray:
        """The latest estimates [N, 3] of the vehicles ``ids``, NaN for those without one yet."""
        nan = np.full(3, np.nan)
        return np.array([self.estimates.get(v, nan) for v in ids], dtype=np.float64).reshape(len(ids), 3)


def warm_start(policy: Policy, samples: InferenceSamples, start: np.ndarray, config: EftConfig) -> np.ndarray:
    """Characters [V, 3] after ``config.warm_iterations`` Adam steps of size ``config.warm_lr`` (scaled units) on
    the estimator's NLL from ``start`` [V, 3], each vehicle's best point kept, clamped into C after every step."""
    space = policy.character_space
    objective = ActorNLL(policy.actor, samples, config.estimator.sigma, config.estimator.cap_tol)
    u = torch.as_tensor(space.scale(start), dtype=torch.float32).unsqueeze(0).contiguous()  # [1, V, 3]
    active = torch.ones(u.shape[:2], dtype=torch.bool)
    best_u, best = u.clone(), torch.full(u.shape[:2], torch.inf)
    m, v = torch.zeros_like(u), torch.zeros_like(u)  # Adam's moments (betas 0.9, 0.999, as torch's defaults)
    for step in range(config.warm_iterations + 1):
        nll, grad = objective(u, active)
        better = nll < best
        best, best_u = torch.where(better, nll, best), torch.where(better.unsqueeze(-1), u, best_u)
        if step == config.warm_iterations:
            break
        m.lerp_(grad, 0.1)
        v.lerp_(grad * grad, 0.001)
        t = step + 1
        u -= config.warm_lr * (m / (1 - 0.9**t)) / ((v / (1 - 0.999**t)).sqrt() + 1e-8)
        u.clamp_(-1.0, 1.0)
    return space.unscale(best_u[0].numpy().astype(np.float64))
