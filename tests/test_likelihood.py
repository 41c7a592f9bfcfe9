"""The character NLL: censored cap, density, refused lane changes, masking, batching, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from character_rl.env.action import post_process
from character_rl.env.layout import OBS_DIM, POLICY_INPUT_DIM, CharacterSpace
from character_rl.inference.likelihood import (
    InferenceSamples,
    continuous_nll,
    discrete_nll,
    negative_log_likelihood,
    requested_lane_change,
    scale_character,
    unscale_character,
)

SPACE = CharacterSpace()
INF = math.inf


def make_samples(
    accel: list[float],
    upper: list[float] | None = None,
    lower: list[float] | None = None,
    lane: list[float] | None = None,
    feasible: list[tuple[bool, bool]] | None = None,
    mask: list[bool] | None = None,
    upper_low: list[float] | None = None,
    seed: int = 0,
) -> InferenceSamples:
    """One vehicle's samples [1, N] with random observations; bounds default to none, lanes to keep."""
    n = len(accel)
    generator = torch.Generator().manual_seed(seed)
    return InferenceSamples(
        obs_scaled=torch.rand(1, n, OBS_DIM, generator=generator) * 2 - 1,
        v_target_scaled=torch.full((1, n), 0.35),
        accel_observed=torch.tensor([accel]),
        accel_upper=torch.tensor([upper or [INF] * n]),
        accel_lower=torch.tensor([lower or [-INF] * n]),
        lane_observed=torch.tensor([lane or [0.0] * n]),
        lane_feasible=torch.tensor([feasible or [(True, True)] * n]),
        mask=torch.tensor([mask or [True] * n]),
        accel_upper_low=None if upper_low is None else torch.tensor([upper_low]),
    )


def small_actor(seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(POLICY_INPUT_DIM, 8), nn.Tanh(), nn.Linear(8, 2), nn.Tanh())


def test_observation_at_the_cap_costs_minus_log_probability_of_asking_at_least_the_cap() -> None:
    # mu = 0.3, cap = 0.5, sigma = 0.4: -ln(1 - Phi(0.5)) = -ln(0.308538) = 1.175911
    samples = make_samples([0.5], upper=[0.5])
    mu = torch.tensor([[0.3]], requires_grad=True)
    nll = continuous_nll(mu, samples, sigma=0.4)
    assert nll.item() == pytest.approx(1.175911, abs=1e-5)
    # d/dmu = -phi(-0.5) / Phi(-0.5) / sigma = -0.352065 / 0.308538 / 0.4 = -2.852700
    (grad,) = torch.autograd.grad(nll.sum(), mu)
    assert grad.item() == pytest.approx(-2.852700, abs=1e-4)


def test_observation_at_the_stopping_floor_costs_minus_log_probability_of_asking_at_most_it() -> None:
    samples = make_samples([-0.5], lower=[-0.5])
    assert continuous_nll(torch.tensor([[-0.3]]), samples, sigma=0.4).item() == pytest.approx(1.175911, abs=1e-5)


def test_below_a_binding_cap_the_density_is_centred_on_the_cap() -> None:
    # mean = min(0.9, 0.5) = 0.5: 0.5 ln(2 pi 0.16) + 0.3^2 / 0.32 = 0.002648 + 0.28125
    samples = make_samples([0.2], upper=[0.5])
    assert continuous_nll(torch.tensor([[0.9]]), samples, sigma=0.4).item() == pytest.approx(0.283898, abs=1e-5)


def test_bounds_that_meet_make_the_sample_say_nothing_about_the_request() -> None:
    # stopped at the minimum gap behind a stopped leader: cap 0 = floor 0, so every request is executed as 0.
    # Censored at the cap it would cost -ln Phi(mu / 0.3): 6.61 at mu = -0.9, 0.69 at 0, 0.001 at 0.9.
    samples = make_samples([0.0] * 5, upper=[0.0] * 5, lower=[0.0] * 5)
    mu = torch.tensor([[-0.9, -0.3, 0.0, 0.3, 0.9]], requires_grad=True)
    nll = continuous_nll(mu, samples, sigma=0.3)
    assert nll[0].tolist() == pytest.approx([0.5 * math.log(2 * math.pi * 0.09)] * 5, abs=1e-6)
    (grad,) = torch.autograd.grad(nll.sum(), mu)
    assert grad.abs().max().item() == 0.0


def test_a_cap_the_policy_cannot_reach_is_not_censoring() -> None:
    # cap 1.2 >= 1: the observation 1.0 is an ordinary sample, density at mu = 0.9
    samples = make_samples([1.0], upper=[1.2])
    expected = 0.5 * math.log(2 * math.pi * 0.16) + 0.01 / 0.32
    assert continuous_nll(torch.tensor([[0.9]]), samples, sigma=0.4).item() == pytest.approx(expected, abs=1e-6)


def test_a_refused_lane_change_costs_nothing_an_unrefused_one_its_distance() -> None:
    # asked left (0.8 -> +1) and kept the lane: free if left was infeasible, |0 - 0.8| if it was feasible
    refused = make_samples([0.0, 0.0], lane=[0.0, 0.0], feasible=[(True, False), (True, True)])
    assert discrete_nll(torch.tensor([[0.8, 0.8]]), refused)[0].tolist() == pytest.approx([0.0, 0.8])


