"""IQE training's convergence options: validation split, early stopping with the best weights
restored, warm-up + cosine schedule, linear lr scaling, their checkpoint fingerprint, and that the
defaults still give the numbers of the code before these options (tiny nets, CPU, no OpenCV)."""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from jaxus.iqe_flax import InputConfig, build_model, cv, default_config, train
from jaxus.iqe_flax.data import Arrays
from jaxus.iqe_flax.transforms import preprocess_batch

INP = InputConfig(size=32, channels=1, mean=(0.5,), std=(0.25,))
TINY = {
    "classifier-ssop": dict(stage_sizes=(1,), width=4, ssop_channels=4, ssop_grid=2, input=INP),
    "unet": dict(width=4, depth=1, input=INP),
}
# one recipe for the early-stopping fits (the jitted step compiles once); lr high enough that the
# validation accuracy moves and then plateaus within a few epochs
FAST = dict(batch_size=8, optimizer="adam", lr=0.02, weight_decay=0.0)


def tiny_data(n_per_class: int = 4, size: int = 32, seed: int = 0):
    """(images (n,S,S) uint8, grades (n,) 1..5, masks (n,S,S) {0,1}): speckle with a dark
    rectangle that grows with the grade (none for grade 1)."""
    rng = np.random.default_rng(seed)
    grades = np.repeat(np.arange(1, 6), n_per_class).astype(np.int32)
    images = rng.integers(100, 220, (len(grades), size, size)).astype(np.uint8)
    masks = np.zeros((len(grades), size, size), np.uint8)
    for i, g in enumerate(grades):
        if g > 1:
            r = 2 + 2 * g
            c = rng.integers(r, size - r, 2)
            masks[i, c[0] - r:c[0] + r, c[1] - r // 2:c[1] + r // 2] = 1
    images = np.where(masks > 0, images // 3, images).astype(np.uint8)
    return images, grades, masks


def _model(kind):
    return build_model(kind, default_config(kind, **TINY[kind]))


def _leaves(tree):
    return np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(tree)])


# Recorded with the code at main's HEAD before the convergence options (commit b4b66a3; jax
# 0.10.2, flax 0.12.8, CPU), this file's _default_fit run against that commit's jaxus:
#   mkdir /tmp/ref && git archive b4b66a3 jaxus | tar -x -C /tmp/ref && cd /tmp/ref &&
#   PYTHONPATH=/tmp/ref:$REPO/tests python -c "import test_iqe_train as t; \
#   [print(k, t._default_fit(k)) for k in ('classifier-ssop', 'unet')]"
# At XLA:CPU optimisation level 0 (JAXUS_TEST_XLA_OPT=fast) they differ by ≤ 2e-7 relative
# (logit mean: 1.2e-6), inside the tolerances below.
REFERENCE = {
    "classifier-ssop": ([1.6983052492141724, 1.6420084238052368, 1.6135755777359009],
                        0.0018479409627616405, 0.08200705796480179),
    "unet": ([2.4597885608673096, 2.3955435752868652, 2.308966636657715],
             0.10267768800258636, 0.10325109958648682),
}


def _default_fit(kind):
    """3 epochs of the default recipe of ``kind`` -> (epoch losses, mean logit, mean |logit|)."""
    images, grades, masks = tiny_data()
    m = _model(kind)
    v, h = train.fit(m, images, masks if kind == "unet" else grades,
                     train.default_train_config(kind, epochs=3), progress=False)
    out = train.predict(m, v, images)
    return h["loss"], float(np.mean(out)), float(np.mean(np.abs(out)))


@pytest.mark.parametrize("kind", ["classifier-ssop", "unet"])
def test_defaults_give_the_numbers_of_the_code_before(kind):
    # a regression guard (recorded numbers, not an oracle): the convergence options left the
    # default recipe's results unchanged; the recipe itself is checked against NumPy in
    # test_default_optimizer_is_usqnets_recipe_written_out
    loss, mean, mean_abs = _default_fit(kind)
    ref_loss, ref_mean, ref_abs = REFERENCE[kind]
    np.testing.assert_allclose(loss, ref_loss, rtol=1e-5)
    assert mean == pytest.approx(ref_mean, rel=1e-4, abs=1e-6)
    assert mean_abs == pytest.approx(ref_abs, rel=1e-5)


