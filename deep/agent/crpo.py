"""CRPO switching (Xu et al. 2021; docs/deep.md, *The algorithm as implemented*).

Per update, the constraint is estimated from the batch as the mean over replay states and the N
sampled actions of the (pessimistic) target cost Q. If it exceeds the discounted per-step budget
d = (B / T) / (1 - gamma) (deep.config.discounted_budget), the E-step maximises the negated cost Q;
otherwise the reward Q. No slack.
The choice is a device tensor (torch.where), so no host sync is needed.
"""

from __future__ import annotations

import torch


def select_objective(
    q_reward: torch.Tensor, q_cost: torch.Tensor, budget: float, constrained: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The E-step objective chosen by CRPO.

    Args:
        q_reward, q_cost: (N, B) target-critic values of the N sampled actions per state.
        budget: d; constrained: False for unconstrained MPO (always the reward).
    Returns:
        (q (N, B) for the E-step, cost_branch () bool, constraint estimate () float).
    """
    estimate = q_cost.mean()
    cost_branch = estimate > budget
    if not constrained:
        cost_branch = torch.zeros_like(cost_branch)
    return torch.where(cost_branch, -q_cost, q_reward), cost_branch, estimate
