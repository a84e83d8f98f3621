"""Training of the IQEs with optax: jit-compiled step, progress bar, checkpoints and resume.

Classifier: categorical cross-entropy; SGD (lr 5e-3, momentum 0.9, weight decay 5e-4, PyTorch-style
decay added to the gradient), reduce-on-plateau on the epoch-mean training loss (factor 0.1,
patience 10: PyTorch's defaults), batch 16, 100 epochs, a class-balanced sampler (with replacement,
weights 1/class count, as PyTorch's ``WeightedRandomSampler``) — all from the authors' USQNet code.
U-Net: L_DJB (or L_DC) with Adam, lr 1e-3, batch 16, shuffled without balancing — our choice, the
paper does not give the U-Net's optimiser. Augmentation: random horizontal flip (p = 0.5; image and
mask together), as in the paper.

Batches always have ``batch_size`` rows (the epoch's index list is padded with random extra draws),
so the step compiles once. Same seed → same batches, flips and numbers, also across a resume: the
epoch's order depends only on (seed, epoch) and the flip key on (seed, step).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization

from jaxus.iqe_flax.estimator import init_variables
from jaxus.iqe_flax.losses import cross_entropy_loss, segmentation_loss
from jaxus.iqe_flax.transforms import preprocess_batch

__all__ = [
    "TrainConfig",
    "TrainState",
    "default_train_config",
    "make_optimizer",
    "epoch_indices",
    "make_train_step",
    "fit",
    "predict",
    "reference_area",
    "CheckpointMismatch",
    "run_fingerprint",
]


class CheckpointMismatch(ValueError):
    """A checkpoint on disk was written by a run with other settings or data."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training hyperparameters (defaults: the USQNet classifier recipe).

    Attributes:
      epochs, batch_size: 100 and 16.
      optimizer: "sgd" (with ``momentum``) or "adam".
      lr, momentum, weight_decay: 5e-3, 0.9, 5e-4.
      plateau_factor, plateau_patience: reduce-on-plateau of the epoch-mean training loss.
      loss: "ce" (classifier) or a segmentation loss "djb" | "dc" | "ji" | "bce".
      balanced: class-balanced sampling (classifier).
      flip: random horizontal flips.
      seed: everything random derives from it.
    """

    epochs: int = 100
    batch_size: int = 16
    optimizer: str = "sgd"
    lr: float = 5e-3
    momentum: float = 0.9
    weight_decay: float = 5e-4
    plateau_factor: float = 0.1
    plateau_patience: int = 10
    loss: str = "ce"
    balanced: bool = True
    flip: bool = True
    seed: int = 0


def default_train_config(kind: str, **overrides) -> TrainConfig:
    """USQNet recipe for the classifiers; Adam 1e-3 + L_DJB, unbalanced, for the U-Net."""
    if kind == "unet":
        base = dict(optimizer="adam", lr=1e-3, weight_decay=0.0, loss="djb", balanced=False)
        return TrainConfig(**{**base, **overrides})
    return TrainConfig(**overrides)


class TrainState(NamedTuple):
    """Everything a resume needs: model variables, optimiser state and the global step."""

    params: Any
    batch_stats: Any
    opt_state: Any
    step: jax.Array


def make_optimizer(cfg: TrainConfig, steps_per_epoch: int) -> optax.GradientTransformationExtraArgs:
    """decay → SGD/Adam → reduce-on-plateau (fed the loss via ``update(..., value=loss)``)."""
    if cfg.optimizer == "sgd":
        opt = optax.sgd(cfg.lr, momentum=cfg.momentum or None)
    elif cfg.optimizer == "adam":
        opt = optax.adam(cfg.lr)
    else:
        raise ValueError(f"unknown optimizer {cfg.optimizer!r}; use sgd|adam")
    return optax.chain(
        optax.add_decayed_weights(cfg.weight_decay),
        opt,
        optax.contrib.reduce_on_plateau(factor=cfg.plateau_factor, patience=cfg.plateau_patience,
                                        accumulation_size=steps_per_epoch),
    )


def epoch_indices(labels: np.ndarray, cfg: TrainConfig, epoch: int) -> np.ndarray:
    """(steps, batch_size) int indices for one epoch; deterministic in (seed, epoch).

    Balanced: n draws with replacement, P(i) ∝ 1 / count(label_i). Otherwise a permutation, padded
    to a whole number of batches with random extra indices.
    """
    n = len(labels)
    rng = np.random.default_rng([cfg.seed, epoch])
    steps = max(1, math.ceil(n / cfg.batch_size))
    total = steps * cfg.batch_size
    if cfg.balanced:
        _, inv, counts = np.unique(labels, return_inverse=True, return_counts=True)
        p = 1.0 / counts[inv]
        idx = rng.choice(n, size=total, replace=True, p=p / p.sum())
    else:
        idx = np.concatenate([rng.permutation(n), rng.integers(0, n, total - n)])
    return idx.reshape(steps, cfg.batch_size)


def _inputs(model, images_u8: jax.Array) -> jax.Array:
    return preprocess_batch(images_u8.astype(jnp.float32) / 255.0, model.config.input)


def make_train_step(model, cfg: TrainConfig, steps_per_epoch: int, segmentation: bool):
    """Jitted ``(state, images_u8 (B,S,S), targets, key) -> (state, loss)``.

    targets: (B,) class indices 0..4 (classifier) or (B, S, S) {0,1} masks (U-Net). Cached on
    (model, cfg without seed/epochs, steps_per_epoch, segmentation), so folds and resumes with the
    same shapes reuse one compiled step.
    """
    return _train_step(model, dataclasses.replace(cfg, seed=0, epochs=0), steps_per_epoch,
                       segmentation)


@functools.lru_cache(maxsize=16)
def _train_step(model, cfg: TrainConfig, steps_per_epoch: int, segmentation: bool):
    tx = make_optimizer(cfg, steps_per_epoch)

    def step(state: TrainState, images, targets, key):
        images = images.astype(jnp.float32)
        if cfg.flip:
            flip = jax.random.bernoulli(key, 0.5, (images.shape[0],))
            images = jnp.where(flip[:, None, None], images[:, :, ::-1], images)
            if segmentation:
                targets = jnp.where(flip[:, None, None], targets[:, :, ::-1], targets)
        x = _inputs(model, images)

        def loss_fn(params):
            out, upd = model.apply({"params": params, "batch_stats": state.batch_stats}, x,
                                   train=True, mutable=["batch_stats"])
            if segmentation:
                loss = segmentation_loss(cfg.loss, targets.astype(jnp.float32), out)
            else:
                loss = cross_entropy_loss(out, targets)
            return loss, upd["batch_stats"]

        (loss, bstats), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        updates, opt_state = tx.update(grads, state.opt_state, state.params, value=loss)
        params = optax.apply_updates(state.params, updates)
        return TrainState(params, bstats, opt_state, state.step + 1), loss

    return jax.jit(step, donate_argnums=0)


def _save_checkpoint(ckpt_dir: Path, state: TrainState, progress: dict) -> None:
    # state first, progress second, each replaced atomically; a kill between the two leaves a
    # state one epoch ahead of progress.json, which _load_checkpoint detects by the step count
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    blob = serialization.to_bytes(jax.device_get(state))
    progress = {**progress, "step": int(state.step)}
    for name, data, mode in (("state.msgpack", blob, "wb"),
                             ("progress.json", json.dumps(progress), "w")):
        tmp = ckpt_dir / (name + ".tmp")
        with open(tmp, mode) as f:
            f.write(data)
        os.replace(tmp, ckpt_dir / name)


def _load_checkpoint(ckpt_dir: Path, template: TrainState):
    sf, pf = ckpt_dir / "state.msgpack", ckpt_dir / "progress.json"
    if not (sf.is_file() and pf.is_file()):
        return None
    state = serialization.from_bytes(template, sf.read_bytes())
    progress = json.loads(pf.read_text())
    if "step" in progress and int(state.step) != progress["step"]:
        raise RuntimeError(f"{ckpt_dir}: state.msgpack (step {int(state.step)}) and progress.json "
                           f"(step {progress['step']}) disagree (interrupted while saving); delete "
                           "the directory to restart training")
    return jax.tree.map(jnp.asarray, state), progress


def run_fingerprint(model, images: np.ndarray, targets: np.ndarray, labels: np.ndarray,
                    cfg: TrainConfig) -> dict:
    """What a resume must match: the training config (all fields but ``epochs``, which a resume
    may extend), sha256 of the model definition, and sha256 of the training data (images,
    targets, sampler labels: bytes, dtype and shape)."""
    def digest(*arrays) -> str:
        h = hashlib.sha256()
        for a in arrays:
            a = np.ascontiguousarray(a)
            h.update(f"{a.dtype}{a.shape}".encode())
            h.update(a.tobytes())
        return h.hexdigest()[:16]

    tc = dataclasses.asdict(cfg)
    tc.pop("epochs")
    return {"train_config": tc, "model": hashlib.sha256(repr(model).encode()).hexdigest()[:16],
            "data": digest(images, targets, labels)}


def _check_fingerprint(ckpt_dir: Path, progress: dict, want: dict) -> None:
    have = progress.get("fingerprint")
    if have is None:
        raise CheckpointMismatch(f"{ckpt_dir}: checkpoint has no run fingerprint (written by an "
                                 "older jaxus); delete it or start fresh (--fresh)")
    diffs = []
    for k, v in want["train_config"].items():
        if have["train_config"].get(k) != v:
            diffs.append(f"{k} {have['train_config'].get(k)!r} != {v!r}")
    for k in ("model", "data"):
        if have.get(k) != want[k]:
            diffs.append(f"{k} differs")
    if diffs:
        raise CheckpointMismatch(f"{ckpt_dir}: checkpoint was written by another run ("
                                 + "; ".join(diffs) + "); delete it or start fresh (--fresh)")


def fit(model, images: np.ndarray, targets: np.ndarray, cfg: TrainConfig, *,
        labels: np.ndarray | None = None, variables=None, ckpt_dir=None, progress: bool = True,
        desc: str = "train", fresh: bool = False):
    """Train ``model`` and return ``(variables, history)``.

    Args:
      model: ``Classifier`` (targets: (n,) grades 1..5) or ``UNet`` (targets: (n, S, S) masks).
      images: (n, S, S) uint8.
      labels: (n,) used by the balanced sampler (default: ``targets`` for a classifier).
      variables: initial variables (default: ``init_variables(model, cfg.seed)``).
      ckpt_dir: if given, a checkpoint is written after every epoch and training resumes from it
        when it was written by the same run (:func:`run_fingerprint`: config but epochs, model,
        data); a checkpoint of another run raises :class:`CheckpointMismatch`.
      fresh: ignore (overwrite) an existing checkpoint in ``ckpt_dir``.
    Returns:
      variables ``{"params", "batch_stats"}`` and history ``{"loss": [epoch-mean losses]}``.
    """
    segmentation = targets.ndim == 3
    if not segmentation:
        targets = np.asarray(targets, np.int32) - 1  # grades 1..5 -> classes 0..4
    labels = targets if labels is None else np.asarray(labels)
    steps = max(1, math.ceil(len(images) / cfg.batch_size))
    tx = make_optimizer(cfg, steps)
    key = jax.random.key(cfg.seed)
    if variables is None:
        variables = init_variables(model, cfg.seed)
    state = TrainState(variables["params"], variables.get("batch_stats", {}),
                       tx.init(variables["params"]), jnp.zeros((), jnp.int32))
    history: dict[str, list] = {"loss": []}
    start = 0
    ckpt_dir = None if ckpt_dir is None else Path(ckpt_dir)
    fingerprint = run_fingerprint(model, images, targets, labels, cfg)
    if ckpt_dir is not None and not fresh:
        pf = ckpt_dir / "progress.json"
        if pf.is_file():
            _check_fingerprint(ckpt_dir, json.loads(pf.read_text()), fingerprint)
        restored = _load_checkpoint(ckpt_dir, state)
        if restored is not None:
            state, prog = restored
            start, history = prog["epoch"], prog["history"]
    step_fn = make_train_step(model, cfg, steps, segmentation)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.epochs * steps, initial=start * steps, desc=desc, unit="step")
    flip_key = jax.random.fold_in(key, 2)
    for epoch in range(start, cfg.epochs):
        losses = []
        for b in epoch_indices(labels, cfg, epoch):
            k = jax.random.fold_in(flip_key, int(epoch * steps + len(losses)))
            state, loss = step_fn(state, jnp.asarray(images[b]), jnp.asarray(targets[b]), k)
            losses.append(loss)
            if bar is not None:
                bar.update(1)
        history["loss"].append(float(jnp.mean(jnp.stack(losses))))
        if bar is not None:
            bar.set_postfix(epoch=epoch + 1, loss=f"{history['loss'][-1]:.4f}")
        if ckpt_dir is not None:
            _save_checkpoint(ckpt_dir, state, {"epoch": epoch + 1, "history": history,
                                               "train_config": dataclasses.asdict(cfg),
                                               "fingerprint": fingerprint})
    if bar is not None:
        bar.close()
    return {"params": state.params, "batch_stats": state.batch_stats}, history


def predict(model, variables, images: np.ndarray, batch_size: int = 64) -> np.ndarray:
    """Inference over (n, S, S) uint8 images in fixed-size batches -> logits (n, 5) or (n, S, S)."""
    fn = _predict_fn(model)
    n = len(images)
    out = []
    for i in range(0, n, batch_size):
        x = images[i:i + batch_size]
        pad = batch_size - len(x)
        if pad:
            x = np.concatenate([x, np.zeros((pad, *x.shape[1:]), x.dtype)])
        out.append(np.asarray(fn(variables, jnp.asarray(x)))[:batch_size - pad])
    return np.concatenate(out)


@functools.lru_cache(maxsize=16)
def _predict_fn(model):
    return jax.jit(lambda v, x: model.apply(v, _inputs(model, x), train=False))


def reference_area(masks: np.ndarray, q: float = 95.0) -> float:
    """q-th percentile of the foreground fraction of the non-empty masks (n, S, S); 1 if none."""
    frac = masks.reshape(len(masks), -1).mean(axis=1)
    frac = frac[frac > 0]
    return float(np.percentile(frac, q)) if len(frac) else 1.0
