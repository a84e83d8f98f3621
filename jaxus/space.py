"""The scanning region A and the unit cube it is optimised in.

A probe pose is ``p = [x, y, f_z, roll, pitch, yaw]`` in SI units (m, m, N, rad, rad, rad).
The paper's region A (Raina et al. 2023, Sec. III-A) is the box

    x ∈ (-0.05, 0.05) m,  y ∈ (-0.02, 0.02) m,  f_z ∈ (5, 20) N,
    roll ∈ (-0.2, 0.2),   pitch ∈ (-0.2, 0.2),  yaw ∈ (-0.5, 0.5) rad.

BO works on the unit cube ``u = (p - low) / (high - low) ∈ [0, 1]^6``; every function here is pure and
vmappable.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "POSE_NAMES",
    "POSE_UNITS",
    "MAX_FORCE",
    "Box",
    "REGION",
    "to_unit",
    "from_unit",
    "clip",
    "contains",
    "check_pose",
    "uniform",
    "latin_hypercube",
]

POSE_NAMES = ("x", "y", "f_z", "roll", "pitch", "yaw")
POSE_UNITS = ("m", "m", "N", "rad", "rad", "rad")
MAX_FORCE = 20.0  # N, the safety limit of the paper's controller


class Box(NamedTuple):
    """An axis-aligned box ``low <= p <= high``; ``low`` and ``high`` have shape (d,)."""

    low: np.ndarray
    high: np.ndarray

    @property
    def dim(self) -> int:
        return int(np.shape(self.low)[0])

    @property
    def width(self) -> np.ndarray:
        return np.asarray(self.high) - np.asarray(self.low)


REGION = Box(
    low=np.array([-0.05, -0.02, 5.0, -0.2, -0.2, -0.5]),
    high=np.array([0.05, 0.02, 20.0, 0.2, 0.2, 0.5]),
)


def to_unit(p: jax.Array, box: Box = REGION) -> jax.Array:
    """Map poses ``p: (..., d)`` in SI units to the unit cube: ``u = (p - low) / (high - low)``."""
    low = jnp.asarray(box.low, dtype=jnp.result_type(p, float))
    high = jnp.asarray(box.high, dtype=low.dtype)
    return (p - low) / (high - low)


def from_unit(u: jax.Array, box: Box = REGION) -> jax.Array:
    """Inverse of :func:`to_unit`: ``p = low + u (high - low)`` for ``u: (..., d)``."""
    low = jnp.asarray(box.low, dtype=jnp.result_type(u, float))
    high = jnp.asarray(box.high, dtype=low.dtype)
    return low + u * (high - low)


def clip(p: jax.Array, box: Box = REGION) -> jax.Array:
    """Clamp poses ``p: (..., d)`` into the box (elementwise)."""
    low = jnp.asarray(box.low, dtype=jnp.result_type(p, float))
    high = jnp.asarray(box.high, dtype=low.dtype)
    return jnp.clip(p, low, high)


def contains(p: jax.Array, box: Box = REGION) -> jax.Array:
    """``True`` where the finite pose ``p: (..., d)`` lies inside the closed box; shape (...)."""
    low = jnp.asarray(box.low, dtype=jnp.result_type(p, float))
    high = jnp.asarray(box.high, dtype=low.dtype)
    inside = (p >= low) & (p <= high) & jnp.isfinite(p)
    return jnp.all(inside, axis=-1)


def check_pose(p, box: Box = REGION) -> np.ndarray:
    """Host-side validation of one pose (d,): returns it as float64 or raises ``ValueError``.

    The error names the offending coordinates and the allowed ranges, so a bad command never reaches
    a robot. Use :func:`clip` instead where clamping is the intended behaviour.
    """
    arr = np.asarray(p, dtype=np.float64)
    if arr.shape != (box.dim,):
        raise ValueError(f"a pose must have shape ({box.dim},) {POSE_NAMES}, got {arr.shape}")
    bad = [
        f"{POSE_NAMES[i]}={float(arr[i])!r} (allowed [{box.low[i]}, {box.high[i]}] {POSE_UNITS[i]})"
        for i in range(box.dim)
        if not (np.isfinite(arr[i]) and box.low[i] <= arr[i] <= box.high[i])
    ]
    if bad:
        raise ValueError("pose outside region A: " + ", ".join(bad))
    return arr


def uniform(key: jax.Array, n: int, box: Box = REGION, dtype=jnp.float32) -> jax.Array:
    """``n`` poses drawn uniformly from the box; shape (n, d)."""
    u = jax.random.uniform(key, (n, box.dim), dtype=dtype)
    return from_unit(u, box)


def latin_hypercube(key: jax.Array, n: int, box: Box = REGION, dtype=jnp.float32) -> jax.Array:
    """A Latin-hypercube sample of ``n`` poses from the box; shape (n, d).

    Each coordinate's range is cut into ``n`` equal strata and every stratum holds exactly one
    point: ``u[i, j] = (π_j(i) + U_ij) / n`` with an independent random permutation π_j per
    dimension and ``U_ij ~ U(0, 1)``. The permutations are argsorts of uniform keys (one sort;
    ``jax.random.permutation`` under ``vmap`` costs seconds of compile time on the CPU).
    """
    d = box.dim
    k_perm, k_jit = jax.random.split(key)
    perms = jnp.argsort(jax.random.uniform(k_perm, (d, n)), axis=1)  # (d, n)
    jitter = jax.random.uniform(k_jit, (n, d), dtype=dtype)
    u = (perms.T.astype(dtype) + jitter) / n
    return from_unit(u, box)
