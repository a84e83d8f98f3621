"""Bayesian optimisation of the probe pose as a pure (init, step) pair over fixed-size buffers.

One BO run (Raina et al. 2023, Sec. II-A): an initial Latin-hypercube design, then ``n_steps``
times: standardise the observed qualities, refit the GP hyperparameters by L-BFGS on the log
marginal likelihood (warm-started from the last fit), maximise EI (ξ on the quality scale) over the
unit cube of region A, evaluate the objective at the chosen pose, append it to the buffer.

    state = init(key, config)                  # empty buffers + the initial design
    pose, state = propose(state, config)       # next pose in SI units (design first, then EI)
    state = update(state, pose, quality)       # append one observation
    trace = run(key, objective, config)        # the whole run: one lax.scan (design, then BO)

``run`` works under ``jax.jit(jax.vmap(lambda k: run(k, objective, config)))``: a study of hundreds
of runs is one compiled call. On a real robot the host loop calls jit-compiled ``propose`` and
``update`` with the robot in between (see ``jaxus.robot``).

Chosen where the paper is silent (all fields of :class:`BOConfig`): 5 initial LHS points; the GP on
unit-cube poses with standardised targets; hyperparameters refit every step from the last fit and
from two fixed restarts; EI maximised by 512 uniform candidates + 8 × 30 projected Adam steps.

The method seams (all static fields of :class:`BOConfig`, so every method runs in the same
vmapped ``run`` and study): ``method`` ("bo", "random", "lhs", "turbo"), ``kernel`` (a
:mod:`jaxus.kernels` name on the pose, or "deep"/"dkl": ``deep_base_kernel`` on φ_D(pose), φ_D
frozen or fine-tuned online through the LML), ``acquisition`` (a :data:`jaxus.ei.ACQUISITIONS`
name) and ``fit.prior``. :func:`method_config` builds the named baselines.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxus import deep_kernel, ei, gp, kernels, space

__all__ = ["BOConfig", "BOState", "Trace", "TurboConfig", "TurboState", "METHODS", "KERNELS",
           "METHOD_NAMES", "method_config", "init", "propose", "acquire", "update", "step", "run",
           "finish", "features"]

METHODS = ("bo", "random", "lhs", "turbo")
DEEP_KERNELS = ("deep", "dkl")
KERNELS = tuple(kernels.KERNELS) + DEEP_KERNELS


class TurboConfig(NamedTuple):
    """TuRBO-1's trust region (Eriksson et al. 2019, Sec. 3 and their defaults for batch size 1).

    The region is a box around the best observed point, side ``length`` (unit cube) scaled per
    dimension by the GP's ARD length-scales (normalised to geometric mean 1). ``success_tol``
    consecutive improvements double it (up to ``length_max``), ``failure_tol`` consecutive
    failures halve it (0: max(4, d), the paper's ⌈max(4/q, d/q)⌉ for q = 1); below ``length_min``
    it restarts at ``length_init``. An improvement is q > q⁺ + 10⁻³|q⁺|.
    """

    length_init: float = 0.8
    length_min: float = 0.5**7
    length_max: float = 1.6
    success_tol: int = 3
    failure_tol: int = 0


class TurboState(NamedTuple):
    """TuRBO-1's trust-region state (scalars, in the scan carry): side length, consecutive
    successes and failures, and the number of restarts so far."""

    length: jax.Array
    n_success: jax.Array
    n_failure: jax.Array
    n_restarts: jax.Array


def _digest(tree) -> str:
    """A content digest of a pytree of arrays (for ``BOConfig`` equality/hash); traced leaves (a
    config built inside ``jit``) get an identity token, so two such configs never compare equal."""
    if tree is None:
        return ""
    leaves, treedef = jax.tree.flatten(tree)
    h = hashlib.sha256(str(treedef).encode())
    for leaf in leaves:
        if isinstance(leaf, jax.core.Tracer):
            return f"traced-{id(tree)}"
        arr = np.asarray(leaf)
        h.update(f"{arr.dtype}{arr.shape}".encode())
        h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


@dataclasses.dataclass(frozen=True)
class BOConfig:
    """Settings of one BO run; defaults follow the paper where it says, and are documented choices
    where it does not.

    Attributes:
      n_steps: BO iterations after the initial design (paper: 50).
      n_init: initial Latin-hypercube points (paper: unstated).
      xi: EI margin ξ on the quality scale (paper: 0.1); divided by the targets' SD internally.
      acquisition: ``"ei"`` (paper), ``"logei"`` (same maximiser, log-EI; better gradients) or
        ``"ucb"`` (μ + √β σ on the standardised scale).
      kernel: ``"rbf"`` (isotropic, on the 6-D unit-cube pose; paper), ``"ard_rbf"``,
        ``"matern52"``, ``"ard_matern52"``, ``"deep"`` (``deep_base_kernel`` on φ_D(pose), φ_D
        frozen; paper) or ``"dkl"`` (the same with φ_D fine-tuned online through the LML).
      deep_kernel_params: the trained φ_D parameters (required for ``"deep"`` and ``"dkl"``);
        compared and hashed by a digest of their values.
      fit: bounds, prior and budget of the L-BFGS hyperparameter fit.
      n_candidates, n_starts, ascent_steps, ascent_lr: the acquisition maximiser (``ei.maximize``).
      low, high: the search box in SI units (region A by default).
      dtype: ``"float32"`` or ``"float64"`` (float64 needs ``jax.enable_x64``).
      method: ``"bo"`` (GP + acquisition over the whole box), ``"random"`` (uniform random
        search), ``"lhs"`` (one Latin hypercube of ``n_total`` points, in order) or ``"turbo"``
        (TuRBO-1: the acquisition maximised in a trust region, see :class:`TurboConfig`).
      deep_base_kernel: the :mod:`jaxus.kernels` kernel on φ_D for ``"deep"``/``"dkl"``.
      ucb_beta: UCB's β.
      ei_fallback: with ``acquisition="ei"``, maximise log-EI in a step where EI is 0 or
        non-finite over every candidate (counted in ``Trace.n_ei_fallbacks``); without it such a
        step takes the first random candidate.
      dkl_steps, dkl_lr: Adam steps and learning rate on φ_D's parameters per BO step (``"dkl"``).
      turbo: TuRBO-1's settings.
    """

    n_steps: int = 50
    n_init: int = 5
    xi: float = 0.1
    acquisition: str = "ei"
    kernel: str = "rbf"
    deep_kernel_params: Any = dataclasses.field(default=None, compare=False, repr=False)
    fit: gp.FitConfig = gp.FitConfig()
    n_candidates: int = 512
    n_starts: int = 8
    ascent_steps: int = 30
    ascent_lr: float = 0.05
    low: tuple[float, ...] = tuple(space.REGION.low.tolist())
    high: tuple[float, ...] = tuple(space.REGION.high.tolist())
    dtype: str = "float32"
    method: str = "bo"
    deep_base_kernel: str = "rbf"
    ucb_beta: float = 2.0
    ei_fallback: bool = True
    dkl_steps: int = 10
    dkl_lr: float = 1e-4
    turbo: TurboConfig = TurboConfig()
    deep_kernel_digest: str = dataclasses.field(default="", init=False, repr=False)

    def __post_init__(self):
        if self.kernel not in KERNELS:
            raise ValueError(f"kernel must be one of {KERNELS}, got {self.kernel!r}")
        if self.deep_base_kernel not in kernels.KERNELS:
            raise ValueError(f"deep_base_kernel must be one of {tuple(kernels.KERNELS)}, "
                             f"got {self.deep_base_kernel!r}")
        if self.acquisition not in ei.ACQUISITIONS:
            raise ValueError(f"acquisition must be one of {tuple(ei.ACQUISITIONS)}, "
                             f"got {self.acquisition!r}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.fit.prior not in gp.PRIORS:
            raise ValueError(f"fit.prior must be one of {gp.PRIORS}, got {self.fit.prior!r}")
        if self.fit.mean not in gp.MEANS:
            raise ValueError(f"fit.mean must be one of {gp.MEANS}, got {self.fit.mean!r}")
        if self.kernel in DEEP_KERNELS and self.deep_kernel_params is None:
            raise ValueError(f"kernel={self.kernel!r} needs deep_kernel_params "
                             "(see jaxus.deep_kernel.train)")
        if self.n_init < 1 or self.n_steps < 0:
            raise ValueError(f"need n_init >= 1 and n_steps >= 0, got {self.n_init}, {self.n_steps}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if self.dtype == "float64" and jax.dtypes.canonicalize_dtype(jnp.float64) != jnp.float64:
            raise ValueError("dtype='float64' needs 64-bit JAX: use `with jax.enable_x64(True):`")
        if len(self.low) != len(self.high) or not np.all(np.less(self.low, self.high)):
            raise ValueError(f"need low < high elementwise, got {self.low}, {self.high}")
        object.__setattr__(self, "deep_kernel_digest", _digest(self.deep_kernel_params))

    @property
    def n_total(self) -> int:
        return self.n_init + self.n_steps

    @property
    def box(self) -> space.Box:
        return space.Box(np.asarray(self.low), np.asarray(self.high))


# The named methods of the baselines study: field overrides on a base config.
_BOTORCH_FIT = gp.FitConfig(lengthscale=(0.025, 100.0), signal_var=(1.0, 1.0), prior="dim_scaled",
                            num_iters=20, mean="constant")
_BOTORCH_LIKE = dict(acquisition="logei", xi=0.0, fit=_BOTORCH_FIT)
_METHODS: dict[str, dict] = {
    "random": dict(method="random"),
    "lhs": dict(method="lhs"),
    "rbf": dict(),  # the paper's baseline: isotropic RBF + EI, ξ = 0.1
    "ard_rbf": dict(kernel="ard_rbf", **_BOTORCH_LIKE),
    "ard_matern52": dict(kernel="ard_matern52", **_BOTORCH_LIKE),
    # TuRBO keeps session 6's zero-mean model (measured so); the constant mean is unmeasured there
    "turbo": dict(method="turbo", kernel="ard_matern52",
                  **(_BOTORCH_LIKE | dict(fit=_BOTORCH_FIT._replace(mean="zero")))),
    "deep": dict(kernel="deep"),  # the paper's Deep Kernel, frozen φ_D
    "dkl": dict(kernel="dkl"),
}
METHOD_NAMES = tuple(_METHODS)


def method_config(name: str, base: BOConfig | None = None, deep_kernel_params=None) -> BOConfig:
    """The config of a named method (:data:`METHOD_NAMES`), on top of ``base`` (budget, box,
    maximiser sizes); ``deep_kernel_params`` is needed for "deep" and "dkl".

    "ard_rbf" and "ard_matern52" are BoTorch's current default model and acquisition (≥ 0.12:
    ARD length-scales with the dimension-scaled prior, no output scale — here σ_r fixed to 1 by
    equal bounds —, a fitted constant mean (``ConstantMean``; ``FitConfig.mean="constant"``),
    log-EI without margin); "turbo" is TuRBO-1 with that model but a zero mean. (BoTorch's default
    kernel is the RBF; "ard_matern52" is the same model with Matérn-5/2.)
    """
    if name not in _METHODS:
        raise ValueError(f"unknown method {name!r}; choose one of {METHOD_NAMES}")
    base = BOConfig() if base is None else base
    over = dict(_METHODS[name])
    if name in DEEP_KERNELS:
        over["deep_kernel_params"] = deep_kernel_params
    return dataclasses.replace(base, **over)


class BOState(NamedTuple):
    """Everything a run carries between steps.

    Attributes:
      data: buffers of size ``n_total``: ``x`` unit-cube poses, ``y`` raw qualities, ``mask``
        (False for empty slots and for non-finite qualities).
      params: the last GP fit (warm start of the next one).
      design: (n_init, d) the initial design, unit cube.
      count: number of evaluations so far (slots used).
      n_nonfinite: evaluations whose quality was not finite (kept out of the GP).
      key: PRNG key for the acquisition maximiser.
      n_ei_fallbacks: steps where EI was 0/non-finite on every candidate and log-EI was used.
      method_state: what the method carries: ``()`` (BO, random search), the (n_total, d) plan
        (LHS), a :class:`TurboState` (TuRBO-1) or φ_D's current parameters (DKL).
    """

    data: gp.Data
    params: gp.GPParams
    design: jax.Array
    count: jax.Array
    n_nonfinite: jax.Array
    key: jax.Array
    n_ei_fallbacks: jax.Array
    method_state: Any


class Trace(NamedTuple):
    """A finished run, evaluations in order (initial design first).

    Attributes:
      poses: (n_total, d) poses in SI units.
      qualities: (n_total,) the objective's values as returned (NaN stays NaN).
      best_so_far: (n_total,) running maximum of the finite qualities (-inf before the first).
      params: GP hyperparameters fitted before each BO step, leaves (n_steps,) (ARD length-scales
        (n_steps, k)); the initial values for methods without a GP.
      n_nonfinite: number of non-finite qualities (kept out of the GP).
      n_degenerate_fits: BO steps whose GP fit looked degenerate (``gp.is_degenerate``): the
        length-scale collapsed or noise swallowed the signal; EI then still runs, but look here
        before trusting a run.
      n_ei_fallbacks: BO steps where EI was 0 or non-finite on every candidate, so log-EI chose the
        pose (``BOConfig.ei_fallback``; without it, the first random candidate).
    """

    poses: jax.Array
    qualities: jax.Array
    best_so_far: jax.Array
    params: gp.GPParams
    n_nonfinite: jax.Array
    n_degenerate_fits: jax.Array
    n_ei_fallbacks: jax.Array


def _dtype(config: BOConfig):
    return jnp.dtype(config.dtype)


def _kernel(config: BOConfig) -> gp.Kernel:
    name = config.deep_base_kernel if config.kernel in DEEP_KERNELS else config.kernel
    return kernels.KERNELS[name].fn


def features(config: BOConfig) -> gp.Features | None:
    """The GP's feature map for ``config``: ``None`` (identity) or φ_D on unit-cube poses (for
    ``"dkl"`` the initial φ_D; the run carries the fine-tuned one in ``BOState.method_state``)."""
    if config.kernel in DEEP_KERNELS:
        return deep_kernel.features(config.deep_kernel_params)
    return None


def _init_params(config: BOConfig, d: int) -> gp.GPParams:
    dtype = _dtype(config)
    if config.kernel in DEEP_KERNELS:
        k = jax.eval_shape(features(config), jax.ShapeDtypeStruct((1, d), dtype)).shape[1]
        name = config.deep_base_kernel
    else:
        k, name = d, config.kernel
    return gp.init_params(dtype=dtype, lengthscale_shape=kernels.lengthscale_shape(name, k))


def _failure_tol(config: BOConfig) -> int:
    return config.turbo.failure_tol or max(4, len(config.low))


def init(key: jax.Array, config: BOConfig) -> BOState:
    """Empty buffers, default hyperparameters and an LHS initial design of ``n_init`` points (for
    ``method="lhs"``: the first ``n_init`` points of one LHS of ``n_total``)."""
    dtype = _dtype(config)
    d = len(config.low)
    k_design, k_run = jax.random.split(key)
    unit = space.Box(np.zeros(d), np.ones(d))
    method_state: Any = ()
    if config.method == "lhs":
        method_state = space.latin_hypercube(k_design, config.n_total, unit, dtype=dtype)
        design = method_state[: config.n_init]
    else:
        design = space.latin_hypercube(k_design, config.n_init, unit, dtype=dtype)
    if config.method == "turbo":
        zero = jnp.zeros((), jnp.int32)
        method_state = TurboState(jnp.asarray(config.turbo.length_init, dtype), zero, zero, zero)
    if config.kernel == "dkl":
        method_state = config.deep_kernel_params
    return BOState(
        data=gp.Data.empty(config.n_total, d, dtype),
        params=_init_params(config, d),
        design=design,
        count=jnp.zeros((), jnp.int32),
        n_nonfinite=jnp.zeros((), jnp.int32),
        key=k_run,
        n_ei_fallbacks=jnp.zeros((), jnp.int32),
        method_state=method_state,
    )


def _standardise(data: gp.Data) -> tuple[gp.Data, jax.Array, jax.Array]:
    """Targets to zero mean and unit SD over the unmasked rows; a constant history (variance below
    1e-12) keeps SD 1 rather than dividing by zero. Returns (data, mean, sd)."""
    m = data.mask
    n = jnp.maximum(jnp.sum(m), 1)
    y = jnp.where(m, data.y, 0.0)
    mean = jnp.sum(y) / n
    var = jnp.sum(jnp.where(m, jnp.square(y - mean), 0.0)) / n
    sd = jnp.where(var > 1e-12, jnp.sqrt(var), 1.0)
    return data._replace(y=jnp.where(m, (y - mean) / sd, 0.0)), mean, sd


def _best_index(data: gp.Data) -> jax.Array:
    return jnp.argmax(jnp.where(data.mask, data.y, -jnp.inf))


def _trust_region(state: BOState, params: gp.GPParams, config: BOConfig):
    """TuRBO-1's box (low, high), each (d,), in the unit cube: side ``length`` around the best
    observed point, scaled per dimension by the ARD length-scales (geometric mean 1)."""
    d = len(config.low)
    center = state.data.x[_best_index(state.data)]
    log_l = params.log_lengthscale
    if jnp.ndim(log_l) == 1 and config.kernel not in DEEP_KERNELS:
        log_w = log_l - jnp.mean(log_l)
    else:  # one length-scale (or length-scales of φ_D, not of the pose): a cube
        log_w = jnp.zeros((d,), center.dtype)
    half = 0.5 * state.method_state.length * jnp.exp(log_w)
    return jnp.clip(center - half, 0.0, 1.0), jnp.clip(center + half, 0.0, 1.0)


def _fine_tune(phi_params, params: gp.GPParams, data: gp.Data, config: BOConfig, kernel):
    """DKL (Wilson et al. 2016): ``dkl_steps`` Adam steps on φ_D's parameters maximising the LML at
    the fitted θ; kept only if the LML got no worse and stayed finite."""
    opt = optax.adam(config.dkl_lr)

    def loss(p):
        return -gp._lml_fast(params, data, deep_kernel.features(p), None, kernel)

    def body(_, carry):
        p, s = carry
        g = jax.grad(loss)(p)
        g = jax.tree.map(lambda a: jnp.where(jnp.isfinite(a), a, 0.0), g)
        upd, s = opt.update(g, s, p)
        return optax.apply_updates(p, upd), s

    new, _ = jax.lax.fori_loop(0, config.dkl_steps, body, (phi_params, opt.init(phi_params)))
    before, after = loss(phi_params), loss(new)
    ok = jnp.isfinite(after) & (after <= before)
    return jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, phi_params)


def _acquire(state: BOState, config: BOConfig) -> tuple[jax.Array, BOState]:
    """The next unit-cube pose of the method past the design, and the state with the new fit, key,
    counters and method state."""
    dtype = _dtype(config)
    d = len(config.low)
    if config.method == "random":
        key, k_u = jax.random.split(state.key)
        return jax.random.uniform(k_u, (d,), dtype), state._replace(key=key)
    if config.method == "lhs":
        return state.method_state[jnp.minimum(state.count, config.n_total - 1)], state

    kernel = _kernel(config)
    phi_params = state.method_state if config.kernel == "dkl" else config.deep_kernel_params
    phi = deep_kernel.features(phi_params) if config.kernel in DEEP_KERNELS else None
    data, _, sd = _standardise(state.data)
    params = gp.fit(state.params, data, phi, config.fit, kernel=kernel)
    method_state = state.method_state
    if config.kernel == "dkl":
        phi_params = _fine_tune(phi_params, params, data, config, kernel)
        phi, method_state = deep_kernel.features(phi_params), phi_params
    if config.fit.mean == "constant":  # the GP of y − ĉ: EI is shift-invariant, so no shift back
        c = gp.constant_mean(params, data, phi, kernel=kernel)
        data = data._replace(y=jnp.where(data.mask, data.y - c, 0.0))
    post = gp.condition(params, data, phi, kernel=kernel)
    best = jnp.max(jnp.where(data.mask, data.y, -jnp.inf))
    acq_state = ei.AcqState(xi=jnp.asarray(config.xi, dtype) / sd,
                            beta=jnp.asarray(config.ucb_beta, dtype))
    score = ei.ACQUISITIONS[config.acquisition]

    def mean_std(u):
        mean, var = gp.predict(post, u[None, :], phi, kernel)
        return mean[0], jnp.sqrt(var[0])

    if config.method == "turbo":
        low, high = _trust_region(state, params, config)
    else:
        low, high = jnp.zeros(d, dtype), jnp.ones(d, dtype)
    key, k_max = jax.random.split(state.key)
    sizes = dict(n_candidates=config.n_candidates, n_starts=config.n_starts,
                 n_steps=config.ascent_steps, learning_rate=config.ascent_lr)
    if config.acquisition == "ei" and config.ei_fallback:
        def both(u):
            m, s = mean_std(u)
            return score(m, s, best, acq_state), ei.ACQUISITIONS["logei"](m, s, best, acq_state)

        u, _, fell_back = ei.maximize_with_fallback(k_max, both, low, high, **sizes)
    else:
        u, _ = ei.maximize(k_max, lambda u: score(*mean_std(u), best, acq_state), low, high, **sizes)
        fell_back = jnp.zeros((), bool)
    return u, state._replace(params=params, key=key, method_state=method_state,
                             n_ei_fallbacks=state.n_ei_fallbacks + fell_back.astype(jnp.int32))


def acquire(state: BOState, config: BOConfig) -> tuple[jax.Array, BOState]:
    """The method's pose (SI units, (d,)) and the state with the new fit and key, whatever
    ``count`` is: :func:`propose` without the initial-design branch (what a vmapped loop past its
    design calls, where ``lax.cond`` would run both branches)."""
    u, state = _acquire(state, config)
    pose = space.from_unit(u, config.box).astype(_dtype(config))
    return pose, state


def propose(state: BOState, config: BOConfig) -> tuple[jax.Array, BOState]:
    """The next pose to evaluate, in SI units (d,), and the state with the new fit and key.

    The first ``n_init`` calls return the initial design; later calls refit the GP and maximise
    the acquisition (``lax.cond``, so a host loop only pays for the branch it takes).
    """

    def from_design(s):
        return s.design[jnp.minimum(s.count, config.n_init - 1)], s

    u, state = jax.lax.cond(
        state.count < config.n_init, from_design, lambda s: _acquire(s, config), state
    )
    pose = space.from_unit(u, config.box).astype(_dtype(config))
    return pose, state


def _turbo_update(ts: TurboState, improved, active, config: BOConfig) -> TurboState:
    """TuRBO-1's success/failure counters and side length after one evaluation (if ``active``)."""
    tc = config.turbo
    succ = jnp.where(improved, ts.n_success + 1, 0)
    fail = jnp.where(improved, 0, ts.n_failure + 1)
    length = ts.length
    grow = succ >= tc.success_tol
    length = jnp.where(grow, jnp.minimum(2.0 * length, tc.length_max), length)
    succ = jnp.where(grow, 0, succ)
    shrink = fail >= _failure_tol(config)
    length = jnp.where(shrink, 0.5 * length, length)
    fail = jnp.where(shrink, 0, fail)
    restart = length < tc.length_min
    new = TurboState(
        length=jnp.where(restart, jnp.asarray(tc.length_init, length.dtype), length).astype(length.dtype),
        n_success=jnp.where(restart, 0, succ).astype(jnp.int32),
        n_failure=jnp.where(restart, 0, fail).astype(jnp.int32),
        n_restarts=ts.n_restarts + restart.astype(jnp.int32),
    )
    return jax.tree.map(lambda a, b: jnp.where(active, a, b), new, ts)


