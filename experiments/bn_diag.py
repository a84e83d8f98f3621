"""Why the classifier's eval-mode accuracy swings from epoch to epoch: BatchNorm diagnostics (CPU).

Trains a small classifier with the paper preset's recipe (SGD, linearly scaled rate, warm-up +
cosine) and after every epoch evaluates it five ways:

* ``val_eval_*``: eval mode, BatchNorm's running averages (what early stopping sees);
* ``val_bn_*``: training mode, each batch normalised by its own statistics;
* ``tr_eval_*`` / ``tr_bn_*``: the same two on a fixed subset of the *training* images (if the
  training images swing with the validation images in eval mode, the swing is not over-fitting);
* ``val_pbn_*``: eval mode after "precise BN" (running statistics replaced by the average of 8
  training batches' statistics, computed by a momentum-0 copy of the model);
* ``val_pbn_only_<group>``: precise BN for one top-level group only (backbone, ssop / bilinear).

Session 12's runs (session-12 notes in docs/iqe.md), on 800 simulated 64² images, 160 per grade:

    python experiments/simulate_npz.py --n 800 --size 64 --out diag/ds64.npz
    python experiments/bn_diag.py --data diag/ds64.npz --epochs 30 --out base.json
    python experiments/bn_diag.py --data diag/ds64.npz --stages 2,2,2,2 --epochs 24 --out deep.json
    python experiments/bn_diag.py --data diag/ds64.npz --lr-base-batch 0 --epochs 30 --out lr5e-3.json
    python experiments/bn_diag.py --data diag/ds64.npz --opt adam --lr 1e-3 --lr-base-batch 0 --epochs 30 \
        --out adam.json
    python experiments/bn_diag.py --data diag/ds64.npz --kind classifier-bilinear --bilinear-scale 1 \
        --epochs 24 --out bil.json

Results: experiments/results/cpu2_s12_bn_diag/ (JSON and logs; fit_check.log is ``train.fit``
with ``bn_recalibrate`` 0 vs 8 on the same data, 12 epochs).
"""
import argparse
import dataclasses
import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxus.iqe_flax import train as T
from jaxus.iqe_flax.estimator import build_model, default_config, init_variables
from jaxus.iqe_flax.losses import cross_entropy_loss
from jaxus.iqe_flax.transforms import InputConfig


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="npz with images (n, S, S) uint8 and grades 1..5")
    ap.add_argument("--kind", default="classifier-ssop")
    ap.add_argument("--stages", default="1,1,1,1")
    ap.add_argument("--width", type=int, default=16)
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--bn-momentum", type=float, default=0.9)
    ap.add_argument("--bilinear-scale", type=float, default=None,
                    help="RN50+BP's feature norm (default: the code's, 8; session 12's bil.json: 1)")
    ap.add_argument("--epochs", type=int, default=25)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--opt", default="sgd")
    ap.add_argument("--lr", type=float, default=5e-3)
    ap.add_argument("--lr-base-batch", type=int, default=16)
    ap.add_argument("--wd", type=float, default=5e-4)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--schedule", default="cosine")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    return ap.parse_args(argv)


