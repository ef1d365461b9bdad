"""Random plausible quadrotors for simulation studies (benchmarks, tests), drawn from a given Generator."""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError
from ..model import GRAVITY
from ..params import QuadParams

__all__ = ["random_quadrotor"]


def random_quadrotor(rng: np.random.Generator) -> QuadParams:
    """A random plausible quadrotor (normalised commands): mass 0.3-2 kg, arm 0.1-0.3 m, thrust-to-weight 1.8-3,
    ``Jx = m d^2 U(0.8, 2)``, ``Jy = Jx U(0.8, 1.25)``, ``Jz = (Jx + Jy) U(0.6, 0.95)``, ``k = b U(0.01, 0.03)`` m.
    Draws from the given Generator only."""
    if not isinstance(rng, np.random.Generator):
        raise ConfigError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    m = rng.uniform(0.3, 2.0)
    d = rng.uniform(0.1, 0.3)
    tw = rng.uniform(1.8, 3.0)
    b = tw * m * GRAVITY / 4.0
    jx = m * d * d * rng.uniform(0.8, 2.0)
    jy = jx * rng.uniform(0.8, 1.25)
    jz = (jx + jy) * rng.uniform(0.6, 0.95)
    k = b * rng.uniform(0.01, 0.03)
    return QuadParams(m=m, d=d, Jx=jx, Jy=jy, Jz=jz, b=b, k=k)
