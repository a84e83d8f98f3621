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
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxus import deep_kernel, ei, gp, space

__all__ = ["BOConfig", "BOState", "Trace", "init", "propose", "acquire", "update", "step", "run",
           "finish", "features"]


@dataclasses.dataclass(frozen=True)
class BOConfig:
    """Settings of one BO run; defaults follow the paper where it says, and are documented choices
    where it does not.

    Attributes:
      n_steps: BO iterations after the initial design (paper: 50).
      n_init: initial Latin-hypercube points (paper: unstated).
      xi: EI margin ξ on the quality scale (paper: 0.1); divided by the targets' SD internally.
      acquisition: ``"ei"`` (paper) or ``"logei"`` (same maximiser, log-EI; better gradients).
      kernel: ``"rbf"`` (on the 6-D unit-cube pose) or ``"deep"`` (RBF on φ_D(pose)).
      deep_kernel_params: the trained φ_D parameters (required for ``kernel="deep"``).
      fit: bounds and budget of the L-BFGS hyperparameter fit.
      n_candidates, n_starts, ascent_steps, ascent_lr: the acquisition maximiser (``ei.maximize``).
      low, high: the search box in SI units (region A by default).
      dtype: ``"float32"`` or ``"float64"`` (float64 needs ``jax.enable_x64``).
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

    def __post_init__(self):
        if self.kernel not in ("rbf", "deep"):
            raise ValueError(f"kernel must be 'rbf' or 'deep', got {self.kernel!r}")
        if self.acquisition not in ("ei", "logei"):
            raise ValueError(f"acquisition must be 'ei' or 'logei', got {self.acquisition!r}")
        if self.kernel == "deep" and self.deep_kernel_params is None:
            raise ValueError("kernel='deep' needs deep_kernel_params (see jaxus.deep_kernel.train)")
        if self.n_init < 1 or self.n_steps < 0:
            raise ValueError(f"need n_init >= 1 and n_steps >= 0, got {self.n_init}, {self.n_steps}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if self.dtype == "float64" and jax.dtypes.canonicalize_dtype(jnp.float64) != jnp.float64:
            raise ValueError("dtype='float64' needs 64-bit JAX: use `with jax.enable_x64(True):`")
        if len(self.low) != len(self.high) or not np.all(np.less(self.low, self.high)):
            raise ValueError(f"need low < high elementwise, got {self.low}, {self.high}")

    @property
    def n_total(self) -> int:
        return self.n_init + self.n_steps

    @property
    def box(self) -> space.Box:
        return space.Box(np.asarray(self.low), np.asarray(self.high))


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
    """

    data: gp.Data
    params: gp.GPParams
    design: jax.Array
    count: jax.Array
    n_nonfinite: jax.Array
    key: jax.Array


class Trace(NamedTuple):
    """A finished run, evaluations in order (initial design first).

    Attributes:
      poses: (n_total, d) poses in SI units.
      qualities: (n_total,) the objective's values as returned (NaN stays NaN).
      best_so_far: (n_total,) running maximum of the finite qualities (-inf before the first).
      params: GP hyperparameters fitted before each BO step, leaves (n_steps,).
      n_nonfinite: number of non-finite qualities (kept out of the GP).
      n_degenerate_fits: BO steps whose GP fit looked degenerate (``gp.is_degenerate``): the
        length-scale collapsed or noise swallowed the signal; EI then still runs, but look here
        before trusting a run.
    """

    poses: jax.Array
    qualities: jax.Array
    best_so_far: jax.Array
    params: gp.GPParams
    n_nonfinite: jax.Array
    n_degenerate_fits: jax.Array


def _dtype(config: BOConfig):
    return jnp.dtype(config.dtype)


def features(config: BOConfig) -> gp.Features | None:
    """The GP's feature map for ``config``: ``None`` (identity) or φ_D on unit-cube poses."""
    if config.kernel == "deep":
        return deep_kernel.features(config.deep_kernel_params)
    return None


