"""Issue 15: why RN50+BP underfits. Init diagnostics and a short training run of one classifier
config on a small simulated set, with the recipe of experiments/gpu_iqe_converge.sh (SGD, momentum
0.9, weight decay 5e-4, batch 64, lr 5e-3 x 64/16, 2 warm-up epochs + cosine, cross-entropy).

    python experiments/simulate_npz.py --n 320 --size 64 --out /tmp/ds64.npz
    python experiments/bp_scale_probe.py --data /tmp/ds64.npz --config bp_none --seed 0 --epochs 30

Configs: ssop, gap; bp_<gain>: RN50+BP with the unit-norm bilinear feature of the N-channel map
times a gain s (ClassifierConfig.bilinear_scale): bp_none s = 1 (the code before the option),
bp_sqrt_channels s = √N, bp_sqrt_dim s = N = √(N²) (unit-RMS components), bp_abs<s> a fixed s
(what matters for the head is s², see pooling.BilinearPool). Prints one JSON line:
init logit std (training-mode forward of one batch of 64), ||f||² of the head's input, the
gradient norms of the head kernel and of the backbone, the epoch-mean training losses, and the
validation accuracy (20 % stratified split) per epoch.
"""

from __future__ import annotations

import argparse
import json
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxus.iqe_flax import (
    ClassifierConfig,
    InputConfig,
    build_model,
    default_config,
    init_variables,
    train,
)
from jaxus.iqe_flax.losses import cross_entropy_loss


def make_model(name: str, stages, width: int, size: int):
    kw = dict(stage_sizes=stages, width=width, input=InputConfig(size=size))
    if name in ("ssop", "gap"):
        kind = "classifier-ssop"
        kw.update(ssop_channels=16, ssop_grid=4)
        return build_model(kind, ClassifierConfig(pooling=name, **kw))
    kind = "classifier-bilinear"
    n = 4 * width * 2 ** (len(stages) - 1)  # channels of the last stage: N, the feature is N²
    scale = name[3:]
    gain = {"none": 1.0, "sqrt_channels": n**0.5, "sqrt_dim": float(n)}.get(scale)
    kw.update(bilinear_scale=float(scale[3:]) if gain is None else gain)
    return build_model(kind, default_config(kind, **kw))


def init_diagnostics(model, variables, images, grades):
    x = train._inputs(model, jnp.asarray(images, jnp.float32))
    y = jnp.asarray(grades - 1)

    def loss_fn(params):
        feats = {}

        def grab(next_fun, args, kwargs, context):
            if context.module.name == "head" and context.method_name == "__call__":
                feats["f"] = args[0]
            return next_fun(*args, **kwargs)

        with nn.intercept_methods(grab):
            out, _ = model.apply({"params": params, "batch_stats": variables["batch_stats"]}, x,
                                 train=True, mutable=["batch_stats"])
        return cross_entropy_loss(out, y), (out, feats["f"])

    (loss, (logits, f)), g = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))(
        variables["params"])
    norm = lambda t: float(jnp.sqrt(sum(jnp.sum(jnp.square(a)) for a in jax.tree.leaves(t))))  # noqa: E731
    return {"init_loss": float(loss), "logit_std": float(jnp.std(logits)),
            "feat_dim": int(f.shape[-1]), "feat_sq_norm": float(jnp.mean(jnp.sum(f * f, -1))),
            "feat_rms": float(jnp.sqrt(jnp.mean(f * f))),
            "grad_head": norm(g["head"]["kernel"]), "grad_backbone": norm(g["backbone"])}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--config", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--stages", default="1,1")
    ap.add_argument("--width", type=int, default=8)
    ap.add_argument("--lr", type=float, default=5e-3)
    args = ap.parse_args(argv)
    d = np.load(args.data)
    images, grades = d["images"], d["grades"]
    stages = tuple(int(s) for s in args.stages.split(","))
    model = make_model(args.config, stages, args.width, images.shape[1])
    cfg = train.TrainConfig(epochs=args.epochs, batch_size=64, lr=args.lr, lr_base_batch=16,
                            schedule="cosine", warmup_epochs=2, seed=args.seed, val_fraction=0.2)
    variables = init_variables(model, args.seed)
    tr, _ = train.validation_split(grades - 1, cfg)
    first = tr[np.random.default_rng(args.seed).permutation(len(tr))[:64]]
    res = {"config": args.config, "seed": args.seed, "stages": stages, "width": args.width,
           "n": len(images), "size": images.shape[1], "epochs": args.epochs,
           "peak_lr": train.effective_lr(cfg)}
    res.update(init_diagnostics(model, variables, images[first], grades[first]))
    t0 = time.perf_counter()
    v, h = train.fit(model, images, grades, cfg, variables=variables, progress=False)
    ev = train.evaluate(model, v, images[tr], grades[tr] - 1, "ce")
    res.update(loss=[round(x, 4) for x in h["loss"]],
               val_acc=[round(x, 4) for x in h["val_metric"]],
               final_loss=h["loss"][-1], min_loss=min(h["loss"]),
               best_val_acc=h["val"]["best"], last_val_acc=h["val_metric"][-1],
               best_epoch_train_acc_eval=ev["metric"], fit_s=round(time.perf_counter() - t0, 1))
    print(json.dumps(res), flush=True)


if __name__ == "__main__":
    main()
