"""The rational tanh of deep.agent.networks (TANH_P, TANH_Q): tanh x = x P(x^2) / Q(x^2) on
|x| <= 7.905, fitted to tanh's relative error by linearised least squares reweighted by 1 / |Q|
(Sanathanan-Koerner iterations), then checked in float32 against float64 tanh.

    .venv/bin/python scripts/fit_tanh.py      # prints the coefficients and the max error in float32 ulps
"""

from __future__ import annotations

import numpy as np
import torch

from deep.agent.networks import tanh_rational

CLAMP = 7.90531110763549805


def fit(p_terms: int = 5, q_terms: int = 5, iterations: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """(P, Q) coefficients from the lowest power of t = x^2 up, Q's constant term 1."""
    x = np.concatenate([np.linspace(0, CLAMP, 40001)[1:], np.geomspace(1e-6, 1, 2000)])
    t, f = x * x, np.tanh(x) / x
    weight = np.ones_like(x)
    for _ in range(iterations):  # P(t) - f t Q'(t) = f, with Q = 1 + t Q'(t)
        a = np.hstack([t[:, None] ** np.arange(p_terms), -(f * t)[:, None] * t[:, None] ** np.arange(q_terms - 1)])
        w = weight / f
        coef, *_ = np.linalg.lstsq(a * w[:, None], f * w, rcond=None)
        p, q = coef[:p_terms], np.concatenate([[1.0], coef[p_terms:]])
        weight = 1 / np.abs(np.polyval(q[::-1], t))
    return p, q


def max_ulps(p: np.ndarray, q: np.ndarray) -> float:
    """The largest error of the float32 evaluation over [-20, 20] and down to 1e-30, in float32 ulps."""
    grid = torch.cat([torch.linspace(-20, 20, 4_000_001), torch.logspace(-30, 1.3, 200_000),
                      -torch.logspace(-30, 1.3, 200_000)])  # fmt: skip
    got = tanh_rational(grid, tuple(map(float, p)), tuple(map(float, q)))
    exact = torch.tanh(grid.double())
    ulp = torch.finfo(torch.float32).eps * exact.float().double().abs().clamp(min=torch.finfo(torch.float32).tiny)
    return float((got.double() - exact).abs().div(ulp).max())


if __name__ == "__main__":
    p, q = fit()
    print("TANH_P =", tuple(p.tolist()))
    print("TANH_Q =", tuple(q.tolist()))
    print(f"max error: {max_ulps(p, q):.2f} float32 ulps")
