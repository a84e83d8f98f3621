"""Acquisition functions behind one interface, and a fixed-cost maximiser over a box.

Every acquisition is a pure, elementwise ``acquisition(mean, std, best, state) -> score`` of the
posterior mean μ and standard deviation σ of the latent objective, the incumbent q⁺ and an
:class:`AcqState` (its own constants: the EI margin ξ, the UCB weight β); :data:`ACQUISITIONS`
names them: ``"ei"`` (the paper's), ``"logei"`` and ``"ucb"``. The underlying functions
(:func:`expected_improvement`, :func:`log_expected_improvement`, :func:`upper_confidence_bound`)
keep their plain keyword signatures.

Shape convention: ``mean``, ``std`` and ``best`` broadcast against each other; every function is
elementwise and pure, so it works under ``jit``/``vmap``/``grad`` in float32 and float64.

σ is the *latent* (noise-free) posterior SD: EI is the expected improvement of the noise-free
objective over the best *observed* value, the usual choice (BoTorch's analytic EI does the same).
At σ = 0 every acquisition takes its limit (EI = max(μ − q⁺ − ξ, 0), log-EI its log, UCB = μ).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax.scipy.special import log_ndtr, ndtr

__all__ = ["expected_improvement", "log_expected_improvement", "upper_confidence_bound", "AcqState",
           "Acquisition", "ACQUISITIONS", "maximize", "maximize_with_fallback"]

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
    ξ enters Z as well as the first term, as in the usual definition with a margin. σ is the latent
    (noise-free) SD, so EI is that of the noise-free objective; at σ = 0 (a point that the GP is
    certain of) it is the limit max(μ − q⁺ − ξ, 0). In float32 EI underflows to exactly 0 once
    Z < −13 or so; :func:`log_expected_improvement` does not.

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
        computed as exp(log_ndtr(−t) − log φ(t)); the relative error of 1 − tM is ≈ ε t²: in
        float32, measured against a float64 erfcx reference (tests/test_ei.py), up to 5e-4 in
        log h for −10 ≤ z < −5 and 4e-5 for −5 ≤ z < 0; float64 1e-12.
      * z < −10: the asymptotic series h ≈ φ(z)/z² (1 − 3/z² + 15/z⁴ − 105/z⁶), error < 1e-5
        (measured 8e-6 in float64 at z = −10).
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


def upper_confidence_bound(mean, std, best=None, beta=2.0):
    """UCB(p) = μ + √β σ (Srinivas et al. 2010, in BoTorch's parametrisation); ``best`` is unused."""
    del best
    return mean + jnp.sqrt(jnp.asarray(beta, jnp.result_type(mean, float))) * std


class AcqState(NamedTuple):
    """The constants an acquisition reads (scalars, on the scale of ``mean``).

    Attributes:
      xi: the EI / log-EI margin ξ.
      beta: the UCB weight β.
    """

    xi: jax.Array
    beta: jax.Array


Acquisition = Callable[[jax.Array, jax.Array, jax.Array, AcqState], jax.Array]
"""``acquisition(mean, std, best, state) -> score``, elementwise."""

ACQUISITIONS: dict[str, Acquisition] = {
    "ei": lambda mean, std, best, state: expected_improvement(mean, std, best, state.xi),
    "logei": lambda mean, std, best, state: log_expected_improvement(mean, std, best, state.xi),
    "ucb": lambda mean, std, best, state: upper_confidence_bound(mean, std, best, state.beta),
}


def _unit_box(low, high):
    low = jnp.asarray(low)
    high = jnp.asarray(high)
    dtype = jnp.result_type(low, high, float)
    return low.astype(dtype), high.astype(dtype), dtype


def _ascend(value_unit, starts, n_steps, learning_rate):
    """Projected Adam ascent of ``value_unit`` in the unit box from each of ``starts`` (s, d)."""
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

    return jax.vmap(ascend)(starts)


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
    low, high, dtype = _unit_box(low, high)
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
    ascended = _ascend(value_unit, cand[top], n_steps, learning_rate)
    asc_values = jax.vmap(value_unit)(ascended)
    points = jnp.concatenate([cand, ascended])
    values = jnp.concatenate([cand_values, asc_values])
    i = jnp.argmax(values)
    return low + points[i] * width, values[i]


def maximize_with_fallback(
    key: jax.Array,
    acquisitions: Callable[[jax.Array], tuple[jax.Array, jax.Array]],
    low: jax.Array,
    high: jax.Array,
    n_candidates: int = 512,
    n_starts: int = 8,
    n_steps: int = 30,
    learning_rate: float = 0.05,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """:func:`maximize` of a primary acquisition, or of a fallback where the primary is flat.

    ``acquisitions(x) -> (primary, fallback)`` returns both scores from one posterior evaluation
    (e.g. EI and log-EI). If no candidate has a finite primary score above zero — EI that is 0
    (underflowed) or non-finite over every candidate, where :func:`maximize` would return the first
    candidate, an arbitrary point — the fallback is maximised instead (same candidates, same
    ascent). When the primary is usable the result is exactly :func:`maximize`'s of the primary.

    Returns:
      ``(x_best, value_best, fell_back)``: (d,), a scalar (the score that was maximised) and a bool.
    """
    low, high, dtype = _unit_box(low, high)
    width = high - low
    cand = jax.random.uniform(key, (n_candidates, low.shape[0]), dtype)

    def both_unit(u):
        p, f = acquisitions(low + u * width)
        return (jnp.where(jnp.isfinite(p), p, -jnp.inf), jnp.where(jnp.isfinite(f), f, -jnp.inf))

    cand_p, cand_f = jax.vmap(both_unit)(cand)
    fell_back = ~jnp.any(cand_p > 0)

    def value_unit(u):
        p, f = both_unit(u)
        return jnp.where(fell_back, f, p)

    cand_values = jnp.where(fell_back, cand_f, cand_p)
    n_starts = min(n_starts, n_candidates)
    _, top = jax.lax.top_k(cand_values, n_starts)
    ascended = _ascend(value_unit, cand[top], n_steps, learning_rate)
    asc_values = jax.vmap(value_unit)(ascended)
    points = jnp.concatenate([cand, ascended])
    values = jnp.concatenate([cand_values, asc_values])
    i = jnp.argmax(values)
    return low + points[i] * width, values[i], fell_back
