"""Scoring a robot's images: the chosen estimator compiled once for the image shape, with the force
gate of the paper (q = 0 when the measured force is below the contact minimum ``f_min``).

    scorer = make_scorer("qc", "runs/quick/iqe-…/qc", f_min=5.0, image_shape=(224, 224))
    q = scorer(image, observation)          # float in [0, 1]

Feedbacks: ``qc`` (a classifier estimator: q_c = argmax grade / 4, or the expected grade), ``qs``
(a U-Net: q_s = normalised mean mask), ``gt`` (the simulator's ground-truth quality, ``SimRobot``
only: a dry run without an estimator).
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["FEEDBACKS", "find_estimator", "check_estimator", "find_deep_kernel", "make_scorer", "digest"]

FEEDBACKS = ("qc", "qs", "gt")
_KINDS = {"qc": ("classifier-ssop", "classifier-bilinear"), "qs": ("unet",)}


def digest(*files) -> str:
    """First 16 hex digits of the SHA-256 over the names and bytes of ``files`` (in order)."""
    h = hashlib.sha256()
    for f in map(Path, files):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def _one(candidates: list[Path], what: str, where: Path, hint: str) -> Path:
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        raise FileNotFoundError(f"{where}: no {what} here ({hint})")
    raise ValueError(f"{where}: several {what}s ({', '.join(map(str, candidates))}); name one of them")


def find_estimator(path, feedback: str) -> Path:
    """The estimator directory for ``feedback`` at ``path``: an estimator directory itself
    (``meta.json``), a study's IQE stage (``PATH/<feedback>/``) or a study directory
    (``PATH/iqe-*/<feedback>/``)."""
    path = Path(path)
    if (path / "meta.json").is_file():
        return path
    direct = path / feedback
    if (direct / "meta.json").is_file():
        return direct
    found = sorted(p.parent for p in path.glob(f"iqe-*/{feedback}/meta.json"))
    return _one(found, f"{feedback} estimator", path,
                "give an estimator directory from `jaxus train-iqe` or a `jaxus study` directory")


def find_deep_kernel(path, feedback: str) -> Path:
    """The φ_D parameter file at ``path``: the file itself, ``PATH/dk_<feedback>.msgpack`` or a study
    directory's ``PATH/dk-*/dk_<feedback>.msgpack``."""
    path = Path(path)
    if path.is_file():
        return path
    direct = path / f"dk_{feedback}.msgpack"
    if direct.is_file():
        return direct
    found = sorted(path.glob(f"dk-*/dk_{feedback}.msgpack"))
    return _one(found, f"deep kernel for {feedback}", path,
                "give a file from jaxus.deep_kernel.save or a `jaxus study` directory")


def check_estimator(estimator_dir, feedback: str) -> dict:
    """The estimator's ``meta.json``, after checking that its kind can give ``feedback``."""
    import json

    meta_file = Path(estimator_dir) / "meta.json"
    try:
        meta = json.loads(meta_file.read_text())
        kind = meta["kind"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{meta_file}: not a readable estimator description ({err})") from err
    if kind not in _KINDS[feedback]:
        raise ValueError(f"{estimator_dir}: a {kind!r} estimator cannot give {feedback}; "
                         f"{feedback} needs one of {_KINDS[feedback]}")
    return meta


def make_scorer(feedback: str, estimator_dir=None, *, f_min: float = 0.0,
                image_shape: tuple[int, int] = (224, 224), expectation: bool = False):
    """A host function ``(image, observation) -> float`` and its compile time (s).

    The estimator is compiled ahead of time for ``image_shape`` (an image of another shape is an
    error, not a recompilation). ``f_min``: q = 0 when ``observation.force < f_min`` (N).
    """
    if feedback not in FEEDBACKS:
        raise ValueError(f"unknown feedback {feedback!r}; allowed: {FEEDBACKS}")
    if feedback == "gt":
        def gt(image, obs):
            if "gt_quality" not in obs.info:
                raise ValueError("feedback 'gt' needs the simulator's ground truth (--robot sim)")
            return float(obs.info["gt_quality"])
        return gt, 0.0
    from jaxus.iqe_flax.estimator import load_estimator
    from jaxus.iqe_flax.score import qc_apply, qc_with_force, qs_apply

    if estimator_dir is None:
        raise ValueError(f"feedback {feedback!r} needs an estimator directory (--estimator DIR)")
    check_estimator(estimator_dir, feedback)
    model, variables, _ = load_estimator(estimator_dir)

    def score(variables, image, force):
        if feedback == "qc":
            q = qc_apply(model, variables, image, expectation)
        else:
            q = qs_apply(model, variables, image)
        return qc_with_force(q, force, f_min)

    t0 = time.perf_counter()
    compiled = jax.jit(score).lower(
        variables, jax.ShapeDtypeStruct(tuple(image_shape), jnp.float32),
        jax.ShapeDtypeStruct((), jnp.float32)).compile()
    compile_s = time.perf_counter() - t0

    def scorer(image, obs):
        image = np.asarray(image, np.float32)
        if image.shape != tuple(image_shape):
            raise ValueError(f"image of shape {image.shape}; the estimator was compiled for "
                             f"{tuple(image_shape)} (set the capture crop or --image-size)")
        return float(compiled(variables, image, np.float32(obs.force)))

    return scorer, compile_s