def test_bilinear_scale_lets_sgd_at_the_recipes_rate_train_bp():
    # issue 15: RN50+BP's unit-norm feature (s = 1) gives its dense head a function-space rate of
    # η (pooling.BilinearPool), so at the recipe's peak rate (SGD 2e-2, momentum 0.9, batch 64 =
    # 5e-3 × 64/16) 30 full-batch steps on one fixed batch barely move the loss; the default gain
    # s = 8 (rate 64 η) fits it. Measured: the loss falls by 4 % (s = 1) and by 75 % (s = 8)
    images, grades, _ = tiny_data()
    x, y = jnp.asarray(images), jnp.asarray(grades - 1)
    cfg = train.TrainConfig(batch_size=len(images), lr=2e-2, schedule="cosine", epochs=10**4,
                            flip=False)  # ~constant rate, no warm-up
    drop = {}
    for scale in (1.0, 8.0):
        m = build_model("classifier-bilinear", default_config(
            "classifier-bilinear", stage_sizes=(1,), width=4, input=INP, bilinear_scale=scale))
        v = train.init_variables(m, 0)
        tx = train.make_optimizer(cfg, 1)
        st = train.TrainState(v["params"], v["batch_stats"], tx.init(v["params"]),
                              jnp.zeros((), jnp.int32))
        step = train.make_train_step(m, cfg, 1, False)
        losses = []
        for _ in range(30):
            st, loss = step(st, x, y, jax.random.key(0))
            losses.append(float(loss))
        drop[scale] = 1 - losses[-1] / losses[0]
    assert drop[1.0] < 0.1, drop
    assert drop[8.0] > 0.5, drop


def test_model_fingerprint_unchanged_where_bilinear_scale_changes_nothing():
    # checkpoints of ssop/gap models, and of BP with s = 1, written before bilinear_scale existed
    # must still resume: run_fingerprint's model hash, recorded with the code of a549b6a
    # (`git archive a549b6a jaxus`, same configs), is unchanged; BP at the new default differs
    images, grades, _ = tiny_data(1)
    want = {("classifier-ssop", 8.0): "d21607e2f0050aa7",
            ("classifier-bilinear", 1.0): "b0665b9f81bbe2a3"}
    kw = {"classifier-ssop": TINY["classifier-ssop"],
          "classifier-bilinear": dict(stage_sizes=(1,), width=4, input=INP)}
    for (kind, scale), digest in want.items():
        m = build_model(kind, default_config(kind, **kw[kind], bilinear_scale=scale))
        assert train.run_fingerprint(m, images, grades, grades, train.TrainConfig())["model"] == digest
    m = build_model("classifier-bilinear", default_config("classifier-bilinear",
                                                          **kw["classifier-bilinear"]))
    fp = train.run_fingerprint(m, images, grades, grades, train.TrainConfig())["model"]
    assert fp != want[("classifier-bilinear", 1.0)]


def test_default_optimizer_is_usqnets_recipe_written_out():
    # the default chain against the recipe in NumPy: SGD with momentum 0.9 at 5e-3 on g + 5e-4 p,
    # the update scaled by 0.1 on the step that completes the 10th epoch (3 steps here) whose mean
    # loss did not improve on the best
    cfg, spe, epochs = train.TrainConfig(), 3, 42
    tx = train.make_optimizer(cfg, spe)
    update = jax.jit(tx.update)
    rng = np.random.default_rng(0)
    p = {"w": rng.normal(size=4).astype(np.float32)}
    st = tx.init(p)
    w, trace = p["w"].astype(np.float64), np.zeros(4)
    scales = []
    for t in range(epochs * spe):
        epoch = t // spe
        loss = 1.0 / (1 + epoch) if epoch < 20 else 0.02  # improving up to epoch 20, then flat
        g = rng.normal(size=4)
        upd, st = update({"w": g.astype(np.float32)}, st, p, value=np.float32(loss))
        trace = 0.9 * trace + (g + 5e-4 * w)
        scale = np.asarray(upd["w"], np.float64) / (-5e-3 * trace)
        np.testing.assert_allclose(scale, scale[0], rtol=1e-3)  # one scale for every weight
        scales.append(scale[0])
        w = w + np.asarray(upd["w"], np.float64)
        p = {"w": w.astype(np.float32)}
    want = np.ones(epochs * spe)
    want[30 * spe + spe - 1:] = 0.1  # epochs 21-30 flat: cut on epoch 30's last step
    want[40 * spe + spe - 1:] = 0.01  # and again after 10 more
    np.testing.assert_allclose(scales, want, rtol=1e-3)


