"""The negative log-likelihood of a character given observed behaviour (SPEC §8, appendix E/F), in torch.

Batched over vehicles (samples padded to [V, N] with a mask; characters [..., V, 3], leading dimensions such as
restarts broadcast). The continuous part models the observer as the safety layer and the road: the executed
acceleration is the policy's mean clamped to [lower, upper], a Gaussian density inside, censored at a bound the
policy could have exceeded, and the smaller of both explanations where the cap itself is uncertain. The discrete
part (appendix F, signs fixed) charges an inconsistent lane observation ``|a^d* - a_bar^d|``, where a kept lane
is consistent with a refused request. The formulas: ``docs/inference.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from character_rl.env.action import EDGE_TOLERANCE, lane_bin_constants
from character_rl.env.layout import OBS_DIM, ROUTE_INPUT_DIM, CharacterSpace, policy_input_dim

ActorFn = Callable[[torch.Tensor], torch.Tensor]
"""A frozen actor: policy inputs [B, 18] (or [B, 20] with route inputs) -> tanh proto-actions [B, 2]
(acceleration, lane)."""

_BIN_SCALE, _BIN_SHIFT = lane_bin_constants(1)  # post_process's, W = 1


@dataclass(frozen=True)
class InferenceSamples:
    """Per-vehicle samples, padded to [V, N]; accelerations in scaled action units ([-1, 1] = [a_min, a_max]).

    ``lane_feasible[..., 0]`` is the right change (-1), ``[..., 1]`` the left one (+1). ``route``: the two
    scaled route inputs of a route-input policy (``env/route.py``), fixed inputs like the observation; None for a
    policy of 18 inputs.
    """

    obs_scaled: torch.Tensor  # [V, N, 14] the policy's view of the observation
    v_target_scaled: torch.Tensor  # [V, N] v*/v_max
    accel_observed: torch.Tensor  # [V, N]
    accel_upper: torch.Tensor  # [V, N] cap on the executed acceleration (the safety cap or the speed limit's)
    accel_lower: torch.Tensor  # [V, N] floor of the executed acceleration (-inf: none)
    lane_observed: torch.Tensor  # [V, N] observed lane change in {-1, 0, +1}
    lane_feasible: torch.Tensor  # [V, N, 2] bool
    mask: torch.Tensor  # [V, N] bool: a real sample (False: padding)
    accel_upper_low: torch.Tensor | None = None  # [V, N] lowest plausible cap (None: accel_upper, exact)
    # Estimated states (None: exact): the std of each observation value [V, N, 14] (scaled units) and the
    # number of the stretch [V, N, 14] over which its error is one shared offset (the smoother's segments).
    obs_std: torch.Tensor | None = None
    obs_segment: torch.Tensor | None = None
    route: torch.Tensor | None = None  # [V, N, 2] exit_distance, exit_lane (scaled)

    def __post_init__(self) -> None:
        if self.accel_upper_low is None:
            object.__setattr__(self, "accel_upper_low", self.accel_upper)
        shape = tuple(self.mask.shape)
        if len(shape) != 2:
            raise ValueError(f"samples.mask must be [V, N], got {shape}")
        if (self.obs_std is None) != (self.obs_segment is None):
            raise ValueError("samples.obs_std and samples.obs_segment come together: give both or neither")
        optional = {} if self.obs_std is None else {"obs_std": (*shape, OBS_DIM), "obs_segment": (*shape, OBS_DIM)}
        if self.route is not None:
            optional["route"] = (*shape, ROUTE_INPUT_DIM)
        expected = {
            **optional,
            "obs_scaled": (*shape, OBS_DIM),
            "lane_feasible": (*shape, 2),
            **{
                name: shape
                for name in ("v_target_scaled", "accel_observed", "accel_upper", "accel_lower", "lane_observed",
                             "accel_upper_low")
            },
        }
        for name, want in expected.items():
            if tuple(getattr(self, name).shape) != want:
                raise ValueError(f"samples.{name} must have shape {want}, got {tuple(getattr(self, name).shape)}")

    @property
    def n_vehicles(self) -> int:
        return int(self.mask.shape[0])

    @property
    def n_samples(self) -> torch.Tensor:
        """Real samples per vehicle, [V] int64."""
        return self.mask.sum(dim=1)

    def to(self, dtype: torch.dtype) -> InferenceSamples:
        """A copy with the floating-point tensors in ``dtype`` (masks and feasibility stay bool)."""
        fields = {name: getattr(self, name) for name in self.__dataclass_fields__}
        return InferenceSamples(**{k: v.to(dtype) if v is not None and v.is_floating_point() else v
                                   for k, v in fields.items()})


def scale_character(c: torch.Tensor, space: CharacterSpace) -> torch.Tensor:
    """c [..., 3] from C to [-1, 1] per component (torch twin of ``CharacterSpace.scale``)."""
    low = torch.as_tensor(space.low, dtype=c.dtype)
    high = torch.as_tensor(space.high, dtype=c.dtype)
    return 2.0 * (c - low) / (high - low) - 1.0


def unscale_character(u: torch.Tensor, space: CharacterSpace) -> torch.Tensor:
    """Inverse of :func:`scale_character`: u [..., 3] in [-1, 1] back to C."""
    low = torch.as_tensor(space.low, dtype=u.dtype)
    high = torch.as_tensor(space.high, dtype=u.dtype)
    return low + (u + 1.0) * 0.5 * (high - low)


def check_inputs(input_dim: int | None, samples: InferenceSamples) -> None:
    """One ValueError unless an actor of ``input_dim`` inputs (None: unknown, not checked) takes what the samples
    give: 18 numbers, or 20 where they carry route inputs."""
    has_route = samples.route is not None
    if input_dim is not None and input_dim != policy_input_dim(has_route):
        built = "with" if has_route else "without"
        raise ValueError(
            f"samples: the actor takes {input_dim} inputs ({policy_input_dim(False)}, or {policy_input_dim(True)} with "
            f"route inputs), but the samples are built {built} route inputs; build them with "
            "samples_from_trajectories(..., route_inputs=policy.route_inputs)")


def proto_actions(
    actor: ActorFn, c: torch.Tensor, samples: InferenceSamples, space: CharacterSpace
) -> tuple[torch.Tensor, torch.Tensor]:
    """The actor's (acceleration, lane) proto-actions [..., V, N] for characters c [..., V, 3]: its inputs
    ``[o, scaled c, v*/v_max]`` and, where the samples carry them, the route inputs last (layout.policy_input)."""
    obs = samples.obs_scaled
    lead = c.shape[:-2]
    n = obs.shape[1]
    c_in = scale_character(c, space).unsqueeze(-2).expand(*lead, -1, n, -1)
    check_inputs(getattr(actor, "input_dim", None), samples)
    parts = [obs.expand(*lead, -1, -1, -1), c_in, samples.v_target_scaled.unsqueeze(-1).expand(*lead, -1, -1, 1)]
    if samples.route is not None:
        parts.append(samples.route.expand(*lead, -1, -1, -1))
    x = torch.cat(parts, dim=-1)
    out = actor(x.reshape(-1, x.shape[-1])).reshape(*x.shape[:-1], 2)
    return out[..., 0], out[..., 1]


def _upper_low(samples: InferenceSamples) -> torch.Tensor:
    """``samples.accel_upper_low``, never None once built: ``__post_init__`` fills it with ``accel_upper``."""
    low = samples.accel_upper_low
    assert low is not None, "InferenceSamples.__post_init__ sets accel_upper_low"
    return low


def bounds_apart(samples: InferenceSamples, tol: float = 1e-3) -> torch.Tensor:
    """Which samples [V, N] have bounds more than ``tol`` apart; where they meet, every request is executed as
    the same acceleration, so the observation is neither censored nor ambiguous."""
    return samples.accel_upper - samples.accel_lower > tol


def censoring(samples: InferenceSamples, tol: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """Which samples [V, N] sit at the (exact) upper bound and which at the lower one (see the module
    docstring): ``tol`` (scaled units) is how close to a bound an observation must be to count as sitting at
    it."""
    a = samples.accel_observed
    upper, lower = samples.accel_upper, samples.accel_lower
    open_interval = bounds_apart(samples, tol)
    at_upper = (_upper_low(samples) >= upper) & (upper < 1.0) & (a >= upper - tol) & open_interval
    at_lower = (lower > -1.0) & (a <= lower + tol) & ~at_upper & open_interval
    return at_upper, at_lower


def ambiguous(samples: InferenceSamples, at_lower: torch.Tensor, tol: float = 1e-3) -> torch.Tensor:
    """Which samples [V, N] may or may not have been capped: at or above the lowest plausible cap
    ``accel_upper_low`` (within ``tol``) where that lies below ``accel_upper`` (an uncertain cap), and not
    at the lower bound nor with bounds that meet."""
    a, low, upper = samples.accel_observed, _upper_low(samples), samples.accel_upper
    return (low < upper) & (a >= low - tol) & ~at_lower & bounds_apart(samples, tol)


def capped_or_free(mu: torch.Tensor, a: torch.Tensor, lower: torch.Tensor,
                   sigma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(NLL, whether "capped" explains it better) of observations ``a`` that may sit at an unseen cap, given
    the policy's means ``mu`` and the floors ``lower`` (all of one shape, scaled units): the better of
    censored at the observation ``a`` (the policy asked for at least ``a``) and the Gaussian density around
    ``max(mu, lower)``. One is a probability and one a density (per scaled unit), which the rule compares as
    they are: it was chosen by measurement against the exact density of min(request, Gaussian cap) at
    sigma = 0.4, where the density peaks at 1.0 (at the default 0.3 it peaks at 1.33) (``docs/results.md``)."""
    capped = -torch.special.log_ndtr((mu - a) / sigma)
    free = 0.5 * math.log(2.0 * math.pi * sigma**2) + (a - torch.maximum(mu, lower)) ** 2 / (2.0 * sigma**2)
    return torch.minimum(capped, free), capped < free


