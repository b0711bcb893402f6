"""The closed-form recalibration objective and the Laplace intervals of w.

The objective's value, gradient and Hessian are checked against autograd on the loss written
out plainly; the Laplace standard deviation on a problem worked out by hand (one logistic
regression per term, whose curvature at the optimum is N q (1 - q)); and recalibrate's
intervals for narrowing as the samples grow."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from trainkit import idm_samples

from dlirl.models.cumulants import CUMULANT_NAMES
from dlirl.models.dlirl import DlirlConfig, DlirlModel
from dlirl.train.dlirl import Z95, _laplace, _OneProblem, _WProblems, recalibrate

from test_recalibrate_known_w import random_w, softmax_target, whitened_archetype  # isort: skip


def plain_loss(psi: torch.Tensor, labels: torch.Tensor, y: torch.Tensor, grid: torch.Tensor,
               w: torch.Tensor, w0: torch.Tensor, prior: float) -> torch.Tensor:
    """Cross-entropy + expected-action MSE (means over rows) + prior, as the old autograd fit
    wrote it."""
    logp = torch.log_softmax(torch.einsum("nak,k->na", psi, w), -1)
    per_row = -(labels * logp).sum(-1) + (logp.exp() @ grid - y) ** 2
    return per_row.mean() + prior * ((w - w0) ** 2).sum()


def random_problem(g: torch.Generator, n: int = 50, a: int = 7
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Ψ [n, a, 12], two-hot labels of actions y between grid points, y, the grid, w0."""
    psi = torch.randn(n, a, 12, generator=g, dtype=torch.float64)
    grid = torch.linspace(-2.0, 1.0, a, dtype=torch.float64)
    hi = torch.randint(1, a, (n,), generator=g)
    frac = torch.rand(n, generator=g, dtype=torch.float64)
    labels = torch.zeros(n, a, dtype=torch.float64)
    labels[torch.arange(n), hi - 1] = 1 - frac
    labels[torch.arange(n), hi] = frac
    y = grid[hi - 1] + frac * (grid[1] - grid[0])
    return psi, labels, y, grid, torch.randn(12, generator=g, dtype=torch.float64)


