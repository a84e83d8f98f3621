"""ResNet backbone (ResNet50 by default) and the 5-class quality classifier.

``Classifier`` = ResNet (bottleneck blocks, stages ``[3, 4, 6, 3]``, base width 64: ResNet50, He et
al. 2016) followed by a pooling head:

* ``"ssop"``: the paper's spatial second-order pooling block, then global average pooling
  (RN50+SSoP);
* ``"bilinear"``: bilinear pooling of the last feature map (RN50+BP, Song et al. 2022);
* ``"gap"``: plain global average pooling (an ablation).

and a dense layer to 5 logits (quality grades 1..5 as classes 0..4). Inputs are (B, S, S, C) as made
by :func:`jaxus.iqe_flax.transforms.preprocess`; outputs are float32 logits (B, 5) whatever the
compute dtype.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxus.iqe_flax.pooling import BilinearPool, SpatialSoP
from jaxus.iqe_flax.transforms import InputConfig

__all__ = ["ClassifierConfig", "Bottleneck", "ResNet", "Classifier", "NUM_CLASSES"]

NUM_CLASSES = 5


@dataclasses.dataclass(frozen=True)
class ClassifierConfig:
    """Classifier hyperparameters; defaults are the paper's RN50+SSoP at 224×224.

    Attributes:
      stage_sizes: bottleneck blocks per stage ([3, 4, 6, 3] = ResNet50).
      width: channels of the stem / first stage (64 in ResNet50; stage k has width·2^k, ×4 out).
      pooling: "ssop" | "bilinear" | "gap".
      ssop_channels, ssop_grid: SSoP reduction channels (128) and pooled grid (8×8), from USQNet.
      bilinear_channels: optional 1×1 reduction before bilinear pooling (None: all channels).
      bilinear_scale: the norm s > 0 of the bilinear feature, f = s·v/‖v‖
        (:class:`jaxus.iqe_flax.pooling.BilinearPool`): the head's SGD rate in function space is
        η s², independent of the channel count. Default 8; 1 is the plain L2 norm of the code
        before this field (what a saved config without the field is loaded with).
      num_classes: 5 quality grades.
      dtype: compute dtype ("float32" or "bfloat16"); parameters stay float32.
      bn_momentum: running-average momentum of BatchNorm, 0.9 = PyTorch's default 0.1 (USQNet
        is PyTorch).
      input: how images are resized/normalised (see ``InputConfig``).
    """

    stage_sizes: tuple[int, ...] = (3, 4, 6, 3)
    width: int = 64
    pooling: str = "ssop"
    ssop_channels: int = 128
    ssop_grid: int = 8
    bilinear_channels: int | None = None
    bilinear_scale: float = 8.0
    num_classes: int = NUM_CLASSES
    dtype: str = "float32"
    bn_momentum: float = 0.9
    input: InputConfig = dataclasses.field(default_factory=InputConfig)

    def __post_init__(self):
        object.__setattr__(self, "stage_sizes", tuple(int(s) for s in self.stage_sizes))
        if isinstance(self.input, dict):
            object.__setattr__(self, "input", InputConfig(**self.input))
        if self.pooling not in ("ssop", "bilinear", "gap"):
            raise ValueError(f"pooling must be ssop|bilinear|gap, got {self.pooling!r}")
        try:
            object.__setattr__(self, "bilinear_scale", float(self.bilinear_scale))
        except (TypeError, ValueError):
            raise ValueError(f"bilinear_scale must be a number > 0, got {self.bilinear_scale!r}") \
                from None
        if not (math.isfinite(self.bilinear_scale) and self.bilinear_scale > 0):
            raise ValueError(f"bilinear_scale must be finite and > 0, got {self.bilinear_scale!r}")


class Bottleneck(nn.Module):
    """1×1 → 3×3 (stride) → 1×1 (×4) bottleneck, projection shortcut, zero-init last BN scale."""

    width: int
    stride: int = 1
    dtype: str = "float32"
    bn_momentum: float = 0.9

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        dt = jnp.dtype(self.dtype)
        bn = lambda **kw: nn.BatchNorm(use_running_average=not train, momentum=self.bn_momentum,  # noqa: E731
                                     dtype=dt, **kw)
        y = nn.Conv(self.width, (1, 1), use_bias=False, dtype=dt)(x)
        y = nn.relu(bn()(y))
        y = nn.Conv(self.width, (3, 3), (self.stride, self.stride), padding=1, use_bias=False,
                    dtype=dt)(y)
        y = nn.relu(bn()(y))
        y = nn.Conv(4 * self.width, (1, 1), use_bias=False, dtype=dt)(y)
        y = bn(scale_init=nn.initializers.zeros)(y)
        if x.shape[-1] != 4 * self.width or self.stride != 1:
            x = nn.Conv(4 * self.width, (1, 1), (self.stride, self.stride), use_bias=False,
                        dtype=dt, name="proj")(x)
            x = bn(name="proj_bn")(x)
        return nn.relu(x + y)


class ResNet(nn.Module):
    """ResNet trunk: (B, S, S, C) -> (B, S/32, S/32, 4·width·2^(len(stages)−1)) feature map."""

    stage_sizes: tuple[int, ...] = (3, 4, 6, 3)
    width: int = 64
    dtype: str = "float32"
    bn_momentum: float = 0.9

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        dt = jnp.dtype(self.dtype)
        x = x.astype(dt)
        x = nn.Conv(self.width, (7, 7), (2, 2), padding=3, use_bias=False, dtype=dt, name="stem")(x)
        x = nn.BatchNorm(use_running_average=not train, momentum=self.bn_momentum, dtype=dt,
                         name="stem_bn")(x)
        x = nn.max_pool(nn.relu(x), (3, 3), (2, 2), padding=((1, 1), (1, 1)))
        for i, n in enumerate(self.stage_sizes):
            for j in range(n):
                stride = 2 if (i > 0 and j == 0) else 1
                x = Bottleneck(self.width * 2**i, stride, self.dtype, self.bn_momentum,
                               name=f"s{i}b{j}")(x, train)
        return x


class Classifier(nn.Module):
    """Quality classifier; ``apply(variables, x (B,S,S,C), train) -> logits (B, num_classes)``."""

    config: ClassifierConfig = dataclasses.field(default_factory=ClassifierConfig)

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        c = self.config
        f = ResNet(c.stage_sizes, c.width, c.dtype, c.bn_momentum, name="backbone")(x, train)
        if c.pooling == "ssop":
            ssop = SpatialSoP(c.ssop_channels, c.ssop_grid, c.dtype, c.bn_momentum, name="ssop")
            f = ssop(f, train)
            f = f.astype(jnp.float32).mean(axis=(1, 2))
        elif c.pooling == "bilinear":
            f = BilinearPool(c.bilinear_channels, c.dtype, c.bn_momentum, c.bilinear_scale,
                             name="bilinear")(f, train)
        else:
            f = f.astype(jnp.float32).mean(axis=(1, 2))
        return nn.Dense(c.num_classes, name="head")(f).astype(jnp.float32)