def test_lane_change_loss_is_zero_on_agreement_and_the_distance_otherwise() -> None:
    samples = make_samples([0.0] * 3, lane=[-1.0, 1.0, 0.0])
    # asked -1 and did -1; asked 0 (0.1) but changed left: |1 - 0.1|; asked right (-0.6) and kept: |0 + 0.6|
    assert discrete_nll(torch.tensor([[-0.6, 0.1, -0.6]]), samples)[0].tolist() == pytest.approx([0.0, 0.9, 0.6])


def test_masked_padding_changes_neither_the_nll_nor_its_gradient() -> None:
    actor = small_actor()
    real = make_samples([0.1, -0.4, 0.3], upper=[INF, -0.4, INF], lane=[0.0, 1.0, 0.0])
    garbage = make_samples([9.0, 0.2], upper=[-3.0, 0.1], lower=[5.0, -INF], lane=[1.0, -1.0], seed=7)
    padded = InferenceSamples(
        **{
            name: torch.cat((getattr(real, name), getattr(garbage, name)), dim=1)
            for name in InferenceSamples.__dataclass_fields__
            if getattr(real, name) is not None
        }
    )
    padded = InferenceSamples(**{**padded.__dict__, "mask": torch.tensor([[True] * 3 + [False] * 2])})
    values, grads = [], []
    for samples in (real, padded):
        c = torch.tensor([[0.5, 1.5, 1.0]], requires_grad=True)
        nll = negative_log_likelihood(actor, c, samples, SPACE, 0.4)
        (grad,) = torch.autograd.grad(nll.sum(), c)
        values.append(nll)
        grads.append(grad)
    torch.testing.assert_close(values[0], values[1])
    torch.testing.assert_close(grads[0], grads[1])


def test_restarts_broadcast_like_separate_evaluations_and_give_finite_gradients() -> None:
    actor = small_actor()
    samples = make_samples([0.1, -0.4, 0.3, 0.9], upper=[INF, -0.4, INF, 0.9], lane=[0.0, 1.0, 0.0, -1.0])
    c = torch.tensor([[[0.5, 1.5, 1.0]], [[2.0, 0.0, 0.3]]], requires_grad=True)  # [R=2, V=1, 3]
    nll = negative_log_likelihood(actor, c, samples, SPACE, 0.4)
    assert nll.shape == (2, 1)
    for r in range(2):
        torch.testing.assert_close(nll[r], negative_log_likelihood(actor, c[r].detach(), samples, SPACE, 0.4))
    (grad,) = torch.autograd.grad(nll.sum(), c)
    assert torch.isfinite(grad).all() and (grad.abs() > 0).any()


def test_scale_character_maps_the_box_to_minus_one_one() -> None:
    space = CharacterSpace(low=(0.0, 1.0, -1.0), high=(2.0, 3.0, 1.0))
    c = torch.tensor([[0.0, 2.0, 1.0]])
    torch.testing.assert_close(scale_character(c, space), torch.tensor([[-1.0, 0.0, 1.0]]))
    torch.testing.assert_close(unscale_character(torch.tensor([[-1.0, 0.0, 1.0]]), space), c)


def test_samples_with_mismatched_shapes_are_rejected() -> None:
    good = make_samples([0.0, 0.0])
    with pytest.raises(ValueError, match=r"samples\.accel_upper must have shape \(1, 2\)"):
        InferenceSamples(**{**good.__dict__, "accel_upper": torch.zeros(1, 3)})


def test_an_observation_that_may_sit_at_an_uncertain_cap_costs_the_better_explanation() -> None:
    # sigma = 0.4. Sample 0: a = 0.2, cap 0.9 but plausibly as low as 0.1: mu = 0.8 asked for more than a,
    # censored at a: -ln Phi(1.5) = 0.069143 (the density would cost 0.5 ln(2 pi 0.16) + 1.125 = 1.127648).
    # Sample 1: the same with mu = 0.2: the density, 0.5 ln(2 pi 0.16) = 0.002648 (censored: ln 2).
    # Sample 2: a = 0.05 below the lowest plausible cap 0.1: the density around mu = 0.8, 1.760460.
    # Sample 3: an exact cap (its lowest plausible value is the cap itself) at a = 0.5: censored at the cap, 1.175911.
    samples = make_samples([0.2, 0.2, 0.05, 0.5], upper=[0.9, 0.9, 0.9, 0.5], upper_low=[0.1, 0.1, 0.1, 0.5])
    mu = torch.tensor([[0.8, 0.2, 0.8, 0.3]])
    nll = continuous_nll(mu, samples, sigma=0.4)[0]
    torch.testing.assert_close(nll, torch.tensor([0.069143, 0.002648, 1.760460, 1.175911]), atol=1e-5, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_requested_lane_change_is_the_post_processor(dtype: torch.dtype) -> None:
    edges = np.array([-1 / 3, 1 / 3])
    near = np.concatenate([np.nextafter(edges, -2), edges, np.nextafter(edges, 2)])
    proto = torch.tensor(np.concatenate([np.linspace(-1.5, 1.5, 3001), near]), dtype=dtype)
    got = requested_lane_change(proto)
    assert got.dtype == dtype
    assert np.array_equal(got.numpy().astype(np.int64), post_process(proto.numpy()))
    with pytest.raises(ValueError, match="NaN"):
        requested_lane_change(torch.tensor([0.0, math.nan]))
