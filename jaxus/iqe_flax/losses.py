"""Segmentation losses of the paper (Raina et al. 2023, Sec. II-B) and the classifier loss.

With y_t the ground-truth mask and y_p the predicted mask probability, sums over the pixels of one
image and s the smoothing constant:

    L_DC  = 1 − (2 Σ y_t y_p + s) / (Σ y_t + Σ y_p + s)
    L_JI  = 1 − (Σ y_t y_p + s) / (Σ y_t + Σ y_p − Σ y_t y_p + s)
    L_BCE = mean over pixels of −y_t log y_p − (1 − y_t) log(1 − y_p)
    L_DJB = L_DC + L_JI + L_BCE

Each loss is computed per image and averaged over the batch. s = 1 by default (the paper does not
give its value; 1 is the usual choice of the Keras implementations it follows). BCE is evaluated
from logits (``optax.sigmoid_binary_cross_entropy``) for numerical stability; it equals the formula
above with y_p = sigmoid(logit).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

__all__ = [
    "SMOOTH",
    "dice_loss",
    "jaccard_loss",
    "bce_loss",
    "djb_loss",
    "segmentation_loss",
    "cross_entropy_loss",
]

SMOOTH = 1.0


def _sums(y_t: jax.Array, y_p: jax.Array):
    axes = tuple(range(1, y_t.ndim))
    inter = jnp.sum(y_t * y_p, axis=axes)
    return inter, jnp.sum(y_t, axis=axes), jnp.sum(y_p, axis=axes)


def dice_loss(y_t: jax.Array, y_p: jax.Array, smooth: float = SMOOTH) -> jax.Array:
    """L_DC for masks (B, H, W) in [0, 1]; returns the batch mean (scalar)."""
    inter, st, sp = _sums(y_t, y_p)
    return jnp.mean(1.0 - (2.0 * inter + smooth) / (st + sp + smooth))


def jaccard_loss(y_t: jax.Array, y_p: jax.Array, smooth: float = SMOOTH) -> jax.Array:
    """L_JI for masks (B, H, W) in [0, 1]; returns the batch mean (scalar)."""
    inter, st, sp = _sums(y_t, y_p)
    return jnp.mean(1.0 - (inter + smooth) / (st + sp - inter + smooth))


def bce_loss(y_t: jax.Array, logits: jax.Array) -> jax.Array:
    """L_BCE from logits (B, H, W): mean over pixels and batch."""
    return jnp.mean(optax.sigmoid_binary_cross_entropy(logits, y_t))


def djb_loss(y_t: jax.Array, logits: jax.Array, smooth: float = SMOOTH) -> jax.Array:
    """L_DJB = L_DC + L_JI + L_BCE, from mask logits (B, H, W) and targets (B, H, W)."""
    y_p = jax.nn.sigmoid(logits)
    return dice_loss(y_t, y_p, smooth) + jaccard_loss(y_t, y_p, smooth) + bce_loss(y_t, logits)


def segmentation_loss(kind: str, y_t: jax.Array, logits: jax.Array,
                      smooth: float = SMOOTH) -> jax.Array:
    """Dispatch by name: "djb" (the paper's multi-loss), "dc", "ji" or "bce"."""
    if kind == "djb":
        return djb_loss(y_t, logits, smooth)
    if kind == "dc":
        return dice_loss(y_t, jax.nn.sigmoid(logits), smooth)
    if kind == "ji":
        return jaccard_loss(y_t, jax.nn.sigmoid(logits), smooth)
    if kind == "bce":
        return bce_loss(y_t, logits)
    raise ValueError(f"unknown segmentation loss {kind!r}; use djb|dc|ji|bce")


def cross_entropy_loss(logits: jax.Array, labels: jax.Array) -> jax.Array:
    """Categorical cross-entropy, logits (B, K), integer labels (B,) in 0..K−1; batch mean."""
    return jnp.mean(optax.softmax_cross_entropy_with_integer_labels(logits, labels))
