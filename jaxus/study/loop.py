"""The closed loop as one program: pose → MJX settle → image → IQE → GP/EI, over 50 steps.

``make_closed_loop(..., method, feedbacks=("qc", "qs"))`` returns a pure function

    study(keys (F, P, R, 2), phantoms (P,), variables, dk_params (F, ...)) -> bo.Trace
                                                         with leaves (F, P, R, ...)

that ``jax.jit`` compiles once per method. It is ``bo.run`` written for a whole batch of runs:
every BO step proposes one pose per run of every feedback (F) and phantom (P) (the GP refit and EI
``vmap``ped over runs), scans all F × P × R poses in one vmapped simulator call, and scores row f
with feedback f's estimator only — each image goes through one network, not both — before the
vmapped update. ``method`` is a :data:`jaxus.bo.METHOD_NAMES` name (``bo.method_config``): the
paper's "rbf" and "deep", and the baselines (random search, LHS, ARD RBF / ARD Matérn-5/2 with the
dimension-scaled prior + log-EI, TuRBO-1, DKL). The Deep Kernel's φ_D parameters (one set per
feedback, trained on that feedback's scores) are traced arguments (``None`` for the other
methods). Each method is its own program (static settings; different GP feature maps). Like
``bo.run``, the program is one ``lax.scan`` over the 5 + 50 evaluations (design points first,
chosen by ``lax.cond`` on the step index), so the simulator and the estimators are traced and
compiled once, not twice.

The program is built from :class:`LoopParts` (``make_loop_parts``): init, acquire, evaluate,
update, finish. ``jaxus study`` calls the parts from a host loop instead (:func:`run_parts`, each
part its own executable), so one evaluate program — the simulator and the estimators, most of
the compile — serves every method of a study; the traces are the one-scan program's, bit for
bit on the tests' loops.

The feedbacks: "qc" and "qs" are the trained estimators (never the ground truth), q forced to 0
below the phantom's contact minimum (``qc_with_force``); "gt" is the simulator's own label of the
image (an ablation: BO with a perfect estimator). The ground truth of every evaluated pose comes
out of the same program with ``with_ground_truth=True`` (the study's choice: the label of the very
scan the estimator saw, and one simulator program fewer to compile), or from a re-scan of the
trace's poses by :func:`make_ground_truth`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxus import bo, space
from jaxus.iqe_flax.score import qc_apply, qc_with_force, qs_apply
from jaxus.phantom import ScanConfig, scan

__all__ = ["FEEDBACKS", "LoopParts", "RUN_AXES", "make_objective", "make_evaluate",
           "make_loop_parts", "shard_parts", "run_parts", "make_closed_loop", "make_ground_truth"]

FEEDBACKS = ("qc", "qs", "gt")  # "gt": the simulator's label (no estimator)


def _score(feedback: str, qc_model, qs_model, variables, expectation: bool):
    """``image (H, W) -> q`` of one feedback with its estimator's ``variables[feedback]``."""
    if feedback == "qc":
        return lambda image: qc_apply(qc_model, variables["qc"], image, expectation)
    if feedback == "qs":
        return lambda image: qs_apply(qs_model, variables["qs"], image)
    if feedback == "gt":
        return None  # the scan's own quality (see _quality)
    raise ValueError(f"feedback must be one of {FEEDBACKS}, got {feedback!r}")


def make_objective(scan_config: ScanConfig, qc_model, qs_model, expectation: bool = False,
                   scan_fn=scan):
    """``objective(phantom, feedback, variables, pose) -> q``: the in-loop quality of one pose
    (what a host loop or one BO run calls; :func:`make_closed_loop` batches the same steps).

    ``variables = {"qc": ..., "qs": ...}`` (the estimators' Flax variables, traced); ``feedback``
    is "qc" or "qs". ``scan_fn(phantom, pose, scan_config)`` returns an object with ``image``
    (H, W) and ``force`` (default: the MJX simulator :func:`jaxus.phantom.scan`; tests pass a
    cheap stand-in).
    """

    def objective(phantom, feedback, variables, pose):
        s = scan_fn(phantom, pose, scan_config)
        if feedback == "gt":
            return s.quality
        q = _score(feedback, qc_model, qs_model, variables, expectation)(s.image)
        return qc_with_force(q, s.force, phantom.min_force)

    return objective