def test_closed_form_value_gradient_and_hessian_equal_autograd() -> None:
    g = torch.Generator().manual_seed(0)
    psi, labels, y, grid, w0 = random_problem(g)
    w = w0 + 0.3 * torch.randn(12, generator=g, dtype=torch.float64)
    problem = _WProblems(psi, labels, y, grid, torch.tensor([0.2, 0.0], dtype=torch.float64), w0,
                         1.0, 1.0)
    value, grad = problem.value_grad(torch.stack([w, w]))
    hess = problem.hessian(torch.stack([w, w]))
    for p, prior in enumerate((0.2, 0.0)):
        wr = w.clone().requires_grad_(True)
        ref = plain_loss(psi, labels, y, grid, wr, w0, prior)
        (ref_grad,) = torch.autograd.grad(ref, wr)
        ref_hess = torch.autograd.functional.hessian(
            lambda v, prior=prior: plain_loss(psi, labels, y, grid, v, w0, prior), w)
        assert float(value[p]) == pytest.approx(float(ref.detach()), rel=1e-12)
        torch.testing.assert_close(grad[p], ref_grad, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(hess[p], ref_hess, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("scale", [1.0, 300.0])
@pytest.mark.parametrize("weights", [(1.0, 1.0), (0.0, 1.0), (1.0, 0.0)])
def test_the_final_fits_objective_equals_autograd_at_any_logit_size(
        scale: float, weights: tuple[float, float]) -> None:
    # logits of hundreds overflow exp without a shift: the objective shifts each row by its
    # log-partition (renewed as w moves) and gives the plain loss's value and gradient
    g = torch.Generator().manual_seed(2)
    psi, labels, y, grid, w0 = random_problem(g)
    psi = psi * scale
    ce, mse = weights
    problem = _WProblems(psi, labels, y, grid, torch.tensor([0.2], dtype=torch.float64), w0,
                         ce, mse)
    objective = _OneProblem(problem)
    shifted = []
    for step in (0.0, 0.3, 30.0, 0.3):  # far from w0 and back
        w = w0 + step * torch.randn(12, generator=g, dtype=torch.float64)
        value, grad = objective.value_grad(w)
        wr = w.clone().requires_grad_(True)
        logp = torch.log_softmax(torch.einsum("nak,k->na", psi, wr), -1)
        ref = (-(ce * labels * logp).sum(-1) + mse * (logp.exp() @ grid - y) ** 2).mean() \
            + 0.2 * ((wr - w0) ** 2).sum()
        (ref_grad,) = torch.autograd.grad(ref, wr)
        assert value == pytest.approx(float(ref.detach()), rel=1e-12)
        torch.testing.assert_close(grad, ref_grad, rtol=1e-10, atol=1e-10)
        shifted.append(objective.shift is not None)
        # in float32, what runs: no overflow, the same numbers to float32's rounding
        single = _OneProblem(_WProblems(psi.float(), labels, y, grid, torch.tensor([0.2]),
                                        w0.float(), ce, mse))
        value32, grad32 = single.value_grad(w.float())
        assert value32 == pytest.approx(value, rel=1e-5)
        torch.testing.assert_close(grad32.double(), grad, rtol=1e-4,
                                   atol=1e-4 * float(grad.abs().max()))
    # unit logits need no shift until w is 30 away; logits of hundreds need one from the start
    assert shifted == ([False, False, True, True] if scale == 1 else [True] * 4)


def logistic_problem(counts: list[int], q: list[float], prior: float
                     ) -> tuple[_WProblems, torch.Tensor]:
    """Two actions (0 and 1), Ψ(s, 0) = 0 and Ψ(s, 1) = e_k for the rows of term k, of which
    a share q[k] chose action 1: cross-entropy only, one logistic regression per term, whose
    optimum without prior is w_k = logit(q_k)."""
    rows = []
    for k, (c, share) in enumerate(zip(counts, q, strict=True)):
        ones = round(c * share)
        rows += [(k, 1.0)] * ones + [(k, 0.0)] * (c - ones)
    n = len(rows)
    psi = torch.zeros(n, 2, 12, dtype=torch.float64)
    psi[torch.arange(n), 1, torch.tensor([k for k, _ in rows])] = 1.0
    chose = torch.tensor([c for _, c in rows], dtype=torch.float64)
    labels = torch.stack([1 - chose, chose], 1)
    grid = torch.tensor([0.0, 1.0], dtype=torch.float64)
    problem = _WProblems(psi, labels, chose, grid, torch.tensor([prior], dtype=torch.float64),
                         torch.zeros(12, dtype=torch.float64), 1.0, 0.0)
    return problem, torch.tensor([math.log(s / (1 - s)) for s in q], dtype=torch.float64)


def test_laplace_sd_is_the_binomial_one_on_a_logistic_problem() -> None:
    counts = [40 * (k + 1) for k in range(12)]
    q = [0.2 + 0.05 * k for k in range(12)]
    problem, w_opt = logistic_problem(counts, q, prior=0.0)
    _, grad = problem.value_grad(w_opt[None])
    assert float(grad.abs().max()) < 1e-12  # logit(q) is the optimum
    rows = _laplace(problem, w_opt, "lon", CUMULANT_NAMES)
    for row, c, s, wk in zip(rows, counts, q, w_opt.tolist(), strict=True):
        sd = 1.0 / math.sqrt(c * s * (1 - s))  # the binomial logit's standard error
        assert row["sd"] == pytest.approx(sd, rel=1e-9)
        assert row["w"] == pytest.approx(wk) and row["archetype"] == 0.0
        assert row["low"] == pytest.approx(wk - 1.96 * sd, rel=1e-3)
        assert row["high"] - row["w"] == pytest.approx(Z95 * sd, rel=1e-12)
    assert [r["term"] for r in rows] == list(CUMULANT_NAMES)
    # the prior adds 2 N prior to the precision of every term (N all the rows)
    n = sum(counts)
    with_prior, _ = logistic_problem(counts, q, prior=0.01)
    for row, c, s in zip(_laplace(with_prior, w_opt, "lon", CUMULANT_NAMES), counts, q,
                         strict=True):
        assert row["sd"] == pytest.approx(1 / math.sqrt(c * s * (1 - s) + 2 * n * 0.01), rel=1e-9)


def test_laplace_reports_no_interval_where_the_curvature_is_flat() -> None:
    counts = [40] * 11 + [0]  # no row informs the last term, and no prior holds it
    problem, w_opt = logistic_problem(counts, [0.5] * 12, prior=0.0)
    rows = _laplace(problem, w_opt, "lat", CUMULANT_NAMES)
    assert all(r["sd"] is None and r["low"] is None and r["high"] is None for r in rows)


def test_recalibrated_intervals_narrow_with_more_samples() -> None:
    states = idm_samples(30.0, 80, 40, seed=3)
    archetype = whitened_archetype(states)
    w_star = random_w(0)
    target = softmax_target(archetype, states, w_star, seed=1)
    quarter = target.select(np.flatnonzero(target.track_id % 4 == 0))
    sd = {}
    for name, s in (("all", target), ("quarter", quarter)):
        model = recalibrate(archetype, s, prior=0.0)
        rows = model.meta["w_posterior"]
        assert [(r["axis"], r["term"]) for r in rows] == [
            (ax, f"learned_{i}") for ax in ("lon", "lat") for i in range(12)]
        for r, net_w in zip(rows, [*model.lon.w[0].tolist(), *model.lat.w[0].tolist()],
                            strict=True):
            assert r["w"] == pytest.approx(net_w)
        sd[name] = np.array([r["sd"] for r in rows])
    # 4x the samples: the standard deviations about halve (1/sqrt(4))
    ratio = sd["all"] / sd["quarter"]
    assert np.median(ratio) == pytest.approx(0.5, abs=0.1)
    assert (ratio < 0.8).all()


def test_state_cumulant_terms_are_named() -> None:
    s = idm_samples(25.0, 6, 30, seed=1)
    torch.manual_seed(0)
    model = recalibrate(DlirlModel(s.schema, DlirlConfig(cumulants="state")), s, max_steps=5)
    rows = model.meta["w_posterior"]
    assert [r["term"] for r in rows] == list(CUMULANT_NAMES) * 2
    assert all(r["sd"] is None or r["sd"] > 0 for r in rows)
