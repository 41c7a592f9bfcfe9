"""The multi-character actor pi(x) and the fused twin critics Q(x, a) (SPEC §7, appendix C.1).

``x`` is the 18-number policy input of :mod:`character_rl.env.layout`, ``a`` the 2-number proto-action. Both
networks are a :class:`StackedMLP`: ``S`` ReLU MLPs of one shape evaluated together by one batched matrix
product per layer (S = 1 for the actor, 2 for the twin critics), every layer a matrix ``[S, fan_out, 1 + fan_in]``
whose first column is the bias, all layers in one flat tensor (one Adam update, one soft update). Two ways
through it: ``forward``, ordinary autograd (the shipped policy, the estimator, the reference TD3), and
:class:`TracedPass`, the learner's hand-written forward and backward on buffers reused between updates, which
the tests hold equal to autograd.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from character_rl.env.layout import ACTION_DIM, POLICY_INPUT_DIM

N_CRITICS = 2
Layers = list[torch.Tensor]
"""Per layer a view ``[S, fan_out, 1 + fan_in]`` (the bias column, then the weights) into one flat tensor."""


def check_hidden(hidden: Sequence[int]) -> tuple[int, ...]:
    """The hidden layer widths as a tuple of ints; a ValueError unless one or more integers >= 1."""
    def width(h: object) -> bool:
        return isinstance(h, int | np.integer) and not isinstance(h, bool) and bool(h >= 1)

    if len(hidden) == 0 or not all(width(h) for h in hidden):
        raise ValueError(f"hidden: need one or more layer widths, each an integer >= 1; got {tuple(hidden)}")
    return tuple(int(h) for h in hidden)


def _validated_sizes(input_dim: int, hidden: Sequence[int], output_dim: int) -> tuple[int, ...]:
    return (input_dim, *check_hidden(hidden), output_dim)


class StackedMLP(nn.Module):
    """``n_stack`` ReLU MLPs with the layer sizes ``sizes`` (input, hidden..., output); linear output.

    Initialised like ``nn.Linear`` (weights and biases uniform in +-1/sqrt(fan_in)).
    """

    def __init__(self, n_stack: int, sizes: Sequence[int], generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.n_stack = n_stack
        self.sizes = tuple(sizes)
        numel = sum(n_stack * o * (1 + i) for i, o in zip(self.sizes[:-1], self.sizes[1:], strict=True))
        self.flat = nn.Parameter(torch.empty(numel))
        with torch.no_grad():
            for layer in self.layers(self.flat):
                bound = 1.0 / math.sqrt(layer.shape[2] - 1)
                layer.uniform_(-bound, bound, generator=generator)

    def layers(self, flat: torch.Tensor) -> Layers:
        """Views of ``flat`` (this network's parameters, their gradient, a target copy) as layers."""
        views: Layers = []
        offset = 0
        for fan_in, fan_out in zip(self.sizes[:-1], self.sizes[1:], strict=True):
            numel = self.n_stack * fan_out * (1 + fan_in)
            views.append(flat[offset : offset + numel].view(self.n_stack, fan_out, 1 + fan_in))
            offset += numel
        return views

    def operands(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per layer, the views of ``flat`` that :meth:`evaluate` multiplies with: (bias [S, 1, out], weights
        transposed [S, in, out]). Valid while ``flat`` is changed only in place; made once, they spare a small
        batch's pass its per-call view ops (a frozen policy's ``act`` keeps them)."""
        return [(layer[:, None, :, 0], layer[:, :, 1:].transpose(1, 2)) for layer in self.layers(self.flat)]

    @staticmethod
    def evaluate(operands: list[tuple[torch.Tensor, torch.Tensor]], x: torch.Tensor) -> torch.Tensor:
        """The pass on :meth:`operands`: x [B, input] -> [S, B, output]."""
        h = x.unsqueeze(0).expand(operands[0][0].shape[0], *x.shape)
        for k, (bias, weights_t) in enumerate(operands):
            h = torch.baddbmm(bias, h, weights_t)
            if k < len(operands) - 1:
                h = torch.relu(h)
        return h

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Autograd pass: x [B, input] -> [S, B, output]."""
        return self.evaluate(self.operands(), x)


def select_members(layers: Layers, members: slice) -> Layers:
    """The same layers restricted to some of the stacked networks (e.g. critic 1 only)."""
    return [layer[members] for layer in layers]


class Trace:
    """Reusable float32 buffers for traced passes of networks shaped like ``layers`` at batch size ``batch``.

    Batch-major: ``inputs[k]`` is the input of layer k, ``[S, B, 1 + fan_in]`` with a first column of ones;
    layer 0 reads one matrix ``x`` [B, 1 + fan_in] for all S networks (pass ``x`` to share it with another
    trace: a view of its first columns). ``output`` is the last layer's ``[S, B, out]``. A backward pass
    computes each hidden gradient in ``scratch`` and leaves it, ReLU-masked, in the activation it belongs
    to; traces may share ``scratch`` (one backward at a time). Every view the passes need is made once, here.
    """

    def __init__(
        self,
        layers: Layers,
        batch: int,
        x: torch.Tensor | None = None,
        scratch: torch.Tensor | None = None,
    ) -> None:
        n_stack = layers[0].shape[0]
        self.x = torch.ones(batch, layers[0].shape[2]) if x is None else x
        if self.x.shape != (batch, layers[0].shape[2]) or not bool((self.x[:, 0] == 1).all()):
            raise ValueError(f"x: expected [{batch}, {layers[0].shape[2]}] with a first column of ones")
        inputs = [self.x.unsqueeze(0).expand(n_stack, *self.x.shape)]
        inputs += [torch.ones(n_stack, batch, layer.shape[2]) for layer in layers[1:]]
        widest = max(layer.shape[1] for layer in layers)
        self.scratch = torch.empty(n_stack * widest * batch) if scratch is None else scratch
        self._bind(inputs, torch.empty(n_stack, batch, layers[-1].shape[1]))

    def _bind(self, inputs: list[torch.Tensor], output: torch.Tensor) -> None:
        self.inputs, self.output = inputs, output
        self.activations = [x[:, :, 1:] for x in inputs[1:]]  # ReLU outputs of the hidden layers
        self.unmasked_grads = [self.scratch[: a.numel()].view(a.shape) for a in self.activations]

    def select(self, members: slice) -> Trace:
        """The same buffers seen by some of the stacked networks (see :func:`select_members`)."""
        view = copy.copy(self)
        view._bind([x[members] for x in self.inputs], self.output[members])
        return view


class TracedPass:
    """A network's parameters ``layers`` bound to the buffers of ``trace``: the hand-written passes.

    The caller writes the input into ``trace.x[:, 1:]`` (column 0 stays ones) before :meth:`forward`.
    """

    def __init__(self, layers: Layers, trace: Trace) -> None:
        self.layers, self.trace = layers, trace
        self._weights_t = [layer.transpose(1, 2) for layer in layers]  # [S, 1 + fan_in, fan_out]
        self._weights = [layer[:, :, 1:] for layer in layers]  # without the bias column

    def forward(self) -> torch.Tensor:
        """No-autograd pass of the input in ``trace.x``; returns the output buffer [S, B, output]."""
        trace = self.trace
        for k, activation in enumerate(trace.activations):
            torch.bmm(trace.inputs[k], self._weights_t[k], out=activation).relu_()
        return torch.bmm(trace.inputs[-1], self._weights_t[-1], out=trace.output)

    def backward(
        self, grad_output: torch.Tensor, grad_layers: Layers | None = None, input_columns: slice | None = None
    ) -> torch.Tensor | None:
        """Backpropagate ``grad_output`` [S, B, output] through the last :meth:`forward` of this trace.

        Writes the parameter gradient into ``grad_layers`` when given (every element is overwritten);
        returns the gradient w.r.t. the input features ``input_columns`` (columns of ``trace.x[:, 1:]``),
        [S, B, n]. The hidden activations are overwritten by their gradients: run :meth:`forward` again
        before reuse. (The weight gradient g^T x reads both operands batch-major, the fast layout for a
        product that sums over the batch.)
        """
        trace, g = self.trace, grad_output
        for k in range(len(self.layers) - 1, 0, -1):
            if grad_layers is not None:
                torch.bmm(g.transpose(1, 2), trace.inputs[k], out=grad_layers[k])
            unmasked = torch.bmm(g, self._weights[k], out=trace.unmasked_grads[k - 1])
            # ReLU backward: the activation is positive exactly where the ReLU's input was.
            g = trace.activations[k - 1]
            torch.ops.aten.threshold_backward.grad_input(unmasked, g, 0, grad_input=g)
        if grad_layers is not None:
            torch.bmm(g.transpose(1, 2), trace.inputs[0], out=grad_layers[0])
        if input_columns is None:
            return None
        return torch.bmm(g, self._weights[0][:, :, input_columns])


class Actor(nn.Module):
    """Deterministic multi-character actor: policy input [B, 18] -> tanh proto-actions [B, 2].

    Output columns: (acceleration proto-action, lane proto-action), each in [-1, 1].
    """

    def __init__(
        self,
        hidden: Sequence[int] = (64, 64),
        generator: torch.Generator | None = None,
        input_dim: int = POLICY_INPUT_DIM,
    ) -> None:
        super().__init__()
        sizes = _validated_sizes(input_dim, hidden, ACTION_DIM)
        self.hidden = sizes[1:-1]
        self.input_dim = input_dim  # 18, or 20 with route inputs (layout.policy_input_dim)
        self.mlp = StackedMLP(1, sizes, generator)

    def preactivation(self, x: torch.Tensor) -> torch.Tensor:
        """The output layer before tanh, [B, 2]."""
        return self.mlp(x)[0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Proto-actions in [-1, 1], [B, 2]."""
        return torch.tanh(self.preactivation(x))


class TwinCritic(nn.Module):
    """Both critics of TD3: (x [B, 18], a [B, 2]) -> [2, B, m], linear output.

    ``m = 1`` for the plain critic Q; ``m = 4`` for the decomposed critic Psi, one discounted sum per
    reward term (R1, R2, R3, r_fail).
    """

    def __init__(
        self,
        hidden: Sequence[int] = (64, 64),
        output_dim: int = 1,
        generator: torch.Generator | None = None,
        input_dim: int = POLICY_INPUT_DIM,
    ) -> None:
        super().__init__()
        self.mlp = StackedMLP(N_CRITICS, _validated_sizes(input_dim + ACTION_DIM, hidden, output_dim), generator)

    def forward(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Both critics' outputs, [2, B, m]."""
        return self.mlp(torch.cat((x, a), dim=1))


def as_policy_input(x: np.ndarray | torch.Tensor, dim: int = POLICY_INPUT_DIM) -> tuple[torch.Tensor, bool]:
    """``x`` ([B, dim] or [dim]; dim 18, or 20 with route inputs) as a float32 tensor [B, dim]; the flag says
    whether it was one row."""
    t = x if isinstance(x, torch.Tensor) else torch.from_numpy(np.asarray(x, dtype=np.float32))
    if t.ndim not in (1, 2) or t.shape[-1] != dim:
        route = " (a policy with route inputs)" if dim > POLICY_INPUT_DIM else ""
        raise ValueError(f"obs: expected shape [B, {dim}] or [{dim}]{route}, got {tuple(t.shape)}")
    return t.to(torch.float32).reshape(-1, dim), t.ndim == 1