def _over_cells(fn):
    """``fn(dk, *args)`` vmapped over (F, P, R): ``dk`` has a leading F axis (one φ_D per
    feedback, shared by its runs; or None); every leaf of ``args`` has leading (F, P, R) axes.

    Two vmap levels (F, then the P × R runs of a row flattened), not three: every vmap level
    re-batches the whole traced body, so fewer levels trace faster; the per-run computation is the
    same."""
    per_run = jax.vmap(lambda dk, args: fn(dk, *args), in_axes=(None, 0))
    rows = jax.vmap(per_run, in_axes=(0, 0))

    def cells(dk, *args):
        F, P, R = jax.tree.leaves(args)[0].shape[:3]
        flat = jax.tree.map(lambda a: a.reshape((F, P * R) + a.shape[3:]), args)
        return jax.tree.map(lambda a: a.reshape((F, P, R) + a.shape[2:]), rows(dk, flat))

    return cells


class LoopParts(NamedTuple):
    """The closed loop cut into the programs a host loop calls (each pure; jit or shard it).

    Shapes as in the module docstring (leaves (F, P, R, ...)); ``dk`` is the φ_D parameters (F,
    ...) of a Deep Kernel method, else None; ``states`` a vmapped :class:`jaxus.bo.BOState`.

    Attributes:
      init: ``(keys, dk) -> (states, design, design_steps)``: design (F, P, R, n_init, d) in SI
        units, and the same as a list of n_init (F, P, R, d) poses, one per design step.
      acquire: ``(states, dk) -> (poses (F, P, R, d), states)``: every run's next pose.
      evaluate: ``(poses, phantoms, variables) -> (q (F, P, R), truth)``: scan every pose, score
        row f with feedback f's estimator; ``truth`` the simulator's ``(quality, grade)`` with
        ``with_ground_truth``, else None. It does not depend on the method: one compiled
        evaluate serves every method of a study.
      update: ``(states, poses, q, dk) -> states``: append the evaluations.
      finish: ``(states, design, q0, poses, qs, params, truths, dk) -> trace`` or ``(trace,
        truth)``: ``q0`` the n_init design qualities, ``poses``/``qs``/``params`` the BO steps'
        (one entry per step: lists, or leaves with the step axis first), ``truths`` every
        evaluation's (None without ground truth); returns what :func:`make_closed_loop`'s
        program returns.
    """

    init: Callable
    acquire: Callable
    evaluate: Callable
    update: Callable
    finish: Callable


# The run axis of every argument of each part (None: the same for every run), for
# jaxus.sharding.shard_runs; every output's run axis is 2.
RUN_AXES = LoopParts(init=(2, None), acquire=(2, None), evaluate=(2, None, None),
                     update=(2, 2, 2, None), finish=(2,) * 7 + (None,))


def shard_parts(parts: LoopParts, mesh, **jit_kwargs) -> LoopParts:
    """Each part jitted with its run axis split over ``mesh`` (``jaxus.sharding.shard_runs``
    with :data:`RUN_AXES`); ``jit_kwargs`` go to ``jax.jit``. Give :func:`run_parts` the keys
    placed by ``jaxus.sharding.prepare``."""
    from jaxus import sharding

    return LoopParts(*(sharding.shard_runs(fn, mesh, axes, out_axis=2, **jit_kwargs)
                       for fn, axes in zip(parts, RUN_AXES, strict=True)))


def _check_feedbacks(feedbacks: tuple[str, ...]) -> None:
    if unknown := sorted(set(feedbacks) - set(FEEDBACKS)):
        raise ValueError(f"feedback must be one of {FEEDBACKS}, got {unknown}")


