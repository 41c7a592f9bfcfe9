"""Batched maximum-likelihood estimate of every target vehicle's character (SPEC §8, Algorithm 2).

All targets and all restarts are optimised together by Adam on ``u`` [restarts, V, 3], the character in the
network's scaled coordinates, clamped into C after each step; the actor is frozen. Each (restart, vehicle) row
has its own step size, shrunk when its NLL stops improving, and is frozen once converged; each vehicle keeps its
best restart. Standard errors come from the curvature of the continuous part of the NLL at the estimate (plus
the smoothed states' errors by the delta method, when the table carries them); a flat or non-positive
curvature gives ``se = inf``. The toolkit's own actor runs through :mod:`~character_rl.inference.fast_nll`, any
other actor module through autograd. The whole method: ``docs/inference.md``.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from character_rl.env.layout import (
    OBS_DIM,
    CharacterSpace,
)
from character_rl.inference.fast_nll import ActorNLL
from character_rl.inference.likelihood import InferenceSamples, negative_log_likelihood, unscale_character
from character_rl.rl.networks import Actor

PER_VEHICLE_CAP_MARGIN_STD = 2.0  # the cap margin measured best with the per-vehicle smoother's states
PAPER_WINDOW = 3000  # the paper's N (appendix C.2): samples per vehicle when no window is given


MAX_START_GRID = 10
"""At most 10^3 grid points to start from (the default 4^3 = 64 already costs about as much as 64 Adam steps)."""


@dataclass(frozen=True)
class EstimatorConfig:
    """Knobs of the estimate; ``lr`` in scaled character units, ``sigma`` and ``cap_tol`` in scaled acceleration units.

    A row's step size starts at ``lr`` and is multiplied by ``lr_decay`` after ``patience`` iterations without an
    improvement of the NLL per sample above ``tol``; the row has converged below ``lr_final``; ``iterations`` caps
    the steps. ``window``: the last N samples per vehicle (None: the paper's 3000, or all of a shorter trajectory);
    fewer than ``min_samples`` is an error. ``start_grid``: restarts begin at the best cell centres of a grid over C
    (0: uniform random starts). ``cap_margin_std``: with smoothed states, how many std below the computed safety cap
    an observation may have been capped (0: the cap is exact). Each option in full: ``docs/inference.md``.
    """

    lr: float = 0.05
    lr_final: float = 1e-3
    lr_decay: float = 0.3
    iterations: int = 1000
    window: int | None = None
    min_samples: int = 50
    sigma: float = 0.3
    cap_tol: float = 1e-3
    restarts: int = 4
    tol: float = 1e-5
    patience: int = 20
    start_grid: int = 4
    cap_margin_std: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        positive = ("lr", "lr_final", "sigma", "tol")
        at_least_one = ("iterations", "window", "min_samples", "restarts", "patience")
        if int(self.start_grid) != self.start_grid or not 0 <= self.start_grid <= MAX_START_GRID:
            raise ValueError(f"estimator.start_grid must be an integer in [0, {MAX_START_GRID}] (a grid of "
                             f"start_grid^3 points, each one NLL evaluation on every sample), got {self.start_grid}")
        for name in positive:
            if not 0 < getattr(self, name) < math.inf:
                raise ValueError(f"estimator.{name} must be a finite number > 0, got {getattr(self, name)}")
        for name in at_least_one:
            value = getattr(self, name)
            if name == "window" and value is None:
                continue
            if int(value) != value or value < 1:
                raise ValueError(f"estimator.{name} must be an integer >= 1, got {value}")
        if not 0 < self.lr_decay < 1:
            raise ValueError(f"estimator.lr_decay must lie in (0, 1), got {self.lr_decay}")
        for name in ("cap_tol", "cap_margin_std"):
            if not 0 <= getattr(self, name) < math.inf:
                raise ValueError(f"estimator.{name} must be a finite number >= 0, got {getattr(self, name)}")
        if self.min_samples > self.samples_per_vehicle:
            raise ValueError(f"estimator.min_samples ({self.min_samples}) must not exceed the samples per vehicle "
                             f"({self.samples_per_vehicle}: estimator.window, --window, or the paper's "
                             f"{PAPER_WINDOW} when it is not given)")

    @property
    def samples_per_vehicle(self) -> int:
        """The most samples a vehicle contributes: ``window``, or :data:`PAPER_WINDOW` when it is not given."""
        return PAPER_WINDOW if self.window is None else self.window


@dataclass(frozen=True)
class EstimateResult:
    """Per-vehicle estimates ([V] or [V, 3] arrays); ``restart_*`` hold every restart ([R, V, ...])."""

    c_hat: np.ndarray  # [V, 3] best estimate inside C
    se: np.ndarray  # [V, 3] standard errors: curvature (+ the states' errors) (inf: flat, NaN: non-finite)
    nll_per_sample: np.ndarray  # [V] NLL of the best restart / n_samples
    n_samples: np.ndarray  # [V] int
    iterations: np.ndarray  # [V] int, Adam steps the best restart took
    converged: np.ndarray  # [V] bool, the best restart met the stopping rule
    restarts: int
    hessian_ok: np.ndarray  # [V] bool, the curvature was finite and positive definite


@dataclass
class _Trace:
    """Optimisation state per (restart, vehicle) row."""

    best_u: torch.Tensor  # [R, V, 3]
    best: torch.Tensor  # [R, V] lowest NLL per sample seen
    streak: torch.Tensor  # [R, V] int, iterations in a row that improved the best by less than tol
    step_scale: torch.Tensor  # [R, V] the row's step size as a fraction of lr
    steps: torch.Tensor  # [R, V] int, Adam steps taken

    @classmethod
    def start(cls, u: torch.Tensor) -> _Trace:
        shape = u.shape[:-1]
        return cls(u.detach().clone(), torch.full(shape, torch.inf), torch.zeros(shape, dtype=torch.long),
                   torch.ones(shape), torch.zeros(shape, dtype=torch.long))  # fmt: skip

    def active(self, config: EstimatorConfig) -> torch.Tensor:
        """Rows still stepping: their step size has not decayed below ``lr_final``, [R, V] bool."""
        return self.step_scale * config.lr >= config.lr_final

    def record(self, u: torch.Tensor, per_sample: torch.Tensor, config: EstimatorConfig) -> torch.Tensor:
        """Keep the best iterate; a row without real improvement for ``patience`` iterations has its step
        size multiplied by ``lr_decay``. Returns the rows that decayed now, [R, V] bool."""
        stalled = per_sample > self.best - config.tol
        improved = per_sample < self.best
        self.best = torch.where(improved, per_sample, self.best)
        self.best_u = torch.where(improved.unsqueeze(-1), u, self.best_u)
        self.streak = torch.where(stalled, self.streak + 1, torch.zeros_like(self.streak))
        plateau = self.streak >= config.patience
        self.step_scale = torch.where(plateau, self.step_scale * config.lr_decay, self.step_scale)
        self.streak = torch.where(plateau, torch.zeros_like(self.streak), self.streak)
        return plateau


@contextlib.contextmanager
def _frozen(actor: nn.Module) -> Iterator[None]:
    """Evaluate ``actor`` with every parameter's ``requires_grad`` off; restore flags and mode afterwards."""
    flags = [p.requires_grad for p in actor.parameters()]
    was_training = actor.training
    actor.requires_grad_(False)
    actor.eval()
    try:
        yield
    finally:
        for p, flag in zip(actor.parameters(), flags, strict=True):
            p.requires_grad_(flag)
        actor.train(was_training)


def _objective(actor: nn.Module, space: CharacterSpace, samples: InferenceSamples, config: EstimatorConfig
               ) -> Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
    """(u [R, V, 3], active [R, V]) -> (NLL [R, V], its gradient in u) of the active rows. The toolkit's own
    actor gets the hand-differentiated :class:`~character_rl.inference.fast_nll.ActorNLL`; any other
    module, autograd through :func:`negative_log_likelihood` (inactive rows evaluated too, not stepped)."""
    if isinstance(actor, Actor):
        return ActorNLL(actor, samples, config.sigma, config.cap_tol)

    def autograd_objective(u: torch.Tensor, active: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        u = u.detach().requires_grad_(True)
        with torch.enable_grad():
            c = unscale_character(u, space)
            nll = negative_log_likelihood(actor, c, samples, space, config.sigma, config.cap_tol)
            (grad,) = torch.autograd.grad((nll * active).sum(), u)
        return nll.detach(), grad

    return autograd_objective


class _Adam:
    """Adam on one tensor, with torch.optim.Adam's defaults and arithmetic (betas 0.9, 0.999, eps 1e-8),
    written out because building a torch optimizer first imports torch's compiler (~1.5 s a process).
    (The learner's :class:`~character_rl.rl.td3.FlatAdam` folds the bias corrections into one scalar instead:
    the same maths, rounded differently; each keeps its own so that neither's results move.)"""

    betas = (0.9, 0.999)
    eps = 1e-8

    def __init__(self, like: torch.Tensor, lr: float) -> None:
        self.lr, self.t = lr, 0
        self.m, self.v = torch.zeros_like(like), torch.zeros_like(like)

    def step(self, x: torch.Tensor, grad: torch.Tensor) -> None:
        """One Adam step of ``x`` (in place) along ``grad``."""
        b1, b2 = self.betas
        self.t += 1
        self.m.lerp_(grad, 1.0 - b1)
        self.v.mul_(b2).addcmul_(grad, grad, value=1.0 - b2)
        denom = (self.v.sqrt() / math.sqrt(1.0 - b2**self.t)).add_(self.eps)
        x.addcdiv_(self.m, denom, value=-self.lr / (1.0 - b1**self.t))


def _starts(objective: Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]],
            n_vehicles: int, config: EstimatorConfig) -> torch.Tensor:
    """Starting points u [R, V, 3]: per vehicle the R grid points with the lowest NLL (``start_grid``), then
    uniform random ones for restarts beyond the grid's size. The grid is evaluated ``restarts`` points at a
    time (the memory of one optimisation step)."""
    generator = torch.Generator().manual_seed(config.seed)
    u = 2.0 * torch.rand(config.restarts, n_vehicles, 3, generator=generator) - 1.0
    if config.start_grid == 0:
        return u
    centres = (torch.arange(config.start_grid, dtype=u.dtype) + 0.5) * (2.0 / config.start_grid) - 1.0
    grid = torch.cartesian_prod(centres, centres, centres)  # [G, 3]
    points = grid.unsqueeze(1).expand(-1, n_vehicles, -1).contiguous()  # [G, V, 3]
    nll = torch.cat([objective(chunk, torch.ones(chunk.shape[:2], dtype=torch.bool))[0]
                     for chunk in points.split(config.restarts)])
    best = nll.argsort(dim=0)[: config.restarts]  # [min(R, G), V]
    u[: len(best)] = grid[best]
    return u


