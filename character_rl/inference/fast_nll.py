"""The NLL of :mod:`~character_rl.inference.likelihood` and its gradient in c for the toolkit's own actor, without
autograd through the network: the estimator's inner loop.

Only the three character inputs change between iterations, so the first layer's response to the rest is
computed once; the hidden products stay with torch (MKL), split over its threads; everything between them (the
first layer's ReLU, the head with the per-sample NLL and its derivative, the masked gradient sums) runs in
compiled numba loops that pass over memory once. Only the rows still optimising are evaluated, in chunks that
bound memory. float32 network, float64 NLL; ``tests/test_fast_nll.py`` holds it to autograd. Details:
``docs/inference.md``.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch
from numba import njit, prange

from character_rl.env.action import EDGE_TOLERANCE, lane_bin_constants
from character_rl.env.layout import OBS_DIM, ROUTE_COLUMNS, ROUTE_INPUT_DIM
from character_rl.inference.likelihood import InferenceSamples, ambiguous, censoring, check_inputs
from character_rl.rl.networks import Actor

# Columns of a first-layer weight [H, 1 + 18] (or [H, 1 + 20] with route inputs): bias, observation, scaled c,
# v*/v_max, then the route inputs (layout.policy_input).
_BIAS, _OBS, _C, _V = 0, slice(1, 1 + OBS_DIM), slice(1 + OBS_DIM, 4 + OBS_DIM), 4 + OBS_DIM
_ROUTE = slice(1 + ROUTE_COLUMNS.start, 1 + ROUTE_COLUMNS.stop)
_BIN_SCALE, _BIN_SHIFT = lane_bin_constants(1)  # post_process's, W = 1
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_SQRT_HALF = math.sqrt(0.5)
# Kinds of sample, the branch of the NLL each takes.
FREE, AT_UPPER, AT_LOWER, UNCERTAIN, PADDING = 0, 1, 2, 3, 4
BLOCK = 512  # samples per parallel work item
MAX_BUFFER_ROWS = 1 << 20  # (row x sample) entries per chunk: 3 buffers of 2^20 x 64 float32 = 805 MB
_FAST = {"nsz", "arcp", "contract", "reassoc"}  # vectorised sums; no 'ninf': the bounds may be infinite


@njit(cache=True, fastmath=_FAST)
def _log_ndtr(z: float) -> float:
    """log Phi(z), accurate in both tails."""
    if z > 6.0:
        return math.log1p(-0.5 * math.erfc(z * _SQRT_HALF))
    if z > -30.0:
        return math.log(0.5 * math.erfc(-z * _SQRT_HALF))
    r = 1.0 / (z * z)  # asymptotic series, error below 1e-10 here
    return -0.5 * z * z - math.log(-z) - _HALF_LOG_2PI + math.log(1.0 - r + 3.0 * r * r - 15.0 * r * r * r)


@njit(cache=True, fastmath=_FAST)
def _censored(z: float) -> tuple[float, float]:
    """(-log Phi(z), its derivative -phi(z) / Phi(z))."""
    log_phi = _log_ndtr(z)
    return -log_phi, -math.exp(-0.5 * z * z - _HALF_LOG_2PI - log_phi)


@njit(cache=True, fastmath=_FAST)
def _tanh32(x: float) -> np.float32:
    """tanh in float64 from exp, rounded to float32 (absolute error ~1e-16): faster than libm's."""
    if abs(x) > 20.0:
        return np.float32(1.0 if x > 0.0 else -1.0)
    return np.float32(1.0 - 2.0 / (math.exp(2.0 * np.float64(x)) + 1.0))


@njit(cache=True, parallel=True, fastmath=_FAST)
def _first_layer(fixed: np.ndarray, u_in: np.ndarray, vehicle: np.ndarray, out: np.ndarray) -> None:
    """out[k N + s] = relu(fixed[vehicle[k], s] + u_in[k]): the first hidden layer of K rows."""
    n, width = fixed.shape[1], fixed.shape[2]
    n_blocks = (n + BLOCK - 1) // BLOCK
    for b in prange(u_in.shape[0] * n_blocks):
        k, v = b // n_blocks, vehicle[b // n_blocks]
        for s in range((b % n_blocks) * BLOCK, min((b % n_blocks + 1) * BLOCK, n)):
            r = k * n + s
            for j in range(width):
                out[r, j] = max(fixed[v, s, j] + u_in[k, j], np.float32(0.0))


