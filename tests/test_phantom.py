"""Tests of the simulated phantom: contact physics, images, ground truth, landscape, dataset I/O.

Small images (48×48) and one batch shape keep compilation to a few programs; the quality rule is
the same at every size (areas in m², angles in rad).
"""

from __future__ import annotations

import functools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxus import space
from jaxus.phantom import (
    PHANTOMS,
    Phantom,
    ScanConfig,
    dataset,
    fan_mask,
    make_phantom,
    scan,
    stack_phantoms,
)
from jaxus.phantom.contact import PROBE_RADIUS, rotation
from jaxus.phantom.dataset import (
    MANIFEST_FIELDS,
    assign_splits,
    read_manifest,
    sample_balanced,
    write_dataset,
)

CFG = ScanConfig(image_size=(48, 48))
BATCH = 100  # every batched scan in this file has this shape (one compile)
NAMES = ("P0", "P1", "P2")


# vmap over stacked phantoms *and* poses: the one batched program of this file.
_scan_stacked = jax.jit(jax.vmap(functools.partial(scan, config=CFG), in_axes=(0, 0)))


def _head(a, n):
    return np.asarray(a)[:n]


def _scans(names, poses: np.ndarray):
    """Scans of ``poses[i]`` on phantom ``names[i]`` (or one name for all), in padded chunks."""
    if isinstance(names, str):
        names = [names] * len(poses)
    out = []
    for i in range(0, len(poses), BATCH):
        chunk, nm = poses[i : i + BATCH], list(names[i : i + BATCH])
        pad = np.concatenate([chunk, np.repeat(chunk[:1], BATCH - len(chunk), 0)])
        nm = nm + [nm[0]] * (BATCH - len(nm))
        phs = stack_phantoms([PHANTOMS[n] for n in nm])
        s = _scan_stacked(phs, jnp.asarray(pad, jnp.float32))
        out.append(jax.tree_util.tree_map(functools.partial(_head, n=len(chunk)), s))
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *out)


@pytest.fixture(scope="module")
def lhs_scans():
    poses = np.asarray(space.latin_hypercube(jax.random.key(7), 300))
    return poses, {n: _scans(n, poses) for n in NAMES}


def test_settled_force_matches_command_within_1pct():
    poses = np.asarray(space.uniform(jax.random.key(0), BATCH))
    st = _scans([NAMES[i % 3] for i in range(BATCH)], poses).contact
    rel = np.abs(np.asarray(st.force) - poses[:, 2]) / poses[:, 2]
    assert rel.max() < 0.01, rel.max()
    # Independent check: with a frictionless contact the normal force is f / cos(tilt), where
    # cos(tilt) is the z-component of the probe axis computed here from the pose.
    cos_tilt = np.cos(poses[:, 3]) * np.cos(poses[:, 4])
    np.testing.assert_allclose(np.asarray(st.normal_force), poses[:, 2] / cos_tilt, rtol=0.01)


def test_dynamic_settle_comes_to_rest_at_the_commanded_force():
    from jaxus.phantom import contact

    poses = jnp.asarray(space.uniform(jax.random.key(4), 24))
    phs = stack_phantoms([PHANTOMS[NAMES[i % 3]] for i in range(24)])
    st = jax.jit(jax.vmap(lambda ph, p: contact.settle(ph, p, method="dynamic", steps=100,
                                                       timestep=0.004)))(phs, poses)
    np.testing.assert_allclose(np.asarray(st.force), np.asarray(poses[:, 2]), rtol=0.01)
    assert np.all(np.asarray(st.speed) < 1e-2)  # residual slide speed (m/s)


def test_softest_allowed_phantom_settles_and_softer_is_refused():
    from jaxus.phantom import contact
    from jaxus.phantom.phantoms import MAX_CONTACT_TIMECONST

    soft = make_phantom(contact_timeconst=MAX_CONTACT_TIMECONST)
    poses = jnp.array([[0.0, 0.0, 20.0, 0.0, 0.0, 0.0], [0.0, 0.0, 20.0, 0.2, 0.2, 0.5]])
    st = jax.jit(jax.vmap(lambda p: contact.settle(soft, p)))(poses)
    np.testing.assert_allclose(np.asarray(st.force), 20.0, rtol=0.01)
    with pytest.raises(ValueError, match="contact_timeconst"):
        make_phantom(contact_timeconst=2 * MAX_CONTACT_TIMECONST)


