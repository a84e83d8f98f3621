"""k-fold cross-validation of the IQEs and the paper's Tables I and II (Markdown + CSV).

Folds: stratified shuffle splits by grade (test share 0.1, 10 folds; the authors' USQNet code).
Each fold trains every configuration from scratch on the fold's training part and evaluates on its
test part; the tables give mean ± SD (sample SD, ddof = 1) over folds, in percent.

Table I (classifiers, "ssop" = RN50+SSoP vs "bilinear" = RN50+BP), per grade 1..5:
precision = TP/(TP+FP), recall = TP/(TP+FN), accuracy = one-vs-rest (TP+TN)/N; the "Avg." row has
the macro-averaged precision and recall and the overall accuracy (fraction correctly classified).
(The paper's per-class "accuracy" is numerically (P+R)/2 in every row; it does not define it.)

Table II (U-Net, "dc" = trained with L_DC vs "djb" = L_DJB), mask = probability > 0.5:
P, R and F1 from the pixel counts pooled over the fold's test images; Dice and IoU per image,
(2|A∩B| + 1)/(|A| + |B| + 1) and (|A∩B| + 1)/(|A∪B| + 1), averaged over the test images.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import time
from pathlib import Path

import jax
import numpy as np

from jaxus.iqe_flax.estimator import build_model, default_config
from jaxus.iqe_flax.train import (
    default_train_config,
    fit,
    hard_dice,
    predict,
    stratified_shuffle_splits,
)

__all__ = [
    "CV_CONFIGS",
    "stratified_shuffle_splits",
    "classification_metrics",
    "segmentation_metrics",
    "run_cv",
    "summarise",
    "table1",
    "table2",
    "write_tables",
    "training_summary",
    "plot_curves",
]

# name -> (estimator kind, training loss)
CV_CONFIGS = {
    "bilinear": ("classifier-bilinear", "ce"),
    "ssop": ("classifier-ssop", "ce"),
    "dc": ("unet", "dc"),
    "djb": ("unet", "djb"),
}


class ResumeMismatch(ValueError):
    """A previous CV result that this CV cannot continue (other settings, models or data)."""


def data_fingerprint(arrays) -> str:
    """sha256 of the images, grades and (if any) masks: what the folds are cut from."""
    h = hashlib.sha256()
    for a in (arrays.images, arrays.grades, arrays.masks):
        if a is not None:
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _model_and_train_config(name: str, model_overrides: dict, train_overrides: dict, seed: int):
    """(kind, model config, TrainConfig) of CV configuration ``name``, as every fold builds it."""
    kind, loss = CV_CONFIGS[name]
    mo = dict(model_overrides)
    if kind == "unet":
        mo = {k: v for k, v in mo.items() if k in ("dtype", "input", "bn_momentum")}
        mo.update(model_overrides.get("unet", {}))
    else:
        mo.pop("unet", None)
    tcfg = default_train_config(kind, **{**train_overrides, "loss": loss, "seed": seed})
    return kind, default_config(kind, **mo), tcfg


def _resume_from(res: dict, previous: dict) -> int:
    """Copy ``previous``'s finished folds into ``res``; returns their number."""
    new = json.loads(json.dumps(res["config"]))  # as the stored one went through JSON
    old = previous.get("config", {})
    if "effective" not in old:
        raise ResumeMismatch(
            "the results there were written before folds.json recorded each model's full "
            "settings, so a changed default (e.g. bilinear_scale) cannot be ruled out; start over "
            "with --fresh or give another --out")
    keys = [k for k in new if k != "folds_done"]
    differ = [k for k in keys if old.get(k) != new[k]]
    if differ:
        raise ResumeMismatch(
            "the results there are of another cross-validation (differs in "
            f"{', '.join(differ)}); start over with --fresh or give another --out")
    done = int(old.get("folds_done", 0))
    for part in ("folds", "seconds", "training"):
        res[part] = {n: list(previous[part][n][:done]) for n in res[part]}
    res["config"]["folds_done"] = done
    return done


