"""Gaussian-process regression over masked, fixed-size data buffers (pure, jit- and vmap-safe).

The kernel is the paper's (Raina et al. 2023, eqs. 4-5)

    κ(a, b) = σ_r · exp(-‖φ(a) − φ(b)‖² / 2l²) + σ_w · 1[a = b]

where φ is the identity for the RBF baseline and the Deep-Kernel MLP φ_D for the Deep Kernel: one GP,
with the feature map passed in as a pure function. σ_r (signal variance), σ_w (noise variance) and
the length-scale l are stored as natural logs in :class:`GPParams`.

Observations live in fixed-size buffers (:class:`Data`) with a boolean mask, so that shapes never
change while BO adds points. Masked-out rows are replaced by rows of the identity (kernel rows and
columns zeroed, diagonal one, target zero): they contribute exactly nothing to the posterior or to the
log marginal likelihood, and no NaN stored in them can leak through.

The mean function is zero; standardise targets before calling (``bo.py`` does).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

__all__ = [
    "GPParams",
    "Data",
    "Features",
    "FitConfig",
    "init_params",
    "rbf",
    "gram",
    "Posterior",
    "condition",
    "predict",
    "posterior",
    "log_marginal_likelihood",
    "fit",
    "is_degenerate",
    "default_jitter",
    "tri_inv",
]

Features = Callable[[jax.Array], jax.Array]
"""A pure map from poses (n, d) to kernel inputs (n, k); ``None`` means the identity."""


class GPParams(NamedTuple):
    """Natural logs of the kernel hyperparameters l, σ_r and σ_w (scalars or batched)."""

    log_lengthscale: jax.Array
    log_signal_var: jax.Array
    log_noise_var: jax.Array


class Data(NamedTuple):
    """Observations in fixed-size buffers.

    Attributes:
      x: (n_max, d) inputs (poses, already normalised by the caller if desired).
      y: (n_max,) targets.
      mask: (n_max,) bool; rows where it is False are ignored by every function in this module.
    """

    x: jax.Array
    y: jax.Array
    mask: jax.Array

    @classmethod
    def empty(cls, n_max: int, d: int, dtype=jnp.float32) -> Data:
        return cls(jnp.zeros((n_max, d), dtype), jnp.zeros((n_max,), dtype), jnp.zeros(n_max, bool))


def init_params(lengthscale=0.5, signal_var=1.0, noise_var=0.01, dtype=jnp.float32) -> GPParams:
    """Hyperparameters from natural values (not logs)."""
    return GPParams(*(jnp.log(jnp.asarray(v, dtype)) for v in (lengthscale, signal_var, noise_var)))


def default_jitter(dtype) -> float:
    """Deterministic diagonal jitter, relative to σ_r, added before every Cholesky."""
    return 1e-6 if jnp.finfo(dtype).bits <= 32 else 1e-10


def rbf(params: GPParams, a: jax.Array, b: jax.Array) -> jax.Array:
    """The noise-free part of κ for two single points a, b of shape (k,): σ_r exp(-‖a−b‖²/2l²)."""
    if a.ndim != 1 or b.ndim != 1:
        raise ValueError(f"rbf takes single points of shape (k,), got {a.shape} and {b.shape}")
    sq = jnp.sum(jnp.square(a - b))
    return jnp.exp(params.log_signal_var - 0.5 * sq * jnp.exp(-2.0 * params.log_lengthscale))


def gram(params: GPParams, xa: jax.Array, xb: jax.Array) -> jax.Array:
    """Cross-covariance matrix ``K[i, j] = rbf(xa[i], xb[j])``; (n, k), (m, k) -> (n, m)."""
    return jax.vmap(lambda a: jax.vmap(lambda b: rbf(params, a, b))(xb))(xa)


def _features(features: Features | None, x: jax.Array) -> jax.Array:
    z = x if features is None else features(x)
    if z.ndim != 2 or z.shape[0] != x.shape[0]:
        raise ValueError(f"features must map (n, d) to (n, k); got {x.shape} -> {z.shape}")
    return z


def _tri_inv_substitution(chol: jax.Array) -> jax.Array:
    """L⁻¹ by forward substitution, one row per ``fori_loop`` step: X[i] = (e_i − L[i] X) / L[ii]."""
    n = chol.shape[-1]
    eye = jnp.eye(n, dtype=chol.dtype)

    def row(i, x):
        return x.at[i].set((eye[i] - chol[i] @ x) / chol[i, i])

    return jax.lax.fori_loop(0, n, row, jnp.zeros_like(chol))


def _tri_inv_solve(chol: jax.Array) -> jax.Array:
    eye = jnp.eye(chol.shape[-1], dtype=chol.dtype)
    return jax.scipy.linalg.solve_triangular(chol, eye, lower=True)


def tri_inv(chol: jax.Array) -> jax.Array:
    """Inverse of a lower-triangular (n, n) matrix.

    On accelerators this is one triangular solve (cuBLAS trsm). XLA's CPU triangular solve with a
    matrix right-hand side is very slow for small batched matrices (measured: 290 ms for 60
    triangular 55×55 solves against 5 ms for row-by-row substitution), so on the CPU the inverse is
    computed by substitution instead. With L⁻¹ at hand every later solve is a matrix product.
    """
    return jax.lax.platform_dependent(chol, cpu=_tri_inv_substitution, default=_tri_inv_solve)


class Posterior(NamedTuple):
    """A GP conditioned on data: everything :func:`predict` needs, computed once.

    Attributes:
      params: the hyperparameters.
      chol: (n, n) lower Cholesky factor L of the masked K + σ_w I (identity rows where masked).
      chol_inv: (n, n) L⁻¹.
      alpha: (n,) (K + σ_w I)⁻¹ y, zero on masked rows.
      z: (n, k) kernel inputs φ(x) of the data.
      y: (n,) targets, zero on masked rows.
      mask: (n,) the data mask.
    """

    params: GPParams
    chol: jax.Array
    chol_inv: jax.Array
    alpha: jax.Array
    z: jax.Array
    y: jax.Array
    mask: jax.Array


def _solve_alpha(params: GPParams, data: Data, features: Features | None, jitter):
    """(chol, alpha, z, y) for the masked K + σ_w I, without forming L⁻¹ (cheap: vector solves)."""
    dtype = data.y.dtype
    jitter = default_jitter(dtype) if jitter is None else jitter
    mask = data.mask
    x = jnp.where(mask[:, None], data.x, 0.0)
    z = _features(features, x)
    pair = mask[:, None] & mask[None, :]
    k = jnp.where(pair, gram(params, z, z), 0.0)
    diag = jnp.exp(params.log_noise_var) + jitter * jnp.exp(params.log_signal_var)
    k = k + jnp.diag(jnp.where(mask, diag, 1.0).astype(dtype))
    chol = jnp.linalg.cholesky(k)
    y = jnp.where(mask, data.y, 0.0)
    alpha = jax.scipy.linalg.cho_solve((chol, True), y)
    return chol, alpha, z, y


def condition(
    params: GPParams, data: Data, features: Features | None = None, jitter: float | None = None
) -> Posterior:
    """Factorise the masked Gram matrix of ``data`` once (O(n³)); see :class:`Posterior`.

    Masked rows and columns of K are zeroed and their diagonal set to one, and their targets to 0,
    so they have no influence on anything computed from the result.
    """
    chol, alpha, z, y = _solve_alpha(params, data, features, jitter)
    return Posterior(params, chol, tri_inv(chol), alpha, z, y, data.mask)


def predict(
    post: Posterior, x_star: jax.Array, features: Features | None = None
) -> tuple[jax.Array, jax.Array]:
    """Latent mean and variance at ``x_star`` (m, d) from a :class:`Posterior`; see
    :func:`posterior`. Cost O(m n²) per call."""
    params = post.params
    zs = _features(features, x_star)
    ks = jnp.where(post.mask[None, :], gram(params, zs, post.z), 0.0)  # (m, n)
    mean = ks @ post.alpha
    v = post.chol_inv @ ks.T  # (n, m)
    var = jnp.exp(params.log_signal_var) - jnp.sum(v * v, axis=0)
    return mean, jnp.maximum(var, 0.0)


def posterior(
    params: GPParams,
    data: Data,
    x_star: jax.Array,
    features: Features | None = None,
    jitter: float | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Zero-mean GP posterior of the latent (noise-free) function at ``x_star``.

        μ(x*) = k*ᵀ (K + σ_w I)⁻¹ y,        v(x*) = σ_r − k*ᵀ (K + σ_w I)⁻¹ k*

    Args:
      params: hyperparameters.
      data: observations; masked rows are ignored.
      x_star: (m, d) query inputs.
      features: optional pure map (n, d) -> (n, k) applied to data and queries (φ_D for the DK).
      jitter: diagonal jitter relative to σ_r; ``None`` uses :func:`default_jitter`.

    Returns:
      ``(mean, var)``, each (m,). ``var`` is the latent variance, clipped at 0; the predictive
      variance of a new noisy observation is ``var + exp(params.log_noise_var)``.
    """
    return predict(condition(params, data, features, jitter), x_star, features)


