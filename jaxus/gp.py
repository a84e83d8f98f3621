"""Gaussian-process regression over masked, fixed-size data buffers (pure, jit- and vmap-safe).

The covariance is a kernel of :mod:`jaxus.kernels` on (possibly mapped) inputs plus white noise,

    k(a, b) = κ_θ(φ(a), φ(b)) + σ_w · 1[a = b]

with κ the paper's isotropic RBF by default (Raina et al. 2023, eqs. 4-5; ARD RBF and Matérn-5/2
are the ``kernel`` argument) and φ the identity, or the Deep-Kernel MLP φ_D (``features``): one
GP, with the kernel and the feature map passed in as pure functions. σ_r (signal variance), σ_w
(noise variance) and the length-scale(s) l are stored as natural logs in :class:`GPParams`.

Observations live in fixed-size buffers (:class:`Data`) with a boolean mask, so that shapes never
change while BO adds points. Masked-out rows are replaced by rows of the identity (kernel rows and
columns zeroed, diagonal one, target zero): they contribute exactly nothing to the posterior or to the
log marginal likelihood, and no NaN stored in them can leak through.

The hyperparameter fit (:func:`fit`) maximises the LML, or the LML plus a log prior (MAP; see
:func:`log_prior`), with one gradient for every kernel: ∂LML/∂K = ½(ααᵀ − K⁻¹) is formed once and
pulled back through the Gram matrix by ``jax.vjp`` (``_lml_fast``).

The mean function is zero; standardise targets before calling (``bo.py`` does). A constant mean
(GPyTorch's ``ConstantMean``, BoTorch's default) is ``FitConfig(mean="constant")``: the fit then
maximises the LML profiled over the constant, whose maximiser for given θ is the generalised
least-squares estimate ĉ(θ) = 1ᵀK⁻¹y / 1ᵀK⁻¹1 (:func:`constant_mean`); condition on y − ĉ.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from jaxus import kernels
from jaxus.kernels import Kernel

__all__ = [
    "GPParams",
    "Data",
    "Features",
    "Kernel",
    "FitConfig",
    "PRIORS",
    "init_params",
    "rbf",
    "gram",
    "Posterior",
    "condition",
    "predict",
    "posterior",
    "log_marginal_likelihood",
    "log_prior",
    "constant_mean",
    "MEANS",
    "fit",
    "is_degenerate",
    "default_jitter",
    "tri_inv",
]

Features = Callable[[jax.Array], jax.Array]
"""A pure map from poses (n, d) to kernel inputs (n, k); ``None`` means the identity."""

rbf = kernels.rbf  # the paper's kernel, kept here as ``gp.rbf``


class GPParams(NamedTuple):
    """Natural logs of the kernel hyperparameters l, σ_r and σ_w (scalars or batched).

    ``log_lengthscale`` is a scalar for an isotropic kernel or (k,) for an ARD kernel on k inputs
    (batched: leading axes in front of either)."""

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


def init_params(lengthscale=0.5, signal_var=1.0, noise_var=0.01, dtype=jnp.float32,
                lengthscale_shape: tuple[int, ...] = ()) -> GPParams:
    """Hyperparameters from natural values (not logs); ``lengthscale_shape=(k,)`` for ARD."""
    ls = jnp.broadcast_to(jnp.asarray(lengthscale, dtype), lengthscale_shape)
    return GPParams(*(jnp.log(jnp.asarray(v, dtype)) for v in (ls, signal_var, noise_var)))


def default_jitter(dtype) -> float:
    """Deterministic diagonal jitter, relative to σ_r, added before every Cholesky."""
    return 1e-6 if jnp.finfo(dtype).bits <= 32 else 1e-10


def gram(params: GPParams, xa: jax.Array, xb: jax.Array, kernel: Kernel = rbf) -> jax.Array:
    """Cross-covariance matrix ``K[i, j] = kernel(params, xa[i], xb[j])``; (n, k), (m, k) -> (n, m)."""
    return kernels.gram(kernel, params, xa, xb)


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


def _noisy_gram(params: GPParams, z: jax.Array, mask: jax.Array, kernel: Kernel, jitter) -> jax.Array:
    """The masked K + (σ_w + jitter·σ_r) I of kernel inputs z (n, k): masked rows/columns are rows
    of the identity. Everything that depends on θ or z goes through here (and ``_lml_fast``
    differentiates exactly this)."""
    dtype = z.dtype
    jitter = default_jitter(dtype) if jitter is None else jitter
    pair = mask[:, None] & mask[None, :]
    k = jnp.where(pair, gram(params, z, z, kernel), 0.0)
    diag = jnp.exp(params.log_noise_var) + jitter * jnp.exp(params.log_signal_var)
    return k + jnp.diag(jnp.where(mask, diag, 1.0).astype(dtype))


def _masked_inputs(data: Data, features: Features | None) -> tuple[jax.Array, jax.Array]:
    """(z, y): kernel inputs φ(x) with masked rows' x replaced by 0 first, targets zero where masked."""
    x = jnp.where(data.mask[:, None], data.x, 0.0)
    return _features(features, x), jnp.where(data.mask, data.y, 0.0)


