"""Covariance functions on single points (tinygp's style), vmapped twice into Gram matrices.

A kernel is a pure function ``kernel(params, a, b) -> scalar`` of the GP hyperparameters
(:class:`jaxus.gp.GPParams`, natural logs) and two single points ``a, b`` of shape (k,); it is the
noise-free part of the covariance (``gp`` adds σ_w on the diagonal). With the scaled distance

    r² = Σ_j (a_j − b_j)² / l_j²

    rbf:       κ(a, b) = σ_r · exp(−r²/2)                               (the paper's eq. 4)
    matern52:  κ(a, b) = σ_r · (1 + √5 r + 5r²/3) · exp(−√5 r)

Isotropic or ARD is the shape of ``params.log_lengthscale``: ``()`` is one length-scale for every
input, ``(k,)`` one per input (automatic relevance determination). :data:`KERNELS` names the four
combinations; :func:`init_lengthscale_shape` says which shape a name needs. The Deep Kernel is not
a kernel here: it is a feature map φ_D composed with any of these (``gp``'s ``features`` argument).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["Kernel", "KernelSpec", "KERNELS", "rbf", "matern52", "scaled_sq_dist", "gram",
           "lengthscale_shape"]

Kernel = Callable[[Any, jax.Array, jax.Array], jax.Array]
"""``kernel(params, a (k,), b (k,)) -> scalar``: the noise-free covariance of two single points."""

_SQRT5 = math.sqrt(5.0)


def _check_points(name: str, a: jax.Array, b: jax.Array) -> None:
    if a.ndim != 1 or b.ndim != 1:
        raise ValueError(f"{name} takes single points of shape (k,), got {a.shape} and {b.shape}")


def scaled_sq_dist(params, a: jax.Array, b: jax.Array) -> jax.Array:
    """r² = Σ_j (a_j − b_j)² / l_j² for single points (k,); l scalar (isotropic) or (k,) (ARD)."""
    log_l = params.log_lengthscale
    diff2 = jnp.square(a - b)
    if jnp.ndim(log_l) == 0:  # one length-scale: sum first (the paper's RBF, bit for bit)
        return jnp.sum(diff2) * jnp.exp(-2.0 * log_l)
    if jnp.shape(log_l) != a.shape:
        raise ValueError(f"ARD length-scales have shape {jnp.shape(log_l)}, points {a.shape}")
    return jnp.sum(diff2 * jnp.exp(-2.0 * log_l))


def rbf(params, a: jax.Array, b: jax.Array) -> jax.Array:
    """Squared exponential σ_r exp(−r²/2) of two single points (k,)."""
    _check_points("rbf", a, b)
    return jnp.exp(params.log_signal_var - 0.5 * scaled_sq_dist(params, a, b))


def matern52(params, a: jax.Array, b: jax.Array) -> jax.Array:
    """Matérn-5/2 σ_r (1 + √5 r + 5r²/3) exp(−√5 r) of two single points (k,).

    r = √r² is taken on a safe branch at r² = 0, so the gradient there is the limit (zero) rather
    than NaN: κ is twice differentiable in r at 0."""
    _check_points("matern52", a, b)
    r2 = scaled_sq_dist(params, a, b)
    pos = r2 > 0
    r = jnp.where(pos, jnp.sqrt(jnp.where(pos, r2, 1.0)), 0.0)
    s5r = _SQRT5 * r
    return jnp.exp(params.log_signal_var) * (1.0 + s5r + (5.0 / 3.0) * r2) * jnp.exp(-s5r)


def gram(kernel: Kernel, params, xa: jax.Array, xb: jax.Array) -> jax.Array:
    """``K[i, j] = kernel(params, xa[i], xb[j])``; (n, k), (m, k) -> (n, m)."""
    return jax.vmap(lambda a: jax.vmap(lambda b: kernel(params, a, b))(xb))(xa)


class KernelSpec(NamedTuple):
    """A named kernel: its single-point function and whether it has one length-scale per input."""

    fn: Kernel
    ard: bool


KERNELS: dict[str, KernelSpec] = {
    "rbf": KernelSpec(rbf, False),
    "ard_rbf": KernelSpec(rbf, True),
    "matern52": KernelSpec(matern52, False),
    "ard_matern52": KernelSpec(matern52, True),
}


def lengthscale_shape(name: str, k: int) -> tuple[int, ...]:
    """Shape of ``log_lengthscale`` that kernel ``name`` needs on k-dimensional inputs."""
    if name not in KERNELS:
        raise ValueError(f"unknown kernel {name!r}; choose one of {sorted(KERNELS)}")
    return (k,) if KERNELS[name].ard else ()