def update(state: BOState, pose: jax.Array, quality: jax.Array, config: BOConfig) -> BOState:
    """Append one evaluation (pose in SI units, scalar quality) to the buffers.

    A non-finite quality is stored but masked out of the GP and counted in ``n_nonfinite``. Calls
    beyond the buffer size are ignored (the buffer is full; nothing is overwritten). For TuRBO an
    evaluation past the design also updates the trust region (a non-finite one is a failure).
    """
    dtype = _dtype(config)
    u = space.to_unit(jnp.asarray(pose, dtype), config.box)
    q = jnp.asarray(quality, dtype)
    ok = jnp.isfinite(q) & jnp.all(jnp.isfinite(u))
    i = state.count
    room = i < state.data.y.shape[0]
    method_state = state.method_state
    if config.method == "turbo":
        prev = jnp.max(jnp.where(state.data.mask, state.data.y, -jnp.inf))
        improved = ok & jnp.where(jnp.isfinite(prev), q > prev + 1e-3 * jnp.abs(prev), True)
        method_state = _turbo_update(method_state, improved, room & (i >= config.n_init), config)
    data = gp.Data(
        x=state.data.x.at[i].set(jnp.where(ok, u, 0.0), mode="drop"),
        y=state.data.y.at[i].set(jnp.where(ok, q, jnp.nan), mode="drop"),
        mask=state.data.mask.at[i].set(ok, mode="drop"),
    )
    return state._replace(
        data=data,
        count=i + room.astype(jnp.int32),
        n_nonfinite=state.n_nonfinite + (room & ~ok).astype(jnp.int32),
        method_state=method_state,
    )