def _solve(params, z, y, mask, kernel, jitter):
    """(chol, alpha) of the masked K + σ_w I (cheap: vector solves, no L⁻¹)."""
    chol = jnp.linalg.cholesky(_noisy_gram(params, z, mask, kernel, jitter))
    return chol, jax.scipy.linalg.cho_solve((chol, True), y)


def condition(
    params: GPParams, data: Data, features: Features | None = None, jitter: float | None = None,
    kernel: Kernel = rbf,
) -> Posterior:
    """Factorise the masked Gram matrix of ``data`` once (O(n³)); see :class:`Posterior`.

    Masked rows and columns of K are zeroed and their diagonal set to one, and their targets to 0,
    so they have no influence on anything computed from the result.
    """
    z, y = _masked_inputs(data, features)
    chol, alpha = _solve(params, z, y, data.mask, kernel, jitter)
    return Posterior(params, chol, tri_inv(chol), alpha, z, y, data.mask)


def predict(
    post: Posterior, x_star: jax.Array, features: Features | None = None, kernel: Kernel = rbf
) -> tuple[jax.Array, jax.Array]:
    """Latent mean and variance at ``x_star`` (m, d) from a :class:`Posterior`; see
    :func:`posterior`. ``features`` and ``kernel`` must be those given to :func:`condition`.
    Cost O(m n²) per call."""
    params = post.params
    zs = _features(features, x_star)
    ks = jnp.where(post.mask[None, :], gram(params, zs, post.z, kernel), 0.0)  # (m, n)
    mean = ks @ post.alpha
    v = post.chol_inv @ ks.T  # (n, m)
    prior_var = jax.vmap(lambda a: kernel(params, a, a))(zs)
    var = prior_var - jnp.sum(v * v, axis=0)
    return mean, jnp.maximum(var, 0.0)


def posterior(
    params: GPParams,
    data: Data,
    x_star: jax.Array,
    features: Features | None = None,
    jitter: float | None = None,
    kernel: Kernel = rbf,
) -> tuple[jax.Array, jax.Array]:
    """Zero-mean GP posterior of the latent (noise-free) function at ``x_star``.

        μ(x*) = k*ᵀ (K + σ_w I)⁻¹ y,        v(x*) = κ(x*, x*) − k*ᵀ (K + σ_w I)⁻¹ k*

    Args:
      params: hyperparameters.
      data: observations; masked rows are ignored.
      x_star: (m, d) query inputs.
      features: optional pure map (n, d) -> (n, k) applied to data and queries (φ_D for the DK).
      jitter: diagonal jitter relative to σ_r; ``None`` uses :func:`default_jitter`.
      kernel: single-point kernel (:mod:`jaxus.kernels`); the paper's isotropic RBF by default.

    Returns:
      ``(mean, var)``, each (m,). ``var`` is the latent variance, clipped at 0; the predictive
      variance of a new noisy observation is ``var + exp(params.log_noise_var)``.
    """
    return predict(condition(params, data, features, jitter, kernel), x_star, features, kernel)