def test_cosine_schedule_matches_the_closed_form_and_drives_the_optimizer():
    cfg = train.TrainConfig(epochs=5, lr=0.1, schedule="cosine", warmup_epochs=1,
                            lr_end_factor=0.01, optimizer="sgd", momentum=0.0, weight_decay=0.0)
    spe = 4  # W = 4 warm-up steps, T = 20 steps
    sched = train.learning_rate(cfg, spe)

    def closed(t, eta=0.1, w=4, total=20, end=0.001):
        if t < w:
            return eta * t / w
        t = min(t, total)
        return end + (eta - end) * 0.5 * (1 + math.cos(math.pi * (t - w) / (total - w)))

    for t in (0, 1, 3, 4, 5, 9, 12, 19, 20, 25):
        assert float(sched(t)) == pytest.approx(closed(t), rel=1e-5, abs=1e-8), t
    assert float(sched(4)) == pytest.approx(0.1) and float(sched(20)) == pytest.approx(0.001)
    # plain SGD with this schedule: the t-th update is −η_t · g
    tx = train.make_optimizer(cfg, spe)
    p = {"w": np.zeros(3, np.float32)}
    st = tx.init(p)
    g = {"w": np.ones(3, np.float32)}
    for t in range(7):
        upd, st = tx.update(g, st, p, value=1.0)
        np.testing.assert_allclose(upd["w"], -closed(t), rtol=1e-5, atol=1e-8)
    # the default is the recipe's plateau chain with the constant rate
    assert train.learning_rate(train.TrainConfig(), spe) == 5e-3
    with pytest.raises(ValueError, match="unknown schedule"):
        train.learning_rate(dataclasses.replace(cfg, schedule="step"), spe)


def test_linear_lr_scaling():
    assert train.effective_lr(train.TrainConfig(lr=5e-3, batch_size=64)) == 5e-3
    assert train.effective_lr(train.TrainConfig(lr=5e-3, batch_size=64, lr_base_batch=16)) == \
        pytest.approx(2e-2)
    cfg = train.TrainConfig(lr=1e-3, batch_size=32, lr_base_batch=16, schedule="cosine",
                            epochs=2, warmup_epochs=1)
    assert float(train.learning_rate(cfg, 10)(10)) == pytest.approx(2e-3)  # the peak


def _reference_stop(values, patience, maximise=True, min_epochs=0):
    """Independent rule for min_delta = 0: best = first arg-best of the prefix; stop at the first
    epoch e (1-based) with e − best_epoch ≥ patience and e ≥ min_epochs."""
    v = np.asarray(values) * (1 if maximise else -1)
    for e in range(1, len(v) + 1):
        best = int(np.argmax(v[:e])) + 1
        if patience and e - best >= patience and e >= min_epochs:
            return e, best
    return len(v), int(np.argmax(v)) + 1


def _run_rule(values, cfg):
    es = train.EarlyStop()
    for e, x in enumerate(values, start=1):
        es, _, stop = train.early_stop_update(es, x, e, cfg)
        if stop:
            return e, es.best_epoch
    return len(values), es.best_epoch


def test_early_stop_rule_on_controlled_sequences():
    cfg = train.TrainConfig(val_fraction=0.2, patience=2)
    seq = [0.2, 0.5, 0.5, 0.4, 0.6, 0.55, 0.5, 0.58]
    assert _run_rule(seq, cfg) == (4, 2)  # a tie is no improvement
    assert _run_rule(seq, dataclasses.replace(cfg, patience=3)) == (8, 5)
    assert _run_rule(seq, dataclasses.replace(cfg, patience=0)) == (8, 5)  # never stops
    loss_cfg = dataclasses.replace(cfg, monitor="loss")
    assert _run_rule([1.0, 0.8, 0.9, 0.7, 0.75, 0.71], loss_cfg) == (6, 4)
    # min_epochs: the stop due at epoch 4 waits; epoch 5 improves, so it stops at 7
    assert _run_rule(seq, dataclasses.replace(cfg, min_epochs=5)) == (7, 5)
    assert _run_rule([0.2, 0.2, 0.2, 0.2, 0.2, 0.2], dataclasses.replace(cfg, min_epochs=5)) == \
        (5, 1)
    # min_delta: 0.5 → 0.52 is not enough
    assert _run_rule([0.5, 0.52, 0.53, 0.6], dataclasses.replace(cfg, min_delta=0.05)) == (3, 1)
    rng = np.random.default_rng(0)
    for _ in range(200):
        values = np.round(rng.uniform(size=rng.integers(1, 15)), 1)  # ties are common
        patience = int(rng.integers(0, 5))
        maximise = bool(rng.integers(0, 2))
        min_epochs = int(rng.integers(0, 8))
        c = dataclasses.replace(cfg, patience=patience, monitor="metric" if maximise else "loss",
                                min_epochs=min_epochs)
        assert _run_rule(list(values), c) == _reference_stop(values, patience, maximise,
                                                             min_epochs)
    with pytest.raises(ValueError, match="unknown monitor"):
        train.early_stop_update(train.EarlyStop(), 1.0, 1, dataclasses.replace(cfg, monitor="acc"))


