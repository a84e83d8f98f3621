"""The closed loop as one program: pose → MJX settle → image → IQE → GP/EI, over 50 steps.

``make_closed_loop(...)`` returns a pure function

    study(keys (F, P, R, 2), phantoms (P,), feedbacks (F,), variables, dk_params (F, ...))
        -> bo.Trace
                                                         with leaves (F, P, R, ...)

that ``jax.jit`` compiles once per kernel: every run of every feedback (F) and phantom (P) is one
``vmap``. Feedback is a traced index per row (0 = q_c, 1 = q_s): the objective evaluates both estimators
and selects, so the two feedbacks share one compiled program; the Deep Kernel's φ_D parameters
(one set per feedback, trained on that feedback's scores) are traced arguments too. The RBF kernel
(6-D poses) and the Deep Kernel (1-D φ_D) have different GP feature maps, so each kernel is its
own program: two compiles for the whole study (plus one for the ground-truth re-scan).

The estimator inside the loop is the trained network (never the ground truth); q is forced to 0
below the phantom's contact minimum (``qc_with_force``). The ground truth of every evaluated pose
is recomputed afterwards by :func:`make_ground_truth` (the simulator is deterministic, so a
re-scan sees exactly the image the loop saw).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxus import bo
from jaxus.iqe_flax.score import qc_apply, qc_with_force, qs_apply
from jaxus.phantom import ScanConfig, scan

__all__ = ["FEEDBACK_INDEX", "make_objective", "make_closed_loop", "make_ground_truth"]

FEEDBACK_INDEX = {"qc": 0, "qs": 1}


def make_objective(scan_config: ScanConfig, qc_model, qs_model, expectation: bool = False,
                   scan_fn=scan):
    """``objective(phantom, feedback, variables, pose) -> q``: the in-loop quality of one pose.

    ``variables = {"qc": ..., "qs": ...}`` (the estimators' Flax variables, traced); ``feedback``
    is 0 (q_c) or 1 (q_s). ``scan_fn(phantom, pose, scan_config)`` returns an object with
    ``image`` (H, W) and ``force`` (default: the MJX simulator :func:`jaxus.phantom.scan`; tests
    pass a cheap stand-in).
    """

    def objective(phantom, feedback, variables, pose):
        s = scan_fn(phantom, pose, scan_config)
        qc = qc_apply(qc_model, variables["qc"], s.image, expectation)
        qs = qs_apply(qs_model, variables["qs"], s.image)
        q = jnp.where(feedback == 0, qc, qs)
        return qc_with_force(q, s.force, phantom.min_force)

    return objective


def make_closed_loop(scan_config: ScanConfig, bo_config: bo.BOConfig, kernel: str, qc_model,
                     qs_model, expectation: bool = False, scan_fn=scan):
    """The study program for one kernel (see the module docstring for shapes); not yet jitted.

    ``scan_fn``: see :func:`make_objective`.
    """
    objective = make_objective(scan_config, qc_model, qs_model, expectation, scan_fn)

    def one_run(key, phantom, feedback, variables, dk_params):
        cfg = bo_config
        if kernel == "deep":
            cfg = dataclasses.replace(bo_config, kernel="deep", deep_kernel_params=dk_params)
        else:
            cfg = dataclasses.replace(bo_config, kernel="rbf", deep_kernel_params=None)
        return bo.run(key, lambda p: objective(phantom, feedback, variables, p), cfg)

    over_runs = jax.vmap(one_run, in_axes=(0, None, None, None, None))
    over_phantoms = jax.vmap(over_runs, in_axes=(0, 0, None, None, None))
    over_feedbacks = jax.vmap(over_phantoms, in_axes=(0, None, 0, None, 0))

    def study(keys, phantoms, feedbacks, variables, dk_params):
        return over_feedbacks(keys, phantoms, feedbacks, variables, dk_params)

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