@pytest.mark.parametrize("method", ["equilibrium", "dynamic"])
def test_capped_solver_settles_like_mujocos_defaults(monkeypatch, method):
    # the capped Newton solver (contact.SOLVER_ITERATIONS) against MuJoCo's 100 / 50 iterations
    from jaxus.phantom import contact

    poses = jnp.asarray(space.latin_hypercube(jax.random.key(11), 24))
    names = [NAMES[i % 3] for i in range(24)]
    phs = stack_phantoms([PHANTOMS[n] for n in names])

    def settle_all():
        f = jax.vmap(lambda ph, p: contact.settle(ph, p, method=method, steps=60, timestep=0.006))
        return jax.jit(f)(phs, poses)

    capped = settle_all()
    original = contact.mjx_model
    monkeypatch.setattr(contact, "mjx_model", lambda: original(100, 50))
    full = settle_all()
    assert contact.mjx_model().opt.iterations == 100
    # the equilibrium's root search amplifies the capped solver's ~1e-4 force noise a little
    rtol = 1e-4 if method == "dynamic" else 2e-3
    for field in ("force", "slide", "contact_fraction"):
        np.testing.assert_allclose(np.asarray(getattr(capped, field)),
                                   np.asarray(getattr(full, field)), rtol=rtol, atol=1e-6)


def test_equilibrium_settle_is_where_mujoco_comes_to_rest():
    # Independent oracle: MuJoCo's C simulator (default solver, 100 Newton iterations) run in time
    # for 2 s from 2 mm above, one pose at a time, against the MJX root search.
    import mujoco

    from jaxus.phantom import contact

    poses = np.asarray(space.latin_hypercube(jax.random.key(5), 9))
    names = [NAMES[i % 3] for i in range(9)]
    eq = jax.jit(jax.vmap(contact.settle))(stack_phantoms([PHANTOMS[n] for n in names]),
                                           jnp.asarray(poses))
    m = mujoco.MjModel.from_xml_string(contact.SCENE_XML)
    d = mujoco.MjData(m)
    for i, (name, (x, y, f_z, roll, pitch, yaw)) in enumerate(zip(names, poses, strict=True)):
        m.body_pos[1] = [x, y, 0.0]
        m.body_quat[1] = np.asarray(contact.quaternion(roll, pitch, yaw))
        m.geom_solref[:] = [float(PHANTOMS[name].contact_timeconst), 1.0]
        mujoco.mj_resetData(m, d)
        d.ctrl[0] = f_z
        d.qpos[0] = float(eq.slide[i]) - 2e-3  # 2 mm above the rest found by MJX
        for _ in range(1000):
            mujoco.mj_step(m, d)
        assert abs(d.qvel[0]) < 1e-5, d.qvel[0]
        assert abs(-d.qfrc_constraint[0] - f_z) < 1e-3 * f_z
        assert abs(d.qpos[0] - float(eq.slide[i])) < 1e-5, (d.qpos[0], float(eq.slide[i]))
        np.testing.assert_allclose(float(eq.force[i]), f_z, rtol=2e-3)


def test_indentation_grows_with_force_and_is_a_few_mm():
    forces = np.linspace(5.0, 20.0, 16)
    rng = np.random.default_rng(1)
    base = np.array(space.uniform(jax.random.key(3), 3))
    base[0, 3:5] = 0.0  # one untilted probe for the geometric check below
    poses = np.repeat(base, 16, 0)
    poses[:, 2] = np.tile(forces, 3)
    st = _scans(NAMES[int(rng.integers(0, 3))], poses).contact
    ind = np.asarray(st.indentation).reshape(3, 16)
    assert np.all(np.diff(ind, axis=1) > 0), ind
    assert np.all((ind > 5e-4) & (ind < 8e-3)), ind
    # Stiffening: the second 7.5 N adds less depth than the first.
    assert np.all(ind[:, -1] - ind[:, 8] < ind[:, 8] - ind[:, 0])
    # Geometric independent check: the lowest face point sits `indentation` below z = 0.
    rot = np.asarray(st.rot)
    lowest = np.asarray(st.apex)[:, 2] - PROBE_RADIUS
    untilted = np.isclose(rot[:, 2, 2], 1.0)
    np.testing.assert_allclose(-lowest[untilted], np.asarray(st.indentation)[untilted], atol=1e-6)


