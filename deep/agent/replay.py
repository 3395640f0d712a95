"""Replay buffer: preallocated tensors on the learner's device, filled block by block.

Transitions are written once per collection block (one copy per field), and sampled with a
``torch.Generator`` on the device, so the update never touches the host. Observations are stored
raw; the learner normalises (and RAMU perturbs) at sampling time.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch


class Batch(NamedTuple):
    """A batch of transitions: obs, next_obs (B, D) raw; action (B, A); reward, cost, not_done (B,)."""

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    cost: torch.Tensor
    next_obs: torch.Tensor
    not_done: torch.Tensor


FIELDS = Batch._fields


class ReplayBuffer:
    """FIFO ring buffer of ``capacity`` transitions (1e6 in the paper)."""

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, device: torch.device) -> None:
        self.capacity, self.size, self.cursor = capacity, 0, 0
        widths = {"obs": obs_dim, "action": action_dim, "next_obs": obs_dim}
        # torch.empty reserves but does not touch pages: memory is committed as the buffer fills.
        try:
            self.data = {
                f: torch.empty((capacity, widths[f]) if f in widths else (capacity,), device=device)
                for f in FIELDS
            }
        except (RuntimeError, MemoryError) as e:  # the allocator refused the reservation
            if "alloc" not in str(e).lower() and not isinstance(e, MemoryError):
                raise
            need = capacity * (sum(widths.values()) + len(FIELDS) - len(widths)) * 4 / 2**30
            raise ValueError(f"--buffer-size {capacity}: the replay buffer needs {need:,.1f} GiB, more than this "
                             "machine can reserve") from None  # fmt: skip

    def extend(self, rows: dict[str, np.ndarray]) -> None:
        """Append T transitions given as host arrays (T, ...) keyed by field name."""
        t = len(rows["reward"])
        idx = (self.cursor + np.arange(t)) % self.capacity
        index = torch.from_numpy(idx).to(self.data["reward"].device)
        for f in FIELDS:
            value = torch.as_tensor(np.asarray(rows[f], dtype=np.float32))
            self.data[f].index_copy_(0, index, value.to(self.data[f].device))
        self.cursor = int((self.cursor + t) % self.capacity)
        self.size = min(self.size + t, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        """Uniform with replacement over the filled part."""
        device = self.data["reward"].device
        idx = torch.randint(self.size, (batch_size,), generator=generator, device=device)
        return Batch(*(self.data[f][idx] for f in FIELDS))

    def state_dict(self) -> dict:
        """Only the filled slots 0..size-1 (host copies) and the write cursor."""
        return {
            "size": self.size,
            "cursor": self.cursor,
            "data": {f: v[: self.size].cpu().clone() for f, v in self.data.items()},
        }

    def load_state_dict(self, state: dict) -> None:
        self.size, self.cursor = int(state["size"]), int(state["cursor"])
        for f, v in state["data"].items():
            self.data[f][: self.size].copy_(v)