def _lml_from(chol, alpha, y, mask) -> jax.Array:
    dtype = y.dtype
    n = jnp.sum(mask).astype(dtype)
    quad = jnp.dot(y, alpha)
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol)))
    return -0.5 * quad - 0.5 * logdet - 0.5 * n * jnp.log(2.0 * jnp.pi).astype(dtype)


def log_marginal_likelihood(
    params: GPParams, data: Data, features: Features | None = None, jitter: float | None = None,
    kernel: Kernel = rbf, mean: str = "zero",
) -> jax.Array:
    """Log marginal likelihood of the observed (unmasked) targets:

        log p(y | θ) = −½ yᵀ (K + σ_w I)⁻¹ y − ½ log|K + σ_w I| − (n/2) log 2π,

    with n the number of unmasked rows. Returns a scalar. Differentiating this uses plain autodiff
    through the Cholesky; :func:`fit` uses the same value with the cheaper gradient of
    ``_lml_fast``. ``mean="constant"``: the LML of y − ĉ(θ) with the GLS constant ĉ(θ) of
    :func:`constant_mean` (the LML maximised over a constant mean: the profile likelihood).
    """
    _check_mean(mean)
    z, y = _masked_inputs(data, features)
    if mean == "constant":
        chol, alpha, yc, _ = _solve_const(params, z, y, data.mask, kernel, jitter)
        return _lml_from(chol, alpha, yc, data.mask)
    chol, alpha = _solve(params, z, y, data.mask, kernel, jitter)
    return _lml_from(chol, alpha, y, data.mask)


MEANS = ("zero", "constant")


def _check_mean(mean: str) -> None:
    if mean not in MEANS:
        raise ValueError(f"mean must be one of {MEANS}, got {mean!r}")


def _solve_const(params, z, y, mask, kernel, jitter):
    """(chol, alpha, y − ĉ, ĉ) with the GLS constant ĉ = 1ᵀK⁻¹y / 1ᵀK⁻¹1 over the unmasked rows
    and alpha = K⁻¹(y − ĉ) (zero on masked rows); ĉ = 0 without data."""
    chol = jnp.linalg.cholesky(_noisy_gram(params, z, mask, kernel, jitter))
    ones = mask.astype(y.dtype)
    # ONE solve with two right-hand sides: two independent solves may run concurrently in XLA's
    # CPU runtime, and jaxlib's batched LAPACK trsm then deadlocked on the shared thread pool
    # (seen twice on the 2-core CPU, every thread waiting in lapack_strsm_ffi's ParallelBatchMap)
    sol = jax.scipy.linalg.cho_solve((chol, True), jnp.stack([y, ones], axis=-1))
    a0, b = sol[:, 0], sol[:, 1]
    den = jnp.dot(ones, b)
    c = jnp.where(den > 0, jnp.dot(ones, a0) / jnp.where(den > 0, den, 1.0), 0.0)
    return chol, a0 - c * b, y - c * ones, c


def constant_mean(
    params: GPParams, data: Data, features: Features | None = None, jitter: float | None = None,
    kernel: Kernel = rbf,
) -> jax.Array:
    """The constant mean that maximises the LML at θ = ``params``: the generalised least-squares
    estimate ĉ = 1ᵀ(K + σ_w I)⁻¹y / 1ᵀ(K + σ_w I)⁻¹1 over the unmasked rows (0 without data).
    Condition on ``y − ĉ`` (and add ĉ back to the posterior mean) for a GP with a constant mean."""
    z, y = _masked_inputs(data, features)
    return _solve_const(params, z, y, data.mask, kernel, jitter)[3]


