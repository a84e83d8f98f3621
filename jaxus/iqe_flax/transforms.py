"""Input preprocessing shared by training, evaluation and in-loop scoring.

One function turns a simulator/disk image into a model input, so that training and the BO loop see
exactly the same numbers:

    image (H, W) float32 in [0, 1]  ->  resize to (S, S)  ->  replicate to C channels
                                    ->  (x - mean_c) / std_c          ->  (S, S, C)

3 channels is the authors' USQNet default (OpenCV reads images as 3 channels; a grayscale scan
gives three equal channels). The mean/std are torchvision's ImageNet values: our choice, since the
paper only says "normalization" and the public facts we use do not give the constants.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

__all__ = ["InputConfig", "preprocess", "preprocess_batch", "adaptive_avg_pool_matrix"]


@dataclasses.dataclass(frozen=True)
class InputConfig:
    """How a (H, W) image in [0, 1] becomes a model input.

    Attributes:
      size: side S of the square model input (the paper resizes to 224).
      channels: C, 3 (USQNet: gray replicated to RGB) or 1.
      mean, std: per-channel normalisation constants, length C (ImageNet values by default).
    """

    size: int = 224
    channels: int = 3
    mean: tuple[float, ...] = (0.485, 0.456, 0.406)
    std: tuple[float, ...] = (0.229, 0.224, 0.225)

    def __post_init__(self):
        object.__setattr__(self, "mean", tuple(float(m) for m in self.mean))
        object.__setattr__(self, "std", tuple(float(s) for s in self.std))
        if len(self.mean) != self.channels or len(self.std) != self.channels:
            raise ValueError(f"mean/std need {self.channels} entries, got {self.mean}, {self.std}")


def preprocess(image: jax.Array, cfg: InputConfig) -> jax.Array:
    """(H, W) float image in [0, 1] -> (S, S, C) normalised model input (pure, vmappable).

    Resizing (only when H, W != S) is bilinear with antialiasing (``jax.image.resize``); the disk
    loader resizes with OpenCV before calling this, so for on-disk data this is a no-op resize.
    """
    image = jnp.asarray(image, jnp.float32)
    if image.ndim != 2:
        raise ValueError(f"expected a (H, W) grayscale image, got shape {image.shape}")
    if image.shape != (cfg.size, cfg.size):
        image = jax.image.resize(image, (cfg.size, cfg.size), method="linear", antialias=True)
    mean = jnp.asarray(cfg.mean, jnp.float32)
    std = jnp.asarray(cfg.std, jnp.float32)
    return (image[..., None] - mean) / std


def preprocess_batch(images: jax.Array, cfg: InputConfig) -> jax.Array:
    """(B, H, W) -> (B, S, S, C); ``vmap`` of :func:`preprocess`."""
    return jax.vmap(lambda im: preprocess(im, cfg))(images)


def adaptive_avg_pool_matrix(n_in: int, n_out: int) -> jax.Array:
    """(n_out, n_in) averaging matrix with PyTorch ``AdaptiveAvgPool`` bins.

    Bin i averages inputs ``floor(i n_in / n_out) <= j < ceil((i + 1) n_in / n_out)``; this also
    works for n_out > n_in (overlapping bins), as when a 7×7 ResNet50 map is pooled to 8×8.
    """
    rows = []
    for i in range(n_out):
        lo = (i * n_in) // n_out
        hi = -((-(i + 1) * n_in) // n_out)
        rows.append([1.0 / (hi - lo) if lo <= j < hi else 0.0 for j in range(n_in)])
    return jnp.asarray(rows, jnp.float32)
