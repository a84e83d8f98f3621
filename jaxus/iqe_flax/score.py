"""Image-quality scores q_c and q_s: pure, jit-able and vmappable functions of one image.

Both scorers take ``image``: a float32 (H, W) grayscale array in [0, 1] (what the simulator renders
and what the disk loader produces before normalising) and return a float32 scalar in [0, 1].

* q_c (classification IQE): with p = softmax(classifier(image)) over grades 1..5,
  ``argmax``: q_c = (argmax_k p_k) / 4 (grade g ↦ (g − 1)/4; the paper's non-smooth score), or
  ``expectation=True``: q_c = Σ_k k p_k / 4 (k = 0..4), a smooth alternative for the GP.
* q_s (segmentation IQE): with m = sigmoid(U-Net(image)) the per-pixel mask probability,
  q_s = clip(mean(m) / area_ref, 0, 1). ``area_ref`` (stored in the U-Net config) is the foreground
  fraction regarded as a fully visible bladder; ``train-iqe`` sets it to the 95th percentile of the
  non-empty training masks' foreground fractions. The paper only says "normalised mean".
* ``qc_with_force``: the paper's q = 0 when the normal force is below the contact minimum
  (applies to either score).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from jaxus.iqe_flax.transforms import preprocess

__all__ = ["make_qc", "make_qs", "qc_apply", "qs_apply", "qc_with_force", "grade_to_quality"]


def grade_to_quality(grade: jax.Array) -> jax.Array:
    """Grade 1..5 -> (grade − 1)/4 in [0, 1]."""
    return (jnp.asarray(grade, jnp.float32) - 1.0) / 4.0


def qc_apply(model, variables, image: jax.Array, expectation: bool = False) -> jax.Array:
    """q_c of one (H, W) image with ``variables`` as an explicit (traceable) argument.

    Prefer this inside a large jit-compiled program: closing over ResNet50's ~95 MB of weights (as
    :func:`make_qc` does) embeds them as constants in the compiled program.
    """
    k = model.config.num_classes
    # float32 head even under bfloat16 compute: q_s averages ~50k probabilities
    logits = model.apply(variables, preprocess(image, model.config.input)[None],
                         train=False)[0].astype(jnp.float32)
    if expectation:
        cls = jnp.sum(jax.nn.softmax(logits) * jnp.arange(k, dtype=jnp.float32))
    else:
        cls = jnp.argmax(logits).astype(jnp.float32)
    return cls / (k - 1)


def qs_apply(model, variables, image: jax.Array, threshold: float | None = None) -> jax.Array:
    """q_s of one (H, W) image with ``variables`` as an explicit argument (see :func:`qc_apply`)."""
    # float32 head even under bfloat16 compute: q_s averages ~50k probabilities
    logits = model.apply(variables, preprocess(image, model.config.input)[None],
                         train=False)[0].astype(jnp.float32)
    m = jax.nn.sigmoid(logits)
    if threshold is not None:
        m = (m > threshold).astype(jnp.float32)
    return jnp.clip(jnp.mean(m) / float(model.config.area_ref), 0.0, 1.0)


def make_qc(model, variables, expectation: bool = False) -> Callable[[jax.Array], jax.Array]:
    """Classification score q_c: ``(H, W) image in [0, 1] -> scalar in [0, 1]``.

    Args:
      model: a :class:`jaxus.iqe_flax.resnet.Classifier` (its ``config.input`` says how to resize
        and normalise).
      variables: ``{"params", "batch_stats"}``, closed over by the returned function.
      expectation: use the expected grade instead of the argmax grade.
    """
    return lambda image: qc_apply(model, variables, image, expectation)


def make_qs(model, variables, threshold: float | None = None) -> Callable[[jax.Array], jax.Array]:
    """Segmentation score q_s: ``(H, W) image in [0, 1] -> scalar in [0, 1]``.

    q_s = clip(mean(m) / model.config.area_ref, 0, 1) with m the mask probability, or the hard mask
    ``m > threshold`` if ``threshold`` is given.
    """
    return lambda image: qs_apply(model, variables, image, threshold)


def qc_with_force(q: jax.Array, force: jax.Array, f_min: float) -> jax.Array:
    """q where the normal force reaches the contact minimum ``f_min`` (N), else 0 (elementwise)."""
    return jnp.where(jnp.asarray(force) >= f_min, q, jnp.zeros_like(q))