def init(key: jax.Array, config: BOConfig) -> BOState:
    """Empty buffers, default hyperparameters and an LHS initial design of ``n_init`` points."""
    dtype = _dtype(config)
    d = len(config.low)
    k_design, k_run = jax.random.split(key)
    unit = space.Box(np.zeros(d), np.ones(d))
    design = space.latin_hypercube(k_design, config.n_init, unit, dtype=dtype)
    return BOState(
        data=gp.Data.empty(config.n_total, d, dtype),
        params=gp.init_params(dtype=dtype),
        design=design,
        count=jnp.zeros((), jnp.int32),
        n_nonfinite=jnp.zeros((), jnp.int32),
        key=k_run,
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


def _acquire(state: BOState, config: BOConfig) -> tuple[jax.Array, gp.GPParams, jax.Array]:
    """Refit the GP and maximise the acquisition; returns (unit-cube pose, params, new key)."""
    dtype = _dtype(config)
    phi = features(config)
    data, _, sd = _standardise(state.data)
    params = gp.fit(state.params, data, phi, config.fit)
    post = gp.condition(params, data, phi)
    best = jnp.max(jnp.where(data.mask, data.y, -jnp.inf))
    xi = jnp.asarray(config.xi, dtype) / sd
    score = ei.log_expected_improvement if config.acquisition == "logei" else ei.expected_improvement

    def acquisition(u):
        mean, var = gp.predict(post, u[None, :], phi)
        return score(mean[0], jnp.sqrt(var[0]), best, xi)

    key, k_max = jax.random.split(state.key)
    d = len(config.low)
    u, _ = ei.maximize(
        k_max,
        acquisition,
        jnp.zeros(d, dtype),
        jnp.ones(d, dtype),
        n_candidates=config.n_candidates,
        n_starts=config.n_starts,
        n_steps=config.ascent_steps,
        learning_rate=config.ascent_lr,
    )
    return u, params, key


def acquire(state: BOState, config: BOConfig) -> tuple[jax.Array, BOState]:
    """The EI pose (SI units, (d,)) and the state with the new fit and key, whatever ``count``
    is: :func:`propose` without the initial-design branch (what a vmapped loop past its design
    calls, where ``lax.cond`` would run both branches)."""
    u, params, key = _acquire(state, config)
    pose = space.from_unit(u, config.box).astype(_dtype(config))
    return pose, state._replace(params=params, key=key)


def propose(state: BOState, config: BOConfig) -> tuple[jax.Array, BOState]:
    """The next pose to evaluate, in SI units (d,), and the state with the new fit and key.

    The first ``n_init`` calls return the initial design; later calls refit the GP and maximise
    the acquisition (``lax.cond``, so a host loop only pays for the branch it takes).
    """

    def from_design(s):
        return s.design[jnp.minimum(s.count, config.n_init - 1)], s.params, s.key

    u, params, key = jax.lax.cond(
        state.count < config.n_init, from_design, lambda s: _acquire(s, config), state
    )
    pose = space.from_unit(u, config.box).astype(_dtype(config))
    return pose, state._replace(params=params, key=key)


def update(state: BOState, pose: jax.Array, quality: jax.Array, config: BOConfig) -> BOState:
    """Append one evaluation (pose in SI units, scalar quality) to the buffers.

    A non-finite quality is stored but masked out of the GP and counted in ``n_nonfinite``. Calls
    beyond the buffer size are ignored (the buffer is full; nothing is overwritten).
    """
    dtype = _dtype(config)
    u = space.to_unit(jnp.asarray(pose, dtype), config.box)
    q = jnp.asarray(quality, dtype)
    ok = jnp.isfinite(q) & jnp.all(jnp.isfinite(u))
    i = state.count
    room = i < state.data.y.shape[0]
    data = gp.Data(
        x=state.data.x.at[i].set(jnp.where(ok, u, 0.0), mode="drop"),
        y=state.data.y.at[i].set(jnp.where(ok, q, jnp.nan), mode="drop"),
        mask=state.data.mask.at[i].set(ok, mode="drop"),
    )
    return state._replace(
        data=data,
        count=i + room.astype(jnp.int32),
        n_nonfinite=state.n_nonfinite + (room & ~ok).astype(jnp.int32),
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
    )
