"""ramu_ref: the pure-numpy functional reference for RAMU's risk measures (no torch import here)."""

from .distortions import (
    Distortion,
    cvar,
    distortion,
    dual_power,
    expectation,
    parse_distortion,
    proportional_hazard,
    wang,
)
from .risk import envelope_maximizer, in_envelope, risk, risk_plus
from .sample import (
    sample_risk,
    sample_risk_plus,
    sample_risk_plus_unsorted_2023,
    sample_risk_unsorted_2023,
    sample_weights,
)

__all__ = [
    "Distortion",
    "cvar",
    "distortion",
    "dual_power",
    "envelope_maximizer",
    "expectation",
    "in_envelope",
    "parse_distortion",
    "proportional_hazard",
    "risk",
    "risk_plus",
    "sample_risk",
    "sample_risk_plus",
    "sample_risk_plus_unsorted_2023",
    "sample_risk_unsorted_2023",
    "sample_weights",
    "wang",
]