def _in_blocks(fn, xs, block: int):
    """``jax.vmap(fn)(xs)`` computed at most ``block`` items at a time (0: all at once).

    The n items of ``xs`` (a pytree, leading axis n) are padded with copies of item 0 to a
    multiple of ``block`` and scanned over in blocks (``lax.map`` of the vmapped ``fn``), then cut
    back to n: one traced and compiled copy of ``fn`` whatever n is (``lax.map``'s own
    ``batch_size`` adds a second, unscanned copy for the remainder)."""
    n = jax.tree.leaves(xs)[0].shape[0]
    if block == 0 or block >= n:
        return jax.vmap(fn)(xs)
    n_blocks = -(-n // block)
    pad = n_blocks * block - n

    def to_blocks(a):
        if pad:
            a = jnp.concatenate([a, jnp.broadcast_to(a[:1], (pad,) + a.shape[1:])])
        return a.reshape((n_blocks, block) + a.shape[1:])

    out = jax.lax.map(jax.vmap(fn), jax.tree.map(to_blocks, xs))
    return jax.tree.map(lambda a: a.reshape((n_blocks * block,) + a.shape[2:])[:n], out)


def make_evaluate(scan_config: ScanConfig, qc_model, qs_model, expectation: bool = False,
                  scan_fn=scan, feedbacks: tuple[str, ...] = FEEDBACKS[:2],
                  with_ground_truth: bool = False, dtype="float32", score_batch: int = 0,
                  scan_batch: int = 0):
    """:attr:`LoopParts.evaluate`: ``(poses (F, P, R, d), phantoms (P,), variables) -> (q (F, P,
    R), truth)``, q in ``dtype`` (the BO's). Arguments as in :func:`make_closed_loop`.

    ``score_batch``: the estimators score at most this many images at once (blocks scanned
    over, the last padded; :func:`_in_blocks`), so their activation memory and the shapes XLA
    compiles them for no longer grow with the runs; 0 (default): each feedback's P·R images in
    one batch. The scores are the same either way (each image is scored on its own; eval-mode
    BatchNorm), up to float round-off. ``scan_batch``: likewise for the simulator, at most this
    many poses of each phantom settled and imaged at once, i.e. P × ``scan_batch`` in all (0: all
    F·R poses of every phantom)."""
    _check_feedbacks(feedbacks)
    for name, b in (("score_batch", score_batch), ("scan_batch", scan_batch)):
        if b < 0:
            raise ValueError(f"{name} must be >= 0 (0: one batch), got {b}")
    dtype = jnp.dtype(dtype)

    def batched(score):
        return lambda images: _in_blocks(score, images, score_batch)

    # (P,) phantoms × (P, F·R) poses: two vmap levels, not three (each level re-batches the
    # whole simulator, the biggest traced function); the phantom-only work stays per phantom
    if scan_batch == 0:
        scan_cells = jax.vmap(jax.vmap(scan_fn, in_axes=(None, 0, None)), in_axes=(0, 0, None))
    else:
        def scan_cells(phantoms, poses, sc):
            return jax.vmap(lambda ph, ps: _in_blocks(lambda p: scan_fn(ph, p, sc), ps,
                                                      scan_batch))(phantoms, poses)

    def evaluate(poses, phantoms, variables):
        F, P, R = poses.shape[:3]
        if F != len(feedbacks):
            raise ValueError(f"poses need a leading axis of {len(feedbacks)} (one row per "
                             f"feedback {feedbacks}); got {poses.shape}")
        scores = [None if fb == "gt" else
                  batched(_score(fb, qc_model, qs_model, variables, expectation))
                  for fb in feedbacks]
        by_phantom = jnp.moveaxis(poses, 1, 0).reshape(P, F * R, -1)
        s = scan_cells(phantoms, by_phantom, scan_config)
        s = jax.tree.map(lambda a: jnp.moveaxis(a.reshape((P, F, R) + a.shape[2:]), 0, 1), s)
        gate = phantoms.min_force[:, None]
        q = jnp.stack([
            s.quality[f] if score is None else qc_with_force(
                score(s.image[f].reshape((P * R,) + s.image.shape[3:])).reshape(P, R),
                s.force[f], gate)
            for f, score in enumerate(scores)])
        return q.astype(dtype), ((s.quality, s.grade) if with_ground_truth else None)

    return evaluate


def _steps_last(a):  # (T, F, P, R, ...) -> (F, P, R, T, ...)
    return jnp.moveaxis(a, 0, 3)


def _stacked(steps):
    """A list of per-step pytrees (or one pytree with the step axis first) -> leaves (T, ...)."""
    if isinstance(steps, list):
        return jax.tree.map(lambda *a: jnp.stack(a), *steps)
    return steps


def make_loop_parts(scan_config: ScanConfig, bo_config: bo.BOConfig, method: str, qc_model,
                    qs_model, expectation: bool = False, scan_fn=scan,
                    feedbacks: tuple[str, ...] = FEEDBACKS[:2],
                    with_ground_truth: bool = False, score_batch: int = 0,
                    scan_batch: int = 0) -> LoopParts:
    """The :class:`LoopParts` of one method (arguments as in :func:`make_closed_loop`).

    :func:`make_closed_loop` scans them in one program; :func:`run_parts` calls them from a host
    loop, where each part is compiled on its own, so a study compiles the simulator and the
    estimators (``evaluate``, the biggest part) once for all of its methods."""
    if method not in bo.METHOD_NAMES:
        raise ValueError(f"method must be one of {bo.METHOD_NAMES}, got {method!r}")
    _check_feedbacks(feedbacks)
    deep = method in bo.DEEP_KERNELS
    base = dataclasses.replace(bo_config, deep_kernel_params=None)
    plain = bo.method_config(method, base) if not deep else None
    dtype = jnp.dtype(bo_config.dtype)
    F, n_init = len(feedbacks), bo_config.n_init

    def config(dk):
        return bo.method_config(method, base, deep_kernel_params=dk) if deep else plain

    def over(fn):  # fn(dk, *args) over (F, P, R); φ_D only for the Deep Kernel methods
        cells = _over_cells(fn)
        return lambda dk, *args: cells(dk if deep else None, *args)

    def init(keys, dk):
        if keys.shape[0] != F or (deep and any(
                leaf.shape[0] != F for leaf in jax.tree.leaves(dk))):
            raise ValueError(f"keys and dk_params need a leading axis of {F} (one row per feedback "
                             f"{feedbacks}); got keys {keys.shape}")
        states = over(lambda dk, k: bo.init(k, config(dk)))(dk, keys)
        design = space.from_unit(states.design, bo_config.box).astype(dtype)  # (F, P, R, n_init, d)
        return states, design, [design[:, :, :, i] for i in range(n_init)]

    def acquire(states, dk):
        return over(lambda dk, s: bo.acquire(s, config(dk)))(dk, states)

    def update(states, poses, q, dk):
        return over(lambda dk, s, p, q: bo.update(s, p, q, config(dk)))(dk, states, poses, q)

    def finish(states, design, q0, poses, qs, params, truths, dk):
        q0, poses, qs, params = (jax.tree.map(_steps_last, _stacked(a))
                                 for a in (q0, poses, qs, params))
        trace = over(lambda dk, s, d, q0, p, q, th: bo.finish(s, d, q0, p, q, th, config(dk)))(
            dk, states, design, q0, poses, qs, params)
        # the trace's poses are the design points, then the BO steps: the order of evaluation
        return trace if truths is None else (trace, jax.tree.map(_steps_last, _stacked(truths)))

    evaluate = make_evaluate(scan_config, qc_model, qs_model, expectation, scan_fn, feedbacks,
                             with_ground_truth, dtype, score_batch, scan_batch)
    return LoopParts(init, acquire, evaluate, update, finish)


def run_parts(parts: LoopParts, n_total: int, keys, phantoms, variables, dk_params):
    """The closed loop driven from Python: :attr:`LoopParts.init`, then ``n_total`` evaluations
    (the design's first, then acquire), each followed by update, then finish.

    ``parts`` may hold jitted or compiled programs (each called with the outputs of the one
    before, so compiled programs need matching shardings: :func:`shard_parts` gives them).
    Returns what :func:`make_closed_loop`'s program returns for the same arguments.
    """
    states, design, design_steps = parts.init(keys, dk_params)
    n_init = len(design_steps)
    if n_total < n_init:
        raise ValueError(f"n_total={n_total} is smaller than the design's {n_init} points")
    q0, poses, qs, params, truths = [], [], [], [], []
    for i in range(n_total):
        if i < n_init:
            pose = design_steps[i]
        else:
            pose, states = parts.acquire(states, dk_params)
            poses.append(pose)
            params.append(states.params)
        q, truth = parts.evaluate(pose, phantoms, variables)
        (q0 if i < n_init else qs).append(q)
        truths.append(truth)
        states = parts.update(states, pose, q, dk_params)
    if not poses:  # no BO steps: empty step axes (finish takes leaves with the step axis first)
        def none(a):
            return jnp.zeros((0,) + a.shape, a.dtype)

        poses, qs, params = none(design_steps[0]), none(q0[0]), jax.tree.map(none, states.params)
    return parts.finish(states, design, q0, poses, qs, params,
                        None if truths[0] is None else truths, dk_params)


def make_closed_loop(scan_config: ScanConfig, bo_config: bo.BOConfig, method: str, qc_model,
                     qs_model, expectation: bool = False, scan_fn=scan,
                     feedbacks: tuple[str, ...] = FEEDBACKS[:2], with_ground_truth: bool = False,
                     score_batch: int = 0, scan_batch: int = 0):
    """The study program for one method (see the module docstring for shapes); not yet jitted.

    ``bo_config``: the budget and maximiser sizes; ``bo.method_config(method, bo_config)`` adds
    the method's own settings. ``feedbacks``: the F rows, in order (static: row f is scored by
    its own estimator). ``scan_fn``: see :func:`make_objective`.

    ``score_batch``, ``scan_batch``: the estimators' and the simulator's largest batch
    (:func:`make_evaluate`; 0: all at once).

    ``with_ground_truth``: the program returns ``(trace, (quality, grade))`` with the simulator's
    label of every evaluated image, ``(F, P, R, n_init + n_steps)`` in the trace's pose order —
    the scan the loop made anyway, so no second simulator program has to be compiled and run
    (:func:`make_ground_truth` re-scans the poses afterwards instead). ``scan_fn`` must then
    return ``quality`` and ``grade`` too.

    The program is :func:`make_loop_parts`'s parts in one ``lax.scan``; :func:`run_parts` runs
    the same parts from a host loop.
    """
    parts = make_loop_parts(scan_config, bo_config, method, qc_model, qs_model, expectation,
                            scan_fn, feedbacks, with_ground_truth, score_batch, scan_batch)
    n_init = bo_config.n_init

    def study(keys, phantoms, variables, dk_params):
        states, design, _ = parts.init(keys, dk_params)

        def step(states, i):
            # evaluation i: the design point i for i < n_init, else the method's pose. The
            # predicate depends on the scan counter only (unbatched), so this stays a real branch:
            # the design steps skip the refit. One scan body = the objective traced and compiled
            # once (one design point at a time for all runs, like the BO steps: a vmapped design
            # would put n_init × runs images through the IQEs at once).
            poses, states = jax.lax.cond(
                i < n_init,
                lambda s: (design[:, :, :, jnp.minimum(i, n_init - 1)], s),
                lambda s: parts.acquire(s, dk_params),
                states)
            q, truth = parts.evaluate(poses, phantoms, variables)
            return parts.update(states, poses, q, dk_params), (poses, q, states.params, truth)

        states, (poses, qs, params, truth) = jax.lax.scan(step, states,
                                                          jnp.arange(bo_config.n_total))
        params = jax.tree.map(lambda a: a[n_init:], params)  # the design steps fit nothing
        return parts.finish(states, design, qs[:n_init], poses[n_init:], qs[n_init:], params,
                            truth, dk_params)

    return study


def make_ground_truth(scan_config: ScanConfig, chunk: int = 256):
    """``gt(phantoms (P,), phantom_index (n,), poses (n, 6)) -> (quality (n,), grade (n,))``.

    Runs ``lax.map`` over blocks of ``chunk`` vmapped scans (n is padded to a multiple of chunk),
    so memory stays bounded for thousands of runs. Jitted; one compile per (n, chunk).
    """

    @jax.jit
    def gt(phantoms, index, poses):
        n = poses.shape[0]
        pad = (-n) % chunk
        idx = jnp.concatenate([index, jnp.zeros((pad,), index.dtype)])
        ps = jnp.concatenate([poses, jnp.broadcast_to(poses[:1], (pad, 6))])

        def block(args):
            i, p = args
            ph = jax.tree.map(lambda a: a[i], phantoms)
            s = jax.vmap(lambda f, q: scan(f, q, scan_config))(ph, p)
            return s.quality, s.grade

        q, g = jax.lax.map(block, (idx.reshape(-1, chunk), ps.reshape(-1, chunk, 6)))
        return q.reshape(-1)[:n], g.reshape(-1)[:n]

    return gt
