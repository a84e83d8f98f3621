"""jaxus.sharding: the study's run axis split over devices.

The closed-loop test runs ``tests/sharded_closed_loop.py`` in a fresh process with 4 simulated CPU
devices (``--xla_force_host_platform_device_count`` must be set before JAX starts its backend,
so it cannot be set inside this pytest process without changing every other test), and checks
its results here against the one-device program of the same process.

What "equal" means (measured on XLA:CPU, jax 0.10): the per-device program of a 4-way partitioned
module is compiled for 2 runs, not 6, and XLA fuses it slightly differently (417 vs 419 fusions in
the compiled HLO), so float32 results move by rounding. The initial design's poses and the counters
are bit-identical, the design's qualities equal to 1e-6; the first BO step agrees to ~1e-4 in the
pose and ~1e-6 in q; BO then amplifies that rounding as it amplifies any (EI's argmax flips to
another candidate), so later steps are not compared — the same tolerance rule as
tests/test_study.py's batched-vs-alone check.
Bit-identical are the real runs whatever the padding holds.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from jaxus import sharding

HERE = os.path.dirname(__file__)
N_INIT = 2  # tests/sharded_closed_loop.py's BOConfig


@pytest.fixture(scope="module")
def four_devices(tmp_path_factory):
    out = tmp_path_factory.mktemp("sharded")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [os.path.dirname(HERE), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    env.pop("XLA_FLAGS", None)
    proc = subprocess.run([sys.executable, os.path.join(HERE, "sharded_closed_loop.py"), str(out)],
                          env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    info = json.loads((out / "sharding.json").read_text())
    z = np.load(out / "result.npz")
    res = {name: {leaf: z[f"{name}/{i}"] for i, leaf in enumerate(info["leaves"])}
           for name in ("one_device", "sharded", "sharded_padded", "sharded_other_padding",
                        "split_sharded")}
    res["pipeline"] = {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith("pipeline/")}
    return info, res


def test_sharded_output_is_split_over_four_devices(four_devices):
    info, res = four_devices
    assert info["runs"] == 6 and info["padded"] == 8  # 6 runs padded to 2 per device
    assert info["spec"] == [None, None, "runs"] and not info["fully_replicated"]
    shards = sorted(info["shards"], key=lambda s: s["start"])
    assert sorted(s["device"] for s in shards) == [0, 1, 2, 3]
    assert [(s["start"], s["stop"]) for s in shards] == [(0, 2), (2, 4), (4, 6), (6, 8)]
    assert all(s["shape"][2] == 2 for s in shards)
    assert res["sharded_padded"][".qualities"].shape[2] == 8
    assert res["sharded"][".qualities"].shape == res["one_device"][".qualities"].shape


def test_sharded_closed_loop_equals_one_device(four_devices):
    _, res = four_devices
    one, sh = res["one_device"], res["sharded"]
    head = N_INIT + 1
    # the design poses are computed from the keys alone: bit-identical. Their qualities go through
    # the estimators, batched 2 per device instead of 6: equal here, but only rounding-equal in
    # general (the quick preset's nets on 4 devices differed; bench_sharding.py reports it)
    np.testing.assert_array_equal(sh[".poses"][..., :N_INIT, :], one[".poses"][..., :N_INIT, :])
    np.testing.assert_allclose(sh[".qualities"][..., :N_INIT], one[".qualities"][..., :N_INIT],
                               rtol=0, atol=1e-6)
    # the first BO step: float32 rounding of a differently fused program
    np.testing.assert_allclose(sh[".poses"][..., :head, :], one[".poses"][..., :head, :],
                               rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(sh[".qualities"][..., :head], one[".qualities"][..., :head],
                               atol=1e-5)
    np.testing.assert_allclose(sh[".params.log_lengthscale"][..., :1],
                               one[".params.log_lengthscale"][..., :1], rtol=1e-4, atol=1e-5)
    for leaf in (".n_nonfinite", ".n_degenerate_fits", ".n_ei_fallbacks"):
        np.testing.assert_array_equal(sh[leaf], one[leaf])
    # the padded slots recompute run 0 (their key is run 0's): a check that device 3 really ran
    pad = res["sharded_padded"]
    np.testing.assert_array_equal(pad[".poses"][:, :, 6:, :N_INIT], one[".poses"][:, :, :1, :N_INIT]
                                  .repeat(2, axis=2))


def test_sharded_host_driven_parts_equal_the_sharded_scan(four_devices):
    # the study's path (jaxus.study.loop.run_parts over shard_parts: each part its own sharded
    # program) against the sharded one-scan program on the same 4 devices
    _, res = four_devices
    for leaf, a in res["sharded"].items():
        np.testing.assert_array_equal(res["split_sharded"][leaf], a, err_msg=leaf)


def test_study_bo_stage_calls_on_four_devices(four_devices):
    # pipeline._run_method with the shared evaluate program and the method's parts (compiled with
    # XLA's default options, the others at -O0): the 6 real runs come back, padding cut; the design
    # and the first BO step agree to float32 rounding of a differently optimised program
    _, res = four_devices
    pl, sh = res["pipeline"], res["split_sharded"]
    assert pl["poses"].shape == sh[".poses"].shape and pl["q"].shape[2] == 6
    np.testing.assert_allclose(pl["poses"][..., :N_INIT, :], sh[".poses"][..., :N_INIT, :],
                               rtol=1e-6, atol=1e-6)
    head = N_INIT + 1
    np.testing.assert_allclose(pl["poses"][..., :head, :], sh[".poses"][..., :head, :],
                               rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(pl["q"][..., :head], sh[".qualities"][..., :head], atol=1e-5)
    np.testing.assert_array_equal(pl["n_ei_fallbacks"], sh[".n_ei_fallbacks"])
    assert pl["gt"].shape == pl["q"].shape and np.all(np.isfinite(pl["gt"]))


def test_padding_does_not_change_the_real_runs(four_devices):
    _, res = four_devices
    for leaf, a in res["sharded"].items():
        np.testing.assert_array_equal(res["sharded_other_padding"][leaf], a, err_msg=leaf)


# ----------------------------------------------------------------------------------------------
# in this process (one CPU device)

def test_pad_and_cut_runs():
    x = {"k": np.arange(2 * 3 * 2).reshape(2, 3, 2), "v": jnp.arange(3.0)[None]}
    p = sharding.pad_runs({"k": x["k"]}, 1, 4)["k"]
    assert p.shape == (2, 4, 2)
    np.testing.assert_array_equal(p[:, :3], x["k"])
    np.testing.assert_array_equal(p[:, 3], x["k"][:, 0])  # padding repeats run 0
    np.testing.assert_array_equal(sharding.cut_runs({"k": p}, 1, 3)["k"], x["k"])
    assert [sharding.padded_size(r, 4) for r in (1, 4, 5, 8, 9)] == [4, 4, 8, 8, 12]
    with pytest.raises(ValueError, match="cannot pad 3 runs down to 2"):
        sharding.pad_runs(x["k"], 1, 2)


def test_bad_arguments_are_refused_clearly():
    with pytest.raises(ValueError, match=r"need 1 <= devices <= 1"):
        sharding.run_mesh(2)
    mesh = sharding.run_mesh()
    with pytest.raises(ValueError, match="disagree on the number of runs"):
        sharding.prepare((np.zeros((3, 2)), np.zeros((4,))), (0, 0), mesh)
    with pytest.raises(ValueError, match="no argument with a run axis"):
        sharding.prepare((np.zeros(3),), (None,), mesh)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _two_processes(script: str, out) -> None:
    """Run ``script PROCESS_ID PORT OUT`` as processes 0 and 1 of one jax.distributed job."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [os.path.dirname(HERE), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    env.pop("XLA_FLAGS", None)
    port = str(_free_port())
    procs = [subprocess.Popen([sys.executable, os.path.join(HERE, script), str(i), port, str(out)],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in (0, 1)]
    logs = [p.communicate(timeout=300)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], "\n".join(log[-3000:] for log in logs)


def _reference(seed: int, runs: int, poses: int, scale: float = 1.0):
    import jax

    from jaxus import objectives, space

    keys = jax.random.split(jax.random.PRNGKey(seed), runs)
    return scale * np.asarray(jax.vmap(
        lambda k: jax.vmap(objectives.hartmann6_quality)(space.uniform(k, poses)))(keys))


def test_two_processes_share_one_mesh(tmp_path):
    # the multi-host path on one machine: jax.distributed.initialize in two processes with two
    # CPU devices each; the mesh spans all four, each process holds its own shards and
    # to_host gathers the whole result onto both
    _two_processes("sharded_two_processes.py", tmp_path)
    got = [json.loads((tmp_path / f"process{i}.json").read_text()) for i in (0, 1)]
    for i, g in enumerate(got):
        assert (g["process_index"], g["process_count"]) == (i, 2)
        assert (g["global_devices"], g["local_devices"]) == (4, 2)
        assert not g["fully_addressable"]
    assert got[0]["local_shard_rows"] == [[0, 2], [2, 4]]
    assert got[1]["local_shard_rows"] == [[4, 6], [6, 8]]
    assert got[0]["result"] == got[1]["result"]  # both processes hold the gathered result
    np.testing.assert_allclose(np.array(got[0]["result"], np.float32), _reference(11, 6, 8, 2.0),
                               rtol=1e-6, atol=1e-7)


def test_run_study_on_two_processes(tmp_path):
    # run_study with stand-in stages on two processes: process 0 alone runs (and writes) every
    # stage but bo, process 1 waits and reads them; both run bo; a rerun finds everything cached
    _two_processes("sharded_study_processes.py", tmp_path)
    runs = {int(f.name[len("process"):-len(".json")]): json.loads(f.read_text())
            for f in tmp_path.glob("process*.json")}
    stages = ("dataset", "iqe", "dkdata", "dk", "bo", "report")
    assert runs[0]["first"] == dict.fromkeys(stages, False)
    assert runs[1]["first"] == {**dict.fromkeys(stages, True), "bo": False}
    assert runs[0]["second"] == runs[1]["second"] == dict.fromkeys(stages, True)
    for s in stages:
        (d,) = tmp_path.glob(f"{s}-*")
        markers = sorted(p.name for p in d.glob("ran-by-*"))
        assert markers == (["ran-by-0", "ran-by-1"] if s == "bo" else ["ran-by-0"]), (s, markers)
        assert (d / "DONE").is_file()
    (bo_dir,) = tmp_path.glob("bo-*")
    np.testing.assert_allclose(np.load(bo_dir / "result.npy"), _reference(4, 6, 4), rtol=1e-6,
                               atol=1e-7)
    assert (tmp_path / "report.md").is_file() and (tmp_path / "stages.json").is_file()
