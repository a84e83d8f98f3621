"""jaxus study: the closed-loop program, reproducibility, stage caching/resume, the report.

The closed-loop tests use the real GP/EI/IQE code with tiny networks but a cheap analytic stand-in
for the MJX simulator (``scan_fn``): compiling MJX inside the BO program takes minutes on a 2-core
CPU. The full path (MJX in the loop) runs in ``jaxus study`` and in ``test_tiny_study_end_to_end``
(marked slow, skipped unless JAXUS_SLOW=1).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import XLA_FAST as FAST
from helpers import fake_scan

from jaxus import bo, deep_kernel, space
from jaxus.iqe_flax import estimator
from jaxus.iqe_flax.transforms import InputConfig
from jaxus.phantom import PHANTOMS, ScanConfig, stack_phantoms
from jaxus.study import config as study_config
from jaxus.study import pipeline, report
from jaxus.study.loop import make_closed_loop, make_loop_parts, make_objective, run_parts

S = 16
INP = InputConfig(size=S, channels=1, mean=(0.449,), std=(0.226,))
SC = ScanConfig(image_size=(S, S), physics_steps=5)
BOC = bo.BOConfig(n_steps=3, n_init=2, n_candidates=16, n_starts=2, ascent_steps=3)
NAMES = ("P0", "P1", "P2")


def _compile(fn, *args):
    return jax.jit(fn).lower(*args).compile(compiler_options=FAST)


@pytest.fixture(scope="module")
def loop():
    mc = estimator.build_model("classifier-ssop", estimator.default_config(
        "classifier-ssop", stage_sizes=(1,), width=4, ssop_channels=8, ssop_grid=2, input=INP))
    ms = estimator.build_model("unet", estimator.default_config(
        "unet", width=4, depth=1, area_ref=0.2, input=INP))
    variables = {"qc": estimator.init_variables(mc, 0), "qs": estimator.init_variables(ms, 1)}
    study = make_closed_loop(SC, BOC, "rbf", mc, ms, expectation=True, scan_fn=fake_scan)
    phantoms = stack_phantoms([PHANTOMS[n] for n in NAMES])
    keys = jax.random.split(jax.random.PRNGKey(3), 2 * 3 * 2).reshape(2, 3, 2, -1)
    fn = _compile(study, keys, phantoms, variables, None)
    tr = fn(keys, phantoms, variables, None)
    objective = make_objective(SC, mc, ms, expectation=True, scan_fn=fake_scan)
    return dict(study=study, fn=fn, phantoms=phantoms, keys=keys, variables=variables,
                trace=tr, objective=objective, models=(mc, ms))


def test_trace_shapes_and_force_gate(loop):
    tr = loop["trace"]
    assert tr.poses.shape == (2, 3, 2, BOC.n_total, 6)
    assert tr.qualities.shape == (2, 3, 2, BOC.n_total)
    q, f = np.asarray(tr.qualities), np.asarray(tr.poses[..., 2])
    assert np.all((q >= 0) & (q <= 1))
    fmin = np.asarray(loop["phantoms"].min_force)[None, :, None, None]
    assert np.all(q[f < fmin] == 0)  # q = 0 below the phantom's contact minimum


def _run_alone(loop, cfg, f, p, r, feedbacks=("qc", "qs"), names=NAMES):
    """The cell's run as one plain ``bo.run`` on the per-pose objective (no batching)."""
    fb = feedbacks[f]
    phantom = PHANTOMS[names[p]]

    def one(key):
        return bo.run(key, lambda pose: loop["objective"](phantom, fb, loop["variables"], pose),
                      cfg)

    key = loop["keys"][f, p, r]
    return _compile(one, key)(key)