def log_marginal_likelihood(
    params: GPParams, data: Data, features: Features | None = None, jitter: float | None = None
) -> jax.Array:
    """Log marginal likelihood of the observed (unmasked) targets:

        log p(y | θ) = −½ yᵀ (K + σ_w I)⁻¹ y − ½ log|K + σ_w I| − (n/2) log 2π,

    with n the number of unmasked rows. Returns a scalar.
    """
    chol, alpha, _, y = _solve_alpha(params, data, features, jitter)
    return _lml_from(chol, alpha, y, data)


def _lml_from(chol, alpha, y, data: Data) -> jax.Array:
    n = jnp.sum(data.mask).astype(data.y.dtype)
    quad = jnp.dot(y, alpha)
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol)))
    return -0.5 * quad - 0.5 * logdet - 0.5 * n * jnp.log(2.0 * jnp.pi).astype(data.y.dtype)


def _zero_cotangent(a):
    if jnp.issubdtype(a.dtype, jnp.bool_) or jnp.issubdtype(a.dtype, jnp.integer):
        return np.zeros(a.shape, dtype=jax.dtypes.float0)
    return jnp.zeros_like(a)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _lml_theta(params: GPParams, data: Data, features, jitter) -> jax.Array:
    """:func:`log_marginal_likelihood` with a closed-form gradient in the hyperparameters only.

    Reverse-mode autodiff through the Cholesky is slow for these small matrices (notably on the
    CPU), so ``fit`` uses this: ∂LML/∂θ_j = ½ tr((α αᵀ − K⁻¹) ∂K/∂θ_j) with, for θ in logs,
    ∂K/∂log σ_r = K_rbf (+ jitter term), ∂K/∂log σ_w = σ_w I, ∂K/∂log l = K_rbf ∘ D²/l².
    The cotangent returned for ``data`` is zero: do not differentiate this with respect to data.
    """
    return log_marginal_likelihood(params, data, features, jitter)