def step(
    state: BOState, objective: Callable[[jax.Array], jax.Array], config: BOConfig
) -> tuple[BOState, tuple[jax.Array, jax.Array]]:
    """One BO iteration: propose, evaluate ``objective(pose) -> quality``, update.

    Returns the new state and ``(pose, quality)`` (the shape ``lax.scan`` expects)."""
    pose, state = propose(state, config)
    q = objective(pose)
    return update(state, pose, q, config), (pose, q)


def run(key: jax.Array, objective: Callable[[jax.Array], jax.Array], config: BOConfig) -> Trace:
    """A whole BO run: one ``lax.scan`` over the ``n_total`` evaluations, the initial design's
    ``n_init`` poses first, then the BO steps.

    The objective appears once in the program (one scan body), so it is traced and compiled once.
    The step index selects the pose by ``lax.cond`` (design point or :func:`acquire`); the index
    is the scan counter, unbatched under ``jax.vmap(run)``, so the branch stays a real branch and
    the design steps do not pay for a refit. When many runs are vmapped, the objective sees one
    batch of size (runs) at a time in the design as in the steps: a vmapped design would put
    n_init × runs images through the in-loop IQEs at once (a U-Net at 224² on 3000 images needs
    more memory than an H100 has).

    Args:
      key: PRNG key; the same key and config give the same trace.
      objective: pure JAX function, pose (d,) in SI units -> scalar quality.
      config: see :class:`BOConfig`.

    Returns:
      A :class:`Trace` with ``n_total = n_init + n_steps`` evaluations.
    """
    dtype = _dtype(config)
    state = init(key, config)
    design_poses = space.from_unit(state.design, config.box).astype(dtype)
    n_init = config.n_init

    def scan_step(s, i):
        pose, s = jax.lax.cond(
            i < n_init, lambda s: (design_poses[jnp.minimum(i, n_init - 1)], s),
            lambda s: acquire(s, config), s)
        q = jnp.asarray(objective(pose), dtype)
        return update(s, pose, q, config), (pose, q, s.params)

    state, (poses, qs, params) = jax.lax.scan(scan_step, state, jnp.arange(config.n_total))
    params = jax.tree.map(lambda a: a[n_init:], params)  # the design steps fit nothing
    return finish(state, design_poses, qs[:n_init], poses[n_init:], qs[n_init:], params, config)


def finish(state: BOState, design_poses: jax.Array, design_q: jax.Array, poses: jax.Array,
           qualities: jax.Array, params: gp.GPParams, config: BOConfig) -> Trace:
    """The :class:`Trace` of a run from its final state, the design's ``(n_init, d)`` poses and
    ``(n_init,)`` qualities, and the BO steps' ``(n_steps, d)`` poses, ``(n_steps,)`` qualities
    and fitted ``params`` (leaves ``(n_steps,)``)."""
    qualities = jnp.concatenate([design_q, qualities])
    finite = jnp.where(jnp.isfinite(qualities), qualities, -jnp.inf)
    return Trace(
        poses=jnp.concatenate([design_poses, poses]),
        qualities=qualities,
        best_so_far=jax.lax.cummax(finite),
        params=params,
        n_nonfinite=state.n_nonfinite,
        n_degenerate_fits=jnp.sum(gp.is_degenerate(params, config.fit)).astype(jnp.int32),
        n_ei_fallbacks=state.n_ei_fallbacks,
    )
