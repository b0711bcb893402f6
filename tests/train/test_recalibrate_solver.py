"""The w solver of recalibration: its analytic gradient and Hessian are those of the loss (checked
against autograd), and Newton's method ends at the optimum, each batched problem at its own."""

from __future__ import annotations

import torch

from dlirl.train.dlirl import _newton, _WProblems


def problems(n_problems: int, seed: int = 0) -> _WProblems:
    """Random Ψ [30, 7, 12], labels and actions on a 7-value grid; problem p uses every row but
    those with index ≡ p (mod 3) and a prior of 0.1·p."""
    g = torch.Generator().manual_seed(seed)
    psi = torch.randn(30, 7, 12, generator=g, dtype=torch.float64)
    grid = torch.linspace(-2.0, 2.0, 7, dtype=torch.float64)
    actions = torch.rand(30, generator=g, dtype=torch.float64) * 4 - 2
    pos = (actions + 2) / (4 / 6)
    lo = pos.floor().long().clamp(max=5)
    labels = torch.zeros(30, 7, dtype=torch.float64)
    labels[torch.arange(30), lo] = 1 - (pos - lo)
    labels[torch.arange(30), lo + 1] += pos - lo
    rows = torch.stack([torch.arange(30) % 3 != p % 3 for p in range(n_problems)])
    prior = 0.1 * torch.arange(n_problems, dtype=torch.float64)
    w0 = torch.randn(12, generator=g, dtype=torch.float64)
    return _WProblems(psi, labels, actions, grid, rows, prior, w0, 1.0, 0.5)


def direct_loss(pr: _WProblems, w: torch.Tensor, p: int) -> torch.Tensor:
    """Problem p's loss written out plainly: the mean over its rows of CE + 0.5 · squared error
    of the expected action, plus its prior."""
    logp = torch.log_softmax(pr.psi @ w, dim=-1)  # [N, A]
    per_row = -(pr.labels * logp).sum(-1) + 0.5 * (logp.exp() @ pr.grid - pr.y) ** 2
    keep = pr.r[p] > 0
    return per_row[keep].mean() + pr.prior[p] * ((w - pr.w0) ** 2).sum()


def test_gradient_and_hessian_are_those_of_the_loss() -> None:
    pr = problems(4)
    w = torch.randn(4, 12, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    value, grad, hess = pr.derivatives(w)
    assert torch.allclose(pr.value(w), value)
    for p in range(4):
        assert torch.allclose(value[p], direct_loss(pr, w[p], p))
        def f(v: torch.Tensor, p: int = p) -> torch.Tensor:
            return direct_loss(pr, v, p)

        g = torch.autograd.functional.jacobian(f, w[p])
        h = torch.autograd.functional.hessian(f, w[p])
        assert torch.allclose(grad[p], g, atol=1e-10), p
        assert torch.allclose(hess[p], h, atol=1e-10), p


def test_newton_ends_at_each_problems_optimum() -> None:
    pr = problems(4)
    w, steps = _newton(pr, pr.w0.expand(4, -1), max_steps=50, tol=1e-12)
    assert steps < 50
    _, grad, hess = pr.derivatives(w)
    assert bool((torch.linalg.eigvalsh(hess) > 0).all())  # near a minimum
    # within 1e-6 of it: the Newton step that remains (quadratic convergence) is that short
    remaining = torch.linalg.solve(hess, grad[..., None])[..., 0].norm(dim=1)
    assert float(remaining.max()) < 1e-6, remaining
    # solved alone, a problem ends where it ended in the batch
    w1, _ = _newton(pr.take(torch.tensor([2])), pr.w0[None], max_steps=50, tol=1e-12)
    assert torch.allclose(w1[0], w[2], atol=1e-6)
    # a stronger prior keeps w nearer the start
    dist = (w - pr.w0).norm(dim=1)
    assert bool((dist[1:] < dist[:-1]).all()), dist