def _es_cfg(**kw):
    return train.default_train_config("classifier-ssop", epochs=15, val_fraction=0.25,
                                      patience=2, **{**FAST, **kw})


def test_early_stopping_stops_and_restores_the_best_epochs_weights(tmp_path):
    images, grades, _ = tiny_data()
    m = _model("classifier-ssop")
    cfg = _es_cfg()
    v, h = train.fit(m, images, grades, cfg, progress=False)
    val = h["val"]
    n = val["epochs_run"]
    assert len(h["loss"]) == len(h["val_metric"]) == len(h["val_loss"]) == n
    assert (n, val["best_epoch"]) == _reference_stop(h["val_metric"], cfg.patience)
    assert val["stopped_early"] and n < cfg.epochs and val["best_epoch"] < n  # not vacuous
    assert (val["n_train"], val["n_val"]) == (15, 5)
    # the returned weights score the best value on the held-out split ...
    tr, va = train.validation_split(grades - 1, cfg)
    assert len(va) == 5 and sorted(grades[va]) == [1, 2, 3, 4, 5]
    ev = train.evaluate(m, v, images[va], grades[va] - 1, "ce")
    assert ev["metric"] == val["best"] == h["val_metric"][val["best_epoch"] - 1]
    assert ev["loss"] == pytest.approx(h["val_loss"][val["best_epoch"] - 1], rel=1e-5)
    # ... and are the training state after the best epoch (a run of best_epoch epochs, read from
    # its checkpoint's raw state), not the last epoch's
    train.fit(m, images, grades, dataclasses.replace(cfg, epochs=val["best_epoch"]),
              ckpt_dir=tmp_path / "at_best", progress=False)
    _, _, _, last = _checkpoint(tmp_path / "at_best", m, cfg)
    np.testing.assert_allclose(train.predict(m, v, images), train.predict(m, last, images),
                               rtol=1e-5, atol=1e-6)
    train.fit(m, images, grades, cfg, ckpt_dir=tmp_path / "full", progress=False)
    _, best, prog, final = _checkpoint(tmp_path / "full", m, cfg)
    assert prog["stopped"] and prog["early_stop"]["best_epoch"] == val["best_epoch"]
    np.testing.assert_allclose(_leaves(best), _leaves(v), rtol=1e-6, atol=1e-7)
    assert not np.allclose(train.predict(m, final, images), train.predict(m, v, images))


def _checkpoint(ck, m, cfg, n_train=15):
    """(raw TrainState, best variables, progress.json, last epoch's variables) of a validated
    run's checkpoint, read with flax.serialization (not through ``fit``)."""
    from jaxus.iqe_flax import init_variables

    tx = train.make_optimizer(cfg, math.ceil(n_train / cfg.batch_size))
    v0 = init_variables(m, cfg.seed)
    st = train.TrainState(v0["params"], v0["batch_stats"], tx.init(v0["params"]), np.int32(0))
    blob = serialization.from_bytes({"state": st, "best": v0}, (ck / "state.msgpack").read_bytes())
    prog = json.loads((ck / "progress.json").read_text())
    s = blob["state"]
    return s, blob["best"], prog, {"params": s.params, "batch_stats": s.batch_stats}