def continuous_nll(
    mu: torch.Tensor,
    samples: InferenceSamples,
    sigma: float,
    tol: float = 1e-3,
) -> torch.Tensor:
    """Per-sample NLL [..., V, N] of the observed scaled accelerations given the policy's means ``mu``.

    ``tol`` (scaled units): how close to a bound an observation must be to count as sitting at it.
    """
    a = samples.accel_observed
    upper, lower = samples.accel_upper, samples.accel_lower
    at_upper, at_lower = censoring(samples, tol)
    mean = torch.minimum(torch.maximum(mu, lower), upper)
    density = 0.5 * math.log(2.0 * math.pi * sigma**2) + (a - mean) ** 2 / (2.0 * sigma**2)
    # Unselected branches are evaluated at a finite bound so that their (discarded) gradient stays finite.
    upper_safe = torch.where(at_upper, upper, torch.zeros_like(upper))
    lower_safe = torch.where(at_lower, lower, torch.zeros_like(lower))
    censored_upper = -torch.special.log_ndtr((mu - upper_safe) / sigma)
    censored_lower = -torch.special.log_ndtr((lower_safe - mu) / sigma)
    either, _ = capped_or_free(mu, a, lower, sigma)
    density = torch.where(ambiguous(samples, at_lower, tol), either, density)
    return torch.where(at_upper, censored_upper, torch.where(at_lower, censored_lower, density))