def _lml_theta_fwd(params, data, features, jitter):
    chol, alpha, z, y = _solve_alpha(params, data, features, jitter)
    return _lml_from(chol, alpha, y, data), (params, chol, alpha, z, data)


def _lml_theta_bwd(features, jitter, res, g):
    params, chol, alpha, z, data = res
    dtype = data.y.dtype
    jitter = default_jitter(dtype) if jitter is None else jitter
    mask = data.mask
    chol_inv = tri_inv(chol)
    w = jnp.outer(alpha, alpha) - chol_inv.T @ chol_inv
    pair = mask[:, None] & mask[None, :]
    sq = jnp.sum(jnp.square(z[:, None, :] - z[None, :, :]), axis=-1)
    k_rbf = jnp.where(pair, gram(params, z, z), 0.0)
    w_diag = jnp.where(mask, jnp.diagonal(w), 0.0)
    signal, noise = jnp.exp(params.log_signal_var), jnp.exp(params.log_noise_var)
    d_len = 0.5 * jnp.sum(w * k_rbf * sq) * jnp.exp(-2.0 * params.log_lengthscale)
    d_sig = 0.5 * (jnp.sum(w * k_rbf) + jitter * signal * jnp.sum(w_diag))
    d_noise = 0.5 * noise * jnp.sum(w_diag)
    cot = GPParams(g * d_len, g * d_sig, g * d_noise)
    cot = jax.tree.map(lambda c, p: jnp.broadcast_to(c, jnp.shape(p)).astype(p.dtype), cot, params)
    return cot, jax.tree.map(_zero_cotangent, data)