def test_fingerprint_refuses_other_early_stopping_settings(tmp_path):
    images, grades, _ = tiny_data()
    m = _model("classifier-ssop")
    cfg = dataclasses.replace(_es_cfg(), epochs=1)
    ck = tmp_path / "ck"
    train.fit(m, images, grades, cfg, ckpt_dir=ck, progress=False)
    for change, msg in ((dict(patience=3), "patience 2 != 3"),
                        (dict(val_fraction=0.5), "val_fraction 0.25 != 0.5"),
                        (dict(monitor="loss"), "monitor 'metric' != 'loss'"),
                        (dict(schedule="cosine"), "schedule 'plateau' != 'cosine'"),
                        (dict(min_epochs=4), "min_epochs 0 != 4"),
                        (dict(lr_base_batch=16), "lr_base_batch 0 != 16")):
        with pytest.raises(train.CheckpointMismatch, match=msg):
            train.fit(m, images, grades, dataclasses.replace(cfg, epochs=2, **change),
                      ckpt_dir=ck, progress=False)
    # under the cosine schedule, epochs set the schedule's length: another epochs is another run
    cos = dataclasses.replace(cfg, schedule="cosine", epochs=2)
    train.fit(m, images, grades, cos, ckpt_dir=tmp_path / "cos", progress=False)
    with pytest.raises(train.CheckpointMismatch, match="epochs 2 != 3"):
        train.fit(m, images, grades, dataclasses.replace(cos, epochs=3),
                  ckpt_dir=tmp_path / "cos", progress=False)


def test_refused_bilinear_resume_names_the_old_gain(tmp_path):
    # a BP checkpoint written at bilinear_scale 1 (the old default) and resumed at 8: the refusal
    # says how to resume it; a BP checkpoint of another architecture gets the plain message
    images, grades, _ = tiny_data()
    cfg = train.default_train_config("classifier-bilinear", epochs=1, **FAST)

    def bp(scale, width=4):
        return build_model("classifier-bilinear", default_config(
            "classifier-bilinear", stage_sizes=(1,), width=width, input=INP,
            bilinear_scale=scale))
    for written, hint in ((bp(1.0), True), (bp(1.0, width=8), False), (bp(8.0, width=8), False)):
        ck = tmp_path / f"ck{len(list(tmp_path.iterdir()))}"
        train.fit(written, images, grades, cfg, ckpt_dir=ck, progress=False)
        with pytest.raises(train.CheckpointMismatch, match="model differs") as err:
            train.fit(bp(8.0), images, grades, dataclasses.replace(cfg, epochs=2), ckpt_dir=ck,
                      progress=False)
        assert ("--bilinear-scale 1" in str(err.value)) == hint, str(err.value)
    _, h = train.fit(bp(1.0), images, grades, dataclasses.replace(cfg, epochs=2),
                     ckpt_dir=tmp_path / "ck0", progress=False)  # the hint's advice resumes it
    assert len(h["loss"]) == 2


def test_checkpoint_without_the_new_fields_still_resumes(tmp_path):
    """A checkpoint written before the convergence options (no such keys in its fingerprint)
    resumes a default run: the study's interrupted stages keep working."""
    images, grades, _ = tiny_data()
    m = _model("classifier-ssop")
    cfg = train.default_train_config("classifier-ssop", epochs=1, **FAST)
    ck = tmp_path / "ck"
    train.fit(m, images, grades, cfg, ckpt_dir=ck, progress=False)
    prog = json.loads((ck / "progress.json").read_text())
    for k in train._ADDED_DEFAULTS:
        del prog["fingerprint"]["train_config"][k]
    (ck / "progress.json").write_text(json.dumps(prog))
    _, h = train.fit(m, images, grades, dataclasses.replace(cfg, epochs=2), ckpt_dir=ck,
                     progress=False)
    assert len(h["loss"]) == 2
    with pytest.raises(train.CheckpointMismatch, match="patience 0 != 1"):
        train.fit(m, images, grades, dataclasses.replace(cfg, epochs=3, val_fraction=0.25,
                                                         patience=1), ckpt_dir=ck, progress=False)


def test_patience_needs_a_validation_split():
    images, grades, _ = tiny_data()
    with pytest.raises(ValueError, match="needs a validation split"):
        train.fit(_model("classifier-ssop"), images, grades,
                  train.TrainConfig(patience=2, epochs=1), progress=False)