def classification_metrics(y_true: np.ndarray, y_pred: np.ndarray, k: int = 5) -> dict:
    """Per-class precision/recall/one-vs-rest accuracy (classes 1..k) and the averages.

    Returns ``{"1": {"precision", "recall", "accuracy"}, ..., "avg": {...}}`` in [0, 1]; a class
    never predicted has precision 0 (and never present: recall 0).
    """
    y_true, y_pred = np.asarray(y_true), np.asarray(y_pred)
    out = {}
    for c in range(1, k + 1):
        tp = np.sum((y_pred == c) & (y_true == c))
        fp = np.sum((y_pred == c) & (y_true != c))
        fn = np.sum((y_pred != c) & (y_true == c))
        out[str(c)] = {
            "precision": float(tp / (tp + fp)) if tp + fp else 0.0,
            "recall": float(tp / (tp + fn)) if tp + fn else 0.0,
            "accuracy": float(np.mean((y_pred == c) == (y_true == c))),
        }
    out["avg"] = {
        "precision": float(np.mean([out[str(c)]["precision"] for c in range(1, k + 1)])),
        "recall": float(np.mean([out[str(c)]["recall"] for c in range(1, k + 1)])),
        "accuracy": float(np.mean(y_pred == y_true)),
    }
    return out


def segmentation_metrics(masks: np.ndarray, prob: np.ndarray, threshold: float = 0.5) -> dict:
    """P, R, F1 (pooled pixels) and per-image-mean Dice and IoU of ``prob > threshold``.

    Args:
      masks: (n, H, W) {0, 1} ground truth; prob: (n, H, W) predicted probabilities.
    """
    t = np.asarray(masks) > 0
    p = np.asarray(prob) > threshold
    tp, fp, fn = np.sum(p & t), np.sum(p & ~t), np.sum(~p & t)
    prec = tp / (tp + fp) if tp + fp else 0.0
    rec = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
    inter = np.sum(p & t, axis=(1, 2))
    st, sp = np.sum(t, axis=(1, 2)), np.sum(p, axis=(1, 2))
    dice = hard_dice(t, p)
    iou = (inter + 1.0) / (st + sp - inter + 1.0)
    return {"P": float(prec), "R": float(rec), "F1": float(f1), "DC": float(dice.mean()),
            "IoU": float(iou.mean())}


