"""Online character inference (SPEC §10): a sliding window of every vehicle's observation-action pairs, and the
characters of the vehicles the inferring agents have seen, re-estimated every K steps.

Observations are shared between vehicles, as in the authors' setup: the observer reads each vehicle's own
six-neighbour observation (the env's, in physical units) rather than rebuilding it from its own sensors, and its
observed actions (speed difference / dt, lane difference), as a trajectory recording has them. One pooled
observer serves all inferring agents: a vehicle seen by any of them is estimated once, for all of them, and every
estimate of a step is one batched call. The observer model is the estimator's
(:mod:`character_rl.inference.likelihood`: the safety layer's cap and lane feasibility, the world's lane rules).

The window becomes the estimator's samples by the recorder's own code: a
:class:`~character_rl.trajectories.drive.Recording` of the window, then
:func:`~character_rl.trajectories.table.recording_frame` and
:func:`~character_rl.inference.samples.samples_from_trajectories`. A vehicle's first estimate is
:func:`~character_rl.inference.estimator.estimate_characters` with ``EftConfig.estimator``'s budget; the later ones
start from the last estimate: ``EftConfig.warm_iterations`` Adam steps on the estimator's own objective
(:class:`~character_rl.inference.fast_nll.ActorNLL`), the best point kept, the character held inside C (the
estimator has no warm start of its own).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable

import numpy as np
import torch

from character_rl.eft.config import EftConfig
from character_rl.env.layout import ACTION_DIM, I_V, OBS_DIM
from character_rl.inference.estimator import estimate_characters
from character_rl.inference.fast_nll import ActorNLL
from character_rl.inference.likelihood import InferenceSamples
from character_rl.inference.samples import samples_from_trajectories
from character_rl.rl.policy import Policy
from character_rl.trajectories.drive import Recording
from character_rl.trajectories.schema import TrajectoryMeta
from character_rl.trajectories.table import recording_frame

_CURVATURE_WARNING = "character inference: the curvature"  # standard errors are not used online


class OnlineInference:
    """The pooled observer of one episode (module docstring): :meth:`reset`, then :meth:`record` after the reset
    and after every step, :meth:`see` the vehicles the inferring agents observe, :meth:`update` when :attr:`due`."""

    def __init__(self, policy: Policy, meta: TrajectoryMeta, config: EftConfig) -> None:
        self.policy, self.meta, self.config = policy, meta, config
        self.estimates: dict[str, np.ndarray] = {}  # vehicle id -> its latest character estimate [3]
        self.estimated_at: dict[str, int] = {}  # vehicle id -> the transitions recorded when it was made
        self._ids: list[str] = []
        self._column: dict[str, int] = {}
        self._seen: set[str] = set()
        self._snapshots = 0

    def reset(self, vehicle_ids: list[str], is_agent: np.ndarray, truth: np.ndarray, v_target_mps: np.ndarray) -> None:
        """A new episode of the vehicles ``vehicle_ids`` (their true characters [V, 3], NaN where unknown, go only
        into the recording's columns, never into an estimate; ``v_target_mps`` [V] is known to the observer)."""
        self._ids, self._column = list(vehicle_ids), {v: i for i, v in enumerate(vehicle_ids)}
        self._is_agent, self._truth = np.asarray(is_agent, dtype=bool), np.asarray(truth, dtype=np.float64)
        self._v_target = np.asarray(v_target_mps, dtype=np.float64)
        w, n = self.config.window, len(vehicle_ids)
        self._obs = np.full((w + 1, n, OBS_DIM), np.nan)
        self._closed = np.zeros((w, n, 2), dtype=bool)
        self._snapshots = 0
        self._seen = set()
        self.estimates, self.estimated_at = {}, {}

    @property
    def transitions(self) -> int:
        """Steps recorded since the reset."""
        return max(self._snapshots - 1, 0)

    def record(self, ids: list[str], obs_phys: np.ndarray, lane_closed: np.ndarray | None = None) -> None:
        """The physical observations [N, 14] of the vehicles ``ids`` after the reset or a step, and for a step the
        world's closed lane changes [N, 2] (right, left) of that step (:meth:`RingTraffic.lane_closed`, False for
        vehicles it does not cover); a vehicle of the episode missing from ``ids`` is absent (NaN)."""
        if unknown := [v for v in ids if v not in self._column]:
            raise RuntimeError(f"eft: vehicles {unknown[:3]} appeared during the episode; online inference knows "
                               "the vehicles of its reset only (the ring's)")
        cols = np.array([self._column[v] for v in ids], dtype=np.int64)
        slot = self._snapshots % (self.config.window + 1)
        self._obs[slot] = np.nan
        self._obs[slot, cols] = obs_phys
        if self._snapshots > 0:
            step = (self._snapshots - 1) % self.config.window
            self._closed[step] = False
            if lane_closed is not None:
                self._closed[step, cols] = lane_closed
        self._snapshots += 1

    def see(self, ids: Iterable[str]) -> None:
        """Vehicles an inferring agent observed (in one of its six neighbour slots); they are estimated from now on."""
        self._seen.update(ids)

    @property
    def due(self) -> bool:
        """Whether this step is a re-estimation step (every ``EftConfig.every`` transitions)."""
        return self.transitions > 0 and self.transitions % self.config.every == 0

    def recording(self) -> Recording:
        """The window as a recording: its last (up to ``window`` + 1) snapshots, in time order."""
        first = max(0, self._snapshots - self.config.window - 1)
        snaps = np.arange(first, self._snapshots)
        obs = self._obs[snaps % (self.config.window + 1)]
        proto = np.full((len(snaps) - 1, len(self._ids), ACTION_DIM), np.nan)  # not observed
        return Recording(vehicle_ids=list(self._ids), is_agent=self._is_agent, characters=self._truth,
                         v_target_mps=self._v_target, obs_phys=obs, proto=proto, dt_s=self.meta.dt_s,
                         lane_closed=self._closed[snaps[:-1] % self.config.window])

    def targets(self, rec: Recording) -> list[str]:
        """The seen vehicles with at least ``estimator.min_samples`` pairs in the window ``rec``, in episode order."""
        v = rec.obs_phys[:, :, I_V]
        pairs = (np.isfinite(v[:-1]) & np.isfinite(v[1:])).sum(axis=0)
        return [vid for vid, n in zip(self._ids, pairs, strict=True)
                if vid in self._seen and n >= self.config.estimator.min_samples]

    def update(self) -> list[str]:
        """Re-estimate every target (:meth:`targets`): the new ones cold, the others warm-started; returns them."""
        rec = self.recording()
        targets = self.targets(rec)
        if not targets:
            return []
        frame = recording_frame(rec, 0, self.meta)
        cold = [v for v in targets if v not in self.estimates]
        warm = [v for v in targets if v in self.estimates]
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=_CURVATURE_WARNING)
            for ids, estimate in ((cold, self._cold), (warm, self._warm)):
                if ids:
                    samples = samples_from_trajectories(frame, self.meta, self.config.estimator, vehicle_ids=ids)
                    for vid, c in zip(ids, estimate(samples.samples, ids), strict=True):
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
