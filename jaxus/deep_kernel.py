"""The Deep Kernel's feature map φ_D: an MLP from a pose to a 1-D quality-like feature.

Paper (Raina et al. 2023, Sec. II-A1): two hidden layers of 400 and 300 ReLU units, trained offline
on (pose, quality) pairs; the GP then uses κ(p, p') = σ_r exp(-|φ_D(p) − φ_D(p')|² / 2l²) + σ_w.
Here the MLP's input is the pose mapped to the unit cube of region A (``space.to_unit``), so one
network fits any box, and its output is linear (it regresses quality, which lies in [0, 1]).

At the jit/vmap boundary the model is ``(MLP, params)``; :func:`features` closes over the params and
returns the pure ``(n, 6) -> (n, 1)`` map that ``gp`` takes.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization

from jaxus import space

__all__ = ["MLP", "TrainConfig", "TrainResult", "init", "apply", "features", "train", "save", "load"]


class MLP(nn.Module):
    """φ_D: (..., d_in) -> (..., out), ReLU hidden layers of the given widths, linear output."""

    hidden: Sequence[int] = (400, 300)
    out: int = 1

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.out)(x)


def init(key: jax.Array, hidden: Sequence[int] = (400, 300), d_in: int = 6) -> dict:
    """Fresh parameters of an :class:`MLP` with the given hidden widths."""
    return MLP(tuple(hidden)).init(key, jnp.zeros((1, d_in)))["params"]


def _hidden_of(params) -> tuple[int, ...]:
    names = sorted(params, key=lambda s: int(s.split("_")[-1]))
    return tuple(int(params[n]["kernel"].shape[1]) for n in names[:-1])


def apply(params, u: jax.Array) -> jax.Array:
    """φ_D of unit-cube poses ``u: (n, 6)``; returns (n, 1). Architecture is read off ``params``."""
    return MLP(_hidden_of(params)).apply({"params": params}, u)


def features(params):
    """The pure feature map for ``gp``: unit-cube poses (n, 6) -> φ_D (n, 1)."""

    def phi(u: jax.Array) -> jax.Array:
        return apply(params, u).astype(u.dtype)

    return phi


class TrainConfig(NamedTuple):
    """Adam on the mean squared error, with a held-out split and early stopping on it."""

    hidden: tuple[int, ...] = (400, 300)
    learning_rate: float = 1e-3
    batch_size: int = 64
    max_epochs: int = 400
    patience: int = 40
    val_fraction: float = 0.2
    weight_decay: float = 0.0


class TrainResult(NamedTuple):
    """``params`` (the best on the held-out split) and the learning curve, one entry per epoch:
    ``train_loss``, ``val_loss`` (MSE) and ``best_epoch``. The loop has fixed length: after early
    stopping (``stopped_epoch``) the parameters are frozen, so ``val_loss`` stays flat and the
    remaining ``train_loss`` entries are those of discarded updates; read the curve up to
    ``stopped_epoch``."""

    params: dict
    train_loss: np.ndarray
    val_loss: np.ndarray
    best_epoch: int
    stopped_epoch: int


def train(
    key: jax.Array,
    poses: jax.Array,
    qualities: jax.Array,
    config: TrainConfig = TrainConfig(),
    box: space.Box = space.REGION,
) -> TrainResult:
    """Train φ_D on (pose, quality) pairs.

    Args:
      key: PRNG key (split, init and shuffling all derive from it).
      poses: (n, 6) poses in SI units inside ``box``.
      qualities: (n,) qualities; non-finite ones are dropped (with their poses).
      config: see :class:`TrainConfig`.

    Returns:
      A :class:`TrainResult`. The loop is one jit-compiled ``lax.scan`` over epochs.
    """
    poses = np.asarray(poses, np.float32)
    qualities = np.asarray(qualities, np.float32)
    if poses.ndim != 2 or poses.shape[1] != box.dim or qualities.shape != (poses.shape[0],):
        raise ValueError(
            f"poses must be (n, {box.dim}) and qualities (n,); got {poses.shape}, {qualities.shape}"
        )
    keep = np.isfinite(qualities) & np.all(np.isfinite(poses), axis=1)
    poses, qualities = poses[keep], qualities[keep]
    n = poses.shape[0]
    n_val = max(1, int(round(config.val_fraction * n)))
    n_train = n - n_val
    if n_train < 2:
        raise ValueError(f"need at least 3 finite (pose, quality) pairs, got {n}")
    k_split, k_init, k_epochs = jax.random.split(key, 3)
    order = np.asarray(jax.random.permutation(k_split, n))
    u = np.asarray(space.to_unit(jnp.asarray(poses), box))
    xt, yt = jnp.asarray(u[order[:n_train]]), jnp.asarray(qualities[order[:n_train]])
    xv, yv = jnp.asarray(u[order[n_train:]]), jnp.asarray(qualities[order[n_train:]])
    batch = min(config.batch_size, n_train)
    n_batches = n_train // batch

    params = init(k_init, config.hidden, box.dim)
    opt = optax.adamw(config.learning_rate, weight_decay=config.weight_decay)

    def mse(p, x, y):
        return jnp.mean(jnp.square(apply(p, x)[:, 0] - y))

    def epoch(carry, k):
        p, opt_state, best_p, best_v, best_e, since, e = carry
        perm = jax.random.permutation(k, n_train)[: n_batches * batch].reshape(n_batches, batch)

        def sgd(c, idx):
            p, s = c
            loss, g = jax.value_and_grad(mse)(p, xt[idx], yt[idx])
            upd, s = opt.update(g, s, p)
            return (optax.apply_updates(p, upd), s), loss

        stopped = since >= config.patience
        (new_p, new_s), losses = jax.lax.scan(sgd, (p, opt_state), perm)
        p = jax.tree.map(lambda a, b: jnp.where(stopped, a, b), p, new_p)
        opt_state = jax.tree.map(lambda a, b: jnp.where(stopped, a, b), opt_state, new_s)
        v = mse(p, xv, yv)
        better = (v < best_v) & ~stopped
        best_p = jax.tree.map(lambda a, b: jnp.where(better, a, b), p, best_p)
        best_e = jnp.where(better, e, best_e)
        since = jnp.where(better, 0, since + 1)
        best_v = jnp.where(better, v, best_v)
        out = (jnp.mean(losses), v, stopped)
        return (p, opt_state, best_p, best_v, best_e, since, e + 1), out

    @jax.jit
    def loop(params, keys):
        carry = (params, opt.init(params), params, jnp.inf, 0, 0, 0)
        carry, (tl, vl, stopped) = jax.lax.scan(epoch, carry, keys)
        return carry[2], carry[4], tl, vl, stopped

    best_p, best_e, tl, vl, stopped = loop(params, jax.random.split(k_epochs, config.max_epochs))
    stopped = np.asarray(stopped)
    stop_epoch = int(np.argmax(stopped)) if stopped.any() else config.max_epochs
    return TrainResult(best_p, np.asarray(tl), np.asarray(vl), int(best_e), stop_epoch)


def save(path: str | Path, params, meta: dict | None = None) -> None:
    """Write ``params`` to ``path`` (msgpack via flax.serialization) and ``path.json`` (metadata)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(serialization.to_bytes(params))
    info = {"hidden": list(_hidden_of(params)), "d_in": int(_d_in(params))} | (meta or {})
    path.with_suffix(path.suffix + ".json").write_text(json.dumps(info, indent=2))


def _d_in(params) -> int:
    first = min(params, key=lambda s: int(s.split("_")[-1]))
    return params[first]["kernel"].shape[0]


def load(path: str | Path) -> dict:
    """Read parameters written by :func:`save`; raises ``ValueError`` naming the file if corrupt."""
    path = Path(path)
    meta_path = path.with_suffix(path.suffix + ".json")
    try:
        info = json.loads(meta_path.read_text())
        template = init(jax.random.PRNGKey(0), info["hidden"], info["d_in"])
        return serialization.from_bytes(template, path.read_bytes())
    except FileNotFoundError:
        raise
    except Exception as err:  # corrupt or mismatched file
        raise ValueError(f"cannot read Deep-Kernel parameters from {path}: {err}") from err