def run_cv(arrays, folds: int = 10, configs=tuple(CV_CONFIGS), model_overrides=None,
           train_overrides=None, test_size: float = 0.1, seed: int = 0,
           progress: bool = True, log=print, on_fold=None, resume: dict | None = None) -> dict:
    """Cross-validate ``configs`` on ``arrays`` (:class:`jaxus.iqe_flax.data.Arrays`).

    Args:
      model_overrides: dict passed to :func:`default_config` for every model (e.g. tiny nets).
      train_overrides: dict passed to :func:`default_train_config` (e.g. ``epochs``).
      on_fold: called as ``on_fold(res)`` after every fold with the results so far (e.g. to write
        the tables incrementally, so a run cut short still leaves its finished folds).
      resume: the results (``folds.json``) of an interrupted run of the same CV: its finished
        folds are kept and the CV goes on from the next one (each fold trains from scratch with
        seed + fold, so the numbers are those of an uninterrupted run). A result of another CV
        (settings, models or data differ) raises :class:`ResumeMismatch`.
    Returns:
      ``{"folds": {name: [metrics per fold]}, "seconds": {name: [s per fold]}, "training": {name:
      [:func:`training_summary` per fold]}, "config": ...}``.
    """
    model_overrides = dict(model_overrides or {})
    train_overrides = dict(train_overrides or {})
    size = arrays.images.shape[1]
    splits = stratified_shuffle_splits(arrays.grades, folds, test_size, seed)
    res = {"folds": {n: [] for n in configs}, "seconds": {n: [] for n in configs},
           "training": {n: [] for n in configs}}
    res["config"] = {"folds": folds, "test_size": test_size, "seed": seed, "image_size": size,
                     "n_images": len(arrays), "model_overrides": _jsonable(model_overrides),
                     "train_overrides": train_overrides, "configs": list(configs),
                     "data_sha256": data_fingerprint(arrays), "folds_done": 0}
    # the settings every model is actually built and trained with, defaults included, so that a
    # resume by code with other defaults is refused (the overrides above are only what was asked)
    res["config"]["effective"] = {
        n: {"model": _jsonable(dataclasses.asdict(c)), "train": _jsonable(dataclasses.asdict(t))}
        for n in configs for _, c, t in [_model_and_train_config(n, model_overrides,
                                                                  train_overrides, seed)]}
    start = 0
    if resume is not None:
        start = _resume_from(res, resume)
        log(f"resuming after fold {start} of {folds} (folds.json of the same CV)")
    for f, (tr, te) in enumerate(splits):
        if f < start:
            continue
        for name in configs:
            kind, mcfg, tcfg = _model_and_train_config(name, model_overrides, train_overrides,
                                                       seed + f)
            model = build_model(kind, mcfg)
            t0 = time.perf_counter()
            if kind == "unet":
                if arrays.masks is None:
                    raise ValueError("segmentation CV needs masks in the dataset")
                # grades stratify the validation split (the unbalanced sampler uses only their count)
                v, hist = fit(model, arrays.images[tr], arrays.masks[tr], tcfg,
                              labels=arrays.grades[tr], progress=progress,
                              desc=f"fold {f + 1}/{folds} {name}")
                prob = jax.nn.sigmoid(predict(model, v, arrays.images[te]))
                m = segmentation_metrics(arrays.masks[te], np.asarray(prob))
            else:
                v, hist = fit(model, arrays.images[tr], arrays.grades[tr], tcfg,
                              progress=progress, desc=f"fold {f + 1}/{folds} {name}")
                pred = predict(model, v, arrays.images[te]).argmax(axis=1) + 1
                m = classification_metrics(arrays.grades[te], pred)
            dt = time.perf_counter() - t0
            res["folds"][name].append(m)
            res["seconds"][name].append(dt)
            res["training"][name].append(training_summary(hist))
            stop = res["training"][name][-1]
            extra = ""
            if "best_epoch" in stop:  # "best" is the monitored value: the metric or the loss
                extra = (f", best epoch {stop['best_epoch']}/{stop['epochs_run']} val "
                         f"{stop['metric']} {stop['best_val_metric']:.4f}")
                if stop["monitor"] == "loss":
                    extra += f", val loss {stop['best']:.4f}"
            log(f"fold {f + 1}/{folds} {name}: {json.dumps(m.get('avg', m))} ({dt:.1f} s{extra})")
        res["config"]["folds_done"] = f + 1
        if on_fold is not None:
            on_fold(res)
    return res


def training_summary(history: dict) -> dict:
    """One fold's training record for folds.json from :func:`fit`'s history.

    ``{"epochs_run", "loss": [per epoch]}``, and with validation ``"val_loss"``, ``"val_metric"``
    (per epoch), ``"metric"`` (accuracy | dice), ``"monitor"``, ``"best_epoch"`` (1-based),
    ``"best"`` (monitored value there), ``"best_val_metric"``, ``"stopped_early"``, ``"n_train"``,
    ``"n_val"``.
    """
    out = {"epochs_run": len(history["loss"]), "loss": list(history["loss"])}
    if "val" in history:
        out.update(history["val"], val_loss=list(history["val_loss"]),
                   val_metric=list(history["val_metric"]))
        out["best_val_metric"] = history["val_metric"][history["val"]["best_epoch"] - 1]
    return out