def test_eval_iqe_with_early_stopping_records_curves(tmp_path, capsys):
    """The whole `jaxus eval-iqe` path with validation, early stopping and the cosine schedule."""
    from jaxus.cli import main

    images, grades, masks = tiny_data()
    np.savez(tmp_path / "ds.npz", images=images, grades=grades, masks=masks,
             ids=np.array([f"{i:03d}" for i in range(20)]), split=np.array(["train"] * 20))
    out = tmp_path / "cv"
    assert main(["eval-iqe", "--data", str(tmp_path / "ds.npz"), "--out", str(out),
                 "--folds", "2", "--test-size", "0.2", "--configs", "ssop,djb", "--size", "32",
                 "--channels", "1", "--stages", "1", "--width", "4", "--unet-width", "4",
                 "--unet-depth", "1", "--epochs", "6", "--batch-size", "8", "--lr", "0.02",
                 "--val-fraction", "0.25", "--patience", "2", "--schedule", "cosine",
                 "--warmup-epochs", "1", "--lr-scale", "linear", "--no-progress"]) == 0
    res = json.loads((out / "folds.json").read_text())
    assert res["config"]["train_overrides"]["lr_base_batch"] == 16
    for name, metric in (("ssop", "accuracy"), ("djb", "dice")):
        assert len(res["training"][name]) == 2
        for t in res["training"][name]:
            assert t["metric"] == metric and 1 <= t["best_epoch"] <= t["epochs_run"] <= 6
            assert len(t["val_metric"]) == len(t["loss"]) == t["epochs_run"]
            assert t["best_val_metric"] == t["val_metric"][t["best_epoch"] - 1]
            # the rule, from the recorded curve: the best epoch is the first maximum, and training
            # ran to the budget or stopped `patience` epochs after its best
            assert t["best_epoch"] == 1 + int(np.argmax(t["val_metric"]))
            assert t["epochs_run"] == min(6, t["best_epoch"] + 2), t
            assert (t["n_train"], t["n_val"]) == (10, 5)  # 15 per fold, 1 per grade held out
    png = out / "val_curves.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    assert "validation curves:" in capsys.readouterr().out


def test_cv_without_validation_records_the_training_loss(tmp_path):
    images, grades, masks = tiny_data()
    a = Arrays(images, grades, masks, np.array([str(i) for i in range(20)]),
               np.array(["train"] * 20))
    res = cv.run_cv(a, folds=1, configs=("ssop",), model_overrides=dict(TINY["classifier-ssop"]),
                    train_overrides=dict(FAST, epochs=2), progress=False, log=lambda *_: None)
    # the recorded curve is the fold's own training: fit on that fold's training images with the
    # fold's seed gives the same losses
    (tr, _), = cv.stratified_shuffle_splits(grades, 1, 0.1, 0)
    model = build_model("classifier-ssop", default_config("classifier-ssop", **TINY["classifier-ssop"]))
    _, hist = train.fit(model, images[tr], grades[tr],
                        train.default_train_config("classifier-ssop", **FAST, epochs=2, loss="ce",
                                                   seed=0), progress=False)
    assert res["training"]["ssop"][0]["epochs_run"] == 2 and set(res["training"]["ssop"][0]) == {
        "epochs_run", "loss"}
    np.testing.assert_allclose(res["training"]["ssop"][0]["loss"], hist["loss"], rtol=1e-6)
    png = cv.plot_curves(res, tmp_path / "loss.png")  # training loss only
    assert png.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="no training curves"):
        cv.plot_curves({"folds": {}}, tmp_path / "none.png")


def test_a_validation_split_with_no_images_is_refused():
    images, grades, _ = tiny_data(n_per_class=1)  # one image per grade: nothing to hold out
    with pytest.raises(ValueError, match="leaves 5 training and 0 validation images of 5"):
        train.fit(_model("classifier-ssop"), images, grades,
                  train.TrainConfig(val_fraction=0.1, epochs=1), progress=False)


# --- BatchNorm recalibration ("precise BN") -----------------------------------------------------

def _trained_a_little(kind, images, grades, masks, steps=3):
    """Variables after a few high-rate steps: running averages that lag the weights."""
    m = _model(kind)
    cfg = train.TrainConfig(**FAST, epochs=1, loss="djb" if kind == "unet" else "ce",
                            balanced=kind != "unet")
    from jaxus.iqe_flax import init_variables

    v = init_variables(m, 0)
    step = train.make_train_step(m, cfg, steps, kind == "unet")
    tx = train.make_optimizer(cfg, steps)
    state = train.TrainState(v["params"], v["batch_stats"], tx.init(v["params"]),
                             jnp.zeros((), jnp.int32))
    targets = masks if kind == "unet" else grades - 1
    for i in range(steps):
        state, _ = step(state, jnp.asarray(images), jnp.asarray(targets), jax.random.key(i))
    return m, {"params": state.params, "batch_stats": state.batch_stats}


