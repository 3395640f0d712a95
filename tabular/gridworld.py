"""An uncertain slippery gridworld: the slip probability differs across K candidate models.

Layout characters: 'S' start, 'G' goal (absorbing, reward 1 per step), '#' hazard (cost 1 per step spent
there, not absorbing), '.' free. Actions 0..3 = up, down, left, right. With probability `slip` the move
goes in a uniformly random direction (possibly the intended one); moves into the border stay put.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .mdp import UncertainMDP

CLIFF = (
    ".......",
    ".......",
    ".......",
    "S#####G",
)
MOVES = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)])


def _parse(layout: Sequence[str]) -> np.ndarray:
    grid = np.array([list(row) for row in layout])
    if grid.ndim != 2 or not set(grid.ravel()) <= set("SG#."):
        raise ValueError("layout must be equal-length rows of 'S', 'G', '#', '.'")
    if (grid == "S").sum() != 1 or (grid == "G").sum() < 1:
        raise ValueError("layout needs exactly one 'S' and at least one 'G'")
    return grid


def gridworld_model(layout: Sequence[str], slip: float) -> np.ndarray:
    """One transition model P(s' | s, a): (S, A, S) for cells numbered row-major."""
    if not 0.0 <= slip <= 1.0:
        raise ValueError(f"slip must lie in [0, 1], got {slip}")
    grid = _parse(layout)
    H, W = grid.shape
    S = H * W
    rows, cols = np.divmod(np.arange(S), W)
    # dest[s, d]: the cell reached from s by moving in direction d (border: stay).
    r = np.clip(rows[:, None] + MOVES[None, :, 0], 0, H - 1)
    c = np.clip(cols[:, None] + MOVES[None, :, 1], 0, W - 1)
    dest = r * W + c
    move = np.zeros((S, 4, S))
    np.put_along_axis(move, dest[:, :, None], 1.0, axis=2)  # move[s, d, dest[s, d]] = 1
    P = (1.0 - slip) * move + slip * move.mean(axis=1, keepdims=True)
    goal = (grid == "G").ravel()
    P[goal] = np.eye(S)[goal][:, None, :]  # the goal is absorbing
    return P


def slippery_gridworld(
    slips: Sequence[float],
    mu: Sequence[float] | None = None,
    layout: Sequence[str] = CLIFF,
    gamma: float = 0.95,
) -> UncertainMDP:
    """UncertainMDP with one model per slip probability, weighted by mu (default uniform), shared by all (s, a)."""
    grid = _parse(layout).ravel()
    P = np.stack([gridworld_model(layout, s) for s in slips])
    A = 4
    reward = np.repeat((grid == "G").astype(float)[:, None], A, axis=1)
    cost = np.repeat((grid == "#").astype(float)[:, None], A, axis=1)
    d0 = (grid == "S").astype(float)
    mu = np.full(len(slips), 1.0 / len(slips)) if mu is None else np.asarray(mu, dtype=float)
    return UncertainMDP(P, mu, reward, cost, gamma, d0)
