"""The IQE subcommands of ``jaxus`` (a thin shell: argument parsing, files, printing).

``jaxus train-iqe``, ``jaxus eval-iqe``, ``jaxus score`` and ``jaxus pack-iqe-data``; registered in
``jaxus/cli.py`` by :func:`add_subcommands`.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

__all__ = ["add_subcommands"]


def _model_args(p) -> None:
    p.add_argument("--size", type=int, default=224, help="model input side (default 224)")
    p.add_argument("--channels", type=int, choices=[1, 3], default=3,
                   help="input channels: gray replicated to 3 (USQNet default) or 1")
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32",
                   help="compute dtype (parameters stay float32)")
    p.add_argument("--stages", default="3,4,6,3", help="ResNet bottleneck blocks per stage")
    p.add_argument("--width", type=int, default=64, help="ResNet stem width")
    p.add_argument("--bilinear-scale", type=float, default=None, metavar="S",
                   help="RN50+BP: norm of the bilinear feature (default 8; 1: the plain L2 norm "
                        "of jaxus before this option)")
    p.add_argument("--unet-width", type=int, default=64, help="U-Net first-level filters")
    p.add_argument("--unet-depth", type=int, default=4, help="U-Net down-samplings")
    p.add_argument("--epochs", type=int, default=100)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=None, help="default 5e-3 (SGD) / 1e-3 (U-Net Adam)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    g = p.add_argument_group("convergence (off by default: the recipe as it is)")
    g.add_argument("--val-fraction", type=float, default=None,
                   help="hold out this stratified share of the training data, validated every "
                        "epoch; the best epoch's weights are kept")
    g.add_argument("--patience", type=int, default=None,
                   help="stop after this many epochs without a better validation value")
    g.add_argument("--monitor", choices=["metric", "loss"], default=None,
                   help="early-stopping value: metric (accuracy | Dice; default) or val loss")
    g.add_argument("--min-delta", type=float, default=None, help="smallest improvement (0)")
    g.add_argument("--min-epochs", type=int, default=None, help="never stop before (0)")
    g.add_argument("--schedule", choices=["plateau", "cosine"], default=None,
                   help="plateau (the recipe) or linear warm-up + cosine decay over --epochs")
    g.add_argument("--warmup-epochs", type=int, default=None, help="cosine warm-up epochs (0)")
    g.add_argument("--bn-recalibrate", type=int, default=None, metavar="K",
                   help="recompute the BatchNorm running statistics of every validated and "
                        "returned weight set from K training batches (0: keep the running "
                        "averages; they lag the weights at a high rate)")
    g.add_argument("--lr-scale", choices=["none", "linear"], default="none",
                   help="linear: lr x batch-size / 16 (the recipe's batch)")


def add_subcommands(sub) -> None:
    p = sub.add_parser("train-iqe", help="train an image-quality estimator on a dataset folder")
    p.add_argument("--data", required=True, help="dataset ROOT (manifest or class folders) or .npz")
    p.add_argument("--kind", required=True,
                   choices=["classifier-ssop", "classifier-bilinear", "unet"])
    p.add_argument("--out", required=True, help="estimator directory (checkpoint kept inside)")
    p.add_argument("--loss", choices=["djb", "dc", "ji", "bce"], default="djb",
                   help="U-Net loss (classifiers use cross-entropy)")
    p.add_argument("--split", choices=["train", "all"], default="train",
                   help="train on the manifest's train split (default) or on every image")
    p.add_argument("--fresh", action="store_true",
                   help="start over, overwriting OUT/checkpoint (a checkpoint of another run "
                        "is otherwise refused)")
    _model_args(p)
    p.set_defaults(func=_train)

    p = sub.add_parser("eval-iqe", help="k-fold cross-validation: the paper's Tables I and II")
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True, help="folder for table1/2 .md/.csv and folds.json")
    p.add_argument("--folds", type=int, default=10)
    p.add_argument("--test-size", type=float, default=0.1)
    p.add_argument("--configs", default="bilinear,ssop,dc,djb",
                   help="comma list of bilinear, ssop (Table I), dc, djb (Table II)")
    p.add_argument("--fresh", action="store_true",
                   help="start over, overwriting OUT/folds.json (by default a CV cut short goes "
                        "on after its last finished fold; the results of another CV there are "
                        "refused)")
    _model_args(p)
    p.set_defaults(func=_eval)

    p = sub.add_parser("score", help="print the quality q in [0, 1] of each image")
    p.add_argument("--model", required=True, help="estimator directory from train-iqe")
    p.add_argument("images", nargs="+")
    p.add_argument("--expectation", action="store_true",
                   help="classifier: expected grade instead of argmax")
    p.add_argument("--force", type=float, default=None, help="measured normal force (N)")
    p.add_argument("--f-min", type=float, default=None, help="contact minimum (N): q=0 below")
    p.set_defaults(func=_score)

    p = sub.add_parser("pack-iqe-data", help="pack a dataset into one .npz (no OpenCV needed)")
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--size", type=int, default=224)
    p.set_defaults(func=_pack)


def _overrides(args, kind: str) -> dict:
    from jaxus.iqe_flax.transforms import InputConfig

    inp = InputConfig(size=args.size) if args.channels == 3 else InputConfig(
        size=args.size, channels=1, mean=(0.449,), std=(0.226,))
    if kind == "unet":
        return dict(width=args.unet_width, depth=args.unet_depth, dtype=args.dtype, input=inp)
    over = dict(stage_sizes=tuple(int(s) for s in args.stages.split(",")), width=args.width,
                dtype=args.dtype, input=inp)
    if getattr(args, "bilinear_scale", None) is not None:
        over["bilinear_scale"] = args.bilinear_scale
    return over


def _train_overrides(args) -> dict:
    d = dict(epochs=args.epochs, batch_size=args.batch_size, seed=args.seed)
    for name in ("lr", "val_fraction", "patience", "monitor", "min_delta", "min_epochs",
                 "schedule", "warmup_epochs", "bn_recalibrate"):
        if getattr(args, name) is not None:
            d[name] = getattr(args, name)
    if args.lr_scale == "linear":
        d["lr_base_batch"] = 16
    return d


def _machine() -> dict:
    import jax

    return {"platform": platform.platform(), "python": platform.python_version(),
            "jax": jax.__version__, "devices": [str(d) for d in jax.devices()]}


def _train(args) -> int:
    import numpy as np

    from jaxus.iqe_flax import data, estimator, train

    arrays = data.load(args.data, size=args.size, progress=not args.no_progress,
                       masks=True if args.kind == "unet" else False)
    if args.split == "train" and np.any(arrays.split == "train"):
        arrays = arrays.subset(np.flatnonzero(arrays.split == "train"))
    if args.bilinear_scale is not None and args.kind != "classifier-bilinear":
        raise ValueError(f"--bilinear-scale is RN50+BP's feature norm: it needs --kind "
                         f"classifier-bilinear, not {args.kind}")
    over = _overrides(args, args.kind)
    if args.kind == "unet":
        over["area_ref"] = train.reference_area(arrays.masks)
        tcfg = train.default_train_config("unet", loss=args.loss, **_train_overrides(args))
        targets = arrays.masks
    else:
        tcfg = train.default_train_config(args.kind, **_train_overrides(args))
        targets = arrays.grades
    config = estimator.default_config(args.kind, **over)
    model = estimator.build_model(args.kind, config)
    t0 = time.perf_counter()
    variables, hist = train.fit(model, arrays.images, targets, tcfg,
                                ckpt_dir=Path(args.out) / "checkpoint", fresh=args.fresh,
                                progress=not args.no_progress, desc=f"train {args.kind}")
    estimator.save_estimator(args.out, args.kind, config, variables,
                             train_config=dataclasses.asdict(tcfg), history=hist,
                             n_images=len(arrays), data=str(args.data),
                             seconds=time.perf_counter() - t0, machine=_machine())
    val = hist.get("val")
    kept = (f"; kept epoch {val['best_epoch']} of {val['epochs_run']}, validation {val['metric']} "
            f"{hist['val_metric'][val['best_epoch'] - 1]:.4f}" if val else "")
    print(f"saved {args.kind} to {args.out} (final loss {hist['loss'][-1]:.4f}{kept})")
    return 0


def _eval(args) -> int:
    from jaxus.iqe_flax import cv, data

    configs = tuple(c.strip() for c in args.configs.split(",") if c.strip())
    unknown = set(configs) - set(cv.CV_CONFIGS)
    if unknown:
        print(f"unknown --configs {sorted(unknown)}; use {list(cv.CV_CONFIGS)}", file=sys.stderr)
        return 2
    if args.bilinear_scale is not None and "bilinear" not in configs:
        print("eval-iqe: --bilinear-scale is RN50+BP's feature norm: it needs 'bilinear' in "
              f"--configs (got {','.join(configs)})", file=sys.stderr)
        return 2
    need_masks = any(cv.CV_CONFIGS[c][0] == "unet" for c in configs)
    t0 = time.perf_counter()
    arrays = data.load(args.data, size=args.size, masks=need_masks,
                       progress=not args.no_progress)
    mo = _overrides(args, "classifier-ssop")
    mo["unet"] = {k: v for k, v in _overrides(args, "unet").items() if k in ("width", "depth")}
    def stamp(res):
        res["wall_s"] = time.perf_counter() - t0
        res["machine"] = _machine()
        res["command"] = " ".join(sys.argv)
        paths = cv.write_tables(res, args.out)
        if any(t and "val_metric" in t[0] for t in res["training"].values()):
            paths["curves"] = cv.plot_curves(res, Path(args.out) / "val_curves.png")
        return paths

    previous = None
    stored = Path(args.out) / "folds.json"
    if stored.is_file() and not args.fresh:
        try:
            previous = json.loads(stored.read_text())
        except (OSError, ValueError) as e:
            print(f"eval-iqe: {stored} is unreadable ({e}); use --fresh to start over",
                  file=sys.stderr)
            return 2
    try:
        res = cv.run_cv(arrays, folds=args.folds, configs=configs, model_overrides=mo,
                        train_overrides=_train_overrides(args), test_size=args.test_size,
                        seed=args.seed, progress=not args.no_progress, on_fold=stamp,
                        resume=previous)
    except cv.ResumeMismatch as e:
        print(f"eval-iqe: {stored}: {e}", file=sys.stderr)
        return 2
    paths = stamp(res)
    for name in ("table1", "table2"):
        if name in paths:
            print(f"\n{name} ({paths[name]}):\n{paths[name].read_text()}")
    if "curves" in paths:
        print(f"validation curves: {paths['curves']}")
    print(f"wall time {res['wall_s']:.1f} s")
    return 0


def _score(args) -> int:
    import jax
    import numpy as np

    from jaxus.iqe_flax import data
    from jaxus.iqe_flax.estimator import load_estimator
    from jaxus.iqe_flax.score import make_qc, make_qs, qc_with_force

    model, variables, meta = load_estimator(args.model)
    if meta["kind"] == "unet":
        q = make_qs(model, variables)
    else:
        q = make_qc(model, variables, expectation=args.expectation)
    q = jax.jit(q)
    for path in args.images:
        img = data.read_image(path).astype(np.float32) / 255.0
        val = q(img)
        if args.force is not None and args.f_min is not None:
            val = qc_with_force(val, args.force, args.f_min)
        print(f"{path}\t{float(val):.4f}")
    return 0


def _pack(args) -> int:
    from jaxus.iqe_flax import data

    out = data.pack(args.data, args.out, size=args.size)
    print(f"wrote {out} ({out.stat().st_size / 2**20:.1f} MiB)")
    return 0


