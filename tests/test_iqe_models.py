"""IQE models, losses and scores against independent NumPy references (tiny nets, CPU)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxus.iqe_flax import (
    InputConfig,
    build_model,
    default_config,
    init_variables,
    load_estimator,
    make_qc,
    make_qs,
    qc_with_force,
    save_estimator,
)
from jaxus.iqe_flax import losses as L
from jaxus.iqe_flax.pooling import BilinearPool, bilinear_pool, covariance
from jaxus.iqe_flax.transforms import adaptive_avg_pool_matrix, preprocess

INP = InputConfig(size=32)
TINY = {
    "classifier-ssop": dict(stage_sizes=(1,), width=4, ssop_channels=8, ssop_grid=2, input=INP),
    "classifier-bilinear": dict(stage_sizes=(1,), width=4, bilinear_channels=6, input=INP),
    "unet": dict(width=4, depth=1, input=INP, area_ref=0.2),
}


def assert_allclose(a, b, dtype=np.float32):
    tol = {np.float32: 1e-5, np.float64: 1e-10}[dtype]
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=tol * 10, atol=tol)


@pytest.fixture(scope="module")
def tiny():
    out = {}
    for kind, kw in TINY.items():
        m = build_model(kind, default_config(kind, **kw))
        out[kind] = (m, init_variables(m, 0))
    return out


def test_output_shapes(tiny):
    x = jax.random.normal(jax.random.key(1), (3, 32, 32, 3))
    for kind in ("classifier-ssop", "classifier-bilinear"):
        m, v = tiny[kind]
        out = jax.jit(m.apply)(v, x)
        assert out.shape == (3, 5) and out.dtype == jnp.float32
    m, v = tiny["unet"]
    assert jax.jit(m.apply)(v, x).shape == (3, 32, 32)


def test_paper_size_shapes_without_compute():
    for kind in ("classifier-ssop", "classifier-bilinear", "unet"):
        m = build_model(kind)
        x = jax.ShapeDtypeStruct((2, 224, 224, 3), jnp.float32)
        v = jax.eval_shape(m.init, jax.random.key(0), x)
        out = jax.eval_shape(m.apply, v, x)
        assert out.shape == ((2, 224, 224) if kind == "unet" else (2, 5))
    # ResNet50 parameter count (23.5M trunk) + SSoP + head: within 1% of 23.8M.
    v = jax.eval_shape(build_model("classifier-ssop").init, jax.random.key(0),
                       jax.ShapeDtypeStruct((1, 224, 224, 3), jnp.float32))
    n = sum(int(np.prod(p.shape)) for p in jax.tree.leaves(v["params"]))
    trunk = sum(int(np.prod(p.shape)) for p in jax.tree.leaves(v["params"]["backbone"]))
    assert abs(trunk - 23_508_032) / 23_508_032 < 1e-3, trunk
    assert n > trunk


def test_covariance_matches_numpy_formula():
    rng = np.random.default_rng(0)
    for m, c in ((64, 128), (5, 3)):
        z = rng.normal(size=(m, c)) * 3 + 1
        i_hat = np.eye(c) / c - np.ones((c, c)) / c**2
        ref = z @ i_hat @ z.T
        assert_allclose(covariance(jnp.asarray(z, jnp.float32)), ref.astype(np.float32) * 1.0)


def test_bilinear_pool_matches_numpy():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(3, 4, 5))
    xf = x.reshape(-1, 5)
    g = xf.T @ xf / 12
    s = (np.sign(g) * np.sqrt(np.abs(g))).ravel()
    assert_allclose(bilinear_pool(jnp.asarray(x, jnp.float32)), s / np.linalg.norm(s))


@pytest.mark.parametrize("n", [5, 12])
def test_bilinear_pool_module_gain_matches_numpy(n):
    # f = s · v/‖v‖ with v = vec(sign(G)√|G|), G = XᵀX/(hw), so ‖f‖ = s for any input
    rng = np.random.default_rng(n)
    x = rng.normal(size=(2, 3, 4, n)) * rng.uniform(0.1, 10, size=(2, 1, 1, 1))
    ref = []
    for xb in x:
        xf = xb.reshape(-1, n)
        g = xf.T @ xf / len(xf)
        v = (np.sign(g) * np.sqrt(np.abs(g))).ravel()
        ref.append(v / np.linalg.norm(v))
    ref = np.stack(ref)
    xj = jnp.asarray(x, jnp.float32)
    for gain in (1.0, 8.0, float(n)):
        mod = BilinearPool(scale=gain)
        f = mod.apply(mod.init(jax.random.key(0), xj, False), xj, False)
        assert_allclose(f, gain * ref)
        np.testing.assert_allclose(np.linalg.norm(np.asarray(f), axis=1), gain, rtol=1e-5)
    assert BilinearPool().scale == 8.0


def test_bilinear_scale_default_validation_and_legacy_load(tiny, tmp_path):
    from jaxus.iqe_flax import ClassifierConfig

    assert ClassifierConfig().bilinear_scale == 8.0
    for bad in (0.0, -1.0, float("nan"), float("inf"), "x", None):
        with pytest.raises(ValueError, match="bilinear_scale"):
            ClassifierConfig(pooling="bilinear", bilinear_scale=bad)
    # an estimator saved before the field existed was trained with s = 1: it must load with 1
    # (not with the new default, which would multiply its logits' feature term by 8)
    m, v = tiny["classifier-bilinear"]
    path = save_estimator(tmp_path / "old", "classifier-bilinear", m.config, v)
    meta = json.loads((path / "meta.json").read_text())
    del meta["config"]["bilinear_scale"]
    (path / "meta.json").write_text(json.dumps(meta))
    m2, v2, _ = load_estimator(path)
    assert m2.config.bilinear_scale == 1.0
    x = jax.random.normal(jax.random.key(3), (2, 32, 32, 3))
    old = build_model("classifier-bilinear", default_config(
        "classifier-bilinear", **TINY["classifier-bilinear"], bilinear_scale=1.0))
    assert_allclose(jax.jit(m2.apply)(v2, x), jax.jit(old.apply)(v, x))
    assert not np.allclose(jax.jit(m.apply)(v, x), jax.jit(old.apply)(v, x))


@pytest.mark.parametrize("n_in,n_out", [(7, 8), (14, 8), (8, 8), (5, 2)])
def test_adaptive_pool_matches_torch_bins(n_in, n_out):
    p = np.asarray(adaptive_avg_pool_matrix(n_in, n_out))
    x = np.arange(n_in, dtype=np.float64) ** 2
    ref = [x[int(np.floor(i * n_in / n_out)):int(np.ceil((i + 1) * n_in / n_out))].mean()
           for i in range(n_out)]
    assert_allclose(p @ x, ref)


def _np_losses(t, logits, s=1.0):
    p = 1 / (1 + np.exp(-logits))
    axes = (1, 2)
    inter, st, sp = (t * p).sum(axes), t.sum(axes), p.sum(axes)
    dc = np.mean(1 - (2 * inter + s) / (st + sp + s))
    ji = np.mean(1 - (inter + s) / (st + sp - inter + s))
    bce = np.mean(-t * np.log(p) - (1 - t) * np.log(1 - p))
    return dc, ji, bce


def test_losses_match_numpy_reference():
    rng = np.random.default_rng(2)
    t = (rng.uniform(size=(4, 8, 8)) > 0.6).astype(np.float64)
    logits = rng.normal(size=(4, 8, 8)) * 2
    dc, ji, bce = _np_losses(t, logits)
    tj, lj = jnp.asarray(t, jnp.float32), jnp.asarray(logits, jnp.float32)
    pj = jax.nn.sigmoid(lj)
    assert_allclose(L.dice_loss(tj, pj), dc)
    assert_allclose(L.jaccard_loss(tj, pj), ji)
    assert_allclose(L.bce_loss(tj, lj), bce)
    assert_allclose(L.djb_loss(tj, lj), dc + ji + bce)
    assert_allclose(L.segmentation_loss("dc", tj, lj), dc)


def test_djb_near_zero_for_perfect_mask_and_large_for_wrong():
    t = np.zeros((2, 16, 16), np.float32)
    t[:, 4:10, 3:12] = 1
    perfect = jnp.asarray(np.where(t > 0, 30.0, -30.0), jnp.float32)
    assert float(L.djb_loss(jnp.asarray(t), perfect)) < 1e-6
    wrong = -perfect
    assert float(L.djb_loss(jnp.asarray(t), wrong)) > 2.0


def test_cross_entropy_matches_numpy():
    rng = np.random.default_rng(3)
    logits = rng.normal(size=(6, 5))
    y = rng.integers(0, 5, 6)
    lse = np.log(np.exp(logits).sum(1))
    ref = np.mean(lse - logits[np.arange(6), y])
    assert_allclose(L.cross_entropy_loss(jnp.asarray(logits, jnp.float32), jnp.asarray(y)), ref)


def test_preprocess_resizes_and_normalises():
    img = jnp.full((50, 40), 0.5, jnp.float32)
    x = preprocess(img, INP)
    assert x.shape == (32, 32, 3)
    assert_allclose(x[0, 0], (0.5 - np.array(INP.mean)) / np.array(INP.std))


def test_scores_are_pure_vmappable_and_in_unit_interval(tiny):
    imgs = jax.random.uniform(jax.random.key(4), (6, 32, 32))
    m, v = tiny["classifier-ssop"]
    q = make_qc(m, v, expectation=True)
    batch = jax.jit(jax.vmap(q))(imgs)
    single = jax.jit(q)(imgs[2])
    assert batch.shape == (6,)
    assert_allclose(batch[2], single)
    assert bool(jnp.all((batch >= 0) & (batch <= 1)))
    qa = jax.jit(jax.vmap(make_qc(m, v)))(imgs)
    assert_allclose(qa * 4, jnp.round(qa * 4))  # argmax scores are grades (g-1)/4
    logits = jax.jit(m.apply)(v, jax.vmap(lambda im: preprocess(im, m.config.input))(imgs))
    assert_allclose(qa, jnp.argmax(logits, axis=1) / 4)
    # expectation mode (the study's): E[grade − 1] / 4 under the softmax, in NumPy from the logits
    z = np.asarray(logits, np.float64)
    p = np.exp(z - z.max(axis=1, keepdims=True))
    p /= p.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(np.asarray(batch), p @ np.arange(5) / 4, atol=1e-5)
    mu, vu = tiny["unet"]
    qs = jax.jit(jax.vmap(make_qs(mu, vu)))(jax.random.uniform(jax.random.key(5), (6, 48, 48)))
    assert qs.shape == (6,) and bool(jnp.all((qs >= 0) & (qs <= 1)))
    prob = jax.nn.sigmoid(jax.jit(mu.apply)(vu, jax.vmap(lambda im: preprocess(im, INP))(imgs)))
    ref = np.clip(np.asarray(prob).mean(axis=(1, 2)) / 0.2, 0, 1)
    assert_allclose(jax.jit(jax.vmap(make_qs(mu, vu)))(imgs), ref)


def test_qc_with_force():
    q = jnp.array([0.5, 0.75, 1.0])
    out = qc_with_force(q, jnp.array([4.0, 5.0, 12.0]), f_min=5.0)
    assert_allclose(out, [0.0, 0.75, 1.0])


def test_save_load_round_trip(tiny, tmp_path):
    x = jax.random.normal(jax.random.key(6), (2, 32, 32, 3))
    for kind, (m, v) in tiny.items():
        save_estimator(tmp_path / kind, kind, m.config, v, note="test")
        m2, v2, meta = load_estimator(tmp_path / kind)
        assert meta["kind"] == kind and meta["note"] == "test"
        assert m2.config == m.config
        assert_allclose(jax.jit(m2.apply)(v2, x), jax.jit(m.apply)(v, x))
    with pytest.raises(FileNotFoundError, match="meta.json"):
        load_estimator(tmp_path / "nothing")


def test_apply_variants_take_variables_as_traced_arguments(tiny):
    from jaxus.iqe_flax import qc_apply, qs_apply

    imgs = jax.random.uniform(jax.random.key(7), (4, 32, 32))
    for kind, apply, make in (("classifier-ssop", qc_apply, make_qc), ("unet", qs_apply, make_qs)):
        m, v = tiny[kind]
        f = jax.jit(jax.vmap(lambda v, im, m=m, apply=apply: apply(m, v, im), in_axes=(None, 0)))
        assert_allclose(f(v, imgs), jax.jit(jax.vmap(make(m, v)))(imgs))
        # a different set of weights changes the output without recompiling the function
        leaves, tree = jax.tree.flatten(v)
        noise = jax.random.split(jax.random.key(8), len(leaves))
        v2 = jax.tree.unflatten(tree, [x + 0.5 * jax.random.normal(k, x.shape, x.dtype)
                                       if x.ndim > 1 else x for x, k in zip(leaves, noise, strict=True)])
        out2 = f(v2, imgs)
        assert_allclose(out2, jax.jit(jax.vmap(make(m, v2)))(imgs))
        if kind == "classifier-ssop":  # (the untrained tiny U-Net's q_s is clipped at 1 for both)
            assert not np.allclose(np.asarray(out2), np.asarray(f(v, imgs)))
        assert f._cache_size() == 1