_lml_theta.defvjp(_lml_theta_fwd, _lml_theta_bwd)


class FitConfig(NamedTuple):
    """Bounds (natural values) and budget of the hyperparameter fit.

    The defaults assume standardised targets and inputs of order one (unit-cube poses, or the
    Deep-Kernel feature): the bounds keep the length-scale from collapsing onto the data and the
    noise from swallowing the signal.
    """

    lengthscale: tuple[float, float] = (0.05, 10.0)
    signal_var: tuple[float, float] = (0.05, 20.0)
    noise_var: tuple[float, float] = (1e-4, 0.5)
    num_iters: int = 10
    memory_size: int = 5
    max_backtracking_steps: int = 12


def is_degenerate(params: GPParams, config: FitConfig = FitConfig()) -> jax.Array:
    """True where a fit looks degenerate: the length-scale at its lower bound (collapsed onto the
    data), the noise at its upper bound, or noise variance above signal variance (noise swallowing
    the signal). Bounds count as hit within 1 %. Works on batched params; ``bo.run`` counts it."""
    ls, nv = jnp.exp(params.log_lengthscale), jnp.exp(params.log_noise_var)
    return (
        (ls <= 1.01 * config.lengthscale[0])
        | (nv >= 0.99 * config.noise_var[1])
        | (params.log_noise_var > params.log_signal_var)
    )


def _bounds(cfg: FitConfig, dtype) -> tuple[jax.Array, jax.Array]:
    lo = jnp.log(jnp.array([cfg.lengthscale[0], cfg.signal_var[0], cfg.noise_var[0]], dtype))
    hi = jnp.log(jnp.array([cfg.lengthscale[1], cfg.signal_var[1], cfg.noise_var[1]], dtype))
    return lo, hi


def _to_params(u: jax.Array, lo, hi) -> GPParams:
    """Unconstrained u (3,) -> bounded log-hyperparameters lo + (hi − lo)·sigmoid(u)."""
    theta = lo + (hi - lo) * jax.nn.sigmoid(u)
    return GPParams(theta[0], theta[1], theta[2])


def _from_params(params: GPParams, lo, hi) -> jax.Array:
    theta = jnp.stack([params.log_lengthscale, params.log_signal_var, params.log_noise_var])
    s = jnp.clip((theta - lo) / (hi - lo), 1e-4, 1.0 - 1e-4)
    return jnp.log(s) - jnp.log1p(-s)


