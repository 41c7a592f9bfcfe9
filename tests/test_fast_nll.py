"""The estimator's hand-differentiated NLL against autograd through the reference NLL."""

from __future__ import annotations

import copy
import dataclasses

import pytest
import torch

from character_rl.env.layout import OBS_DIM, CharacterSpace
from character_rl.inference.fast_nll import ActorNLL, _log_ndtr, _tanh32
from character_rl.inference.likelihood import InferenceSamples, negative_log_likelihood
from character_rl.rl.networks import Actor

SPACE = CharacterSpace()


def random_samples(n_vehicles: int, n_samples: int, seed: int) -> InferenceSamples:
    """Samples with every case: capped (censored) and floored accelerations, uncertain caps (some observations
    at or above the lowest plausible cap), bounds that meet, lane changes observed, refused and infeasible,
    and padding."""
    g = torch.Generator().manual_seed(seed)
    shape = (n_vehicles, n_samples)
    accel = torch.rand(shape, generator=g) * 2 - 1
    upper = torch.where(torch.rand(shape, generator=g) < 0.3, accel, torch.tensor(torch.inf))
    lower = torch.where(torch.rand(shape, generator=g) < 0.1, accel, torch.tensor(-torch.inf))
    mask = torch.rand(shape, generator=g) < 0.9
    mask[:, :5] = True
    uncertain = (upper == torch.inf) & (torch.rand(shape, generator=g) < 0.4)
    upper = torch.where(uncertain, accel + torch.rand(shape, generator=g), upper)
    upper_low = torch.where(uncertain, upper - 2 * torch.rand(shape, generator=g), upper)
    floor = torch.where(uncertain & (torch.rand(shape, generator=g) < 0.5), accel - torch.rand(shape, generator=g),
                        torch.tensor(-torch.inf))  # finite floors under some uncertain caps
    lower = torch.where(uncertain, floor, torch.where(upper < torch.inf, -torch.inf, lower))
    meet = torch.rand(shape, generator=g) < 0.05  # bounds that meet: stopped behind a stopped leader
    upper, lower, upper_low = (torch.where(meet, accel, x) for x in (upper, lower, upper_low))
    return InferenceSamples(
        obs_scaled=torch.rand(*shape, OBS_DIM, generator=g) * 2 - 1,
        v_target_scaled=torch.rand(shape, generator=g),
        accel_observed=accel, accel_upper=upper, accel_lower=lower,
        lane_observed=torch.randint(-1, 2, shape, generator=g).float(),
        lane_feasible=torch.rand(*shape, 2, generator=g) < 0.7, mask=mask, accel_upper_low=upper_low,
    )


def reference(actor: Actor, u: torch.Tensor, samples: InferenceSamples) -> tuple[torch.Tensor, torch.Tensor]:
    """NLL [R, V] and its gradient in u by autograd through negative_log_likelihood (c = unscale(u))."""
    u = u.clone().requires_grad_(True)
    low, high = torch.as_tensor(SPACE.low), torch.as_tensor(SPACE.high)
    nll = negative_log_likelihood(actor, low + (u + 1) * 0.5 * (high - low), samples, SPACE, 0.4, 1e-3)
    (grad,) = torch.autograd.grad(nll.sum(), u)
    return nll.detach(), grad


