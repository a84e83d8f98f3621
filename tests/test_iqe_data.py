"""IQE disk I/O, training (overfit, resume) and cross-validation on tiny synthetic datasets."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxus.iqe_flax import InputConfig, build_model, cv, data, default_config, train
from jaxus.iqe_flax.estimator import load_estimator
from jaxus.iqe_flax.transforms import preprocess

cv2 = pytest.importorskip("cv2")

INP = InputConfig(size=32, channels=1, mean=(0.5,), std=(0.25,))
TINY_CLS = dict(stage_sizes=(1,), width=4, ssop_channels=4, ssop_grid=2, input=INP)
TINY_UNET = dict(width=4, depth=1, input=INP)
# One training recipe for every tiny fit, so the jitted step compiles once per model (cached).
FAST = dict(batch_size=20, optimizer="adam", lr=0.02, weight_decay=0.0, flip=False)


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return data.write_synthetic(tmp_path_factory.mktemp("ds"), n_per_class=4, size=32, seed=0)


def test_manifest_dataset_loads(ds):
    a = data.load(ds, size=32)
    assert a.images.shape == (20, 32, 32) and a.images.dtype == np.uint8
    assert a.masks.shape == (20, 32, 32) and set(np.unique(a.masks)) <= {0, 1}
    assert sorted(np.bincount(a.grades)[1:]) == [4] * 5
    assert a.masks[a.grades == 1].sum() == 0 and a.masks[a.grades == 5].sum() > 0
    assert set(a.split) == {"train", "val"}


def test_png_round_trip_and_polygon_equals_png_mask(ds):
    recs = data.scan(ds)
    for r in recs:
        written = cv2.imread(str(r.image), cv2.IMREAD_GRAYSCALE)
        np.testing.assert_array_equal(data.read_image(r.image, 32, require_size=True), written)
        from_png = data.read_mask(r.mask, (32, 32))
        from_json = data.read_mask(r.polygon, (32, 32))
        np.testing.assert_array_equal(from_json, from_png)
    only_poly = [data.Record(r.id, r.image, r.grade, None, r.polygon) for r in recs]
    np.testing.assert_array_equal(data.load(only_poly, 32).masks, data.load(ds, 32).masks)


def test_bare_class_folders_and_resize(tmp_path):
    root = data.write_synthetic(tmp_path / "bare", n_per_class=2, size=40, manifest=False)
    a = data.load(root, size=32)
    assert a.images.shape == (10, 32, 32) and a.masks.shape == (10, 32, 32)
    assert list(a.grades) == [1, 1, 2, 2, 3, 3, 4, 4, 5, 5]
    with pytest.raises(data.DatasetError, match=r"\.png: image is 40x40, expected 32x32"):
        data.load(root, size=32, require_size=True)


def test_npz_pack_round_trip(ds, tmp_path):
    out = data.pack(ds, tmp_path / "p.npz", size=32)
    a, b = data.load(ds, 32), data.load(out, 32)
    np.testing.assert_array_equal(a.images, b.images)
    np.testing.assert_array_equal(a.masks, b.masks)
    np.testing.assert_array_equal(a.grades, b.grades)


def test_bad_files_name_the_file(tmp_path):
    root = data.write_synthetic(tmp_path / "bad", n_per_class=1, size=32)
    recs = data.scan(root)
    broken = recs[2].image
    broken.write_bytes(b"not a png at all")
    with pytest.raises(data.DatasetError, match=f"{broken}: unreadable image \\(allowed: 8-bit PNG"):
        data.load(root, 32)
    with pytest.raises(data.DatasetError, match="missing.png: image file not found"):
        data.read_image(tmp_path / "missing.png")
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((16, 16), np.uint8))
    with pytest.raises(data.DatasetError, match="small.png: mask is 16x16 but its image is 32x32"):
        data.read_mask(small, (32, 32))
    poly = recs[3].polygon
    d = json.loads(poly.read_text())
    d["width"] = 64
    poly.write_text(json.dumps(d))
    with pytest.raises(data.DatasetError, match=f"{poly}: polygon canvas 64x32"):
        data.read_mask(poly, (32, 32))
    poly.write_text("{")
    with pytest.raises(data.DatasetError, match=f"{poly}: invalid polygon JSON"):
        data.read_mask(poly, (32, 32))
    (root / "manifest.csv").write_text("id,grade,image\nx,7,images/1/x.png\n")
    with pytest.raises(data.DatasetError, match="manifest.csv:2: grade 7"):
        data.scan(root)
    (root / "manifest.csv").write_text("id,grade,image,split\nx,2,images/1/x.png,validation\n")
    with pytest.raises(data.DatasetError, match="manifest.csv:2: split 'validation' is not one "
                                                "of train, val"):
        data.scan(root)


def test_zero_one_and_zero_255_masks_are_the_same_mask(tmp_path):
    rng = np.random.default_rng(0)
    m = (rng.random((32, 32)) < 0.3).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "01.png"), m)
    cv2.imwrite(str(tmp_path / "0255.png"), m * 255)
    for name in ("01.png", "0255.png"):
        np.testing.assert_array_equal(data.read_mask(tmp_path / name, (32, 32)), m)


def test_empty_mask_on_a_grade5_image_is_flagged(tmp_path):
    root = data.write_synthetic(tmp_path / "g5", n_per_class=1, size=32)
    rec = [r for r in data.scan(root) if r.grade == 5][0]
    cv2.imwrite(str(rec.mask), np.zeros((32, 32), np.uint8))
    with pytest.raises(data.DatasetError, match=f"{rec.mask}: empty mask on a grade-5 image"):
        data.load(root, 32, masks=True)
    assert data.load(root, 32, masks=False).masks is None  # classifier use is unaffected


@pytest.mark.parametrize("shape", [(40, 40), (50, 40), (24, 20)])
def test_nearest_resize_samples_pixel_centres_like_pillow_and_opencv_exact(shape):
    from PIL import Image

    a = (np.arange(shape[0] * shape[1]) % 251).astype(np.uint8).reshape(shape)
    out = data._resize(a, 32, nearest=True)
    assert out.shape == (32, 32) and out.dtype == np.uint8
    # two independent implementations of centre sampling: Pillow's NEAREST and OpenCV's
    # INTER_NEAREST_EXACT (OpenCV's plain INTER_NEAREST samples the corner, half a pixel off)
    np.testing.assert_array_equal(out, np.asarray(Image.fromarray(a).resize((32, 32), Image.NEAREST)))
    np.testing.assert_array_equal(out, cv2.resize(a, (32, 32), interpolation=cv2.INTER_NEAREST_EXACT))


def test_resize_without_opencv_uses_pillow_or_says_what_is_missing(monkeypatch):
    import builtins

    pil = pytest.importorskip("PIL")
    a = (np.arange(40 * 40) % 251).astype(np.uint8).reshape(40, 40)
    mask_with_cv2 = data._resize(a, 32, nearest=True)
    real_import = builtins.__import__

    def no_cv2(name, *args, **kw):
        if name == "cv2":
            raise ImportError("no cv2")
        return real_import(name, *args, **kw)

    monkeypatch.setattr(builtins, "__import__", no_cv2)
    # a mask is resized the same with or without OpenCV
    np.testing.assert_array_equal(data._resize(a, 32, nearest=True), mask_with_cv2)
    # downsizing by 2 with Pillow's BOX filter is the 2 × 2 block mean (to rounding)
    b = np.random.default_rng(0).integers(0, 256, (64, 64)).astype(np.uint8)
    box = data._resize(b, 32, nearest=False).astype(float)
    np.testing.assert_allclose(box, b.reshape(32, 2, 32, 2).mean(axis=(1, 3)), atol=1.0)

    def no_cv2_no_pil(name, *args, **kw):
        if name == "cv2" or name.startswith("PIL"):
            raise ImportError(name)
        return real_import(name, *args, **kw)

    monkeypatch.setattr(builtins, "__import__", no_cv2_no_pil)
    with pytest.raises(data.DatasetError, match="needs OpenCV or Pillow"):
        data._resize(a, 32, nearest=False)
    del pil


def test_epoch_indices_balanced_and_deterministic():
    labels = np.array([0] * 30 + [1] * 6 + [2] * 4)
    cfg = train.TrainConfig(batch_size=8, seed=3)
    a, b = train.epoch_indices(labels, cfg, 0), train.epoch_indices(labels, cfg, 0)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (5, 8)
    assert not np.array_equal(a, train.epoch_indices(labels, cfg, 1))
    many = np.concatenate([train.epoch_indices(labels, cfg, e).ravel() for e in range(100)])
    frac = np.bincount(labels[many], minlength=3) / len(many)
    np.testing.assert_allclose(frac, 1 / 3, atol=0.03)
    plain = train.epoch_indices(labels, train.TrainConfig(batch_size=8, balanced=False), 0)
    assert set(plain.ravel()) == set(range(40))


def test_tiny_classifier_overfits(ds):
    a = data.load(ds, 32)
    m = build_model("classifier-ssop", default_config("classifier-ssop", **TINY_CLS))
    cfg = train.default_train_config("classifier-ssop", epochs=60, **FAST)
    v, hist = train.fit(m, a.images, a.grades, cfg, progress=False)
    assert hist["loss"][-1] < 0.6 * hist["loss"][0]
    pred = train.predict(m, v, a.images).argmax(1) + 1
    assert np.mean(pred == a.grades) >= 0.6  # chance is 0.2


def test_tiny_unet_overfits(ds):
    a = data.load(ds, 32)
    m = build_model("unet", default_config("unet", **TINY_UNET))
    cfg = train.default_train_config("unet", epochs=30, **FAST)
    v, hist = train.fit(m, a.images, a.masks, cfg, progress=False)
    assert hist["loss"][-1] < 0.6 * hist["loss"][0]
    prob = 1 / (1 + np.exp(-train.predict(m, v, a.images)))
    assert cv.segmentation_metrics(a.masks, prob)["DC"] > 0.5


@pytest.mark.parametrize("early_stop", [False, True])
def test_resume_gives_the_same_numbers(ds, tmp_path, early_stop):
    a = data.load(ds, 32)
    m = build_model("classifier-ssop", default_config("classifier-ssop", **TINY_CLS))
    cfg3 = train.default_train_config("classifier-ssop", epochs=3, **dict(FAST, flip=True))
    if early_stop:  # validation + early stopping: the best weights and the stop survive a resume
        cfg3 = dataclasses.replace(cfg3, epochs=20, val_fraction=0.25, patience=4, batch_size=8)
    v_straight, h_straight = train.fit(m, a.images, a.grades, cfg3, progress=False)
    cut = 2
    if early_stop:
        # cut between the best epoch and the stop, so the resume must bring back the best
        # weights and the epochs-since-best count from the checkpoint
        cut = h_straight["val"]["best_epoch"] + 1
        assert h_straight["val"]["stopped_early"] and cut < h_straight["val"]["epochs_run"]
    train.fit(m, a.images, a.grades, dataclasses.replace(cfg3, epochs=cut),
              ckpt_dir=tmp_path / "ck", progress=False)
    assert json.loads((tmp_path / "ck" / "progress.json").read_text())["epoch"] == cut
    v_resumed, h_resumed = train.fit(m, a.images, a.grades, cfg3, ckpt_dir=tmp_path / "ck",
                                     progress=False)
    runs = [(v_resumed, h_resumed)]
    if early_stop:
        assert h_resumed["val"] == h_straight["val"]
        np.testing.assert_allclose(h_resumed["val_metric"], h_straight["val_metric"], rtol=1e-6)
        # a rerun after the stop trains nothing and returns the best weights again
        runs.append(train.fit(m, a.images, a.grades, cfg3, ckpt_dir=tmp_path / "ck",
                              progress=False))
    for v, h in runs:
        np.testing.assert_allclose(h["loss"], h_straight["loss"], rtol=1e-5)
        for x, y in zip(np.concatenate([np.ravel(t) for t in _leaves(v)]),
                        np.concatenate([np.ravel(t) for t in _leaves(v_straight)]), strict=True):
            assert abs(x - y) <= 1e-5 + 1e-4 * abs(y)
    # a kill between writing state.msgpack and progress.json leaves them one epoch apart: refused
    prog = json.loads((tmp_path / "ck" / "progress.json").read_text())
    (tmp_path / "ck" / "progress.json").write_text(json.dumps({**prog, "epoch": 2, "step": 1}))
    with pytest.raises(RuntimeError, match="disagree"):
        train.fit(m, a.images, a.grades, cfg3, ckpt_dir=tmp_path / "ck", progress=False)


def test_checkpoint_of_another_run_is_refused(ds, tmp_path):
    a = data.load(ds, 32)
    m = build_model("classifier-ssop", default_config("classifier-ssop", **TINY_CLS))
    cfg = train.default_train_config("classifier-ssop", epochs=1, **FAST)
    ck = tmp_path / "ck"
    v1, _ = train.fit(m, a.images, a.grades, cfg, ckpt_dir=ck, progress=False)
    other_lr = dataclasses.replace(cfg, lr=0.5 * cfg.lr, epochs=2)
    with pytest.raises(train.CheckpointMismatch, match=r"lr 0\.02 != 0\.01"):
        train.fit(m, a.images, a.grades, other_lr, ckpt_dir=ck, progress=False)
    other_data = a.images.copy()
    other_data[0, 0, 0] ^= 1
    with pytest.raises(train.CheckpointMismatch, match="data differs"):
        train.fit(m, other_data, a.grades, dataclasses.replace(cfg, epochs=2), ckpt_dir=ck,
                  progress=False)
    # fresh=True starts over: the same numbers as a run without any checkpoint
    v_fresh, h_fresh = train.fit(m, a.images, a.grades, other_lr, ckpt_dir=ck, progress=False,
                                 fresh=True)
    v_none, h_none = train.fit(m, a.images, a.grades, other_lr, progress=False)
    np.testing.assert_allclose(h_fresh["loss"], h_none["loss"], rtol=1e-5)
    # extending the epochs of the same run resumes (the fingerprint leaves out `epochs`)
    _, h_more = train.fit(m, a.images, a.grades, dataclasses.replace(other_lr, epochs=3),
                          ckpt_dir=ck, progress=False)
    np.testing.assert_allclose(h_more["loss"][:2], h_fresh["loss"], rtol=1e-6)


def _leaves(tree):
    import jax

    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def test_stratified_splits():
    labels = np.repeat(np.arange(1, 6), 20)
    splits = cv.stratified_shuffle_splits(labels, 10, 0.1, seed=0)
    assert len(splits) == 10
    for tr, te in splits:
        assert len(te) == 10 and np.all(np.bincount(labels[te])[1:] == 2)
        assert not set(tr) & set(te) and len(tr) + len(te) == 100
    assert not np.array_equal(splits[0][1], splits[1][1])


def test_classification_metrics_match_sklearn():
    metrics = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(0)
    t = rng.integers(1, 6, 200)
    p = np.where(rng.uniform(size=200) < 0.7, t, rng.integers(1, 6, 200))
    m = cv.classification_metrics(t, p)
    np.testing.assert_allclose([m[str(c)]["precision"] for c in range(1, 6)],
                               metrics.precision_score(t, p, average=None))
    np.testing.assert_allclose([m[str(c)]["recall"] for c in range(1, 6)],
                               metrics.recall_score(t, p, average=None))
    assert m["avg"]["accuracy"] == pytest.approx(metrics.accuracy_score(t, p))
    assert m["3"]["accuracy"] == pytest.approx(np.mean((t == 3) == (p == 3)))


def test_segmentation_metrics_reference():
    t = np.zeros((2, 4, 4), np.uint8)
    t[0, :2] = 1  # 8 px
    p = np.zeros((2, 4, 4))
    p[0, :1] = 0.9  # 4 px, all inside
    m = cv.segmentation_metrics(t, p)
    assert m["P"] == 1.0 and m["R"] == 0.5 and m["F1"] == pytest.approx(2 / 3)
    assert m["DC"] == pytest.approx(((2 * 4 + 1) / (8 + 4 + 1) + 1.0) / 2)
    assert m["IoU"] == pytest.approx(((4 + 1) / (8 + 1) + 1.0) / 2)


def test_cross_validation_writes_tables(ds, tmp_path):
    a = data.load(ds, 32)
    res = cv.run_cv(a, folds=2, configs=("ssop", "djb"), model_overrides=dict(
        TINY_CLS, unet=dict(width=4, depth=1)), train_overrides=dict(FAST, epochs=1),
        progress=False, log=lambda *_: None)
    paths = cv.write_tables(res, tmp_path / "cv")
    md1 = paths["table1"].read_text()
    assert "RN50+SSoP precision" in md1 and "| Avg. |" in md1 and "RN50+BP" not in md1
    assert "| L_DJB |" in (tmp_path / "cv" / "table2.md").read_text()
    rows = (tmp_path / "cv" / "table1.csv").read_text().splitlines()
    assert rows[0] == "method,score,metric,mean,sd" and len(rows) == 1 + 6 * 3
    assert len(res["folds"]["ssop"]) == 2


def test_cross_validation_cut_short_resumes_to_the_uninterrupted_numbers(ds, tmp_path):
    a = data.load(ds, 32)
    kw = dict(folds=3, configs=("ssop",), model_overrides=dict(TINY_CLS),
              train_overrides=dict(FAST, epochs=1), progress=False, log=lambda *_: None)
    whole = cv.run_cv(a, **kw)

    class Cut(Exception):
        pass

    saved = {}

    def cut_after_two(res):
        saved["res"] = json.loads(json.dumps(res))  # what folds.json holds
        if res["config"]["folds_done"] == 2:
            raise Cut

    with pytest.raises(Cut):
        cv.run_cv(a, on_fold=cut_after_two, **kw)
    trained = []
    resumed = cv.run_cv(a, resume=saved["res"], on_fold=lambda r: trained.append(
        r["config"]["folds_done"]), **kw)
    assert trained == [3]  # only the third fold was trained again
    assert resumed["folds"] == json.loads(json.dumps(whole["folds"]))
    # another CV's results are refused, naming what differs
    with pytest.raises(cv.ResumeMismatch, match="seed"):
        cv.run_cv(a, resume=saved["res"], **{**kw, "seed": 1})
    other = data.Arrays(a.images[::-1].copy(), a.grades[::-1].copy(), None, a.ids, a.split)
    with pytest.raises(cv.ResumeMismatch, match="data_sha256"):
        cv.run_cv(other, resume=saved["res"], **kw)
    # the same overrides, but results of code whose defaults built another model (here: RN50+BP's
    # feature gain of before session 13) or of code that did not record the full settings
    eff = saved["res"]["config"]["effective"]["ssop"]
    assert eff["model"]["pooling"] == "ssop" and eff["model"]["bilinear_scale"] == 8.0
    assert eff["train"]["epochs"] == 1 and eff["train"]["loss"] == "ce"
    older = json.loads(json.dumps(saved["res"]))
    older["config"]["effective"]["ssop"]["model"]["bn_momentum"] = 0.99
    with pytest.raises(cv.ResumeMismatch, match="effective"):
        cv.run_cv(a, resume=older, **kw)
    del older["config"]["effective"]
    with pytest.raises(cv.ResumeMismatch, match="full settings"):
        cv.run_cv(a, resume=older, **kw)


def test_cli_train_then_score(ds, tmp_path, capsys):
    from jaxus.cli import main

    out = tmp_path / "unet"
    assert main(["train-iqe", "--data", str(ds), "--kind", "unet", "--out", str(out),
                 "--size", "32", "--channels", "1", "--unet-width", "4", "--unet-depth", "1",
                 "--epochs", "2", "--batch-size", "20", "--no-progress"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["kind"] == "unet" and len(meta["history"]["loss"]) == 2
    assert 0 < meta["config"]["area_ref"] < 1
    records = data.scan(ds)
    imgs = [str(records[0].image), str(records[-1].image)]
    # the 2-epoch net's mask probabilities are ~0.5 everywhere, so q_s would clip at 1 for any
    # image: a larger reference area (read from meta.json, as a user's edit would be) unclips it
    meta["config"]["area_ref"] = 4.0
    (out / "meta.json").write_text(json.dumps(meta))
    capsys.readouterr()
    assert main(["score", "--model", str(out), *imgs]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [ln.split("\t")[0] for ln in lines] == imgs
    # each printed score is q_s = clip(mean σ(logits) / area_ref, 0, 1) of that image, from the
    # saved network's raw output
    model, variables, _ = load_estimator(out)
    for line, path in zip(lines, imgs, strict=True):
        x = preprocess(jnp.asarray(data.read_image(path), jnp.float32) / 255.0, model.config.input)
        prob = jax.nn.sigmoid(np.asarray(model.apply(variables, x[None]), np.float64))
        want = np.clip(prob.mean() / meta["config"]["area_ref"], 0, 1)
        assert 0.01 < want < 0.99 and float(line.split("\t")[1]) == pytest.approx(want, abs=6e-5)
    assert main(["score", "--model", str(out), imgs[1], "--force", "3", "--f-min", "5"]) == 0
    assert capsys.readouterr().out.strip().endswith("0.0000")


def test_cli_bad_input_prints_one_line_and_exits_2(ds, tmp_path, capsys):
    from jaxus.cli import main

    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG not really")
    out = tmp_path / "est"
    assert main(["score", "--model", str(out), str(corrupt)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("jaxus score: ") and "meta.json" in err[0]
    assert main(["train-iqe", "--data", str(ds), "--kind", "unet", "--out", str(out),
                 "--size", "32", "--channels", "1", "--unet-width", "4", "--unet-depth", "1",
                 "--epochs", "1", "--batch-size", "20", "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["score", "--model", str(out), str(corrupt)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"jaxus score: {corrupt}: unreadable image (allowed: 8-bit PNG, JPEG, BMP or "
                   "TIFF)"]
    assert main(["train-iqe", "--data", str(tmp_path / "nowhere"), "--kind", "unet", "--out",
                 str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nowhere: not a directory" in err[0]
    # a second run with other settings is refused with one line, not silently resumed
    assert main(["train-iqe", "--data", str(ds), "--kind", "unet", "--out", str(out),
                 "--size", "32", "--channels", "1", "--unet-width", "4", "--unet-depth", "1",
                 "--epochs", "2", "--batch-size", "20", "--lr", "0.5", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "checkpoint was written by another run" in err[0] and "lr" in err[0]
    # RN50+BP's feature norm given where no RN50+BP is trained: refused, not silently ignored
    assert main(["train-iqe", "--data", str(ds), "--kind", "unet", "--out", str(out),
                 "--bilinear-scale", "8", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--bilinear-scale" in err[0] and "classifier-bilinear" in err[0]
    assert main(["eval-iqe", "--data", str(ds), "--configs", "ssop", "--out", str(tmp_path / "cv"),
                 "--bilinear-scale", "8", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--bilinear-scale" in err[0] and "'bilinear'" in err[0]
