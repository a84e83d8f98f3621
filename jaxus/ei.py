"""Expected Improvement (and its logarithm) and a fixed-cost maximiser over a box.

Shape convention: ``mean``, ``std`` and ``best`` broadcast against each other; every function is
elementwise and pure, so it works under ``jit``/``vmap``/``grad`` in float32 and float64.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax
from jax.scipy.special import log_ndtr, ndtr

__all__ = ["expected_improvement", "log_expected_improvement", "maximize"]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)  # a Python float: keeps the caller's dtype
_ASYMPTOTIC_BELOW = -10.0  # where the asymptotic series of log h takes over (see _log_h)


def _improvement(mean, std, best, xi):
    imp = mean - best - xi
    safe_std = jnp.where(std > 0, std, 1.0)
    return imp, safe_std, imp / safe_std


def expected_improvement(mean, std, best, xi=0.1):
    """EI(p) = (μ − q⁺ − ξ) Φ(Z) + σ φ(Z),  Z = (μ − q⁺ − ξ) / σ;  EI = max(μ − q⁺ − ξ, 0) at σ = 0.

    This is the standard EI (Jones et al. 1998). The paper's eq. (9) writes σ² where σ belongs (in
    the φ term and in Z); that is dimensionally inconsistent, so the standard formula is used, and
    ξ enters Z as well as the first term, as in the usual definition with a margin.

    Args:
      mean: posterior mean μ(p) of the latent quality.
      std: posterior standard deviation σ(p) ≥ 0 (latent, without observation noise).
      best: the incumbent q⁺ (best observed value).
      xi: the exploration margin ξ (paper: 0.1).
    """
    imp, safe_std, z = _improvement(mean, std, best, xi)
    ei = imp * ndtr(z) + safe_std * jnp.exp(-0.5 * z * z - _LOG_SQRT_2PI)
    return jnp.where(std > 0, jnp.maximum(ei, 0.0), jnp.maximum(imp, 0.0))


def _log_h(z):
    """log h(z) with h(z) = φ(z) + z Φ(z), finite with finite gradients for all finite z.

    Three regimes, each evaluated on inputs made safe for the others (so no NaN leaks into
    gradients through ``jnp.where``):
      * z ≥ 0: directly, both terms positive.
      * −10 ≤ z < 0: h = φ(z) (1 − t M(t)) with t = −z and the Mills ratio M(t) = Φ(−t)/φ(t)
        computed as exp(log_ndtr(−t) − log φ(t)); the relative error of 1 − tM is ≈ ε t², fine here.
      * z < −10: the asymptotic series h ≈ φ(z)/z² (1 − 3/z² + 15/z⁴ − 105/z⁶), error < 1e-5.
    """
    dtype = jnp.result_type(z, float)
    z = jnp.asarray(z, dtype)
    pos = z >= 0
    mid = (z < 0) & (z >= _ASYMPTOTIC_BELOW)

    za = jnp.where(pos, z, 1.0)
    log_pos = jnp.log(jnp.exp(-0.5 * za * za - _LOG_SQRT_2PI) + za * ndtr(za))

    tb = jnp.where(mid, -z, 1.0)
    log_phi_b = -0.5 * tb * tb - _LOG_SQRT_2PI
    mills = jnp.exp(log_ndtr(-tb) - log_phi_b)
    log_mid = log_phi_b + jnp.log1p(-jnp.minimum(tb * mills, 1.0 - jnp.finfo(dtype).eps))

    tc = jnp.where(pos | mid, 20.0, -z)
    inv2 = 1.0 / (tc * tc)
    series = jnp.log1p(inv2 * (-3.0 + inv2 * (15.0 - 105.0 * inv2)))
    log_tail = -0.5 * tc * tc - _LOG_SQRT_2PI - 2.0 * jnp.log(tc) + series

    return jnp.where(pos, log_pos, jnp.where(mid, log_mid, log_tail))


def log_expected_improvement(mean, std, best, xi=0.1):
    """log EI = log σ + log h(Z), with h(z) = φ(z) + z Φ(z) and Z as in :func:`expected_improvement`.

    Finite, with finite gradients, far into the tail (Z ≪ 0) in float32, where EI itself underflows
    to 0 (cf. Ament et al. 2023, "Unexpected improvements to expected improvement"). At σ = 0 it is
    log max(μ − q⁺ − ξ, 0), i.e. −inf when there is no improvement.
    """
    imp, safe_std, z = _improvement(mean, std, best, xi)
    log_ei = jnp.log(safe_std) + _log_h(z)
    safe_imp = jnp.where(imp > 0, imp, 1.0)
    at_zero_std = jnp.where(imp > 0, jnp.log(safe_imp), -jnp.inf)
    return jnp.where(std > 0, log_ei, at_zero_std)


def maximize(
    key: jax.Array,
    acquisition: Callable[[jax.Array], jax.Array],
    low: jax.Array,
    high: jax.Array,
    n_candidates: int = 512,
    n_starts: int = 8,
    n_steps: int = 30,
    learning_rate: float = 0.05,
) -> tuple[jax.Array, jax.Array]:
    """Maximise ``acquisition(x) -> scalar`` over the box ``low <= x <= high`` (each (d,)).

    1. ``n_candidates`` uniform random candidates are scored (one vmapped call).
    2. The best ``n_starts`` start projected Adam ascent for ``n_steps`` steps in coordinates
       scaled to the unit box (step size ``learning_rate`` of the box width), clipped to the box
       after every step; non-finite gradients count as zero.
    3. The best point seen (candidates and ascended points) is returned.

    The cost is fixed (no data-dependent loops), so it can run inside ``lax.scan`` and ``vmap``.

    Returns:
      ``(x_best, value_best)``: (d,) and a scalar.
    """
    low = jnp.asarray(low)
    high = jnp.asarray(high)
    dtype = jnp.result_type(low, high, float)
    low, high = low.astype(dtype), high.astype(dtype)
    width = high - low
    # Uniform rather than Latin-hypercube candidates: LHS needs a sort, which costs seconds of XLA
    # compile time on the CPU and buys little at 512 points in 6-D.
    cand = jax.random.uniform(key, (n_candidates, low.shape[0]), dtype)  # (n, d) in [0, 1]

    def value_unit(u):
        v = acquisition(low + u * width)
        return jnp.where(jnp.isfinite(v), v, -jnp.inf)

    cand_values = jax.vmap(value_unit)(cand)
    n_starts = min(n_starts, n_candidates)
    _, top = jax.lax.top_k(cand_values, n_starts)
    starts = cand[top]

    opt = optax.adam(learning_rate)
    grad_fn = jax.grad(lambda u: -value_unit(u))

    def ascend(u0):
        def body(_, carry):
            u, state = carry
            g = grad_fn(u)
            g = jnp.where(jnp.isfinite(g), g, 0.0)
            updates, state = opt.update(g, state, u)
            return jnp.clip(optax.apply_updates(u, updates), 0.0, 1.0), state

        u, _ = jax.lax.fori_loop(0, n_steps, body, (u0, opt.init(u0)))
        return u

    ascended = jax.vmap(ascend)(starts)
    asc_values = jax.vmap(value_unit)(ascended)
    points = jnp.concatenate([cand, ascended])
    values = jnp.concatenate([cand_values, asc_values])
    i = jnp.argmax(values)
    return low + points[i] * width, values[i]