def _lbfgs_from(loss: Callable, u0: jax.Array, cfg: FitConfig) -> tuple[jax.Array, jax.Array]:
    """``cfg.num_iters`` guarded L-BFGS steps on ``loss(u)`` from ``u0``; returns (u, loss).

    Every step is guarded: a step whose parameters, loss or gradient is not finite, or that does not
    decrease the loss, is rejected, the last good point is kept, the curvature memory is reset and
    the next step is damped (×0.25 per consecutive rejection).
    The line search is a bounded backtracking one, so the loop length is fixed under ``vmap``.
    """
    opt = optax.lbfgs(
        memory_size=cfg.memory_size,
        linesearch=optax.scale_by_backtracking_linesearch(
            max_backtracking_steps=cfg.max_backtracking_steps
        ),
    )
    big = jnp.asarray(jnp.finfo(u0.dtype).max / 4, u0.dtype)

    def safe_loss(u):
        v = loss(u)
        return jnp.where(jnp.isfinite(v), v, big)

    def finite_grad(u):
        v, g = jax.value_and_grad(safe_loss)(u)
        return v, jnp.where(jnp.isfinite(g), g, 0.0)

    def body(_, carry):
        u, value, grad, opt_state, damping = carry
        updates, new_state = opt.update(
            grad, opt_state, u, value=value, grad=grad, value_fn=safe_loss
        )
        new_u = u + damping * updates
        new_v, new_g = finite_grad(new_u)
        ok = jnp.all(jnp.isfinite(new_u)) & (new_v < big) & (new_v <= value)
        keep = lambda a, b: jnp.where(ok, a, b)  # noqa: E731
        opt_state = jax.tree.map(keep, new_state, opt.init(u))
        # after a rejection the same state would propose the same step: shrink it instead
        damping = jnp.where(ok, 1.0, 0.25 * damping).astype(damping.dtype)
        return keep(new_u, u), keep(new_v, value), keep(new_g, grad), opt_state, damping

    v0, g0 = finite_grad(u0)
    init = (u0, v0, g0, opt.init(u0), jnp.ones((), u0.dtype))
    u, v, _, _, _ = jax.lax.fori_loop(0, cfg.num_iters, body, init)
    return u, v


def fit(
    params: GPParams,
    data: Data,
    features: Features | None = None,
    config: FitConfig = FitConfig(),
    restarts: GPParams | None = None,
    jitter: float | None = None,
) -> GPParams:
    """Maximise the log marginal likelihood over θ = (log l, log σ_r, log σ_w) with L-BFGS.

    θ is kept inside the box given by ``config`` through θ = lo + (hi − lo)·sigmoid(u), and L-BFGS
    (``optax.lbfgs`` with a bounded backtracking line search) runs for a fixed number of iterations
    on u, so the function has fixed cost and works under ``jit``, ``vmap`` and ``lax.scan``.
    Optimisation starts from ``params`` and from each of ``restarts`` (a :class:`GPParams` whose
    leaves have a leading restart axis; by default a short-length-scale/low-noise and a
    long-length-scale/high-noise start), all in parallel; the start with the best final LML wins.
    Non-finite steps are rejected (see ``_lbfgs_from``), and if no start produces a finite LML the
    (clipped) input ``params`` are returned.

    Args:
      params: the starting hyperparameters (e.g. the previous fit, as a warm start).
      data: observations with standardised targets.
      features: optional feature map, as in :func:`posterior`.
      config: bounds and iteration budget.
      restarts: extra starting points, leaves of shape (r,).

    Returns:
      The fitted :class:`GPParams` (scalars).
    """
    dtype = data.y.dtype
    lo, hi = _bounds(config, dtype)
    if restarts is None:
        restarts = GPParams(
            jnp.log(jnp.array([0.2, 1.0], dtype)),
            jnp.log(jnp.array([1.0, 1.0], dtype)),
            jnp.log(jnp.array([1e-3, 0.1], dtype)),
        )
    starts = jax.tree.map(
        lambda p, r: jnp.concatenate([jnp.reshape(p, (1,)).astype(dtype), r.astype(dtype)]),
        params,
        restarts,
    )

    def loss(u):
        return -_lml_theta(_to_params(u, lo, hi), data, features, jitter)

    u0 = jax.vmap(lambda p: _from_params(p, lo, hi))(starts)
    us, losses = jax.vmap(lambda u: _lbfgs_from(loss, u, config))(u0)
    best = jnp.argmin(losses)
    fitted = _to_params(us[best], lo, hi)
    any_ok = jnp.isfinite(losses[best]) & (losses[best] < jnp.finfo(dtype).max / 8)
    fallback = _to_params(u0[0], lo, hi)
    return jax.tree.map(lambda a, b: jnp.where(any_ok, a, b), fitted, fallback)