@pytest.mark.parametrize("hidden", [(16,), (32, 32), (24, 16, 8)])
def test_nll_and_gradient_equal_autograd_through_the_reference(hidden: tuple[int, ...]) -> None:
    actor = Actor(hidden, generator=torch.Generator().manual_seed(1)).requires_grad_(False)
    samples = random_samples(5, 40, seed=2)
    u = torch.rand(3, 5, 3, generator=torch.Generator().manual_seed(3)) * 2 - 1
    nll, grad = ActorNLL(actor, samples, 0.4, 1e-3)(u, torch.ones(3, 5, dtype=torch.bool))
    expected_nll, expected_grad = reference(actor, u, samples)
    torch.testing.assert_close(nll, expected_nll, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(grad, expected_grad, rtol=1e-4, atol=1e-3)
    assert grad.abs().max() > 0.1  # the comparison is not between zeros


def test_only_active_rows_are_evaluated_in_chunks_of_bounded_size() -> None:
    actor = Actor((16, 16), generator=torch.Generator().manual_seed(4)).requires_grad_(False)
    samples = random_samples(4, 30, seed=5)
    u = torch.rand(2, 4, 3, generator=torch.Generator().manual_seed(6)) * 2 - 1
    active = torch.tensor([[True, False, True, True], [False, True, True, False]])
    fn = ActorNLL(actor, samples, 0.4, 1e-3, max_buffer_rows=2 * 30)  # two rows per chunk: three chunks
    nll, grad = fn(u, active)
    expected_nll, expected_grad = reference(actor, u, samples)
    torch.testing.assert_close(nll[active], expected_nll[active], rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(grad[active], expected_grad[active], rtol=1e-4, atol=1e-3)
    assert nll[~active].isnan().all() and (grad[~active] == 0).all()
    again, _ = fn(u, active)  # reused buffers and cached rows give the same numbers
    torch.testing.assert_close(again, nll, equal_nan=True)


@pytest.mark.parametrize("threads", [2, 3])
def test_products_split_over_threads_give_the_single_thread_values(threads: int) -> None:
    # 3 x 5 x 41 = 615 rows x samples: with 2 threads padded to 616 (308 per block), with 3 split 205 each
    actor = Actor((32, 32, 32), generator=torch.Generator().manual_seed(7)).requires_grad_(False)
    samples = random_samples(5, 41, seed=8)
    u = torch.rand(3, 5, 3, generator=torch.Generator().manual_seed(9)) * 2 - 1
    active = torch.ones(3, 5, dtype=torch.bool)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        expected = ActorNLL(actor, samples, 0.4, 1e-3)(u, active)
        torch.set_num_threads(threads)
        fn = ActorNLL(actor, samples, 0.4, 1e-3)
        got, again = fn(u, active), fn(u, active)
    finally:
        torch.set_num_threads(before)
    for a, b in ((got, expected), (again, expected)):
        torch.testing.assert_close(a[0], b[0], rtol=1e-6, atol=1e-5)
        torch.testing.assert_close(a[1], b[1], rtol=1e-5, atol=1e-4)


def test_compiled_log_ndtr_and_tanh_match_torch_in_both_tails() -> None:
    z = torch.linspace(-40.0, 12.0, 2001, dtype=torch.float64)
    ours = torch.tensor([_log_ndtr(float(x)) for x in z], dtype=torch.float64)
    torch.testing.assert_close(ours, torch.special.log_ndtr(z), rtol=1e-9, atol=1e-12)
    x = torch.linspace(-25.0, 25.0, 4001, dtype=torch.float32)
    tanh = torch.tensor([float(_tanh32(float(v))) for v in x], dtype=torch.float32)
    torch.testing.assert_close(tanh, torch.tanh(x), rtol=0.0, atol=2e-7)


@pytest.mark.parametrize("hidden", [(16,), (32, 32), (24, 16, 8)])
def test_hessian_equals_autograd_twice_through_the_reference(hidden: tuple[int, ...]) -> None:
    actor = Actor(hidden, generator=torch.Generator().manual_seed(7)).requires_grad_(False)
    samples = random_samples(5, 40, seed=8)
    u = torch.rand(5, 3, generator=torch.Generator().manual_seed(9), dtype=torch.float64) * 2 - 1
    low, high = torch.as_tensor(SPACE.low), torch.as_tensor(SPACE.high)
    c = (low + (u + 1) * 0.5 * (high - low)).requires_grad_(True)
    samples64 = samples.to(torch.float64)
    actor64 = copy.deepcopy(actor).to(torch.float64)
    total = negative_log_likelihood(actor64, c, samples64, SPACE, 0.4, 1e-3, include_discrete=False).sum()
    (grad,) = torch.autograd.grad(total, c, create_graph=True)
    expected = torch.stack([torch.autograd.grad(grad[:, k].sum(), c, retain_graph=True)[0] for k in range(3)], dim=1)
    du_dc = 2.0 / (high - low)
    obs = samples64.obs_scaled.clone().requires_grad_(True)
    total = negative_log_likelihood(actor64, c, dataclasses.replace(samples64, obs_scaled=obs), SPACE, 0.4, 1e-3,
                                    include_discrete=False).sum()
    (grad,) = torch.autograd.grad(total, c, create_graph=True)
    expected_mixed = torch.stack([torch.autograd.grad(grad[:, k].sum(), obs, retain_graph=True)[0]
                                  for k in range(3)], dim=-1)  # [V, N, 14, 3]
    fn = ActorNLL(actor, samples, 0.4, 1e-3, max_buffer_rows=2 * 40)  # in chunks of 2 vehicles
    hessian, mixed = fn.hessian(u, mixed=True)
    torch.testing.assert_close(hessian * du_dc[:, None] * du_dc[None, :], expected, rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(mixed * du_dc, expected_mixed, rtol=1e-6, atol=1e-8)
    assert expected.abs().max() > 1e-2 and expected_mixed.abs().max() > 1e-2
    assert fn.hessian(u)[1] is None