def _train_mode_output(m, v, images):
    """The oracle: the net as training mode computes it, BN on this batch's own statistics."""
    x = preprocess_batch(jnp.asarray(images, jnp.float32) / 255.0, m.config.input)
    return np.asarray(m.apply(v, x, train=True, mutable=["batch_stats"])[0])


def _eval_mode_output(m, v, images):
    x = preprocess_batch(jnp.asarray(images, jnp.float32) / 255.0, m.config.input)
    return np.asarray(m.apply(v, x, train=False))


@pytest.mark.parametrize("kind", ["classifier-ssop", "unet"])
def test_recalibrated_bn_makes_eval_mode_compute_what_training_mode_computes(kind):
    images, grades, masks = tiny_data()
    m, v = _trained_a_little(kind, images, grades, masks)
    want = _train_mode_output(m, v, images)
    # the lagging running averages give another net (so the check below can fail)...
    assert not np.allclose(_eval_mode_output(m, v, images), want, rtol=1e-3, atol=1e-3)
    # ... each recalibration batch holding all 20 images once, the running statistics become the
    # batch statistics of the whole set, layer after layer
    r = train.recalibrate_bn(m, v, images, batch_size=len(images), n_batches=2, seed=3)
    np.testing.assert_allclose(_eval_mode_output(m, r, images), want, rtol=1e-4, atol=1e-4)
    assert _leaves(r["params"]).tobytes() == _leaves(v["params"]).tobytes()


def test_recalibration_averages_batch_statistics():
    """First BN layer (its input does not depend on BN): over whole permutations of the data, the
    mean of the batch means is the data mean, and the mean of the batch variances is at most the
    data variance (law of total variance: the between-batch part is missing)."""
    images, grades, masks = tiny_data()
    m, v = _trained_a_little("classifier-ssop", images, grades, masks)
    full = train.recalibrate_bn(m, v, images, batch_size=20, n_batches=1)["batch_stats"]
    small = train.recalibrate_bn(m, v, images, batch_size=5, n_batches=8)["batch_stats"]
    f, s = full["backbone"]["stem_bn"], small["backbone"]["stem_bn"]
    np.testing.assert_allclose(np.asarray(s["mean"]), np.asarray(f["mean"]), rtol=1e-5, atol=1e-6)
    assert np.all(np.asarray(s["var"]) <= np.asarray(f["var"]) * (1 + 1e-5))
    assert np.any(np.asarray(s["var"]) < np.asarray(f["var"]) * 0.999)


def test_fit_validates_and_returns_recalibrated_weights():
    images, grades, masks = tiny_data()
    m = _model("classifier-ssop")
    # without validation: the final weights; the batch covers the whole training set
    cfg = train.TrainConfig(**{**FAST, "batch_size": 20}, epochs=2)
    for k, equal in ((0, False), (1, True)):
        v, _ = train.fit(m, images, grades, dataclasses.replace(cfg, bn_recalibrate=k),
                         progress=False)
        same = np.allclose(_eval_mode_output(m, v, images), _train_mode_output(m, v, images),
                           rtol=1e-4, atol=1e-4)
        assert same == equal, k
    # with validation: the kept best epoch's weights, recalibrated on the training part
    cfg = train.TrainConfig(**{**FAST, "batch_size": 15}, epochs=3, val_fraction=0.25,
                            bn_recalibrate=1)
    v, h = train.fit(m, images, grades, cfg, progress=False)
    tr, va = train.validation_split(grades - 1, cfg)
    assert (len(tr), h["val"]["n_train"]) == (15, 15)
    np.testing.assert_allclose(_eval_mode_output(m, v, images[tr]),
                               _train_mode_output(m, v, images[tr]), rtol=1e-4, atol=1e-4)
    best = h["val"]["best_epoch"] - 1
    ev = train.evaluate(m, v, images[va], grades[va] - 1, "ce")
    np.testing.assert_allclose(ev["loss"], h["val_loss"][best], rtol=1e-5)
