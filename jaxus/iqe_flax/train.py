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

Convergence options (all off by default, so the recipe above runs bit-for-bit as before):

* ``val_fraction``: a stratified share of the training data (by grade; for a U-Net without
  ``labels``, by empty/non-empty mask) is held out and evaluated after every epoch (eval mode):
  validation loss (the training loss) and metric (accuracy for a classifier, the mean per-image
  hard Dice of ``σ(logit) > 0.5`` for a U-Net, as in Table II). The best epoch's weights are
  kept and returned.
* ``patience``: stop once ``patience`` epochs in a row have not improved the monitored value
  (``monitor``: "metric", higher is better, or "loss", lower is better) by more than
  ``min_delta``, but not before ``min_epochs`` epochs (a net still at chance in its first epochs
  is not converged); the best epoch is the first one that reached the best value.
* ``schedule="cosine"``: linear warm-up from 0 over ``warmup_epochs`` to the peak rate, then
  cosine decay to ``lr_end_factor`` × peak at the last of ``epochs`` (replaces reduce-on-plateau).
* ``lr_base_batch``: the linear scaling rule (Goyal et al. 2017): the peak rate is
  ``lr · batch_size / lr_base_batch``, for a larger batch than the recipe's.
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
    "effective_lr",
    "learning_rate",
    "make_optimizer",
    "stratified_shuffle_splits",
    "validation_split",
    "EarlyStop",
    "early_stop_update",
    "hard_dice",
    "evaluate",
    "epoch_indices",
    "make_train_step",
    "recalibrate_bn",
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
      val_fraction: held-out stratified share for per-epoch validation (0: none).
      patience: early stopping after this many epochs without improvement (0: never; needs
        ``val_fraction > 0``).
      monitor, min_delta: "metric" (accuracy | Dice, maximised) or "loss" (minimised); the
        improvement that counts.
      min_epochs: early stopping never stops before this many epochs.
      schedule: "plateau" (the recipe) or "cosine" (warm-up + cosine decay over ``epochs``).
      warmup_epochs, lr_end_factor: the cosine schedule's warm-up and final rate / peak rate.
      lr_base_batch: if > 0, the rate is scaled linearly: ``lr · batch_size / lr_base_batch``.
      bn_recalibrate: if > 0, every weight set that is validated or returned gets its BatchNorm
        running statistics recomputed from this many training batches (:func:`recalibrate_bn`):
        at a high rate the exponential averages lag the changing weights, so the eval-mode net
        (and early stopping on it) swings from epoch to epoch while the weights themselves do not.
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
    val_fraction: float = 0.0
    patience: int = 0
    monitor: str = "metric"
    min_delta: float = 0.0
    min_epochs: int = 0
    schedule: str = "plateau"
    warmup_epochs: int = 0
    lr_end_factor: float = 0.0
    lr_base_batch: int = 0
    bn_recalibrate: int = 0


# fields added after checkpoints were first written: a checkpoint without them was written with
# these values (so the study's interrupted stages still resume)
_ADDED_DEFAULTS = {f: getattr(TrainConfig, f) for f in (
    "val_fraction", "patience", "monitor", "min_delta", "min_epochs", "schedule", "warmup_epochs",
    "lr_end_factor", "lr_base_batch", "bn_recalibrate")}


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


def effective_lr(cfg: TrainConfig) -> float:
    """Peak learning rate: ``lr``, or ``lr · batch_size / lr_base_batch`` (linear scaling rule)."""
    if cfg.lr_base_batch > 0:
        return cfg.lr * cfg.batch_size / cfg.lr_base_batch
    return cfg.lr


