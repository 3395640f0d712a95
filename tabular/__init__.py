"""tabular: finite MDPs with model uncertainty, RAMU Bellman operators and their robust equivalents."""

from .bellman import (
    Evaluation,
    evaluate,
    greedy_policy,
    model_risk,
    policy_values,
    ramu_bellman,
    ramu_bellman_optimal,
    solve,
    start_value,
    value,
)
from .crpo import CRPOResult, CRPOTrace, softmax_policy, tabular_crpo
from .exact import evaluate_exact, start_value_exact
from .gridworld import gridworld_model, slippery_gridworld
from .mdp import UncertainMDP, model_expectations
from .robust_lp import envelope_lp, robust_bellman_lp
from .worst_case import WorstCase, mixture_model, worst_case_model

__all__ = [
    "CRPOResult",
    "CRPOTrace",
    "Evaluation",
    "UncertainMDP",
    "WorstCase",
    "envelope_lp",
    "evaluate",
    "evaluate_exact",
    "greedy_policy",
    "gridworld_model",
    "mixture_model",
    "model_expectations",
    "model_risk",
    "policy_values",
    "ramu_bellman",
    "ramu_bellman_optimal",
    "robust_bellman_lp",
    "slippery_gridworld",
    "softmax_policy",
    "solve",
    "start_value",
    "start_value_exact",
    "tabular_crpo",
    "value",
    "worst_case_model",
]