@njit(cache=True, parallel=True, fastmath=_FAST)
def _masked_sum(g: np.ndarray, act: np.ndarray, n: int, out: np.ndarray) -> None:
    """out[k] = sum over the N samples of row k of g * (act > 0): the first layer's gradient, summed."""
    n_rows, width = out.shape
    n_blocks = (n + BLOCK - 1) // BLOCK
    partial = np.zeros((n_rows * n_blocks, width), dtype=np.float32)
    for b in prange(n_rows * n_blocks):
        k = b // n_blocks
        for s in range((b % n_blocks) * BLOCK, min((b % n_blocks + 1) * BLOCK, n)):
            r = k * n + s
            for j in range(width):
                partial[b, j] += g[r, j] if act[r, j] > 0.0 else np.float32(0.0)
    for k in range(n_rows):  # plain loops: an array expression here slows numba's parallel loop
        for j in range(width):
            total = 0.0
            for b in range(k * n_blocks, (k + 1) * n_blocks):
                total += partial[b, j]
            out[k, j] = total


@njit(cache=True, fastmath=_FAST)
def _sample_nll(kind: int, mu: float | np.float32, lane: float | np.float32, a: float, lower: float, upper: float,
                bound: float, lane_observed: float, right_ok: bool, left_ok: bool, sigma: float, log_norm: float
                ) -> tuple[float, float, float]:
    """(NLL, d/d mu, d/d lane) of one sample given the proto-actions (mu, lane), by ``kind``: the density
    around clamp(mu, lower, upper), censored at ``bound`` (above or below), or capped-or-free with
    ``bound`` the floor; then the lane-consistency term. ``log_norm`` = 0.5 log(2 pi sigma^2)."""
    inv_var = 1.0 / (sigma * sigma)
    if kind == FREE:
        residual = min(max(mu, lower), upper) - a
        nll = 0.5 * residual * residual * inv_var + log_norm
        g_mu = residual * inv_var if lower < mu < upper else 0.0
    elif kind == AT_UPPER:
        nll, d = _censored((mu - bound) / sigma)
        g_mu = d / sigma
    elif kind == AT_LOWER:
        nll, d = _censored((bound - mu) / sigma)
        g_mu = -d / sigma
    else:  # UNCERTAIN: the better of censored at a and the density around max(mu, floor)
        capped, d = _censored((mu - a) / sigma)
        mean = max(mu, bound)
        free = log_norm + 0.5 * (a - mean) * (a - mean) * inv_var
        if capped < free:
            nll, g_mu = capped, d / sigma
        else:
            nll, g_mu = free, ((mean - a) * inv_var if mu > bound else 0.0)
    requested = min(max(math.floor(_BIN_SCALE * (min(max(lane, -1.0), 1.0) + _BIN_SHIFT) + EDGE_TOLERANCE),
                        -1.0), 1.0)
    consistent = requested == lane_observed
    if not consistent and lane_observed == 0.0 and requested != 0.0:
        consistent = not (left_ok if requested > 0.0 else right_ok)  # refused by the safety layer, kept
    g_lane = 0.0
    if not consistent:
        miss = lane_observed - lane
        nll += abs(miss)
        g_lane = -1.0 if miss > 0.0 else (1.0 if miss < 0.0 else 0.0)
    return nll, g_mu, g_lane


