"""Analytic objectives over region A, for tests and benchmarks of the BO loop (no simulator).

``hartmann6_quality`` is the Hartmann-6 function (Dixon & Szegő 1978), a standard 6-D BO
benchmark with one global and several local maxima, evaluated on the unit-cube image of a pose and
divided by its global maximum so that it lies in [0, 1] like an image quality.

:data:`ANALYTIC` holds the 6-D test functions of the benchmark against BoTorch
(``experiments/bench_vs_botorch.py``), defined as in ``botorch.test_functions`` (to be minimised,
on their usual boxes, with their known minima).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxus import space

__all__ = ["hartmann6", "hartmann6_quality", "HARTMANN6_MAX", "HARTMANN6_ARGMAX", "Analytic",
           "ANALYTIC", "ackley", "levy", "styblinski_tang", "rosenbrock"]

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


def ackley(x: jax.Array) -> jax.Array:
    """Ackley (a = 20, b = 0.2, c = 2π) of x (d,); minimum 0 at 0."""
    d = x.shape[-1]
    part1 = -20.0 * jnp.exp(-0.2 * jnp.sqrt(jnp.sum(x * x, -1) / d))
    part2 = -jnp.exp(jnp.sum(jnp.cos(2.0 * jnp.pi * x), -1) / d)
    return part1 + part2 + 20.0 + jnp.e


def levy(x: jax.Array) -> jax.Array:
    """Levy of x (d,); minimum 0 at 1."""
    w = 1.0 + (x - 1.0) / 4.0
    head = jnp.sin(jnp.pi * w[..., 0]) ** 2
    mid = jnp.sum((w[..., :-1] - 1.0) ** 2 * (1.0 + 10.0 * jnp.sin(jnp.pi * w[..., :-1] + 1.0) ** 2), -1)
    tail = (w[..., -1] - 1.0) ** 2 * (1.0 + jnp.sin(2.0 * jnp.pi * w[..., -1]) ** 2)
    return head + mid + tail


def styblinski_tang(x: jax.Array) -> jax.Array:
    """Styblinski-Tang ½ Σ (x⁴ − 16x² + 5x) of x (d,); minimum −39.166166 d at −2.903534."""
    return 0.5 * jnp.sum(x**4 - 16.0 * x**2 + 5.0 * x, -1)


def rosenbrock(x: jax.Array) -> jax.Array:
    """Rosenbrock Σ 100(x_{i+1} − x_i²)² + (x_i − 1)² of x (d,); minimum 0 at 1."""
    return jnp.sum(100.0 * (x[..., 1:] - x[..., :-1] ** 2) ** 2 + (x[..., :-1] - 1.0) ** 2, -1)


class Analytic(NamedTuple):
    """A test function to minimise: ``fn(x (d,)) -> scalar`` on the box [low, high]^d."""

    fn: object
    low: float
    high: float
    minimum: float


ANALYTIC: dict[str, Analytic] = {
    "hartmann6": Analytic(lambda x: -hartmann6(x), 0.0, 1.0, -HARTMANN6_MAX),
    "ackley6": Analytic(ackley, -32.768, 32.768, 0.0),
    "levy6": Analytic(levy, -10.0, 10.0, 0.0),
    "styblinski_tang6": Analytic(styblinski_tang, -5.0, 5.0, -39.166166 * 6),
    "rosenbrock6": Analytic(rosenbrock, -5.0, 10.0, 0.0),
}