def _assert_same_head(alone, batched):
    head = BOC.n_init + 1  # BO amplifies batched-vs-unbatched float32 rounding: compare the head
    np.testing.assert_allclose(np.asarray(alone.poses[:head]), np.asarray(batched.poses[:head]),
                               rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(np.asarray(alone.qualities[:head]),
                               np.asarray(batched.qualities[:head]), atol=1e-4)


def test_batched_cell_equals_a_plain_bo_run(loop):
    # the study's hand-batched loop (one scan of all runs, row f scored by feedback f's network)
    # against bo.run of that one cell
    for f, p, r in ((1, 2, 1), (0, 0, 0)):
        batched = jax.tree.map(lambda a, f=f, p=p, r=r: a[f, p, r], loop["trace"])
        _assert_same_head(_run_alone(loop, BOC, f, p, r), batched)


@pytest.mark.parametrize("method", ["deep", "dkl"])
def test_deep_kernel_rows_use_their_own_feature_map(loop, method):
    # two different φ_D (one per feedback): each row's runs must equal bo.run with its own (for
    # DKL: its own starting φ_D, fine-tuned within the run)
    mc, ms = loop["models"]
    dks = [deep_kernel.init(jax.random.PRNGKey(s), hidden=(8, 8)) for s in (0, 1)]
    study = make_closed_loop(SC, BOC, method, mc, ms, expectation=True, scan_fn=fake_scan)
    phantoms = jax.tree.map(lambda a: a[:1], loop["phantoms"])
    keys = loop["keys"][:, :1, :1]
    dk_params = jax.tree.map(lambda *a: jnp.stack(a), *dks)
    tr = _compile(study, keys, phantoms, loop["variables"], dk_params)(
        keys, phantoms, loop["variables"], dk_params)
    for f in (0, 1):
        cfg = bo.method_config(method, BOC, deep_kernel_params=dks[f])
        _assert_same_head(_run_alone(loop, cfg, f, 0, 0),
                          jax.tree.map(lambda a, f=f: a[f, 0, 0], tr))


def test_baseline_methods_and_ground_truth_feedback_equal_plain_runs(loop):
    # TuRBO-1 (its trust region lives in the state: init, acquire and update all need the method's
    # config) with the simulator's own label as feedback ("gt": no estimator, no force gate)
    # against bo.run of the same cell; LHS (no GP) against its plan from bo.init
    mc, ms = loop["models"]
    phantoms = jax.tree.map(lambda a: a[1:], loop["phantoms"])  # P1, P2
    keys = loop["keys"][:1, 1:, :1]
    runs = {}
    for method in ("turbo", "lhs"):
        study = make_closed_loop(SC, BOC, method, mc, ms, expectation=True, scan_fn=fake_scan,
                                 feedbacks=("gt",))
        runs[method] = _compile(study, keys, phantoms, loop["variables"], None)(
            keys, phantoms, loop["variables"], None)
    tr = runs["turbo"]
    alone = _run_alone(dict(loop, keys=keys), bo.method_config("turbo", BOC), 0, 1, 0, ("gt",),
                       NAMES[1:])
    _assert_same_head(alone, jax.tree.map(lambda a: a[0, 1, 0], tr))
    truth = jax.vmap(jax.vmap(jax.vmap(lambda ph, pose: fake_scan(ph, pose, SC).quality,
                                       in_axes=(None, 0)), in_axes=(None, 0)), in_axes=(0, 0))(
        phantoms, tr.poses[0])
    np.testing.assert_allclose(np.asarray(tr.qualities[0]), np.asarray(truth), rtol=1e-6)
    lhs = bo.method_config("lhs", BOC)
    for p in (0, 1):
        plan = space.from_unit(bo.init(keys[0, p, 0], lhs).method_state, lhs.box)
        np.testing.assert_allclose(np.asarray(runs["lhs"].poses[0, p, 0]), np.asarray(plan),
                                   rtol=1e-6)


def test_loop_ground_truth_is_the_label_of_each_evaluated_pose(loop):
    # with_ground_truth: the program also returns the simulator's label of every image it
    # scanned, in the trace's pose order (design points, then the BO steps); it must equal a
    # re-scan of the trace's poses, and the trace itself must not change
    mc, ms = loop["models"]
    study = make_closed_loop(SC, BOC, "rbf", mc, ms, expectation=True, scan_fn=fake_scan,
                             with_ground_truth=True)
    args = (loop["keys"], loop["phantoms"], loop["variables"], None)
    tr, (gq, gg) = _compile(study, *args)(*args)
    jax.tree.map(np.testing.assert_array_equal, tr, loop["trace"])
    poses = np.asarray(tr.poses)  # (F, P, R, T, 6)
    assert gq.shape == gg.shape == poses.shape[:-1]
    rescan = jax.vmap(lambda ph, p: fake_scan(ph, p, SC))
    for p_i, name in enumerate(NAMES):
        mine = poses[:, p_i].reshape(-1, 6)
        ph = jax.tree.map(lambda a, i=p_i, n=len(mine): jnp.broadcast_to(a[i], (n,) + a.shape[1:]),
                          loop["phantoms"])
        s = rescan(ph, jnp.asarray(mine))
        np.testing.assert_allclose(np.asarray(gq)[:, p_i].reshape(-1), s.quality, rtol=1e-6,
                                   atol=1e-7, err_msg=name)
        np.testing.assert_array_equal(np.asarray(gg)[:, p_i].reshape(-1), s.grade)
    assert len(np.unique(np.asarray(gq))) > 10  # not a constant: every pose has its own label


def test_host_driven_parts_equal_the_one_scan_program(loop):
    # the study runs the loop's parts as separate programs from a host loop (one evaluate program
    # for every method); it must give make_closed_loop's one-scan trace, design steps, BO steps,
    # fitted params and all, bit for bit (same ops, same compiler options, on one CPU device)
    mc, ms = loop["models"]
    parts = make_loop_parts(SC, BOC, "rbf", mc, ms, expectation=True, scan_fn=fake_scan)
    jitted = type(parts)(*(jax.jit(f, compiler_options=FAST) for f in parts))
    tr = run_parts(jitted, BOC.n_total, loop["keys"], loop["phantoms"],
                   loop["variables"], None)
    # (the reference trace is the one-scan program's, so a wrong order of design and BO steps or
    # a stale carry between the parts shows here)
    jax.tree.map(np.testing.assert_array_equal, tr, loop["trace"])


def test_scores_in_blocks_equal_one_batch_and_each_image_alone(loop):
    """score_batch: the estimators score the P·R images of a row in blocks (3 × 4 + 3 here);
    each image's q must be what one batch gives and what scoring it alone (the objective) gives."""
    from jaxus.study.loop import make_evaluate

    mc, ms = loop["models"]
    poses = space.from_unit(jax.random.uniform(jax.random.PRNGKey(8), (2, 3, 5, 6)), BOC.box)
    poses = poses.at[..., 2].set(jnp.linspace(3.0, 15.0, 5))  # forces both sides of the gate
    fns = {b: jax.jit(make_evaluate(SC, mc, ms, True, fake_scan, score_batch=b, scan_batch=b,
                                    with_ground_truth=True), compiler_options=FAST)
           for b in (0, 4)}
    (q0, t0), (qb, tb) = (fns[b](poses, loop["phantoms"], loop["variables"]) for b in (0, 4))
    q0, qb = np.asarray(q0), np.asarray(qb)
    np.testing.assert_allclose(qb, q0, rtol=0, atol=1e-6)
    jax.tree.map(np.testing.assert_array_equal, tb, t0)  # the simulator's labels, in blocks of 4
    one = jax.jit(loop["objective"], static_argnums=1, compiler_options=FAST)
    for f, fb in enumerate(("qc", "qs")):
        for p, r in ((0, 0), (1, 3), (2, 4)):
            ph = jax.tree.map(lambda a, p=p: a[p], loop["phantoms"])
            alone = float(one(ph, fb, loop["variables"], poses[f, p, r]))
            assert qb[f, p, r] == pytest.approx(alone, abs=1e-5), (fb, p, r)
    assert len(np.unique(qb.round(4))) > 4  # not a constant the test could not tell apart
    for name in ("score_batch", "scan_batch"):
        with pytest.raises(ValueError, match=name):
            make_evaluate(SC, mc, ms, **{name: -1})
    # in blocks with a remainder (10 poses per phantom in blocks of 4): the simulator is traced
    # once (padded blocks, no second copy for the rest), and the blocks are a loop in the program
    traces = []

    def counted_scan(ph, pose, sc):
        traces.append(1)
        return fake_scan(ph, pose, sc)

    args = (poses, loop["phantoms"], loop["variables"])
    for b in (0, 4):
        traces.clear()
        jaxpr = str(jax.make_jaxpr(make_evaluate(SC, mc, ms, True, counted_scan, scan_batch=b,
                                                 score_batch=b))(*args))
        assert len(traces) == 1, (b, len(traces))
        assert (" scan[" in jaxpr) == (b > 0)


def test_feedback_rows_must_match_the_keys(loop):
    mc, ms = loop["models"]
    study = make_closed_loop(SC, BOC, "rbf", mc, ms, scan_fn=fake_scan, feedbacks=("qs",))
    with pytest.raises(ValueError, match="leading axis of 1"):
        study(loop["keys"], loop["phantoms"], loop["variables"], None)  # keys have 2 rows


def test_programs_compiled_ahead_on_threads_equal_sequential_compiles(loop):
    # compile_ahead traces each program in turn and compiles them on worker threads; the
    # executables must be the sequential compile's (same numbers, bit for bit)
    mc, ms = loop["models"]
    args = (loop["keys"], loop["phantoms"], loop["variables"], None)

    def lower(method):
        study = make_closed_loop(SC, BOC, method, mc, ms, expectation=True, scan_fn=fake_scan)
        return {"lowered": jax.jit(study, compiler_options=FAST).trace(*args).lower()}

    ahead = pipeline.compile_ahead(lower, ["random", "rbf"], workers=2)
    for method, fut in ahead.items():
        threaded = fut.result()["compiled"](*args)
        sequential = lower(method)["lowered"].compile()(*args)
        jax.tree.map(np.testing.assert_array_equal, threaded, sequential)
    assert not np.array_equal(ahead["rbf"].result()["compiled"](*args).qualities,
                              ahead["random"].result()["compiled"](*args).qualities)


def test_same_seed_same_results(loop):
    # a fresh build and compile of the program gives the same numbers, and each run's trace
    # depends on its own key only: with the run axis reversed, the trace comes back reversed
    mc, ms = loop["models"]
    fresh = _compile(make_closed_loop(SC, BOC, "rbf", mc, ms, expectation=True, scan_fn=fake_scan),
                     loop["keys"], loop["phantoms"], loop["variables"], None)
    again = fresh(loop["keys"], loop["phantoms"], loop["variables"], None)
    jax.tree.map(np.testing.assert_array_equal, again, loop["trace"])
    flipped = loop["fn"](loop["keys"][:, :, ::-1], loop["phantoms"], loop["variables"], None)
    np.testing.assert_array_equal(np.asarray(flipped.poses)[:, :, ::-1],
                                  np.asarray(loop["trace"].poses))
    np.testing.assert_array_equal(np.asarray(flipped.qualities)[:, :, ::-1],
                                  np.asarray(loop["trace"].qualities))


def test_stage_hashes_follow_dependencies():
    a = pipeline.stage_dirs(study_config.preset("quick"))
    b = pipeline.stage_dirs(study_config.preset("quick", runs=7))
    for s in ("dataset", "iqe", "dkdata", "dk"):
        assert a[s][0] == b[s][0]  # more runs: nothing upstream of BO recomputes
    assert a["bo"][0] != b["bo"][0] and a["report"][0] != b["report"][0]
    c = pipeline.stage_dirs(study_config.preset("quick", iqe_epochs=3))
    assert c["dataset"][0] == a["dataset"][0] and c["iqe"][0] != a["iqe"][0]
    for change in ({"settle": "dynamic"}, {"settle_iterations": 8}):  # the simulator changed
        d = pipeline.stage_dirs(study_config.preset("quick", **change))
        assert all(d[s][0] != a[s][0] for s in ("dataset", "dkdata", "bo")), change
    assert c["dk"][0] != a["dk"][0]  # downstream of the IQE
    # sharded over 4 devices: the BO stage (rounding differs) and its report move, nothing else;
    # one device keeps the unsharded hashes
    e = pipeline.stage_dirs(study_config.preset("quick"), 4)
    assert [e[s][0] == a[s][0] for s in pipeline.STAGES] == [True] * 4 + [False] * 2
    assert pipeline.stage_dirs(study_config.preset("quick"), 1) == a
    # the estimators' blocks (score_batch): likewise the BO stage and its report only
    for name in ("score_batch", "scan_batch"):
        g = pipeline.stage_dirs(study_config.preset("quick", **{name: 64}))
        assert [g[s][0] == a[s][0] for s in pipeline.STAGES] == [True] * 4 + [False] * 2
        with pytest.raises(ValueError, match=name):
            study_config.preset("quick", **{name: -1})
    assert (pipeline.stage_dirs(study_config.preset("quick", score_batch=64))["bo"]
            != pipeline.stage_dirs(study_config.preset("quick", scan_batch=64))["bo"])
    # each method's cached runs (and the evaluate program's export key) follow them too
    inputs = {u: f"/x/{u}-0" for u in pipeline.UPSTREAM["bo"]}
    md = [pipeline.method_dir(study_config.preset("quick", **k), "/x", inputs, "rbf")
          for k in ({}, {"score_batch": 64}, {"scan_batch": 64})]
    assert len(set(md)) == 3
    for bad in (2.5, True, "8"):
        with pytest.raises(ValueError, match="scan_batch"):
            study_config.preset("quick", scan_batch=bad)


def test_overrides_parse_validate_and_rehash():
    over = study_config.parse_overrides(
        ["iqe_epochs=7", 'unet={"width": 16, "dtype": "bfloat16"}', "timestep=1",
         'phantoms=["P0", "P2"]'])
    assert over == {"iqe_epochs": 7, "unet": (("dtype", "bfloat16"), ("width", 16)),
                    "timestep": 1.0, "phantoms": ("P0", "P2")}
    # a network override merges into the preset's entries instead of replacing them
    quick = study_config.preset("quick")
    merged = study_config.parse_overrides(['classifier={"width": 16}'], quick)["classifier"]
    assert dict(merged) == {**dict(quick.classifier), "width": 16}
    cfg = study_config.preset("paper", **over)
    base = pipeline.stage_dirs(study_config.preset("paper"))
    new = pipeline.stage_dirs(cfg)
    assert new["dataset"][0] != base["dataset"][0]  # timestep is in the hash (dynamic settle)
    for bad, says in (("iqe_epochs=2.5", "int"), ("nope=1", "iqe_epochs"), ("unet=3", "JSON object"),
                      ("write_png=1", "bool"), ("runs", "KEY=VALUE"),
                      ('unet={"widht": 16}', "widht"), ('phantoms=["P9"]', "P9"),
                      ("runs=0", "runs")):
        with pytest.raises(ValueError, match=says):
            study_config.preset("paper", **study_config.parse_overrides([bad]))


def test_iqe_training_configs_layer_recipe_shared_and_per_network_settings():
    paper = study_config.preset("paper")
    cls = pipeline.iqe_train_config(paper, "classifier-ssop")
    unet = pipeline.iqe_train_config(paper, "unet")
    # the paper preset: early stopping on a validation split, the classifier at batch 64 with the
    # linearly scaled USQNet rate, the U-Net at the shared batch 16 with its own recipe (Adam)
    assert (cls.batch_size, cls.lr_base_batch, cls.optimizer, cls.lr) == (64, 16, "sgd", 5e-3)
    assert (unet.batch_size, unet.optimizer, unet.loss) == (16, "adam", "djb")
    # the classifier's own schedule and stopping rule (Table I's recipe: docs/iqe.md) beside the
    # U-Net's shared 30 epochs
    assert (cls.epochs, cls.monitor, cls.patience, cls.min_epochs, cls.bn_recalibrate) == (
        60, "loss", 12, 20, 16)
    assert (unet.epochs, unet.monitor, unet.patience, unet.bn_recalibrate) == (30, "metric", 6, 0)
    for t in (cls, unet):
        assert (t.val_fraction, t.schedule) == (0.1, "cosine")
    over = study_config.parse_overrides(
        ["iqe_epochs=100", "iqe_batch=8", 'unet_train={"val_fraction": 0, "patience": 0}'], paper)
    unet = pipeline.iqe_train_config(study_config.preset("paper", **over), "unet")
    assert (unet.epochs, unet.batch_size, unet.val_fraction, unet.patience) == (100, 8, 0.0, 0)
    assert unet.min_epochs == 8  # merged into the preset's entries, not replacing them


def test_cli_refuses_a_bad_override_before_any_work(tmp_path, capsys):
    from jaxus.cli import main

    for bad, says in (("n_step=3", "n_step"), ("runs=0", "runs")):
        with pytest.raises(SystemExit, match=says):  # --fast-compile off: leave XLA_FLAGS alone
            main(["study", "--out", str(tmp_path / "s"), "--fast-compile", "off", "--set", bad])
    assert not (tmp_path / "s").exists()


def _synthetic_traces(d, K=2, F=2, P=3, R=6, T=12, n_init=2, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.uniform(0, 0.75, (K, F, P, R, T))
    q[1, :, :, :, 5:] = 0.9  # "deep" reaches HQR at evaluation 6 in every run
    q[0, :, :2, :3, 8:] = 0.85  # "rbf": half the runs on P0/P1 from evaluation 9, never on P2
    best = np.maximum.accumulate(q, axis=-1)
    np.savez(d / "traces.npz", kernels=np.array(["rbf", "deep"]), feedbacks=np.array(["qc", "qs"]),
             phantoms=np.array(NAMES), poses=np.zeros((K, F, P, R, T, 6)), q=q, best_so_far=best,
             gt=q, gt_grade=np.ones(q.shape, int), n_nonfinite=np.zeros((K, F, P, R)),
             n_init=np.array(n_init))
    return q


def test_report_contains_headline_numbers(tmp_path):
    q = _synthetic_traces(tmp_path)
    cfg = study_config.preset("quick", runs=6, n_init=2, n_steps=10)
    s = report.write_report(tmp_path, cfg, tmp_path, None, None)
    cell = {(c["phantom"], c["feedback"], c["method"]): c for c in s["cells"]}
    assert len(cell) == 12 and cell[("P0", "qc", "deep")]["n_runs"] == 6
    assert cell[("P2", "qs", "deep")]["median_steps_to_first_hqr"] == 6
    assert cell[("P2", "qs", "deep")]["share_reaching_hqr"] == 1.0
    assert cell[("P2", "qc", "rbf")]["share_reaching_hqr"] == 0.0
    assert cell[("P0", "qc", "rbf")]["share_reaching_hqr"] == 0.5
    assert cell[("P0", "qc", "rbf")]["median_steps_to_first_hqr"] == 9
    # censored at T + 1 = 13 for the runs that never reach HQR: median of 9, 9, 9, 13, 13, 13
    assert cell[("P0", "qc", "rbf")]["evals_to_first_hqr_median"] == 11
    assert cell[("P2", "qc", "rbf")]["evals_to_first_hqr_median"] == 13
    assert cell[("P0", "qc", "deep")]["hqr_samples_mean"] == 7  # evaluations 6..12 of 3..12
    assert "hqr_samples_ci95" in cell[("P0", "qc", "deep")]
    rbf = (q[0, 0, :, :, 2:] > 0.8).sum(-1).mean()
    dk = (q[1, 0, :, :, 2:] > 0.8).sum(-1).mean()
    fb = s["feedbacks"]["qc"]
    assert fb["pct_more_hqr_dk_vs_rbf"] == pytest.approx(100 * (dk - rbf) / rbf)
    lo, hi = fb["pct_more_hqr_ci95"]
    assert lo <= fb["pct_more_hqr_dk_vs_rbf"] <= hi
    assert cell[("P1", "qs", "deep")]["final_best_mean"] == pytest.approx(0.9)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["feedbacks"]["qs"]["pct_more_hqr_dk_vs_rbf"] == pytest.approx(
        s["feedbacks"]["qs"]["pct_more_hqr_dk_vs_rbf"])
    md = (tmp_path / "report.md").read_text()
    assert "more HQR samples than RBF" in md and f"{fb['pct_more_hqr_dk_vs_rbf']:.1f}%" in md
    for f in ("summary.csv", "fig_qc.png", "fig_qs.png", "traces.npz", "config.json"):
        assert (tmp_path / f).is_file()


def test_interrupted_study_resumes_without_recomputing(tmp_path):
    calls = {s: 0 for s in pipeline.STAGES}

    def stub(name):
        def fn(config, d, inputs, log):
            calls[name] += 1
            for u, ud in inputs.items():
                assert (ud / "DONE").is_file(), f"{name} ran before {u} finished"
            if name == "bo":
                _synthetic_traces(d)
            elif name == "report":
                report.write_report(d, config, inputs["bo"], None, None)
            else:
                (d / "out.txt").write_text(name)
        return fn

    stages = {s: stub(s) for s in pipeline.STAGES}
    boom = dict(stages)

    def crash(config, d, inputs, log):
        (d / "partial").write_text("half")
        raise KeyboardInterrupt

    boom["dk"] = crash
    cfg = study_config.preset("quick", runs=6)
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_study(tmp_path, cfg, stages=boom, log=lambda *a: None)
    assert calls == {"dataset": 1, "iqe": 1, "dkdata": 1, "dk": 0, "bo": 0, "report": 0}
    dirs = pipeline.stage_dirs(cfg)
    assert not (tmp_path / dirs["dk"][0] / "DONE").exists()
    mtime = (tmp_path / dirs["dataset"][0] / "DONE").stat().st_mtime_ns
    res = pipeline.run_study(tmp_path, cfg, stages=stages, log=lambda *a: None)
    assert calls == {s: 1 for s in pipeline.STAGES}
    assert [res[s]["cached"] for s in pipeline.STAGES] == [True] * 3 + [False] * 3
    assert (tmp_path / dirs["dataset"][0] / "DONE").stat().st_mtime_ns == mtime
    assert not (tmp_path / dirs["dk"][0] / "partial").exists()  # the half-written stage was redone
    summary = json.loads((tmp_path / "summary.json").read_text())
    versions = summary["bo_machine"]["versions"]  # what ran the BO stage, for reproducing it
    assert versions["numpy"] == np.__version__ and versions["jax"] == jax.__version__
    assert f"numpy {np.__version__}" in (tmp_path / "report.md").read_text()
    stage_cfg = json.loads((tmp_path / dirs["bo"][0] / "config.json").read_text())
    assert stage_cfg["runs"] == 6 and stage_cfg["upstream"]["dk"] == dirs["dk"][0]
    # a rerun of a finished study computes nothing; more runs recompute only bo + report
    pipeline.run_study(tmp_path, cfg, stages=stages, log=lambda *a: None)
    pipeline.run_study(tmp_path, dataclasses.replace(cfg, runs=9), stages=stages, log=lambda *a: None)
    assert calls == {"dataset": 1, "iqe": 1, "dkdata": 1, "dk": 1, "bo": 2, "report": 2}


def test_interrupted_iqe_training_resumes_at_its_last_epoch(tmp_path, monkeypatch):
    from jaxus.iqe_flax import train
    from jaxus.iqe_flax.estimator import load_estimator

    S = 32
    cfg = study_config.preset("quick", iqe_epochs=2, iqe_batch=8)
    n = 16  # 2 steps per epoch

    def fake_dataset(config, d, inputs, log):
        rng = np.random.default_rng(0)
        np.savez(d / "dataset.npz", images=rng.integers(0, 255, (n, S, S), dtype=np.uint8),
                 masks=(rng.random((n, S, S)) > 0.7).astype(np.uint8),
                 grades=np.arange(n) % 5 + 1, split=np.array(["train"] * n))

    class Stop(Exception):
        pass

    def stop(config, d, inputs, log):
        raise Stop

    steps = {"n": 0, "crash_at": None}
    make = train.make_train_step

    def counting(*a, **k):
        fn = make(*a, **k)

        def step(*args):
            steps["n"] += 1
            if steps["n"] == steps["crash_at"]:
                raise KeyboardInterrupt
            return fn(*args)
        return step

    monkeypatch.setattr(train, "make_train_step", counting)
    stages = {s: stop for s in pipeline.STAGES}
    stages |= {"dataset": fake_dataset, "iqe": pipeline.stage_iqe}
    steps["crash_at"] = 4  # the 2nd step of q_c's 2nd epoch
    with pytest.raises(KeyboardInterrupt):
        pipeline.run_study(tmp_path / "a", cfg, stages=stages, log=lambda *a: None)
    steps.update(n=0, crash_at=None)
    with pytest.raises(Stop):  # resumes: q_c's epoch 2 (2 steps) + q_s (4 steps), then stops
        pipeline.run_study(tmp_path / "a", cfg, stages=stages, log=lambda *a: None)
    assert steps["n"] == 2 + 4
    steps["n"] = 0
    with pytest.raises(Stop):  # the same study without an interruption
        pipeline.run_study(tmp_path / "b", cfg, stages=stages, log=lambda *a: None)
    assert steps["n"] == 8
    iqe = pipeline.stage_dirs(cfg)["iqe"][0]
    assert sorted(p.name for p in (tmp_path / "a" / iqe).iterdir()) == ["DONE", "config.json", "qc",
                                                                         "qs"]
    for name in ("qc", "qs"):
        _, va, meta_a = load_estimator(tmp_path / "a" / iqe / name)
        _, vb, meta_b = load_estimator(tmp_path / "b" / iqe / name)
        jax.tree.map(np.testing.assert_array_equal, va, vb)  # resumed = uninterrupted, bit for bit
        assert meta_a["history"] == meta_b["history"]


TINY = dict(image_size=16, n_images=25, iqe_epochs=1, iqe_batch=8, dk_per_phantom=20,
            dk_max_epochs=5, dk_hidden=(8, 8), runs=2, n_steps=2, n_init=2, n_candidates=16,
            n_starts=2, ascent_steps=2, physics_steps=20, gt_chunk=16,
            classifier=(("stage_sizes", (1,)), ("width", 4), ("ssop_channels", 8), ("ssop_grid", 2)),
            unet=(("width", 4), ("depth", 1)))


@pytest.mark.skipif(not os.environ.get("JAXUS_SLOW"), reason="minutes on CPU; set JAXUS_SLOW=1")
def test_tiny_study_end_to_end(tmp_path):
    cfg = study_config.preset("quick", **TINY)
    res = pipeline.run_study(tmp_path, cfg, log=lambda *a: None)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert len(s["cells"]) == 12 and set(s["feedbacks"]) == {"qc", "qs"}
    again = pipeline.run_study(tmp_path, cfg, log=lambda *a: None)
    assert all(again[k]["cached"] for k in res)


def test_config_names_match_the_library():
    from jaxus.study import loop as study_loop

    assert study_config.METHODS == bo.METHOD_NAMES and study_config.FEEDBACKS == study_loop.FEEDBACKS
    assert study_config.parse_overrides(["kernels=[\"rbf\", \"turbo\"]"]) == {
        "methods": ("rbf", "turbo")}  # the field's former name still works
    for bad, says in (('methods=["rbf", "gp"]', "gp"), ('methods=["rbf", "rbf"]', "repeated"),
                      ('feedbacks=["qc", "oracle"]', "oracle"), ("xi=-0.1", "xi")):
        with pytest.raises(ValueError, match=says):
            study_config.preset("paper", **study_config.parse_overrides([bad]))
    b, p = (pipeline.stage_dirs(study_config.preset(n)) for n in ("baselines", "paper"))
    assert all(b[s][0] == p[s][0] for s in ("dataset", "iqe", "dkdata", "dk"))  # stages shared


def test_each_method_runs_once_across_studies(tmp_path, monkeypatch):
    # a study that adds methods to a finished one runs only the new ones; the assembled traces
    # hold each method's own arrays in the study's order
    calls = []

    def fake_run(config, method, placed, evaluate, log, runs, program, cache_before=None):
        calls.append(method)
        prep = program()
        assert prep["method"] == method  # the program of this very method
        assert evaluate["method"] == pipeline.EVALUATE  # the one shared evaluate program
        F, P, R = placed[0].shape[:3]
        T = config.n_init + config.n_steps
        rng = np.random.default_rng(zlib.crc32(method.encode()))  # distinct data per method
        q = rng.uniform(0, 1, (F, P, R, T))
        out = {"poses": rng.uniform(0, 1, (F, P, R, T, 6)), "q": q,
               "best_so_far": np.maximum.accumulate(q, -1), "gt": q, "gt_grade": np.ones(q.shape),
               "n_nonfinite": np.zeros((F, P, R)), "n_ei_fallbacks": np.zeros((F, P, R)),
               "n_degenerate_fits": np.zeros((F, P, R))}
        return out, {"compile_s": 1.0, "run_s": 1.0, "runs": F * P * R}

    monkeypatch.setattr(pipeline, "_run_method", fake_run)
    lowered = []
    monkeypatch.setattr(pipeline, "_lower_method",
                        lambda config, method, *a, **k: lowered.append(method) or {"method": method})
    monkeypatch.setattr(pipeline, "_lower_evaluate",
                        lambda *a, **k: lowered.append("evaluate") or {"method": "evaluate",
                                                                      "how": "off", "out": None})
    monkeypatch.setattr(pipeline, "_compile_lowered", lambda prep: {**prep, "trace_lower_s": 1.0,
                                                                    "xla_compile_s": 2.0,
                                                                    "compiled_at": 0.0})
    monkeypatch.setattr(pipeline, "_load_iqes", lambda d: (None, None, {}))
    monkeypatch.setattr(deep_kernel, "load", lambda path: {"w": jnp.zeros(2)})
    inputs = {"iqe": tmp_path / "iqe-a", "dk": tmp_path / "dk-b"}
    first = study_config.preset("quick", runs=3, methods=("rbf", "random"))
    more = dataclasses.replace(first, methods=("lhs", "rbf", "deep", "random"))
    for cfg in (first, more):
        d = tmp_path / pipeline.stage_dirs(cfg)["bo"][0]
        d.mkdir()
        pipeline.stage_bo(cfg, d, inputs, log=lambda *a: None)
    assert calls == ["rbf", "random", "lhs", "deep"]
    # the evaluate program once per study that has methods to run, before them; each method's
    # own programs once
    assert lowered == ["evaluate", "rbf", "random", "evaluate", "lhs", "deep"]
    z = np.load(d / "traces.npz")
    assert list(z["methods"]) == ["lhs", "rbf", "deep", "random"]
    for i, m in enumerate(z["methods"]):
        np.testing.assert_array_equal(z["q"][i], fake_run(
            more, m, (np.zeros((2, 3, 3, 2)),), {"method": "evaluate"}, None, 3,
            lambda m=m: {"method": m})[0]["q"])
    timing = json.loads((d / "timing.json").read_text())
    assert timing["rbf"]["cached"] and "cached" not in timing["lhs"]
    # another budget is another cache entry
    assert pipeline.method_dir(first, tmp_path, inputs, "rbf") != pipeline.method_dir(
        dataclasses.replace(first, n_steps=7), tmp_path, inputs, "rbf")


def test_methods_table_bootstrap_and_winner(tmp_path):
    rng = np.random.default_rng(1)
    K, F, P, R, T, n_init = 3, 1, 2, 200, 20, 5
    q = rng.uniform(0, 0.79, (K, F, P, R, T))
    # method 0 ("deep"): ~Binomial(15, 0.6) HQR samples; methods 1, 2: the same law, ~Bin(15, 0.2)
    for k, p_hqr in ((0, 0.6), (1, 0.2), (2, 0.2)):
        hit = rng.random((F, P, R, T - n_init)) < p_hqr
        q[k, :, :, :, n_init:] = np.where(hit, 0.9, q[k, :, :, :, n_init:])
    s = report.summarise(q, np.maximum.accumulate(q, -1), q, ["deep", "rbf", "turbo"], ["qc"],
                         ["P0", "P1"], n_init)
    for c in s["cells"]:
        hqr = (q[["deep", "rbf", "turbo"].index(c["method"]), 0, ["P0", "P1"].index(c["phantom"]),
                 :, n_init:] > 0.8).sum(-1)
        lo, hi = c["boot_ci95"]["hqr_samples_mean"]
        half = 1.96 * hqr.std(ddof=1) / np.sqrt(R)  # the normal-theory interval, n = 200
        assert lo < hqr.mean() < hi and abs((hi - lo) / 2 - half) < 0.15 * half
    for cell, e in s["best_method"].items():
        assert e["best"] == "deep" and e["tied_with_best"] == [], cell
    md = report.methods_table(s)
    assert md.count("| qc | P0 |") == 3 and "[" in md
    q[2] = q[0]  # "turbo" now draws the same as "deep": tied with it
    s = report.summarise(q, np.maximum.accumulate(q, -1), q, ["deep", "rbf", "turbo"], ["qc"],
                         ["P0", "P1"], n_init)
    for e in s["best_method"].values():
        assert e["best"] in ("deep", "turbo") and e["tied_with_best"] == [
            {"deep": "turbo", "turbo": "deep"}[e["best"]]]
    assert "most HQR samples" in report.winners(s)
    # no method above the threshold anywhere: no winner is named, and the headline says so
    q0 = np.minimum(q, 0.8)
    s0 = report.summarise(q0, np.maximum.accumulate(q0, -1), q0, ["deep", "rbf", "turbo"], ["qc"],
                          ["P0", "P1"], n_init)
    assert report.winners(s0).count("no method has an HQR sample") == 2
    assert "neither DK nor RBF has an HQR sample" in report._headline(s0)
    # one HQR sample in 200 runs: the t-interval's lower end is -0.005, printed as 0.0, not "-0.0"
    q0[0, 0, 0, 0, -1] = 0.9
    s0 = report.summarise(q0, np.maximum.accumulate(q0, -1), q0, ["deep", "rbf", "turbo"], ["qc"],
                          ["P0", "P1"], n_init)
    assert -0.01 < s0["cells"][0]["hqr_samples_ci95"][0] < 0
    for md in (report.methods_table(s0), report._table(s0)):
        assert "0.0 [0.0, 0.0]" in md and not re.search(r"-0\.0(?!\d)", md), md