@njit(cache=True, parallel=True, fastmath=_FAST)
def _head(z: np.ndarray, bias: np.ndarray, vehicle: np.ndarray, w_out: np.ndarray, b_out: np.ndarray,
          kind: np.ndarray, data: np.ndarray, feasible: np.ndarray, sigma: float, nll_out: np.ndarray,
          g_z: np.ndarray) -> None:
    """From the last hidden layer's pre-activations less their bias ``z`` [K N, H]: per row k the summed
    NLL ``nll_out[k]`` and, per sample, its gradient in ``z`` (written into ``g_z``). ``data`` [5, V, N]:
    observed acceleration, floor, cap, censoring bound, observed lane change; ``feasible`` [V, N, 2]."""
    n, width = kind.shape[1], z.shape[1]
    n_rows = vehicle.shape[0]
    n_blocks = (n + BLOCK - 1) // BLOCK
    partial = np.zeros(n_rows * n_blocks)
    log_norm = 0.5 * math.log(2.0 * math.pi * sigma * sigma)
    for b in prange(n_rows * n_blocks):
        k, v = b // n_blocks, vehicle[b // n_blocks]
        total = 0.0
        for s in range((b % n_blocks) * BLOCK, min((b % n_blocks + 1) * BLOCK, n)):
            r = k * n + s
            if kind[v, s] == PADDING:
                for i in range(width):
                    g_z[r, i] = 0.0
                continue
            o0, o1 = b_out[0], b_out[1]
            for i in range(width):
                h = max(z[r, i] + bias[i], np.float32(0.0))
                o0 += w_out[0, i] * h
                o1 += w_out[1, i] * h
            mu, lane = _tanh32(o0), _tanh32(o1)
            nll, g_mu, g_lane = _sample_nll(kind[v, s], mu, lane, data[0, v, s], data[1, v, s], data[2, v, s],
                                            data[3, v, s], data[4, v, s], feasible[v, s, 0], feasible[v, s, 1],
                                            sigma, log_norm)
            total += nll
            g0 = np.float32(g_mu * (1.0 - mu * mu))  # through tanh
            g1 = np.float32(g_lane * (1.0 - lane * lane))
            for i in range(width):
                g_z[r, i] = g0 * w_out[0, i] + g1 * w_out[1, i] if z[r, i] + bias[i] > 0.0 else np.float32(0.0)
        partial[b] = total
    for k in range(n_rows):
        total = 0.0
        for b in range(k * n_blocks, (k + 1) * n_blocks):
            total += partial[b]
        nll_out[k] = total


def _fixed_part(first: torch.Tensor, samples: InferenceSamples) -> np.ndarray:
    """The first layer's pre-activation [V, N, H] less its response to c: its bias and its response to the inputs
    fixed per sample (the observation, v*/v_max and, with route inputs, those), from its weight ``first``."""
    obs, v = samples.obs_scaled.float(), samples.v_target_scaled.float()
    fixed_in, weight = obs.reshape(-1, OBS_DIM), first[:, _OBS]
    if samples.route is not None:
        fixed_in = torch.cat((fixed_in, samples.route.float().reshape(-1, ROUTE_INPUT_DIM)), dim=1)
        weight = torch.cat((weight, first[:, _ROUTE]), dim=1)
    return torch.addmm(first[:, _BIAS], fixed_in, weight.T).view(*obs.shape[:2], -1).addcmul_(
        v.unsqueeze(-1), first[:, _V]).numpy()


