"""The NLL of :mod:`~character_rl.inference.likelihood` and its gradient in c, for the toolkit's own actor,
without autograd through the network: the estimator's inner loop.

The estimate evaluates one frozen ReLU MLP on every (restart, vehicle, sample) row hundreds of times, with
only the three character inputs changing. So:

* the first layer's response to the parts of the input that never change (the observation, v*, the
  bias) is computed once, ``P = W_obs o + W_v v* + b`` [V, N, H] (+ the constant unit below); an iteration
  adds ``W_c u`` per (restart, vehicle) row, ``u`` the character in the network's scaled coordinates;
* a constant unit appended to the first layer's outputs carries the second layer's bias, so that layer is
  one matrix product with no separate bias pass; the output layer is computed as ``W_out A^T`` [2, rows]
  (its long side last: 2x faster than ``A W_out^T`` here), which also leaves mu and the lane proto-action
  contiguous for the per-sample math;
* the backward pass runs by hand, only for the gradient in ``u`` (no weight gradients), into buffers
  reused from one iteration to the next (a large tensor freshly allocated each time costs page faults);
  the ReLU backward is one fused ``threshold_backward``;
* the per-sample NLL of :func:`~character_rl.inference.likelihood.continuous_nll` and
  :func:`~character_rl.inference.likelihood.discrete_nll` is differentiated by hand too, with their
  censoring and lane-consistency rules (the same functions) and what depends on the samples alone kept;
* censored samples and those with an uncertain cap (a few percent) are evaluated at their indices alone;
* only the rows still optimising (``pairs``) are evaluated, in chunks that bound the buffers' memory.

``tests/test_fast_nll.py`` checks values and gradients against autograd through
:func:`~character_rl.inference.likelihood.negative_log_likelihood`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from character_rl.env.layout import OBS_DIM
from character_rl.inference.likelihood import (
    InferenceSamples,
    ambiguous,
    capped_or_free,
    censoring,
    lane_consistent,
    requested_lane_change,
)
from character_rl.rl.networks import Actor

# Columns of a first-layer weight [H, 1 + 18]: bias, observation, scaled c, v*/v_max (layout.policy_input).
_BIAS, _OBS, _C, _V = 0, slice(1, 1 + OBS_DIM), slice(1 + OBS_DIM, 4 + OBS_DIM), 4 + OBS_DIM
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
MAX_BUFFER_ROWS = 1 << 20  # (row x sample) entries per chunk: 3 buffers of 2^20 x 65 float32 = 816 MB


class ActorNLL:
    """Summed NLL per (restart, vehicle) row of an :class:`~character_rl.rl.networks.Actor` and its gradient
    in the scaled character ``u`` [R, V, 3] (``u = CharacterSpace.scale(c)``), for fixed ``samples``."""

    def __init__(self, actor: Actor, samples: InferenceSamples, sigma: float, tol: float,
                 max_buffer_rows: int = MAX_BUFFER_ROWS) -> None:
        layers = [layer[0] for layer in actor.mlp.layers(actor.mlp.flat.detach())]  # each [out, 1 + in]
        first, dtype = layers[0], layers[0].dtype
        obs, v = samples.obs_scaled.to(dtype), samples.v_target_scaled.to(dtype)
        fixed = torch.addmm(first[:, _BIAS], obs.reshape(-1, OBS_DIM), first[:, _OBS].T).view(
            *obs.shape[:2], -1).addcmul_(v.unsqueeze(-1), first[:, _V])  # [V, N, H]
        # A constant unit after the first layer's: relu(1) = 1, so the next layer's bias becomes its weight and
        # that layer one matrix product, without a separate pass adding the bias.
        self.fixed = torch.cat((fixed, torch.ones_like(fixed[..., :1])), dim=-1)  # [V, N, H + 1]
        self.w_c = torch.cat((first[:, _C], torch.zeros_like(first[:1, _C])))  # [H + 1, 3]
        self.layers: list[tuple[torch.Tensor, torch.Tensor | None]] = [
            (layer[:, 1:].contiguous(), layer[:, 0].contiguous()) for layer in layers[1:]]  # (weight, bias)
        w, b = self.layers[0]
        self.layers[0] = (torch.cat((w, b.unsqueeze(1)), dim=1), None)
        self.samples, self.sigma, self.tol = samples, sigma, tol
        self.n_samples = samples.mask.shape[1]
        self.chunk = max(1, max_buffer_rows // max(self.n_samples, 1))
        self._buffers: list[torch.Tensor] = []
        self._rows_cache: dict[tuple[int, ...], _Rows] = {}
        self._log_norm = 0.5 * math.log(2.0 * math.pi * sigma**2)
        self._every_vehicle = torch.arange(self.fixed.shape[0])

    def __call__(self, u: torch.Tensor, active: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(NLL [R, V], gradient [R, V, 3]) at ``u`` [R, V, 3] for the rows where ``active`` [R, V] is True;
        the other rows get NLL NaN and gradient 0."""
        nll = torch.full(u.shape[:-1], torch.nan, dtype=u.dtype)
        grad = torch.zeros_like(u)
        restart, vehicle = active.nonzero(as_tuple=True)
        for start in range(0, restart.numel(), self.chunk):
            r, v = restart[start:start + self.chunk], vehicle[start:start + self.chunk]
            nll[r, v], grad[r, v] = self._rows(u[r, v], v)
        return nll, grad

    def _buffer(self, index: int, rows: int, width: int) -> torch.Tensor:
        """Reusable buffer ``index``, viewed as [rows x N, width] (grown to a whole chunk when too small)."""
        while len(self._buffers) <= index:
            self._buffers.append(torch.empty(0, dtype=self.fixed.dtype))
        need = rows * self.n_samples * width
        if self._buffers[index].numel() < need:
            self._buffers[index] = torch.empty(max(need, self.chunk * self.n_samples * width), dtype=self.fixed.dtype)
        return self._buffers[index][:need].view(rows * self.n_samples, width)

    def _rows(self, u: torch.Tensor, vehicle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """NLL [K] and gradient [K, 3] of K rows: characters ``u`` [K, 3] of the vehicles ``vehicle`` [K]."""
        k, n = u.shape[0], self.n_samples
        first = self._buffer(0, k, self.w_c.shape[0])
        u_in = u @ self.w_c.T  # [K, H + 1]
        n_vehicles = self.fixed.shape[0]
        if k % n_vehicles == 0 and torch.equal(vehicle, self._every_vehicle.repeat(k // n_vehicles)):
            # Whole restarts (the usual case): broadcast the fixed part instead of gathering it row by row.
            torch.add(self.fixed, u_in.view(-1, n_vehicles, 1, u_in.shape[1]),
                      out=first.view(-1, n_vehicles, n, u_in.shape[1]))
        else:
            torch.index_select(self.fixed, 0, vehicle, out=first.view(k, n, -1))
            first.view(k, n, -1).add_(u_in.unsqueeze(1))
        first.relu_()
        activations = [first]  # each [K x N, width]
        for i, (w, b) in enumerate(self.layers[:-1], start=1):
            out, x = self._buffer(i, k, w.shape[0]), activations[-1]
            out = torch.mm(x, w.T, out=out) if b is None else torch.addmm(b, x, w.T, out=out)
            activations.append(out.relu_())
        w_out, b_out = self.layers[-1]
        pre = torch.mm(w_out, activations[-1].T)  # [2, K x N]: the long side last is the faster product here
        if b_out is not None:
            pre.add_(b_out.unsqueeze(1))
        proto = pre.tanh_().view(-1, k, n)
        nll, g_proto = self._per_sample(proto, vehicle)
        # Backward, for the gradient in u alone: the gradient of each activation is ReLU-masked in place into
        # the pre-activation's, and the next one down goes into the buffer of the activation just used up.
        g = torch.mm(g_proto.view(-1, k * n).T, w_out, out=self._buffer(len(activations), k, w_out.shape[1]))
        for i in range(len(activations) - 1, 0, -1):
            torch.ops.aten.threshold_backward.grad_input(g, activations[i], 0.0, grad_input=g)
            w = self.layers[i - 1][0]
            g = torch.mm(g, w, out=self._buffer(i, k, w.shape[1]))
        torch.ops.aten.threshold_backward.grad_input(g, activations[0], 0.0, grad_input=g)
        return nll, g.view(k, n, -1).sum(dim=1) @ self.w_c

    def _per_sample(self, proto: torch.Tensor, vehicle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(summed NLL [K], its gradient [2, K, N] in the network's pre-tanh outputs) from the proto-actions
        ``proto`` [2, K, N] (acceleration, lane) of the vehicles ``vehicle`` [K]: the NLL of
        :func:`continuous_nll` + :func:`discrete_nll`, differentiated by hand. The Gaussian density is
        evaluated everywhere, then overwritten where a sample is censored or its cap uncertain (the
        samples' flat indices are kept in :class:`_Rows`: a few percent of them, typically)."""
        rows, sigma = self._rows_of(vehicle), self.sigma
        s = rows.samples
        mu, lane = proto[0], proto[1]
        # The Gaussian density around the mean clamp(mu, lower, upper).
        residual = torch.clamp(mu, s.accel_lower, s.accel_upper).sub_(s.accel_observed)
        nll = (residual * residual).div_(2.0 * sigma**2).add_(self._log_norm)
        g_mu = residual.mul_(rows.inside_mean(mu)).div_(sigma**2)
        mu_flat, nll_flat, g_flat = mu.reshape(-1), nll.view(-1), g_mu.view(-1)
        # Censored samples: -log Phi(z), whose derivative in z is -phi(z) / Phi(z).
        for index, bound, sign in ((rows.upper_index, rows.upper_bound, 1.0),
                                   (rows.lower_index, rows.lower_bound, -1.0)):
            z = (mu_flat[index] - bound).mul_(sign / sigma)
            log_phi = torch.special.log_ndtr(z)
            nll_flat[index] = -log_phi
            g_flat[index] = torch.exp(-0.5 * z * z - _HALF_LOG_2PI - log_phi).mul_(-sign / sigma)
        # Uncertain caps: the better of censored at a and the density around max(mu, lower), and its slope.
        index, a, lower = rows.uncertain_index, rows.uncertain_observed, rows.uncertain_lower
        mu_u = mu_flat[index]
        either, capped = capped_or_free(mu_u, a, lower, sigma)
        z_at = (mu_u - a) / sigma
        hazard_at = torch.exp(-0.5 * z_at * z_at - _HALF_LOG_2PI + either)  # where capped, either = -log Phi(z_at)
        free_slope = (torch.maximum(mu_u, lower) - a) * (mu_u > lower) / sigma**2
        nll_flat[index] = either
        g_flat[index] = torch.where(capped, -hazard_at / sigma, free_slope)
        # Lane changes: |observed - a_bar^d| where inconsistent.
        inconsistent = ~lane_consistent(requested_lane_change(lane), s)
        miss = s.lane_observed - lane
        nll = torch.where(s.mask, nll.add_(miss.abs().mul_(inconsistent)), 0.0)
        g_lane = torch.sign(miss).mul_(inconsistent).neg_()
        g = torch.stack((g_mu, g_lane)).mul_(s.mask).mul_(1.0 - proto * proto)  # tanh
        return nll.sum(dim=-1), g

    def _rows_of(self, vehicle: torch.Tensor) -> _Rows:
        """The samples of the vehicles ``vehicle`` [K] and what follows from them alone (kept while the same
        rows are asked for)."""
        key = tuple(vehicle.tolist())
        if key not in self._rows_cache:
            if len(self._rows_cache) >= 16:  # the rows still optimising changed: forget the older sets
                self._rows_cache.clear()
            s = self.samples
            self._rows_cache[key] = _Rows.of(InferenceSamples(**{
                name: getattr(s, name).index_select(0, vehicle) for name in s.__dataclass_fields__}), self.tol)
        return self._rows_cache[key]


@dataclass(frozen=True)
class _Rows:
    """Samples of some vehicles and what follows from them alone: the flat (row x sample) indices of the
    samples censored at the upper bound (:func:`censoring`), at the lower bound, and with an uncertain cap
    (:func:`ambiguous`), with their bounds and observations there."""

    samples: InferenceSamples
    upper_index: torch.Tensor
    upper_bound: torch.Tensor
    lower_index: torch.Tensor
    lower_bound: torch.Tensor
    uncertain_index: torch.Tensor
    uncertain_observed: torch.Tensor
    uncertain_lower: torch.Tensor

    @classmethod
    def of(cls, samples: InferenceSamples, tol: float) -> _Rows:
        at_upper, at_lower = censoring(samples, tol)
        upper = at_upper.view(-1).nonzero().squeeze(1)
        lower = at_lower.view(-1).nonzero().squeeze(1)
        uncertain = ambiguous(samples, at_lower, tol).view(-1).nonzero().squeeze(1)
        a, low = samples.accel_observed.reshape(-1), samples.accel_lower.reshape(-1)
        return cls(samples, upper, samples.accel_upper.reshape(-1)[upper], lower, low[lower],
                   uncertain, a[uncertain], low[uncertain])

    def inside_mean(self, mu: torch.Tensor) -> torch.Tensor:
        """Where the model mean clamp(mu, lower, upper) is mu itself (its derivative in mu is 1)."""
        return (mu > self.samples.accel_lower) & (mu < self.samples.accel_upper)