def _optimise(
    actor: nn.Module, space: CharacterSpace, samples: InferenceSamples, config: EstimatorConfig, progress: bool
) -> _Trace:
    """Adam on u [R, V, 3] from the starts of :func:`_starts`, each row with its own decaying step size; rows
    that have converged are no longer evaluated."""
    objective = _objective(actor, space, samples, config)
    u = _starts(objective, samples.n_vehicles, config)
    adam = _Adam(u, config.lr)
    n = samples.n_samples.to(u.dtype)
    trace = _Trace.start(u)
    active = trace.active(config)
    bar = tqdm(total=config.iterations, desc="character inference", unit="it", disable=not progress)
    for step in range(config.iterations + 1):
        nll, grad = objective(u, active)
        per_sample = torch.where(active, nll / n, trace.best)  # a converged row stays at its best
        plateau = trace.record(u, per_sample, config)
        active = trace.active(config)
        if step == config.iterations or not active.any():
            break
        # A decayed row restarts from its best and takes its next step from the gradient there, next iteration.
        u.copy_(torch.where(plateau.unsqueeze(-1), trace.best_u, u))
        stepping = active & ~plateau
        held = u.clone()
        adam.step(u, grad * stepping.unsqueeze(-1))
        scale = (trace.step_scale * stepping).unsqueeze(-1)
        u.copy_((held + scale * (u - held)).clamp(-1.0, 1.0))
        trace.steps += stepping
        bar.set_postfix(nll=f"{trace.best.min(0).values.mean().item():.4f}",
                        converged=f"{int((~active).sum())}/{active.numel()} vehicle x restart",
                        refresh=False)  # fmt: skip  # drawn by update, at most every mininterval
        bar.update()
    bar.close()
    return trace