def _product(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """``out = a @ b`` for a tall ``a`` [M, K]: with P torch threads and M a multiple of P, one batched product
    of P blocks of rows, each on its own thread; else one product."""
    parts = torch.get_num_threads()
    if parts == 1 or a.shape[0] % parts:
        return torch.mm(a, b, out=out)
    rows = a.shape[0] // parts
    torch.bmm(a.view(parts, rows, -1), b.expand(parts, *b.shape), out=out.view(parts, rows, -1))
    return out


class ActorNLL:
    """Summed NLL per (restart, vehicle) row of an :class:`~character_rl.rl.networks.Actor` and its gradient
    in the scaled character ``u`` [R, V, 3] (``u = CharacterSpace.scale(c)``), for fixed ``samples``."""

    def __init__(self, actor: Actor, samples: InferenceSamples, sigma: float, tol: float,
                 max_buffer_rows: int = MAX_BUFFER_ROWS) -> None:
        check_inputs(actor.input_dim, samples)
        layers = [layer[0].float() for layer in actor.mlp.layers(actor.mlp.flat.detach())]  # each [out, 1 + in]
        first = layers[0]
        self.fixed = _fixed_part(first, samples)
        self.w_c = first[:, _C].contiguous()  # [H, 3]
        self.w_obs = first[:, _OBS].contiguous()  # [H, 14]
        # Hidden layers after the first: (W^T for the forward product, W for the backward one, bias).
        self.hidden = [(layer[:, 1:].T.contiguous(), layer[:, 1:].contiguous(), layer[:, 0].contiguous())
                       for layer in layers[1:-1]]
        # The head adds the last hidden layer's bias itself (none after the first layer: that one has its own).
        self.head_bias = self.hidden[-1][2].numpy() if self.hidden else np.zeros(first.shape[0], np.float32)
        self.w_out, self.b_out = layers[-1][:, 1:].contiguous().numpy(), layers[-1][:, 0].contiguous().numpy()
        at_upper, at_lower = censoring(samples, tol)
        kind = torch.full(samples.mask.shape, FREE, dtype=torch.int8)
        kind[at_upper], kind[at_lower] = AT_UPPER, AT_LOWER
        kind[ambiguous(samples, at_lower, tol)] = UNCERTAIN
        kind[~samples.mask] = PADDING
        self.kind = kind.numpy()
        bound = torch.where(at_upper, samples.accel_upper, samples.accel_lower)
        self.data = torch.stack([samples.accel_observed, samples.accel_lower, samples.accel_upper, bound,
                                 samples.lane_observed]).to(torch.float64).numpy()
        self.feasible = samples.lane_feasible.contiguous().numpy()
        self.sigma = float(sigma)
        self.n_samples = samples.mask.shape[1]
        self.chunk = max(1, max_buffer_rows // max(self.n_samples, 1))
        self._buffers: list[torch.Tensor] = []

    def __call__(self, u: torch.Tensor, active: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(NLL [R, V], gradient [R, V, 3]) at ``u`` [R, V, 3] for the rows where ``active`` [R, V] is True;
        the other rows get NLL NaN and gradient 0. Runs on torch's number of threads."""
        nll = torch.full(u.shape[:-1], torch.nan, dtype=u.dtype)
        grad = torch.zeros_like(u)
        restart, vehicle = active.nonzero(as_tuple=True)
        # numba.config sets its settings at import (globals().update), invisible to its type information
        numba.set_num_threads(min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]
        for start in range(0, restart.numel(), self.chunk):
            r, v = restart[start:start + self.chunk], vehicle[start:start + self.chunk]
            nll[r, v], grad[r, v] = self._rows(u[r, v], v)
        return nll, grad

    def _buffer(self, index: int, rows: int, width: int) -> torch.Tensor:
        """Reusable buffer ``index``, viewed as [rows x N, width], plus up to one padding row per torch thread
        so that :func:`_product` can split it evenly. Kept from call to call (a large tensor freshly allocated
        each call costs page faults) and grown only when too small: the first call has the most rows, as the
        optimisation's active rows only shrink (sizing it to a whole chunk instead zeroed ~1 GB per estimate at
        21 x 3000 samples, 0.5 s of the paper budget's 6). The kernels never read the padding rows."""
        while len(self._buffers) <= index:
            self._buffers.append(torch.empty(0))
        parts = torch.get_num_threads()
        padded = -(-rows * self.n_samples // parts) * parts
        if self._buffers[index].numel() < padded * width:
            self._buffers[index] = torch.zeros(padded * width)
        return self._buffers[index][:padded * width].view(padded, width)

    def _rows(self, u: torch.Tensor, vehicle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """NLL [K] and gradient [K, 3] of K rows: characters ``u`` [K, 3] of the vehicles ``vehicle`` [K]."""
        k, n = u.shape[0], self.n_samples
        vehicle_np = vehicle.numpy()
        first = self._buffer(0, k, self.w_c.shape[0])
        _first_layer(self.fixed, (u.float() @ self.w_c.T).contiguous().numpy(), vehicle_np, first.numpy())
        activations = [first]  # each [K x N, width]; the last one without its bias or ReLU (the head's)
        for i, (w_t, _, bias) in enumerate(self.hidden, start=1):
            out = _product(activations[-1], w_t, self._buffer(i, k, w_t.shape[1]))
            if i < len(self.hidden):
                out.add_(bias).relu_()
            activations.append(out)
        nll = np.empty(k)
        g = self._buffer(len(activations), k, activations[-1].shape[1])
        _head(activations[-1].numpy(), self.head_bias, vehicle_np, self.w_out, self.b_out, self.kind, self.data,
              self.feasible, self.sigma, nll, g.numpy())
        # Backward, for the gradient in u alone: each layer's gradient goes into the buffer of the activation
        # just used up, and is ReLU-masked in place (the first layer's by the masked sum).
        for i in range(len(activations) - 1, 0, -1):
            w = self.hidden[i - 1][1]
            g = _product(g, w, self._buffer(i, k, w.shape[1]))
            if i > 1:
                torch.ops.aten.threshold_backward.grad_input(g, activations[i - 1], 0.0, grad_input=g)
        g_sum = np.empty((k, first.shape[1]), dtype=np.float32)
        _masked_sum(g.numpy(), first.numpy(), n, g_sum)
        return torch.from_numpy(nll).to(u.dtype), (torch.from_numpy(g_sum) @ self.w_c).to(u.dtype)

    def hessian(self, u: torch.Tensor, mixed: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        """At ``u`` [V, 3], in float64: the 3x3 Hessians [V, 3, 3] in ``u`` of each vehicle's continuous NLL (the
        lane term left out, as SPEC §8's standard errors have it), and with ``mixed`` the per-sample second
        derivatives [V, N, 14, 3] in (scaled observation value, u), else None. The ReLU layers are piecewise
        linear, so with ``o_n`` the acceleration output before tanh, ``l''_n`` the sample's NLL's second
        derivative in it and ``J_n`` the gradient of ``o_n`` in u (``K_n``: in the observation), the Hessian is
        ``sum_n l''_n J_n J_n^T`` and the mixed derivative ``l''_n K_n J_n^T``."""
        f64 = torch.float64
        w_c, w_obs = self.w_c.to(f64), self.w_obs.to(f64)
        hessians, mixed_parts = [], []
        for start in range(0, u.shape[0], self.chunk):
            rows = slice(start, start + self.chunk)
            activations = [torch.relu(torch.from_numpy(self.fixed[rows]).to(f64)
                                      + (u[rows].to(f64) @ w_c.T).unsqueeze(1))]  # each [V, N, width]
            for w_t, _, bias in self.hidden:
                activations.append(torch.relu(activations[-1] @ w_t.to(f64) + bias.to(f64)))
            w_out = torch.from_numpy(self.w_out[0]).to(f64)
            mu = torch.tanh(activations[-1] @ w_out + float(self.b_out[0]))  # [V, N]
            d1, d2 = self._accel_derivatives(mu, rows)
            weight = d2 * (1.0 - mu * mu) ** 2 - 2.0 * mu * (1.0 - mu * mu) * d1  # d^2 l / d o^2, through tanh
            g = (activations[-1] > 0) * w_out
            for i in range(len(self.hidden), 0, -1):
                g = (g @ self.hidden[i - 1][1].to(f64)) * (activations[i - 1] > 0)
            jacobian = g @ w_c  # [V, N, 3]
            hessians.append(torch.einsum("vn,vni,vnj->vij", weight, jacobian, jacobian))
            if mixed:
                mixed_parts.append(torch.einsum("vn,vnj,vni->vnji", weight, g @ w_obs, jacobian))
        return torch.cat(hessians), torch.cat(mixed_parts) if mixed else None

    def _accel_derivatives(self, mu: torch.Tensor, rows: slice) -> tuple[torch.Tensor, torch.Tensor]:
        """(dl/d mu, d^2 l / d mu^2) [V, N] of the continuous NLL l of each sample of the vehicles ``rows``,
        by kind (0 for padding); mu in float64."""
        kind = torch.from_numpy(self.kind[rows]).long()
        a, lower, upper, bound = (torch.from_numpy(self.data[i, rows]) for i in range(4))
        sigma = self.sigma

        def censored(z: torch.Tensor, sign: float) -> tuple[torch.Tensor, torch.Tensor]:
            """-log Phi(z) with z = sign (mu - b) / sigma: its derivatives in mu."""
            hazard = torch.exp(-0.5 * z * z - _HALF_LOG_2PI - torch.special.log_ndtr(z))
            return -sign * hazard / sigma, hazard * (z + hazard) / sigma**2

        inside = ((mu > lower) & (mu < upper)).to(mu.dtype)
        d1 = (torch.clamp(mu, lower, upper) - a) * inside / sigma**2
        d2 = inside / sigma**2
        up1, up2 = censored(torch.where(kind == AT_UPPER, mu - bound, 0.0) / sigma, 1.0)
        low1, low2 = censored(torch.where(kind == AT_LOWER, bound - mu, 0.0) / sigma, -1.0)
        capped1, capped2 = censored(torch.where(kind == UNCERTAIN, mu - a, 0.0) / sigma, 1.0)
        floor = torch.where(kind == UNCERTAIN, bound, -torch.inf)
        mean = torch.maximum(mu, floor)
        free = 0.5 * math.log(2.0 * math.pi * sigma**2) + (a - mean) ** 2 / (2.0 * sigma**2)
        capped = (kind == UNCERTAIN) & (-torch.special.log_ndtr((mu - a) / sigma) < free)
        free_inside = (mu > floor).to(mu.dtype)
        cases = [(kind == AT_UPPER, up1, up2), (kind == AT_LOWER, low1, low2),
                 (capped, capped1, capped2),
                 ((kind == UNCERTAIN) & ~capped, (mean - a) * free_inside / sigma**2, free_inside / sigma**2),
                 (kind == PADDING, torch.zeros_like(mu), torch.zeros_like(mu))]
        for where, first, second in cases:
            d1, d2 = torch.where(where, first, d1), torch.where(where, second, d2)
        return d1, d2
