"""The paper's U-Net (Ronneberger et al. 2015, as configured in Raina et al. 2023, Sec. II-B).

Each level: two (3×3 same-padded Conv → BatchNorm → ReLU); contracting path: 2×2 max-pool, filters
doubling per level (64, 128, 256, 512, bottleneck 1024 by default); expanding path: 2×2 up-sampling
(nearest, as Keras ``UpSampling2D``), concatenation with the skip, two Conv-BN-ReLU with filters
halving; a final 1×1 conv gives one mask logit per pixel. ``apply(v, x (B,S,S,C)) -> (B,S,S)``
float32 logits; S must be divisible by 2**depth (224 = 14·16).
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxus.iqe_flax.transforms import InputConfig

__all__ = ["UNetConfig", "DoubleConv", "UNet"]


@dataclasses.dataclass(frozen=True)
class UNetConfig:
    """U-Net hyperparameters.

    Attributes:
      width: filters at the first level (64 in the original U-Net; the paper does not say).
      depth: number of 2×2 down-samplings (4 in the original U-Net).
      dtype: compute dtype ("float32" | "bfloat16").
      bn_momentum: BatchNorm running-average momentum (0.9 = PyTorch's 0.1).
      area_ref: reference foreground fraction for q_s = clip(mean(mask) / area_ref, 0, 1); set by
        ``train-iqe`` to the 95th percentile of the training masks' non-empty foreground fractions.
      input: resize/normalisation of the input.
    """

    width: int = 64
    depth: int = 4
    dtype: str = "float32"
    bn_momentum: float = 0.9
    area_ref: float = 1.0
    input: InputConfig = dataclasses.field(default_factory=InputConfig)

    def __post_init__(self):
        if isinstance(self.input, dict):
            object.__setattr__(self, "input", InputConfig(**self.input))


class DoubleConv(nn.Module):
    """Two (3×3 Conv → BN → ReLU)."""

    features: int
    dtype: str = "float32"
    bn_momentum: float = 0.9

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        dt = jnp.dtype(self.dtype)
        for _ in range(2):
            x = nn.Conv(self.features, (3, 3), padding=1, use_bias=False, dtype=dt)(x)
            x = nn.relu(nn.BatchNorm(use_running_average=not train, momentum=self.bn_momentum,
                                        dtype=dt)(x))
        return x


class UNet(nn.Module):
    """Binary segmentation U-Net; returns per-pixel mask logits (B, S, S) in float32."""

    config: UNetConfig = dataclasses.field(default_factory=UNetConfig)

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        c = self.config
        s = x.shape[1]
        if s % (2**c.depth) or x.shape[2] % (2**c.depth):
            raise ValueError(f"input {x.shape[1:3]} not divisible by 2**depth = {2**c.depth}")
        x = x.astype(jnp.dtype(c.dtype))
        skips = []
        for i in range(c.depth):
            x = DoubleConv(c.width * 2**i, c.dtype, c.bn_momentum, name=f"down{i}")(x, train)
            skips.append(x)
            x = nn.max_pool(x, (2, 2), (2, 2))
        x = DoubleConv(c.width * 2**c.depth, c.dtype, c.bn_momentum, name="bottom")(x, train)
        for i in reversed(range(c.depth)):
            x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)  # 2×2 nearest up-sampling
            x = jnp.concatenate([x, skips[i]], axis=-1)
            x = DoubleConv(c.width * 2**i, c.dtype, c.bn_momentum, name=f"up{i}")(x, train)
        logits = nn.Conv(1, (1, 1), dtype=jnp.dtype(c.dtype), name="out")(x)
        return logits[..., 0].astype(jnp.float32)