def _curvatures(
    actor: nn.Module, c_hat: np.ndarray, samples: InferenceSamples, space: CharacterSpace, config: EstimatorConfig
) -> tuple[np.ndarray, np.ndarray | None]:
    """At ``c_hat``, in float64: the 3x3 Hessians [V, 3, 3] of each vehicle's continuous NLL in c, and where
    the states are estimates (``samples.obs_std``) the covariance [V, 3, 3] of the NLL's gradient that their
    errors cause (:func:`state_error_covariance`), else None. For the toolkit's own actor from
    :meth:`ActorNLL.hessian <character_rl.inference.fast_nll.ActorNLL.hessian>` (one pass, much faster), for any
    other module by autograd twice through the reference NLL."""
    if isinstance(actor, Actor):
        u = torch.as_tensor(space.scale(c_hat), dtype=torch.float64)
        du_dc = torch.as_tensor(2.0 / (space.high_array - space.low_array))
        h_u, mixed_u = ActorNLL(actor, samples, config.sigma, config.cap_tol).hessian(
            u, mixed=samples.obs_std is not None)
        hessian, mixed = h_u * du_dc[:, None] * du_dc[None, :], None if mixed_u is None else mixed_u * du_dc
    else:
        hessian, mixed = _autograd_curvatures(actor, c_hat, samples, space, config)
    state = None
    if mixed is not None:  # only for estimated states, which carry both obs_std and obs_segment
        obs_std, obs_segment = samples.obs_std, samples.obs_segment
        assert obs_std is not None and obs_segment is not None
        state = state_error_covariance(mixed, obs_std, obs_segment)
    return hessian.numpy(), state