def learning_rate(cfg: TrainConfig, steps_per_epoch: int):
    """The rate SGD/Adam is built with: a float (plateau) or an optax schedule of the step t.

    Cosine, with peak η = :func:`effective_lr`, W = warmup_epochs · steps_per_epoch warm-up steps,
    T = epochs · steps_per_epoch steps in all and η_end = lr_end_factor · η (optax's
    ``warmup_cosine_decay_schedule`` from 0)::

        η_t = η · t / W                                          for t < W
        η_t = η_end + (η − η_end) · ½ (1 + cos(π (t − W) / (T − W)))    for W ≤ t ≤ T, η_end after
    """
    lr = effective_lr(cfg)
    if cfg.schedule == "plateau":
        return lr
    if cfg.schedule != "cosine":
        raise ValueError(f"unknown schedule {cfg.schedule!r}; use plateau|cosine")
    total = max(1, cfg.epochs * steps_per_epoch)
    warm = min(cfg.warmup_epochs * steps_per_epoch, total - 1)
    return optax.warmup_cosine_decay_schedule(0.0, lr, warm, total, lr * cfg.lr_end_factor)


def make_optimizer(cfg: TrainConfig, steps_per_epoch: int) -> optax.GradientTransformationExtraArgs:
    """decay → SGD/Adam → reduce-on-plateau (fed the loss via ``update(..., value=loss)``).

    With ``schedule="cosine"``: decay → SGD/Adam with the schedule of :func:`learning_rate`, no
    plateau reduction.
    """
    lr = learning_rate(cfg, steps_per_epoch)
    if cfg.optimizer == "sgd":
        opt = optax.sgd(lr, momentum=cfg.momentum or None)
    elif cfg.optimizer == "adam":
        opt = optax.adam(lr)
    else:
        raise ValueError(f"unknown optimizer {cfg.optimizer!r}; use sgd|adam")
    if cfg.schedule == "cosine":
        return optax.chain(optax.add_decayed_weights(cfg.weight_decay), opt)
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