def test_ballistic_layer_is_stiffer():
    pose = np.tile([0.0, 0.0, 12.0, 0.0, 0.0, 0.0], (2, 1))
    ind = _scans(["P0", "P2"], pose).contact.indentation
    assert ind[1] < ind[0]


def test_same_pose_same_image_and_nearby_poses_correlate(lhs_scans):
    poses, scans = lhs_scans
    again = _scans("P0", poses[:BATCH])
    np.testing.assert_array_equal(again.image, scans["P0"].image[:BATCH])
    # A 0.5 mm step correlates strongly; a pose 3 cm away does not (speckle fixed in the phantom).
    p = np.array([[0.005, 0.0, 14.0, 0.0, 0.0, 0.1]], np.float32)
    near = p + np.array([[5e-4, 0, 0, 0, 0, 0]], np.float32)
    far = p + np.array([[0.0, 0.018, 0, 0, 0, 0]], np.float32)
    s = _scans("P0", np.concatenate([p, near, far]))
    fan = fan_mask(CFG.imaging)
    c_near = np.corrcoef(s.image[0][fan], s.image[1][fan])[0, 1]
    c_far = np.corrcoef(s.image[0][fan], s.image[2][fan])[0, 1]
    assert c_near > 0.6 and c_near > c_far + 0.2, (c_near, c_far)


def test_images_in_range_and_masks_inside_fan(lhs_scans):
    _, scans = lhs_scans
    fan = fan_mask(CFG.imaging)
    for s in scans.values():
        assert s.image.shape[1:] == (48, 48) and s.image.dtype == np.float32
        assert s.image.min() >= 0 and s.image.max() <= 1
        assert np.all(s.image[:, ~fan] == 0)
        assert np.all(s.mask[:, ~fan] == 0)
        assert s.mask.any()
        assert set(np.unique(s.mask)) <= {0.0, 1.0}


def test_grade_rule_and_contact_minimum(lhs_scans):
    poses, scans = lhs_scans
    for name, s in scans.items():
        q, g = s.quality, s.grade
        assert np.all((q >= 0) & (q <= 1))
        below = poses[:, 2] < float(PHANTOMS[name].min_force)
        assert np.all(g[below] == 1) and np.all(q[below] == 0)
        expect = np.minimum(5, 1 + np.floor(5 * q)).astype(int)
        np.testing.assert_array_equal(g[~below], expect[~below])
        assert np.all((q > 0.8) == (g == 5) | (q == 0.8))
        np.testing.assert_allclose(s.force, poses[:, 2], rtol=0.01)


def test_hqr_share_under_lhs_is_about_9pct(lhs_scans):
    _, scans = lhs_scans
    for name, s in scans.items():
        share = float(np.mean(s.quality > 0.8))
        assert 0.05 <= share <= 0.15, (name, share)


def test_every_pose_parameter_matters(lhs_scans):
    poses, scans = lhs_scans
    for name in NAMES:
        best = poses[int(np.argmax(scans[name].quality))]
        sweeps = []
        for d in range(6):
            grid = np.linspace(space.REGION.low[d], space.REGION.high[d], 16)
            p = np.repeat(best[None], 16, 0)
            p[:, d] = grid
            sweeps.append(p)
        q = _scans(name, np.concatenate(sweeps)).quality.reshape(6, 16)
        assert scans[name].quality.max() > 0.8
        assert np.all(q.min(axis=1) < 0.8), (name, q.min(axis=1))


def test_landscape_differs_between_phantoms(lhs_scans):
    _, scans = lhs_scans
    q0, q2 = scans["P0"].quality, scans["P2"].quality
    assert np.mean(np.abs(q0 - q2)) > 0.01