def poor_fit_nll(sigma: float, misses: float = 2.0) -> float:
    """NLL per sample above which the policy explains a vehicle at no character: the density term of a sample
    missed by ``misses`` sigma, ``0.5 ln(2 pi sigma^2) + misses^2 / 2`` (1.71 for sigma 0.3). Censored and
    lane-consistent samples cost less, so a vehicle above it is missed by more than that on average."""
    return 0.5 * math.log(2.0 * math.pi * sigma**2) + 0.5 * misses**2


def lane_consistent(requested: torch.Tensor, samples: InferenceSamples) -> torch.Tensor:
    """Whether each observed lane change agrees with the ``requested`` one g(a_bar^d) [..., V, N]: equal, or
    kept where the requested direction was infeasible (refused by the safety layer)."""
    observed = samples.lane_observed
    feasible_requested = torch.where(requested > 0, samples.lane_feasible[..., 1], samples.lane_feasible[..., 0])
    refused_and_kept = (observed == 0) & (requested != 0) & ~feasible_requested
    return (requested == observed) | refused_and_kept


def requested_lane_change(lane_proto: torch.Tensor) -> torch.Tensor:
    """g(a_bar^d) with W = 1, as a tensor of ``lane_proto``'s dtype: the post-processor
    :func:`~character_rl.env.action.post_process` in torch, the same float64 operations (piecewise constant:
    no gradient)."""
    a = lane_proto.detach().to(torch.float64).clamp(-1.0, 1.0)
    if torch.isnan(a).any():
        raise ValueError("lane_proto must not contain NaN")
    bins = torch.floor(_BIN_SCALE * (a + _BIN_SHIFT) + EDGE_TOLERANCE).clamp_(-1.0, 1.0)
    return bins.to(lane_proto.dtype)


def discrete_nll(lane_proto: torch.Tensor, samples: InferenceSamples) -> torch.Tensor:
    """Per-sample loss [..., V, N] of the observed lane changes given the lane proto-actions ``a_bar^d``."""
    consistent = lane_consistent(requested_lane_change(lane_proto), samples)
    return torch.where(consistent, torch.zeros_like(lane_proto), (samples.lane_observed - lane_proto).abs())


def negative_log_likelihood(
    actor: ActorFn,
    c: torch.Tensor,
    samples: InferenceSamples,
    space: CharacterSpace,
    sigma: float,
    tol: float = 1e-3,
    *,
    include_discrete: bool = True,
) -> torch.Tensor:
    """Summed NLL per vehicle [..., V] of characters c [..., V, 3] (padding masked out).

    ``include_discrete=False`` gives the continuous (Gaussian/censored) part alone, the part with curvature.
    """
    mu, lane_proto = proto_actions(actor, c, samples, space)
    per_sample = continuous_nll(mu, samples, sigma, tol)
    if include_discrete:
        per_sample = per_sample + discrete_nll(lane_proto, samples)
    return torch.where(samples.mask, per_sample, torch.zeros_like(per_sample)).sum(dim=-1)