def plot_curves(res, path) -> Path:
    """Write a PNG of the per-epoch curves of every configuration (a column each) and fold (a
    line each): validation metric (top) and validation loss (bottom), the best epoch marked; the
    training loss alone where there was no validation. ``res``: :func:`run_cv`'s result or a
    ``folds.json`` path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not isinstance(res, dict):
        res = json.loads(Path(res).read_text())
    runs = {n: t for n, t in res.get("training", {}).items() if t}
    if not runs:
        raise ValueError("no training curves in this result (folds.json written before "
                         "eval-iqe recorded them?)")
    val = any("val_metric" in t[0] for t in runs.values())
    rows = (("val_metric", "validation {metric}"), ("val_loss", "validation loss")) if val else (
        ("loss", "training loss"),)
    ncol = max(1, len(runs))
    fig, axes = plt.subplots(len(rows), ncol, figsize=(3.6 * ncol, 2.8 * len(rows)),
                             squeeze=False)
    for c, (name, folds) in enumerate(runs.items()):
        for r, (key, label) in enumerate(rows):
            ax = axes[r][c]
            for f, t in enumerate(folds):
                y = t.get(key) or t["loss"]
                line, = ax.plot(np.arange(1, len(y) + 1), y, lw=1, label=f"fold {f + 1}")
                if "best_epoch" in t:
                    ax.plot(t["best_epoch"], y[t["best_epoch"] - 1], "o", ms=4,
                            color=line.get_color())
            ax.set_ylabel(label.format(metric=folds[0].get("metric", "")), fontsize=8)
            ax.grid(alpha=0.3)
        axes[0][c].set_title(f"{name} ({CV_CONFIGS[name][0]})", fontsize=9)
        axes[-1][c].set_xlabel("epoch")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def _jsonable(d):
    return json.loads(json.dumps(d, default=lambda o: dataclasses.asdict(o)))


def summarise(values) -> tuple[float, float]:
    """(mean, SD) in percent of fractions ``values``; SD with ddof = 1 (0 for a single fold)."""
    v = 100.0 * np.asarray(values, np.float64)
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0


def _fmt(ms):
    return f"{ms[0]:.1f} ± {ms[1]:.1f}"


def table1(res: dict) -> tuple[str, list[list]]:
    """Table I as (Markdown, CSV rows [method, score, metric, mean, sd])."""
    methods = [(n, lbl) for n, lbl in (("bilinear", "RN50+BP"), ("ssop", "RN50+SSoP"))
               if res["folds"].get(n)]
    metrics = ("precision", "recall", "accuracy")
    head = "| Score | " + " | ".join(f"{lbl} {m}" for _, lbl in methods for m in metrics) + " |"
    lines = [head, "|" + "---|" * (1 + len(methods) * len(metrics))]
    rows = []
    for row in ("1", "2", "3", "4", "5", "avg"):
        cells = []
        for n, lbl in methods:
            for m in metrics:
                ms = summarise([fold[row][m] for fold in res["folds"][n]])
                cells.append(_fmt(ms))
                rows.append([lbl, row, m, *ms])
        lines.append(f"| {'Avg.' if row == 'avg' else row} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n", rows


def table2(res: dict) -> tuple[str, list[list]]:
    """Table II as (Markdown, CSV rows [loss, metric, mean, sd])."""
    metrics = ("P", "R", "F1", "DC", "IoU")
    lines = ["| Loss | " + " | ".join(metrics) + " |", "|" + "---|" * (1 + len(metrics))]
    rows = []
    for n, lbl in (("dc", "L_DC"), ("djb", "L_DJB")):
        if not res["folds"].get(n):
            continue
        cells = []
        for m in metrics:
            ms = summarise([fold[m] for fold in res["folds"][n]])
            cells.append(_fmt(ms))
            rows.append([lbl, m, *ms])
        lines.append(f"| {lbl} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n", rows


def write_tables(res: dict, out_dir) -> dict[str, Path]:
    """Write table1/table2 ``.md`` and ``.csv``, ``folds.json`` (all per-fold numbers + config)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, fn, header in (("table1", table1, ["method", "score", "metric", "mean", "sd"]),
                             ("table2", table2, ["loss", "metric", "mean", "sd"])):
        md, rows = fn(res)
        if not rows:
            continue
        (out / f"{name}.md").write_text(md)
        with open(out / f"{name}.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(header)
            w.writerows(rows)
        paths[name] = out / f"{name}.md"
    (out / "folds.json").write_text(json.dumps(res, indent=1))
    paths["folds"] = out / "folds.json"
    return paths
