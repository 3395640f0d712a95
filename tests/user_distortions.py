"""User distortions importable by name ("user:user_distortions:exp2"), for the tests of study variations."""

import numpy as np


def exp2(u):
    """The exponential distortion g(u) = (1 - e^(-2u)) / (1 - e^(-2)), concave."""
    return (1.0 - np.exp(-2.0 * u)) / (1.0 - np.exp(-2.0))


def exponential(a):
    """The exponential family g_a(u) = (1 - e^(-a u)) / (1 - e^(-a)), a > 0: "user:user_distortions:exponential:2"."""
    return lambda u: (1.0 - np.exp(-a * u)) / (1.0 - np.exp(-a))