def _autograd_curvatures(
    actor: nn.Module, c_hat: np.ndarray, samples: InferenceSamples, space: CharacterSpace, config: EstimatorConfig
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(Hessians [V, 3, 3], mixed second derivatives [V, N, 14, 3] in (observation, c) or None) by autograd."""
    samples64 = samples.to(torch.float64)
    if samples.obs_std is not None:
        samples64 = dataclasses.replace(samples64, obs_scaled=samples64.obs_scaled.clone().requires_grad_(True))
    c = torch.as_tensor(c_hat, dtype=torch.float64).clone().requires_grad_(True)
    total = negative_log_likelihood(
        copy.deepcopy(actor).to(torch.float64), c, samples64, space, config.sigma, config.cap_tol,
        include_discrete=False,
    ).sum()
    (grad,) = torch.autograd.grad(total, c, create_graph=True)
    if not grad.requires_grad:  # the NLL is linear in c: no curvature at all
        zero = torch.zeros(c.shape[0], 3, 3, dtype=torch.float64)
        return zero, None if samples.obs_std is None else torch.zeros((*samples.obs_scaled.shape, 3),
                                                                       dtype=torch.float64)
    wrt = (c,) if samples.obs_std is None else (c, samples64.obs_scaled)
    rows = [torch.autograd.grad(grad[:, k].sum(), wrt, retain_graph=True, allow_unused=True) for k in range(3)]
    hessian = torch.stack([torch.zeros_like(c) if r[0] is None else r[0] for r in rows], dim=1)
    if samples.obs_std is None:
        return hessian.detach(), None
    obs = samples64.obs_scaled
    return hessian.detach(), torch.stack([torch.zeros_like(obs) if r[1] is None else r[1] for r in rows], -1)


def state_error_groups(obs_segment: torch.Tensor) -> torch.Tensor:
    """Per vehicle the group [V, N x 14] of every (sample, observation value) entry: one group, numbered from 0,
    per (segment, value), the entries that share one offset of the state's error."""
    v, n = obs_segment.shape[:2]
    return (obs_segment.long() * OBS_DIM + torch.arange(OBS_DIM)).reshape(v, n * OBS_DIM)


def state_error_covariance(mixed: torch.Tensor, obs_std: torch.Tensor, obs_segment: torch.Tensor) -> np.ndarray:
    """The covariance [V, 3, 3] of the NLL's gradient in c caused by errors of estimated states.

    ``mixed`` [V, N, 14, 3]: d^2 l_n / (d o_nj d c) per sample n and observation value j; ``obs_std``
    [V, N, 14]: each value's std; ``obs_segment`` [V, N, 14]: the stretch over which its error is one shared
    offset. A smoother's error in a segment is dominated by its level, so each (value, segment) gets one
    unit normal z: the gradient moves by ``Q = sum_n mixed_nj std_nj`` times z, and the covariance is
    ``sum Q Q^T`` over (value, segment). The estimate then moves by ``-H^-1 Q z`` (the delta method;
    :func:`standard_errors` adds ``H^-1 (sum Q Q^T) H^-1`` to the curvature's ``H^-1``)."""
    v, n = obs_std.shape[:2]
    weighted = (mixed * obs_std.to(mixed.dtype).unsqueeze(-1)).reshape(v, n * OBS_DIM, 3)
    key = state_error_groups(obs_segment)
    q = torch.zeros(v, int(key.max()) + 1 if key.numel() else 1, 3, dtype=mixed.dtype)
    q.scatter_add_(1, key.unsqueeze(-1).expand(-1, -1, 3), weighted)
    return torch.einsum("vgi,vgj->vij", q, q).numpy()


def standard_errors(hessians: np.ndarray, state_covariance: np.ndarray | None = None,
                    rel_tol: float = 1e-8) -> tuple[np.ndarray, np.ndarray]:
    """(se [V, 3], ok [V]) from NLL Hessians [V, 3, 3]: ``sqrt(diag(H^-1 + H^-1 S H^-1))`` on the well-curved
    eigenspace, ``S`` [V, 3, 3] the gradient's covariance from the states' errors
    (:func:`state_error_covariance`; None: exact states, ``sqrt(diag(H^-1))``).

    An eigenvalue below ``rel_tol`` times the largest |eigenvalue| is a flat (or negative) direction: every
    component with a share in it gets ``inf``. A non-finite Hessian gives NaN. ``ok`` is False in both cases.
    """
    h = np.asarray(hessians, dtype=np.float64)
    finite = np.asarray(np.isfinite(h).all(axis=(1, 2)), dtype=np.bool_)  # [V]
    h = np.where(finite[:, None, None], 0.5 * (h + np.swapaxes(h, 1, 2)), np.eye(3))
    eigenvalues, vectors = np.linalg.eigh(h)
    scale = np.maximum(np.abs(eigenvalues).max(axis=1, keepdims=True), np.finfo(np.float64).tiny)
    curved = eigenvalues > rel_tol * scale  # [V, 3]
    inverse = np.where(curved, 1.0 / np.where(curved, eigenvalues, 1.0), 0.0)
    pseudo = np.einsum("vkj,vj,vlj->vkl", vectors, inverse, vectors)  # H^-1 on the curved eigenspace
    covariance = pseudo
    if state_covariance is not None:
        covariance = pseudo + pseudo @ np.nan_to_num(np.asarray(state_covariance, dtype=np.float64)) @ pseudo
    variance = np.maximum(np.diagonal(covariance, axis1=1, axis2=2), 0.0)
    flat_share = np.einsum("vkj,vj->vk", vectors**2, (~curved).astype(np.float64)) > 1e-12
    se = np.where(flat_share, np.inf, np.sqrt(variance))
    se[~finite] = np.nan
    return se, finite & curved.all(axis=1)


def estimate_characters(
    actor: nn.Module,
    character_space: CharacterSpace,
    samples: InferenceSamples,
    config: EstimatorConfig | None = None,
    progress: bool = True,
) -> EstimateResult:
    """Maximum-likelihood characters of every vehicle in ``samples``, one batched optimisation (module doc)."""
    config = config or EstimatorConfig()
    if samples.n_vehicles == 0:
        raise ValueError("samples: no vehicles to estimate")
    with _frozen(actor):
        trace = _optimise(actor, character_space, samples, config, progress)
        best = trace.best.argmin(dim=0)  # [V]
        cols = torch.arange(samples.n_vehicles)
        c_hat = unscale_character(trace.best_u[best, cols], character_space).numpy().astype(np.float64)
        se, ok = standard_errors(*_curvatures(actor, c_hat, samples, character_space, config))
    if (n_bad := int((~ok).sum())) > 0:
        warnings.warn(
            f"character inference: the curvature of {n_bad} of {ok.size} vehicle(s) is flat, not positive or "
            "not finite; their standard errors (the *_se columns) are inf or NaN",
            stacklevel=2,
        )
    return EstimateResult(
        c_hat=c_hat,
        se=se,
        nll_per_sample=trace.best[best, cols].numpy().astype(np.float64),
        n_samples=samples.n_samples.numpy().astype(np.int64),
        iterations=trace.steps[best, cols].numpy().astype(np.int64),
        converged=(~trace.active(config)[best, cols]).numpy(),
        restarts=config.restarts,
        hessian_ok=ok,
    )
