"""Running mean / standard deviation (Chan et al. parallel merge), kept on the host in float64.

Used for the observation normalisation and for the critic-loss scale (a running std of discounted
returns, a reference-code fact; see ``deep.agent.actor``). Statistics are merged once per collection block, so they are fixed
while a block is collected and while its updates run.
"""

from __future__ import annotations

import numpy as np


class RunningMeanStd:
    """Mean and variance over all rows seen so far, per feature: update with (rows, *shape) arrays."""

    def __init__(self, shape: tuple[int, ...] = ()) -> None:
        self.count = 0
        self.mean = np.zeros(shape, dtype=np.float64)
        self.var = np.ones(shape, dtype=np.float64)

    def update(self, rows: np.ndarray) -> None:
        rows = np.asarray(rows, dtype=np.float64)
        n = rows.shape[0]
        if n == 0:
            return
        batch_mean, batch_var = rows.mean(axis=0), rows.var(axis=0)
        total = self.count + n
        delta = batch_mean - self.mean
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.mean = self.mean + delta * n / total
        self.var = m2 / total
        self.count = total

    def std(self, floor: float, unbiased: bool = False) -> np.ndarray:
        """sqrt(var), at least ``floor`` (constant features would otherwise divide by zero).

        ``unbiased``: the sample variance (count - 1 in the denominator) as the authors' normaliser
        keeps it, which reads std = 1 until it has seen two rows."""
        if not unbiased:
            return np.maximum(np.sqrt(self.var), floor)
        if self.count < 2:
            return np.ones_like(self.var)
        return np.maximum(np.sqrt(self.var * self.count / (self.count - 1)), floor)

    def state_dict(self) -> dict:
        """Plain containers (float64 values as Python floats, exactly), loadable with weights_only=True."""
        return {"count": self.count, "mean": self.mean.tolist(), "var": self.var.tolist()}

    def load_state_dict(self, state: dict) -> None:
        shape = self.mean.shape
        self.count = int(state["count"])
        self.mean = np.array(state["mean"], dtype=np.float64).reshape(shape)
        self.var = np.array(state["var"], dtype=np.float64).reshape(shape)

