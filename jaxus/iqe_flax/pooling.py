"""Second-order pooling heads: the paper's spatial SoP block and bilinear pooling (Song et al.).

Spatial second-order pooling (SSoP; Raina et al. 2023, Sec. II-B; block layout from the authors'
USQNet code, itself the spatial variant of GSoP-Net, Gao et al. 2019):

    X (h, w, N) --1x1 conv+BN+ReLU--> (h, w, C')  --adaptive avg pool--> (g, g, C') -> Z (M=g², C')
    Cov = Z Î Zᵀ,  Î = I/C' − 11ᵀ/C'²            (M, M): covariance of positions over channels
    BN over rows -> row-wise grouped conv (kernel 1×M, 4 per row -> 4M) -> ReLU -> 1×1 conv -> M
    w = sigmoid(.) reshaped (g, g), resized to (h, w);  V = X ⊙ w   (each position reweighted)

Bilinear pooling (B-CNN; Song et al. 2022): G = XᵀX / (hw) (N, N), signed square root, L2 norm,
then a constant gain s (``BilinearPool.scale``, default 8; see there).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxus.iqe_flax.transforms import adaptive_avg_pool_matrix

__all__ = ["covariance", "SpatialSoP", "bilinear_pool", "BilinearPool"]


def covariance(z: jax.Array) -> jax.Array:
    """Covariance of the rows of ``z`` over its columns: ``z Î zᵀ`` with ``Î = I/C − 11ᵀ/C²``.

    Args:
      z: (M, C) features, one row per spatial position.
    Returns:
      (M, M) ``= (1/C) (z − z̄)(z − z̄)ᵀ`` where z̄ is each row's mean over the C channels.
    """
    z = z.astype(jnp.float32)
    zc = z - z.mean(axis=1, keepdims=True)
    return zc @ zc.T / z.shape[1]


class SpatialSoP(nn.Module):
    """Spatial second-order pooling block; (B, h, w, N) -> (B, h, w, N) reweighted features.

    Attributes:
      channels: C', the channel count after the 1×1 reduction (USQNet: 128).
      grid: g, positions are pooled to g×g before the (g², g²) covariance (USQNet: 8).
    """

    channels: int = 128
    grid: int = 8
    dtype: str = "float32"
    bn_momentum: float = 0.9

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        dt = jnp.dtype(self.dtype)
        b, h, w, _ = x.shape
        g, m = self.grid, self.grid * self.grid
        z = nn.Conv(self.channels, (1, 1), use_bias=False, dtype=dt, name="reduce")(x)
        z = nn.BatchNorm(use_running_average=not train, momentum=self.bn_momentum, dtype=dt,
                         name="reduce_bn")(z)
        z = nn.relu(z)
        z = jnp.einsum(
            "ih,jw,bhwc->bijc", adaptive_avg_pool_matrix(h, g), adaptive_avg_pool_matrix(w, g),
            z.astype(jnp.float32),
        ).reshape(b, m, self.channels)
        cov = jax.vmap(covariance)(z)  # (B, M, M)
        cov = nn.BatchNorm(use_running_average=not train, axis=1, momentum=self.bn_momentum,
                           name="cov_bn")(cov)
        # Row-wise conv: row i of Cov is convolved with its own 4 kernels of size 1×M (groups=M).
        kern = self.param("row_kernel", nn.initializers.lecun_normal(), (m, 4, m))
        bias = self.param("row_bias", nn.initializers.zeros, (m, 4))
        r = jnp.einsum("bij,ikj->bik", cov, kern) + bias  # (B, M, 4)
        r = nn.relu(r.reshape(b, 4 * m))
        wts = nn.sigmoid(nn.Dense(m, name="adapt")(r)).reshape(b, g, g, 1)
        wts = jax.image.resize(wts, (b, h, w, 1), method="linear")
        return x * wts.astype(x.dtype)


def bilinear_pool(x: jax.Array, eps: float = 1e-8) -> jax.Array:
    """Bilinear (second-order) pooling of one feature map.

    Args:
      x: (h, w, N) features.
    Returns:
      (N·N,) ``vec(sign(G) sqrt|G|)`` L2-normalised, where ``G = XᵀX / (hw)`` and X is (hw, N).
    """
    xf = x.reshape(-1, x.shape[-1]).astype(jnp.float32)
    gram = xf.T @ xf / xf.shape[0]
    s = jnp.sign(gram) * jnp.sqrt(jnp.abs(gram) + eps)
    s = s.reshape(-1)
    return s / jnp.maximum(jnp.linalg.norm(s), eps)


class BilinearPool(nn.Module):
    """(B, h, w, N) -> (B, N²) bilinear features of constant norm ``scale``.

    With X the (hw, N) features (after the optional 1×1 reduction to N = ``channels``)::

        G = XᵀX / (hw),   v = vec(sign(G) √|G|),   f = s · v / ‖v‖     (‖f‖ = s for every input)

    The gain s sets how fast SGD trains the dense head on top (lecun-normal kernel W, bias b):
    a step of rate η on one example's cross-entropy changes the logits of any f' by
    −η (p − y)(f·f' + 1) = −η (p − y)(s² cos(f, f') + 1): the head's rate in function space is
    η s², whatever N (the unit norm removes the dimension). At s = 1 (B-CNN's plain L2 norm, the
    code before this option) that is η, against ‖f‖² ≈ 75 for RN50+SSoP's and ≈ 316 for a
    global-average-pooled ResNet50's head input at init (224², measured): the head barely moves
    at the recipe's rate, and B-CNN trains its classifier first, at a far larger rate, for this
    reason (Lin et al. 2015). The default s = 8 (s² = 64) puts the head near RN50+SSoP's rate;
    much larger gains (s² ≳ 2 000 at η = 2e-2 with momentum 0.9, experiments/bp_scale_probe.py)
    blow the loss up in the first epochs, as the features of all images are nearly parallel
    (cos ≈ 0.95) and the common direction gets the whole gain.
    """

    channels: int | None = None
    dtype: str = "float32"
    bn_momentum: float = 0.9
    scale: float = 8.0

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        if self.channels is not None:
            x = nn.Conv(self.channels, (1, 1), use_bias=False, dtype=jnp.dtype(self.dtype))(x)
            x = nn.BatchNorm(use_running_average=not train, momentum=self.bn_momentum,
                             dtype=jnp.dtype(self.dtype))(x)
            x = nn.relu(x)
        return jax.vmap(bilinear_pool)(x) * jnp.float32(self.scale)