def test_vmap_equals_python_loop(lhs_scans):
    poses, scans = lhs_scans
    for i in range(3):
        one = scan(PHANTOMS["P1"], jnp.asarray(poses[i]), CFG)
        np.testing.assert_allclose(scans["P1"].image[i], one.image, atol=2e-4)
        np.testing.assert_array_equal(scans["P1"].mask[i], one.mask)
        np.testing.assert_allclose(scans["P1"].quality[i], one.quality, atol=1e-5)
        np.testing.assert_allclose(scans["P1"].force[i], one.force, rtol=1e-4)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="shape"):
        scan(PHANTOMS["P0"], jnp.zeros(5), CFG)
    with pytest.raises(TypeError):
        scan({"not": "a phantom"}, jnp.zeros(6), CFG)
    with pytest.raises(ValueError):
        make_phantom(bladder_axes=(0.03, -0.01, 0.02))
    with pytest.raises(ValueError):
        make_phantom(bladder_center=(0, 0, -0.01))  # pokes through the surface
    with pytest.raises(ValueError):
        ScanConfig(image_size=(4, 4))
    with pytest.raises(ValueError, match="unknown phantom"):
        sample_balanced(jax.random.key(0), 10, ("P9",), CFG)


def test_user_phantom_is_a_pytree():
    ph = make_phantom(bladder_fill=0.5, layer_thickness=0.005, speckle_seed=9)
    assert isinstance(ph, Phantom)
    leaves = jax.tree_util.tree_leaves(ph)
    assert all(isinstance(x, jax.Array) for x in leaves)
    np.testing.assert_allclose(ph.effective_axes, ph.bladder_axes * 0.5 ** (1 / 3), rtol=1e-6)
    np.testing.assert_allclose(ph.bladder_center[2], -0.050 - 0.005, rtol=1e-6)


def test_rotation_is_orthonormal():
    r = np.asarray(rotation(0.1, -0.2, 0.4))
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-6)


def test_assign_splits_is_stratified():
    grades = np.repeat(np.arange(1, 6), 458)
    split = assign_splits(grades, 229, seed=0)
    assert (split == "val").sum() == 229
    per = [(split[grades == g] == "val").sum() for g in range(1, 6)]
    assert max(per) - min(per) <= 1
    np.testing.assert_array_equal(split, assign_splits(grades, 229, seed=0))


def test_dataset_writer_round_trips(tmp_path, monkeypatch):
    cv2 = pytest.importorskip("cv2")

    # Reuse this file's compiled batch program (same config and batch shape) to save a compile.
    def stacked_scan_batch(ph, poses, config):
        assert config == CFG and poses.shape == (BATCH, 6)
        return _scan_stacked(stack_phantoms([ph] * BATCH), poses)

    monkeypatch.setattr(dataset, "scan_batch", stacked_scan_batch)
    recs = sample_balanced(
        jax.random.key(1), 10, ("P0", "P1"), CFG, screen_size=48, batch=BATCH, render_batch=BATCH
    )
    assert sorted(r.grade for r in recs) == [1, 1, 2, 2, 3, 3, 4, 4, 5, 5]
    root = str(tmp_path / "ds")
    write_dataset(root, recs, n_val=1, seed=0)
    rows = read_manifest(root)
    with open(os.path.join(root, "manifest.csv")) as fh:
        assert fh.readline().strip() == ",".join(MANIFEST_FIELDS)
    assert len(rows) == 10 and sum(r["split"] == "val" for r in rows) == 1
    for row, rec in zip(rows, recs, strict=True):
        assert row["image"] == f"images/{rec.grade}/{row['id']}.png"
        img = cv2.imread(os.path.join(root, row["image"]), cv2.IMREAD_UNCHANGED)
        msk = cv2.imread(os.path.join(root, row["mask"]), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(img, rec.image)
        np.testing.assert_array_equal(msk, rec.mask)
        assert set(np.unique(msk)) <= {0, 255}
        assert int(row["grade"]) == rec.grade and row["phantom"] == rec.phantom
        np.testing.assert_allclose(
            [float(row[k]) for k in ("x", "y", "f_z", "roll", "pitch", "yaw")],
            rec.pose,
            rtol=1e-5,
            atol=1e-9,
        )
        with open(os.path.join(root, row["polygon"])) as fh:
            poly = json.load(fh)
        assert poly["image"] == row["image"] and (poly["width"], poly["height"]) == (48, 48)
        if msk.any():
            # Rasterising the polygon recovers the mask (up to the boundary pixels).
            filled = np.zeros_like(msk)
            cv2.fillPoly(filled, [np.array(poly["polygons"][0], np.int32)], 255)
            inter = np.logical_and(filled > 0, msk > 0).sum()
            union = np.logical_or(filled > 0, msk > 0).sum()
            assert inter / union > 0.8
        else:
            assert poly["polygons"] == []