def main(argv=None):
    a = parse(argv)
    d = np.load(a.data)
    images, grades = d["images"], d["grades"]
    extra = {} if a.bilinear_scale is None else {"bilinear_scale": a.bilinear_scale}
    cfg = default_config(a.kind, stage_sizes=tuple(int(s) for s in a.stages.split(",")), width=a.width,
                         dtype=a.dtype, bn_momentum=a.bn_momentum, input=InputConfig(size=images.shape[1]),
                         **extra)
    model = build_model(a.kind, cfg)
    tc = T.TrainConfig(epochs=a.epochs, batch_size=a.batch, optimizer=a.opt, lr=a.lr,
                       weight_decay=a.wd, schedule=a.schedule, warmup_epochs=a.warmup,
                       lr_base_batch=a.lr_base_batch, seed=a.seed, val_fraction=0.1)
    targets = grades.astype(np.int32) - 1
    tr, va = T.validation_split(targets, tc)
    xtr, ytr, xva, yva = images[tr], targets[tr], images[va], targets[va]
    sub = np.random.default_rng(123).choice(len(tr), size=min(len(va) * 2, len(tr)), replace=False)
    xsub, ysub = xtr[sub], ytr[sub]
    steps = math.ceil(len(xtr) / a.batch)
    tx = T.make_optimizer(tc, steps)
    v = init_variables(model, a.seed)
    state = T.TrainState(v["params"], v["batch_stats"], tx.init(v["params"]), jnp.zeros((), jnp.int32))
    step_fn = T.make_train_step(model, tc, steps, False)
    fwd_train = jax.jit(lambda variables, x: model.apply(
        variables, T._inputs(model, x), train=True, mutable=["batch_stats"])[0])
    model0 = build_model(a.kind, dataclasses.replace(cfg, bn_momentum=0.0))
    stats_of = jax.jit(lambda variables, x: model0.apply(
        variables, T._inputs(model0, x), train=True, mutable=["batch_stats"])[1]["batch_stats"])

    def eval_trainmode(variables, x, y):
        outs = []
        for i in range(0, len(x), a.batch):
            xb = x[i:i + a.batch]
            if len(xb) < a.batch:  # filled up with the set's start so that shapes stay fixed
                xb = np.concatenate([xb, x[:a.batch - len(xb)]])
            outs.append(np.asarray(fwd_train(variables, jnp.asarray(xb))))
        out = np.concatenate(outs)[:len(x)]
        return (float(cross_entropy_loss(jnp.asarray(out), jnp.asarray(y))),
                float(np.mean(out.argmax(1) == y)))

    def precise_bn(variables, x, nb=8):
        r = np.random.default_rng(7)
        acc = None
        for _ in range(nb):
            s = stats_of(variables, jnp.asarray(x[r.choice(len(x), a.batch, replace=False)]))
            acc = s if acc is None else jax.tree.map(jnp.add, acc, s)
        return {"params": variables["params"], "batch_stats": jax.tree.map(lambda t: t / nb, acc)}

    def stat_gaps(variables, x):
        """Per BN layer: max over channels of |running − precise mean| / precise SD, and of
        |log(running var / precise var)|."""
        pb = precise_bn(variables, x)["batch_stats"]
        flat_r = dict(jax.tree_util.tree_flatten_with_path(variables["batch_stats"])[0])
        flat_p = dict(jax.tree_util.tree_flatten_with_path(pb)[0])
        gaps = {}
        for path, r in flat_r.items():
            if path[-1].key != "mean":
                continue
            var = path[:-1] + (jax.tree_util.DictKey("var"),)
            p, pv, rv = flat_p[path], flat_p[var], flat_r[var]
            gaps["/".join(k.key for k in path[:-1])] = (
                float(jnp.max(jnp.abs(r - p) / jnp.sqrt(pv + 1e-5))),
                float(jnp.max(jnp.abs(jnp.log((rv + 1e-5) / (pv + 1e-5))))))
        return gaps

    hist = []
    fk = jax.random.fold_in(jax.random.key(a.seed), 2)
    t0 = time.time()
    for ep in range(a.epochs):
        losses = []
        for b in T.epoch_indices(ytr, tc, ep):
            k = jax.random.fold_in(fk, ep * steps + len(losses))
            state, loss = step_fn(state, jnp.asarray(xtr[b]), jnp.asarray(ytr[b]), k)
            losses.append(float(loss))
        var = {"params": state.params, "batch_stats": state.batch_stats}
        ev = T.evaluate(model, var, xva, yva, "ce")
        es = T.evaluate(model, var, xsub, ysub, "ce")
        vl_t, va_t = eval_trainmode(var, xva, yva)
        _, sa_t = eval_trainmode(var, xsub, ysub)
        pbn = precise_bn(var, xtr)
        evp = T.evaluate(model, pbn, xva, yva, "ce")
        only = {}
        for g in pbn["batch_stats"]:
            bs = dict(var["batch_stats"]) | {g: pbn["batch_stats"][g]}
            only[f"val_pbn_only_{g}"] = T.evaluate(
                model, {"params": var["params"], "batch_stats": bs}, xva, yva, "ce")["metric"]
        row = dict(ep=ep + 1, train_loss=float(np.mean(losses)), val_eval_loss=ev["loss"],
                   val_eval_acc=ev["metric"], val_bn_loss=vl_t, val_bn_acc=va_t,
                   tr_eval_acc=es["metric"], tr_eval_loss=es["loss"], tr_bn_acc=sa_t,
                   val_pbn_acc=evp["metric"], val_pbn_loss=evp["loss"], **only)
        hist.append(row)
        print(" ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()),
              f"t={time.time() - t0:.0f}s", flush=True)
    gaps = stat_gaps({"params": state.params, "batch_stats": state.batch_stats}, xtr)
    worst = sorted(gaps.items(), key=lambda kv: -kv[1][0])[:6]
    print("largest running-vs-batch mean gaps (in batch SDs), log var ratio:", worst)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(dict(args=vars(a), hist=hist, gaps=gaps), f, indent=1, default=float)


if __name__ == "__main__":
    main()