def _zero_cotangent(a):
    if jnp.issubdtype(a.dtype, jnp.bool_) or jnp.issubdtype(a.dtype, jnp.integer):
        return np.zeros(a.shape, dtype=jax.dtypes.float0)
    return jnp.zeros_like(a)


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _lml_inputs(params: GPParams, z: jax.Array, y: jax.Array, mask: jax.Array, kernel: Kernel,
                jitter) -> jax.Array:
    """The LML of kernel inputs ``z`` (n, k), targets ``y`` (n,) (zero where masked) and ``mask``,
    with a gradient that any kernel gets for free:

        ∂LML/∂K = ½ W,   W = α αᵀ − (K + σ_w I)⁻¹,

    formed once from L⁻¹ and pulled back to θ and z by one ``jax.vjp`` of ``_noisy_gram`` with
    cotangent ½W (∂LML/∂y = −α). Reverse-mode autodiff through the Cholesky itself is slow for
    these small matrices, notably on the CPU. Gradients reach a feature map's parameters through z
    (the Deep Kernel fine-tuned online).
    """
    chol, alpha = _solve(params, z, y, mask, kernel, jitter)
    return _lml_from(chol, alpha, y, mask)


def _lml_inputs_fwd(params, z, y, mask, kernel, jitter):
    chol, alpha = _solve(params, z, y, mask, kernel, jitter)
    return _lml_from(chol, alpha, y, mask), (params, z, mask, chol, alpha)


def _lml_inputs_bwd(kernel, jitter, res, g):
    params, z, mask, chol, alpha = res
    chol_inv = tri_inv(chol)
    w = jnp.outer(alpha, alpha) - chol_inv.T @ chol_inv
    _, pullback = jax.vjp(lambda p, zz: _noisy_gram(p, zz, mask, kernel, jitter), params, z)
    d_params, d_z = pullback((0.5 * g) * w)
    return d_params, d_z, -g * alpha, _zero_cotangent(mask)


