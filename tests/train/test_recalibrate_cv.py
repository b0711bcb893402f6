"""The prior's cross-validation in recalibrate(prior="auto"): every fold x prior problem is
solved by Newton's method to its own optimum (checked on a logistic problem whose optimum is
known by hand), on its own rows, with the same numbers on one thread as on two."""

from __future__ import annotations

import math

import torch
from trainkit import idm_samples

from dlirl.train.dlirl import _newton, _WProblems, recalibrate

from test_recalibrate_known_w import random_w, softmax_target, whitened_archetype  # isort: skip


def logistic_rows(counts: list[int], q: list[float]
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Two actions (0 and 1), Ψ(s, 1) = e_k on the rows of term k, a share q[k] choosing 1:
    (Ψ, two-hot labels, actions, row term), cross-entropy only: w_k = logit(q_k) at the optimum."""
    rows = []
    for k, (c, share) in enumerate(zip(counts, q, strict=True)):
        ones = round(c * share)
        rows += [(k, 1.0)] * ones + [(k, 0.0)] * (c - ones)
    n = len(rows)
    term = torch.tensor([k for k, _ in rows])
    psi = torch.zeros(n, 2, 12, dtype=torch.float64)
    psi[torch.arange(n), 1, term] = 1.0
    chose = torch.tensor([c for _, c in rows], dtype=torch.float64)
    return psi, torch.stack([1 - chose, chose], 1), chose, term


def test_newton_reaches_each_problems_own_optimum_on_its_own_rows() -> None:
    counts, q = [50] * 12, [0.1 + 0.06 * k for k in range(12)]
    psi, labels, chose, term = logistic_rows(counts, q)
    # problem 0: every row, no prior; problem 1: the even rows only (their own share of ones
    # per term), no prior; problem 2: every row, a strong prior toward 0
    even = torch.arange(len(chose)) % 2 == 0
    rows = torch.stack([torch.ones_like(even), even, torch.ones_like(even)])
    prior = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    grid = torch.tensor([0.0, 1.0], dtype=torch.float64)
    w0 = torch.zeros(12, dtype=torch.float64)
    problems = _WProblems(psi, labels, chose, grid, prior, w0, 1.0, 0.0, rows)
    problems.curvature_tables()
    w, steps = _newton(problems, w0)
    assert steps < 20
    logit = torch.tensor([math.log(s / (1 - s)) for s in q], dtype=torch.float64)
    # Newton stops when its step would lower the loss by under 1e-10 of it: w to about 1e-5
    torch.testing.assert_close(w[0], logit, rtol=0, atol=1e-4)
    share_even = torch.stack([chose[even & (term == k)].mean() for k in range(12)])
    torch.testing.assert_close(w[1], torch.log(share_even / (1 - share_even)), rtol=0, atol=1e-4)
    _, grad = problems.value_grad(w)
    assert float(grad.abs().max()) < 1e-5
    # with the prior: mean cross-entropy + ‖w‖² is stationary where (σ(w_k) − q_k) / 12 +
    # 2 w_k = 0 (each term holds 1/12 of the rows), pulled toward 0 but on logit's side
    sig = torch.sigmoid(w[2])
    torch.testing.assert_close((sig - torch.tensor(q, dtype=torch.float64)) / 12 + 2 * w[2],
                               torch.zeros(12, dtype=torch.float64), rtol=0, atol=1e-7)
    assert bool(((w[2] * logit) > 0).all()) and bool((w[2].abs() < logit.abs()).all())


def test_the_tables_hessian_is_the_direct_one() -> None:
    g = torch.Generator().manual_seed(1)
    n, a = 60, 9
    psi = torch.randn(n, a, 12, generator=g, dtype=torch.float64)
    grid = torch.linspace(-2.0, 2.0, a, dtype=torch.float64)
    labels = torch.softmax(torch.randn(n, a, generator=g, dtype=torch.float64), -1)
    y = torch.randn(n, generator=g, dtype=torch.float64)
    w0 = torch.randn(12, generator=g, dtype=torch.float64)
    rows = torch.rand(3, n, generator=g) < 0.6
    w = w0 + 0.3 * torch.randn(3, 12, generator=g, dtype=torch.float64)
    prior = torch.tensor([0.0, 0.1, 1.0], dtype=torch.float64)
    direct = _WProblems(psi, labels, y, grid, prior, w0, 1.0, 1.0, rows).hessian(w)
    tabled = _WProblems(psi, labels, y, grid, prior, w0, 1.0, 1.0, rows)
    tabled.curvature_tables()
    torch.testing.assert_close(tabled.hessian(w), direct, rtol=1e-10, atol=1e-12)
    # and each problem's Hessian is that of its own rows alone
    for p in range(3):
        alone = _WProblems(psi[rows[p]], labels[rows[p]], y[rows[p]], grid, prior[p:p + 1], w0,
                           1.0, 1.0).hessian(w[p:p + 1])
        torch.testing.assert_close(direct[p:p + 1], alone, rtol=1e-10, atol=1e-12)
    # Newton's one-softmax call gives the separate calls' numbers exactly
    value, grad, hess = tabled.value_grad_hessian(w)
    value1, grad1 = tabled.value_grad(w)
    assert torch.equal(value, value1) and torch.equal(grad, grad1)
    assert torch.equal(hess, tabled.hessian(w))


def test_auto_prior_gives_the_same_numbers_on_one_thread_and_on_two() -> None:
    states = idm_samples(30.0, 60, 12, seed=4)
    archetype = whitened_archetype(states)
    w_star = random_w(2)
    target = softmax_target(archetype, states, w_star, seed=3)
    before = torch.get_num_threads()
    fits = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            fits.append(recalibrate(archetype, target, prior="auto", seed=1))
    finally:
        torch.set_num_threads(before)
    one, two = fits
    assert one.meta["history"] == two.meta["history"]
    assert one.meta["history"][0]["cv_mse"] is not None
    assert one.meta["history"][0]["cv_steps"] > 0
    for a, b in zip(one.axes(), two.axes(), strict=True):
        assert torch.equal(a.w, b.w)
