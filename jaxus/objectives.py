"""Analytic objectives over region A, for tests and benchmarks of the BO loop (no simulator).

``hartmann6_quality`` is the Hartmann-6 function (Dixon & Szegő 1978), a standard 6-D BO
benchmark with one global and several local maxima, evaluated on the unit-cube image of a pose and
divided by its global maximum so that it lies in [0, 1] like an image quality.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxus import space

__all__ = ["hartmann6", "hartmann6_quality", "HARTMANN6_MAX", "HARTMANN6_ARGMAX"]

_ALPHA = np.array([1.0, 1.2, 3.0, 3.2])
_A = np.array(
    [
        [10.0, 3.0, 17.0, 3.5, 1.7, 8.0],
        [0.05, 10.0, 17.0, 0.1, 8.0, 14.0],
        [3.0, 3.5, 1.7, 10.0, 17.0, 8.0],
        [17.0, 8.0, 0.05, 10.0, 0.1, 14.0],
    ]
)
_P = 1e-4 * np.array(
    [
        [1312, 1696, 5569, 124, 8283, 5886],
        [2329, 4135, 8307, 3736, 1004, 9991],
        [2348, 1451, 3522, 2883, 3047, 6650],
        [4047, 8828, 8732, 5743, 1091, 381],
    ]
)
HARTMANN6_MAX = 3.32237
HARTMANN6_ARGMAX = (0.20169, 0.150011, 0.476874, 0.275332, 0.311652, 0.6573)


def hartmann6(u: jax.Array) -> jax.Array:
    """H(u) = Σ_i α_i exp(−Σ_j A_ij (u_j − P_ij)²) for u (6,) in [0, 1]⁶ (to be maximised)."""
    u = jnp.asarray(u)
    inner = jnp.sum(jnp.asarray(_A, u.dtype) * jnp.square(u - jnp.asarray(_P, u.dtype)), axis=-1)
    return jnp.sum(jnp.asarray(_ALPHA, u.dtype) * jnp.exp(-inner), axis=-1)


def hartmann6_quality(pose: jax.Array) -> jax.Array:
    """Hartmann-6 of a pose (6,) in region A (SI units), scaled to [0, 1]."""
    return hartmann6(space.to_unit(pose)) / HARTMANN6_MAX