_lml_inputs.defvjp(_lml_inputs_fwd, _lml_inputs_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _lml_inputs_const(params: GPParams, z: jax.Array, y: jax.Array, mask: jax.Array,
                      kernel: Kernel, jitter) -> jax.Array:
    """``_lml_inputs`` profiled over a constant mean: the LML of y − ĉ(θ). Its gradient is
    ``_lml_inputs``'s at fixed ĉ, with α = K⁻¹(y − ĉ): ∂LML/∂ĉ = 0 at the GLS estimate, so ĉ's
    own dependence on θ, z and y drops out (envelope theorem)."""
    chol, alpha, yc, _ = _solve_const(params, z, y, mask, kernel, jitter)
    return _lml_from(chol, alpha, yc, mask)


def _lml_inputs_const_fwd(params, z, y, mask, kernel, jitter):
    chol, alpha, yc, _ = _solve_const(params, z, y, mask, kernel, jitter)
    return _lml_from(chol, alpha, yc, mask), (params, z, mask, chol, alpha)


_lml_inputs_const.defvjp(_lml_inputs_const_fwd, _lml_inputs_bwd)


def _lml_fast(params: GPParams, data: Data, features: Features | None = None,
              jitter: float | None = None, kernel: Kernel = rbf, mean: str = "zero") -> jax.Array:
    """:func:`log_marginal_likelihood` with the gradient of ``_lml_inputs`` (``_lml_inputs_const``
    for ``mean="constant"``)."""
    _check_mean(mean)
    z, y = _masked_inputs(data, features)
    if mean == "constant":
        return _lml_inputs_const(params, z, y, data.mask, kernel, jitter)
    return _lml_inputs(params, z, y, data.mask, kernel, jitter)


PRIORS = ("none", "dim_scaled")
_SQRT2, _SQRT3 = float(np.sqrt(2.0)), float(np.sqrt(3.0))


def _log_normal_logpdf(log_x, loc, scale):
    """log density of LogNormal(loc, scale) at x = exp(log_x), with respect to x (as GPyTorch)."""
    return (-log_x - np.log(scale) - 0.5 * np.log(2.0 * np.pi)
            - 0.5 * jnp.square((log_x - loc) / scale))


def log_prior(params: GPParams, dim: int, prior: str = "dim_scaled") -> jax.Array:
    """Log prior density of the hyperparameters (a scalar; 0 for ``prior="none"``).

    ``"dim_scaled"``: BoTorch's default since 0.12 (Hvarfner et al. 2024, "Vanilla Bayesian
    optimization performs great in high dimensions"):

        l_j ~ LogNormal(√2 + ½ log dim, √3) for each length-scale,   σ_w ~ LogNormal(−4, 1),

    densities in the natural values (as GPyTorch adds ``prior.log_prob(lengthscale)``), no prior on
    σ_r. ``dim`` is the number of kernel inputs. An isotropic length-scale gets the prior once.
    """
    if prior == "none":
        return jnp.zeros((), params.log_noise_var.dtype)
    if prior != "dim_scaled":
        raise ValueError(f"prior must be one of {PRIORS}, got {prior!r}")
    loc = _SQRT2 + 0.5 * float(np.log(dim))
    ls = jnp.sum(_log_normal_logpdf(params.log_lengthscale, loc, _SQRT3))
    return ls + _log_normal_logpdf(params.log_noise_var, -4.0, 1.0)


class FitConfig(NamedTuple):
    """Bounds (natural values), prior and budget of the hyperparameter fit.

    The defaults assume standardised targets and inputs of order one (unit-cube poses, or the
    Deep-Kernel feature): the bounds keep the length-scale from collapsing onto the data and the
    noise from swallowing the signal. A length-scale bound applies to each ARD length-scale; equal
    lower and upper bounds fix that hyperparameter. ``prior`` is one of :data:`PRIORS` (see
    :func:`log_prior`): with a prior the fit is a MAP estimate, LML + log prior. ``mean`` is one
    of :data:`MEANS`: ``"zero"`` (the paper's GP on standardised targets) or ``"constant"`` (a
    constant mean fitted with θ, as GPyTorch's ``ConstantMean``: the LML profiled over it, see
    :func:`constant_mean`; the caller conditions on y − ĉ).
    """

    lengthscale: tuple[float, float] = (0.05, 10.0)
    signal_var: tuple[float, float] = (0.05, 20.0)
    noise_var: tuple[float, float] = (1e-4, 0.5)
    num_iters: int = 10
    memory_size: int = 5
    max_backtracking_steps: int = 12
    prior: str = "none"
    mean: str = "zero"


def is_degenerate(params: GPParams, config: FitConfig = FitConfig()) -> jax.Array:
    """True where a fit looks degenerate: a length-scale at its lower bound (collapsed onto the
    data), the noise at its upper bound, or noise variance above signal variance (noise swallowing
    the signal). Bounds count as hit within 1 %. Works on batched params (ARD length-scales: any
    one at the bound counts); ``bo.run`` counts it."""
    ls, nv = jnp.exp(params.log_lengthscale), jnp.exp(params.log_noise_var)
    collapsed = ls <= 1.01 * config.lengthscale[0]
    if collapsed.ndim > jnp.ndim(params.log_signal_var):  # ARD: reduce the length-scale axis
        collapsed = jnp.any(collapsed, axis=-1)
    return (
        collapsed
        | (nv >= 0.99 * config.noise_var[1])
        | (params.log_noise_var > params.log_signal_var)
    )


def _bounds(cfg: FitConfig, params: GPParams, dtype) -> tuple[jax.Array, jax.Array]:
    """Flat (p,) log-bounds in the layout of ``ravel_pytree(params)``."""

    def flat(i):
        pairs = (cfg.lengthscale, cfg.signal_var, cfg.noise_var)
        leaves = [jnp.full(jnp.shape(p), pr[i], dtype) for p, pr in zip(params, pairs, strict=True)]
        return jnp.log(jnp.concatenate([jnp.ravel(v) for v in leaves]))

    return flat(0), flat(1)


def _to_theta(u: jax.Array, lo, hi) -> jax.Array:
    """Unconstrained u (p,) -> bounded flat log-hyperparameters lo + (hi − lo)·sigmoid(u)."""
    return lo + (hi - lo) * jax.nn.sigmoid(u)


def _from_theta(theta: jax.Array, lo, hi) -> jax.Array:
    width = hi - lo
    s = jnp.where(width > 0, (theta - lo) / jnp.where(width > 0, width, 1.0), 0.5)
    s = jnp.clip(s, 1e-4, 1.0 - 1e-4)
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


def _default_restarts(params: GPParams, dtype) -> GPParams:
    """A short-length-scale/low-noise and a long-length-scale/high-noise start (leaves (2, ...))."""
    ls = jnp.log(jnp.array([0.2, 1.0], dtype))
    return GPParams(
        jnp.broadcast_to(ls.reshape((2,) + (1,) * jnp.ndim(params.log_lengthscale)),
                         (2,) + jnp.shape(params.log_lengthscale)),
        jnp.log(jnp.array([1.0, 1.0], dtype)),
        jnp.log(jnp.array([1e-3, 0.1], dtype)),
    )


def fit(
    params: GPParams,
    data: Data,
    features: Features | None = None,
    config: FitConfig = FitConfig(),
    restarts: GPParams | None = None,
    jitter: float | None = None,
    kernel: Kernel = rbf,
) -> GPParams:
    """Maximise the log marginal likelihood (plus ``log_prior`` if ``config.prior`` is set) over
    θ = (log l, log σ_r, log σ_w) with L-BFGS; l is a scalar or, for ARD, one per kernel input.

    θ is kept inside the box given by ``config`` through θ = lo + (hi − lo)·sigmoid(u), and L-BFGS
    (``optax.lbfgs`` with a bounded backtracking line search) runs for a fixed number of iterations
    on u, so the function has fixed cost and works under ``jit``, ``vmap`` and ``lax.scan``.
    Optimisation starts from ``params`` and from each of ``restarts`` (a :class:`GPParams` whose
    leaves have a leading restart axis; by default a short-length-scale/low-noise and a
    long-length-scale/high-noise start), all in parallel; the start with the best final objective
    wins. Non-finite steps are rejected (see ``_lbfgs_from``), and if no start produces a finite
    objective the (clipped) input ``params`` are returned. The gradient is ``_lml_fast``'s (any
    kernel).

    Args:
      params: the starting hyperparameters (e.g. the previous fit, as a warm start); the shape of
        ``log_lengthscale`` (scalar or (k,)) is kept.
      data: observations with standardised targets.
      features: optional feature map, as in :func:`posterior`.
      config: bounds, prior and iteration budget.
      restarts: extra starting points, leaves of shape (r, ...).
      kernel: single-point kernel, as in :func:`posterior`.

    Returns:
      The fitted :class:`GPParams` (the shapes of ``params``).
    """
    dtype = data.y.dtype
    params = jax.tree.map(lambda p: jnp.asarray(p, dtype), params)
    _, unravel = ravel_pytree(params)
    lo, hi = _bounds(config, params, dtype)
    if restarts is None:
        restarts = _default_restarts(params, dtype)
    starts = jax.tree.map(
        lambda p, r: jnp.concatenate([p[None], jnp.broadcast_to(r, r.shape[:1] + p.shape)]).astype(dtype),
        params,
        restarts,
    )
    dim = _features(features, data.x[:1]).shape[1]

    def objective(u):
        theta = unravel(_to_theta(u, lo, hi))
        value = _lml_fast(theta, data, features, jitter, kernel, config.mean)
        if config.prior != "none":
            value = value + log_prior(theta, dim, config.prior)
        return -value

    u0 = jax.vmap(lambda p: _from_theta(ravel_pytree(p)[0], lo, hi))(starts)
    us, losses = jax.vmap(lambda u: _lbfgs_from(objective, u, config))(u0)
    best = jnp.argmin(losses)
    fitted = unravel(_to_theta(us[best], lo, hi))
    any_ok = jnp.isfinite(losses[best]) & (losses[best] < jnp.finfo(dtype).max / 8)
    fallback = unravel(_to_theta(u0[0], lo, hi))
    return jax.tree.map(lambda a, b: jnp.where(any_ok, a, b), fitted, fallback)