def stratified_shuffle_splits(labels: np.ndarray, n_splits: int = 10, test_size: float = 0.1,
                              seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n_splits`` independent (train_idx, test_idx) splits, each class split in proportion.

    Per class c with n_c members, round(test_size · n_c) (at least 1 when n_c > 1) go to test.
    """
    labels = np.asarray(labels)
    rng = np.random.default_rng(seed)
    splits = []
    for _ in range(n_splits):
        test = []
        for c in np.unique(labels):
            idx = np.flatnonzero(labels == c)
            k = int(round(test_size * len(idx)))
            k = max(k, 1) if len(idx) > 1 else 0
            test.append(rng.permutation(idx)[:k])
        test = np.sort(np.concatenate(test))
        train = np.setdiff1d(np.arange(len(labels)), test)
        splits.append((train, test))
    return splits


def validation_split(strata: np.ndarray, cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """(train_idx, val_idx) of ``fit``'s validation: one stratified split of share
    ``cfg.val_fraction`` of the (n,) ``strata``, seeded by ``cfg.seed``."""
    return stratified_shuffle_splits(strata, 1, cfg.val_fraction, seed=cfg.seed)[0]


class EarlyStop(NamedTuple):
    """Early-stopping state after an epoch: best monitored value, its epoch (1-based; 0 = none
    yet) and the number of epochs since it (``bad``)."""

    best: float = math.nan
    best_epoch: int = 0
    bad: int = 0


def early_stop_update(es: EarlyStop, value: float, epoch: int, cfg: TrainConfig
                      ) -> tuple[EarlyStop, bool, bool]:
    """Fold epoch ``epoch``'s (1-based) monitored ``value`` into ``es``.

    Improvement: ``value > best + min_delta`` (monitor "metric") or ``value < best − min_delta``
    ("loss"); the first epoch always improves. Stop when ``patience > 0``, ``bad ≥ patience``
    and ``epoch ≥ min_epochs``.
    Returns ``(es, improved, stop)``.
    """
    if cfg.monitor not in ("metric", "loss"):
        raise ValueError(f"unknown monitor {cfg.monitor!r}; use metric|loss")
    sign = 1.0 if cfg.monitor == "metric" else -1.0
    improved = (es.best_epoch == 0 or (math.isnan(es.best) and not math.isnan(value))
                or sign * (value - es.best) > cfg.min_delta)
    es = EarlyStop(value, epoch, 0) if improved else es._replace(bad=es.bad + 1)
    return es, improved, cfg.patience > 0 and es.bad >= cfg.patience and epoch >= cfg.min_epochs


def hard_dice(masks: np.ndarray, prob: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """(n,) per-image Dice (2|A∩B| + 1)/(|A| + |B| + 1) of ``prob > threshold`` vs ``masks > 0``,
    both (n, H, W) (smoothing 1: an empty mask predicted empty scores 1)."""
    t = np.asarray(masks) > 0
    p = np.asarray(prob) > threshold
    inter = np.sum(p & t, axis=(1, 2))
    return (2 * inter + 1.0) / (np.sum(t, axis=(1, 2)) + np.sum(p, axis=(1, 2)) + 1.0)


def evaluate(model, variables, images: np.ndarray, targets: np.ndarray, loss: str) -> dict:
    """Eval-mode loss and metric on (n, S, S) uint8 ``images``.

    targets: (n,) classes 0..4 (``loss="ce"``: metric = accuracy) or (n, S, S) {0,1} masks
    (metric = mean :func:`hard_dice`). Returns ``{"loss": float, "metric": float}``.
    """
    out = predict(model, variables, images)
    if loss == "ce":
        return {"loss": float(cross_entropy_loss(jnp.asarray(out), jnp.asarray(targets))),
                "metric": float(np.mean(out.argmax(axis=1) == targets))}
    val = segmentation_loss(loss, jnp.asarray(targets, jnp.float32), jnp.asarray(out))
    # σ(logit) > 0.5 ⇔ logit > 0, without overflow in exp
    return {"loss": float(val), "metric": float(np.mean(hard_dice(targets, out, threshold=0.0)))}


def _inputs(model, images_u8: jax.Array) -> jax.Array:
    return preprocess_batch(images_u8.astype(jnp.float32) / 255.0, model.config.input)


def recalibrate_bn(model, variables, images_u8: np.ndarray, batch_size: int, n_batches: int,
                   seed: int = 0) -> dict:
    """``variables`` with every BatchNorm's running statistics recomputed for its weights.

    "Precise BN" (Wu & Johnson 2021): for each layer, mean μ̂ = (1/K) Σ_k μ_k and variance
    σ̂² = (1/K) Σ_k σ²_k over K = ``n_batches`` batches of ``batch_size`` training images (drawn
    without replacement, cycling through fresh permutations), where μ_k, σ²_k are the batch
    statistics that training-mode BN uses on batch k — read off a momentum-0 copy of ``model``,
    with the eval-time inputs (no flip). With one batch holding every image once, eval mode then
    computes exactly what training mode computes on that batch.

    Args:
      model: a Classifier or UNet (anything with a ``config.bn_momentum``).
      variables: ``{"params", "batch_stats"}``; returned unchanged without batch statistics.
      images_u8: (n, S, S) uint8 training images.
    Returns:
      ``{"params": variables["params"], "batch_stats": recomputed}``.
    """
    if not variables.get("batch_stats") or n_batches <= 0:
        return variables
    stats_of = _batch_stats_fn(type(model)(dataclasses.replace(model.config, bn_momentum=0.0)))
    rng = np.random.default_rng([seed, 7919])
    need = n_batches * batch_size
    order = np.concatenate([rng.permutation(len(images_u8))
                            for _ in range(-(-need // len(images_u8)))])[:need]
    total = None
    for b in order.reshape(n_batches, batch_size):
        s = stats_of(variables, jnp.asarray(images_u8[b]))
        total = s if total is None else jax.tree.map(jnp.add, total, s)
    return {"params": variables["params"],
            "batch_stats": jax.tree.map(lambda t: t / n_batches, total)}


@functools.lru_cache(maxsize=16)
def _batch_stats_fn(model):
    return jax.jit(lambda v, x: model.apply(v, _inputs(model, x), train=True,
                                            mutable=["batch_stats"])[1]["batch_stats"])


def make_train_step(model, cfg: TrainConfig, steps_per_epoch: int, segmentation: bool):
    """Jitted ``(state, images_u8 (B,S,S), targets, key) -> (state, loss)``.

    targets: (B,) class indices 0..4 (classifier) or (B, S, S) {0,1} masks (U-Net). Cached on
    (model, the cfg fields the step depends on, steps_per_epoch, segmentation), so folds and
    resumes with the same shapes reuse one compiled step.
    """
    key = dataclasses.replace(cfg, seed=0, val_fraction=0.0, patience=0, monitor="metric",
                              min_delta=0.0, min_epochs=0)
    if cfg.schedule == "plateau":  # the cosine schedule's length depends on epochs
        key = dataclasses.replace(key, epochs=0)
    return _train_step(model, key, steps_per_epoch, segmentation)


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


def _step_of(blob) -> int:
    return int((blob["state"] if isinstance(blob, dict) else blob).step)


def _save_checkpoint(ckpt_dir: Path, blob, progress: dict) -> None:
    """``blob``: the TrainState, or ``{"state", "best"}`` with validation (one file, so the best
    weights and the state cannot come apart)."""
    # state first, progress second, each replaced atomically; a kill between the two leaves a
    # state one epoch ahead of progress.json, which _load_checkpoint detects by the step count
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    payload = serialization.to_bytes(jax.device_get(blob))
    progress = {**progress, "step": _step_of(blob)}
    for name, data, mode in (("state.msgpack", payload, "wb"),
                             ("progress.json", json.dumps(progress), "w")):
        tmp = ckpt_dir / (name + ".tmp")
        with open(tmp, mode) as f:
            f.write(data)
        os.replace(tmp, ckpt_dir / name)


def _load_checkpoint(ckpt_dir: Path, template):
    sf, pf = ckpt_dir / "state.msgpack", ckpt_dir / "progress.json"
    if not (sf.is_file() and pf.is_file()):
        return None
    state = serialization.from_bytes(template, sf.read_bytes())
    progress = json.loads(pf.read_text())
    if "step" in progress and _step_of(state) != progress["step"]:
        raise RuntimeError(f"{ckpt_dir}: state.msgpack (step {_step_of(state)}) and progress.json "
                           f"(step {progress['step']}) disagree (interrupted while saving); delete "
                           "the directory to restart training")
    return jax.tree.map(jnp.asarray, state), progress


def run_fingerprint(model, images: np.ndarray, targets: np.ndarray, labels: np.ndarray,
                    cfg: TrainConfig) -> dict:
    """What a resume must match: the training config (all fields but ``epochs``, which a resume
    may extend under the plateau schedule; the cosine schedule's length is ``epochs``, so there it
    must match too), sha256 of the model definition, and sha256 of the training data (images,
    targets, sampler labels: bytes, dtype and shape)."""
    def digest(*arrays) -> str:
        h = hashlib.sha256()
        for a in arrays:
            a = np.ascontiguousarray(a)
            h.update(f"{a.dtype}{a.shape}".encode())
            h.update(a.tobytes())
        return h.hexdigest()[:16]

    tc = dataclasses.asdict(cfg)
    if cfg.schedule == "plateau":
        tc.pop("epochs")
    return {"train_config": tc,
            "model": _model_hash(model),
            "data": digest(images, targets, labels)}


def _model_hash(model) -> str:
    return hashlib.sha256(_model_text(model).encode()).hexdigest()[:16]


def _model_text(model) -> str:
    """``repr(model)`` as the code before ``ClassifierConfig.bilinear_scale`` printed it wherever
    the field gives that code's model (pooling other than bilinear, or a gain of 1), so that
    checkpoints written then still resume; other models print the field."""
    text, c = repr(model), getattr(model, "config", None)
    scale = getattr(c, "bilinear_scale", None)
    if scale is not None and (c.pooling != "bilinear" or scale == 1.0):
        text = text.replace(f", bilinear_scale={scale!r}", "")
    return text


def _scale_one_model_hash(model) -> str | None:
    """The model hash of ``model`` at ``bilinear_scale`` 1 (the gain before it was 8) where it is a
    bilinear classifier at another gain, else None: names the cause of a refused resume."""
    c = getattr(model, "config", None)
    if getattr(c, "pooling", None) != "bilinear" or getattr(c, "bilinear_scale", 1.0) == 1.0:
        return None
    return _model_hash(model.clone(config=dataclasses.replace(c, bilinear_scale=1.0)))


def _check_fingerprint(ckpt_dir: Path, progress: dict, want: dict,
                       scale_one_hash: str | None = None) -> None:
    have = progress.get("fingerprint")
    if have is None:
        raise CheckpointMismatch(f"{ckpt_dir}: checkpoint has no run fingerprint (written by an "
                                 "older jaxus); delete it or start fresh (--fresh)")
    diffs = []
    for k, v in want["train_config"].items():
        old = have["train_config"].get(k, _ADDED_DEFAULTS.get(k))
        if old != v:
            diffs.append(f"{k} {old!r} != {v!r}")
    if have.get("model") != want["model"]:
        legacy = scale_one_hash is not None and have.get("model") == scale_one_hash
        diffs.append("model differs" if not legacy else
                     "model differs: the checkpoint's is this bilinear model at bilinear_scale 1, "
                     "the default before it became 8; pass --bilinear-scale 1 to resume it")
    if have.get("data") != want["data"]:
        diffs.append("data differs")
    if diffs:
        raise CheckpointMismatch(f"{ckpt_dir}: checkpoint was written by another run ("
                                 + "; ".join(diffs) + "); delete it or start fresh (--fresh)")


def _strata(labels: np.ndarray, targets: np.ndarray, segmentation: bool) -> np.ndarray:
    """(n,) classes for the validation split: 1-D labels, else empty/non-empty mask."""
    if labels.ndim == 1 or not segmentation:
        return labels
    return targets.reshape(len(targets), -1).any(axis=1).astype(np.int32)


def _host_copy(variables):
    # a copy on the host: the jitted step donates the state's buffers
    return jax.tree.map(lambda x: np.array(x, copy=True), jax.device_get(variables))


def fit(model, images: np.ndarray, targets: np.ndarray, cfg: TrainConfig, *,
        labels: np.ndarray | None = None, variables=None, ckpt_dir=None, progress: bool = True,
        desc: str = "train", fresh: bool = False):
    """Train ``model`` and return ``(variables, history)``.

    Args:
      model: ``Classifier`` (targets: (n,) grades 1..5) or ``UNet`` (targets: (n, S, S) masks).
      images: (n, S, S) uint8.
      labels: (n,) used by the balanced sampler and to stratify the validation split (default:
        ``targets`` for a classifier; a U-Net without labels is stratified by empty mask).
      variables: initial variables (default: ``init_variables(model, cfg.seed)``).
      ckpt_dir: if given, a checkpoint is written after every epoch and training resumes from it
        when it was written by the same run (:func:`run_fingerprint`: config but epochs, model,
        data); a checkpoint of another run raises :class:`CheckpointMismatch`. With validation
        it also holds the best epoch's weights and the early-stopping state, so a resumed run
        gives the numbers of an uninterrupted one.
      fresh: ignore (overwrite) an existing checkpoint in ``ckpt_dir``.
    Returns:
      variables ``{"params", "batch_stats"}`` (with ``val_fraction > 0``: the best epoch's) and
      history ``{"loss": [epoch-mean training losses]}``; with validation also ``val_loss`` and
      ``val_metric`` per epoch and ``val``: {metric, monitor, best_epoch (1-based), best,
      epochs_run, stopped_early, n_train, n_val}.
    """
    segmentation = targets.ndim == 3
    if not segmentation:
        targets = np.asarray(targets, np.int32) - 1  # grades 1..5 -> classes 0..4
    labels = targets if labels is None else np.asarray(labels)
    fingerprint = run_fingerprint(model, images, targets, labels, cfg)
    validate = cfg.val_fraction > 0
    if cfg.patience > 0 and not validate:
        raise ValueError("early stopping (patience > 0) needs a validation split (val_fraction > 0)")
    if cfg.monitor not in ("metric", "loss"):
        raise ValueError(f"unknown monitor {cfg.monitor!r}; use metric|loss")
    if validate:
        tr, va = validation_split(_strata(labels, targets, segmentation), cfg)
        if len(va) == 0 or len(tr) == 0:
            raise ValueError(f"val_fraction {cfg.val_fraction} leaves {len(tr)} training and "
                             f"{len(va)} validation images of {len(images)}")
        images, targets, labels, val_images, val_targets = (
            images[tr], targets[tr], labels[tr], images[va], targets[va])
    steps = max(1, math.ceil(len(images) / cfg.batch_size))
    tx = make_optimizer(cfg, steps)
    key = jax.random.key(cfg.seed)
    if variables is None:
        variables = init_variables(model, cfg.seed)
    state = TrainState(variables["params"], variables.get("batch_stats", {}),
                       tx.init(variables["params"]), jnp.zeros((), jnp.int32))
    history: dict[str, Any] = {"loss": []}
    es, best, stopped = EarlyStop(), None, False
    if validate:
        history.update(val_loss=[], val_metric=[])
        best = _host_copy({"params": state.params, "batch_stats": state.batch_stats})
    start = 0
    ckpt_dir = None if ckpt_dir is None else Path(ckpt_dir)
    if ckpt_dir is not None and not fresh:
        pf = ckpt_dir / "progress.json"
        if pf.is_file():
            _check_fingerprint(ckpt_dir, json.loads(pf.read_text()), fingerprint,
                               _scale_one_model_hash(model))
        restored = _load_checkpoint(ckpt_dir, {"state": state, "best": best} if validate else state)
        if restored is not None:
            blob, prog = restored
            start, history = prog["epoch"], prog["history"]
            state = blob["state"] if validate else blob
            if validate:
                best = _host_copy(blob["best"])
                es, stopped = EarlyStop(**prog["early_stop"]), prog["stopped"]
    step_fn = make_train_step(model, cfg, steps, segmentation)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.epochs * steps, initial=start * steps, desc=desc, unit="step")
    flip_key = jax.random.fold_in(key, 2)
    for epoch in range(start, cfg.epochs):
        if stopped:
            break
        losses = []
        for b in epoch_indices(labels, cfg, epoch):
            k = jax.random.fold_in(flip_key, int(epoch * steps + len(losses)))
            state, loss = step_fn(state, jnp.asarray(images[b]), jnp.asarray(targets[b]), k)
            losses.append(loss)
            if bar is not None:
                bar.update(1)
        history["loss"].append(float(jnp.mean(jnp.stack(losses))))
        post = dict(epoch=epoch + 1, loss=f"{history['loss'][-1]:.4f}")
        if validate:
            current = {"params": state.params, "batch_stats": state.batch_stats}
            current = recalibrate_bn(model, current, images, cfg.batch_size, cfg.bn_recalibrate,
                                     cfg.seed + epoch + 1)
            ev = evaluate(model, current, val_images, val_targets, cfg.loss)
            history["val_loss"].append(ev["loss"])
            history["val_metric"].append(ev["metric"])
            es, improved, stopped = early_stop_update(es, ev[cfg.monitor], epoch + 1, cfg)
            if improved:
                best = _host_copy(current)
            history["val"] = {"metric": "dice" if segmentation else "accuracy",
                              "monitor": cfg.monitor, "best_epoch": es.best_epoch,
                              "best": es.best, "epochs_run": epoch + 1, "stopped_early": stopped,
                              "n_train": len(images), "n_val": len(val_images)}
            post.update(val=f"{ev['metric']:.4f}", best=es.best_epoch)
        if bar is not None:
            bar.set_postfix(**post)
        if ckpt_dir is not None:
            prog = {"epoch": epoch + 1, "history": history,
                    "train_config": dataclasses.asdict(cfg), "fingerprint": fingerprint}
            if validate:
                prog.update(early_stop=es._asdict(), stopped=stopped)
            _save_checkpoint(ckpt_dir, {"state": state, "best": best} if validate else state,
                             prog)
    if bar is not None:
        bar.close()
    if validate:
        return jax.tree.map(jnp.asarray, best), history
    final = {"params": state.params, "batch_stats": state.batch_stats}
    final = recalibrate_bn(model, final, images, cfg.batch_size, cfg.bn_recalibrate, cfg.seed)
    return final, history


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
