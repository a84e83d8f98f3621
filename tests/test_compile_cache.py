"""The persistent compilation cache (issue 14): a rerun with the same shapes and static settings
loads the cached executable; a changed static setting or shape compiles anew, so the cache can
never hand back the program of another config. Hits and misses are JAX's own monitoring events
(counted by ``compile_cache.stats``); ``jax.clear_caches()`` drops the in-memory executables so
each compile below has to go to the disk cache, as a fresh process would."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxus import bo, cli, compile_cache, gp, space


@pytest.fixture
def cache(tmp_path):
    d = compile_cache.enable(tmp_path / "xla")
    yield d
    compile_cache.disable()


def _compile(fn, *args):
    """(compiled, cache hits, cache misses) of a fresh ``jax.jit(fn)`` compile."""
    jax.clear_caches()
    before = compile_cache.stats()
    compiled = jax.jit(fn).lower(*args).compile()
    after = compile_cache.stats()
    return compiled, after["hits"] - before["hits"], after["misses"] - before["misses"]


@dataclasses.dataclass(frozen=True)
class _Config:
    n: int
    scale: float


def _program(cfg: _Config):
    """x ← scale · sin(x), ``n`` times (both fields static: baked into the program)."""
    return lambda x: jax.lax.fori_loop(0, cfg.n, lambda _, v: cfg.scale * jnp.sin(v), x)


def _reference(cfg: _Config, x):
    x = np.asarray(x, np.float64)
    for _ in range(cfg.n):
        x = cfg.scale * np.sin(x)
    return x


def test_same_program_hits_changed_static_config_or_shape_misses(cache):
    x = jnp.linspace(0.1, 1.0, 4)
    a = _Config(3, 0.5)
    fn, hits, misses = _compile(_program(a), x)
    assert (hits, misses) == (0, 1)
    assert any(cache.iterdir())  # the executable was written
    np.testing.assert_allclose(fn(x), _reference(a, x), rtol=1e-6)

    # a second "process": same static config and shapes, other traced values -> cached executable
    y = jnp.linspace(-2.0, 2.0, 4)
    fn, hits, misses = _compile(_program(_Config(3, 0.5)), y)
    assert (hits, misses) == (1, 0)
    np.testing.assert_allclose(fn(y), _reference(a, y), rtol=1e-6)

    # any changed static setting is another program: compiled anew, and computes its own result
    for changed in (_Config(3, 0.25), _Config(4, 0.5)):
        fn, hits, misses = _compile(_program(changed), y)
        assert (hits, misses) == (0, 1), changed
        np.testing.assert_allclose(fn(y), _reference(changed, y), rtol=1e-6)
    # a changed shape too
    z = jnp.linspace(0.1, 1.0, 5)
    fn, hits, misses = _compile(_program(a), z)
    assert (hits, misses) == (0, 1)
    np.testing.assert_allclose(fn(z), _reference(a, z), rtol=1e-6)


def test_bo_config_fields_are_in_the_key(cache):
    """The real thing at tiny size: ``bo.acquire`` under two BOConfigs that differ only in one
    float (ξ, a constant inside the program) must not share an executable."""
    cfg = bo.BOConfig(n_steps=2, n_init=3, n_candidates=16, n_starts=1, ascent_steps=2)
    state = bo.init(jax.random.PRNGKey(0), cfg)
    poses = space.latin_hypercube(jax.random.PRNGKey(1), 4)
    for i, q in enumerate((0.1, 0.5, 0.2, 0.9)):
        state = bo.update(state, poses[i], q, cfg)

    def acquire(c):
        return lambda s: bo.acquire(s, c)[0]

    cold, hits, misses = _compile(acquire(cfg), state)
    assert (hits, misses) == (0, 1)
    warm, hits, misses = _compile(acquire(dataclasses.replace(cfg)), state)
    assert (hits, misses) == (1, 0)
    np.testing.assert_array_equal(np.asarray(warm(state)), np.asarray(cold(state)))
    other = dataclasses.replace(cfg, xi=0.3)
    _, hits, misses = _compile(acquire(other), state)
    assert (hits, misses) == (0, 1)


def test_resolve_env_and_defaults(monkeypatch, tmp_path):
    monkeypatch.delenv(compile_cache.ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compile_cache.resolve() == tmp_path / "jaxus" / "xla"
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "mine"))
    assert compile_cache.resolve() == tmp_path / "mine"
    assert compile_cache.resolve(tmp_path / "flag") == tmp_path / "flag"  # a flag beats the env
    monkeypatch.setenv(compile_cache.ENV, "off")
    assert compile_cache.resolve() is None
    assert compile_cache.enable() is None
    assert jax.config.jax_compilation_cache_dir is None


@pytest.mark.parametrize("command", [["demo"], ["study", "--out", "x"], ["train-iqe"]])
def test_every_command_takes_the_cache_flags(command):
    parser = cli.build_parser()
    try:
        args = parser.parse_args(command + ["--no-compile-cache"])
    except SystemExit:  # a command with other required arguments: just check the flag exists
        sub = parser._subparsers._group_actions[0].choices[command[0]]
        assert "--no-compile-cache" in sub._option_string_actions
        assert "--compile-cache" in sub._option_string_actions
        return
    assert args.no_compile_cache
    args = parser.parse_args(command + ["--compile-cache", "/tmp/somewhere"])
    assert args.compile_cache == "/tmp/somewhere" and not args.no_compile_cache


def test_report_timing_lines_say_cold_or_warm():
    from jaxus.study.report import timing_lines

    lines = timing_lines({
        "rbf": {"compile_s": 70.0, "trace_lower_s": 64.4, "xla_compile_s": 5.6,
                "compile_cache": "hit", "run_s": 18.2, "runs": 30},
        "deep": {"compile_s": 27.2, "run_s": 19.4, "runs": 30},  # a timing.json from before
        "ground_truth_s": 9.3})
    assert lines[0] == ("bo rbf: warm start (cached XLA executable) 70.0 s = trace+lower 64.4 + "
                        "XLA 5.6; 30 runs in 18.2 s")
    assert lines[1] == "bo deep: compile 27.2 s; 30 runs in 19.4 s"
    assert lines[2] == "ground-truth re-scan (compile + run): 9.3 s"
    assert timing_lines({"rbf": {**{"compile_s": 1.0, "run_s": 1.0, "runs": 1},
                                 "compile_cache": "miss"}})[0].startswith("bo rbf: cold compile")
    ahead = timing_lines({"rbf": {"compile_s": 1.0, "run_s": 1.0, "runs": 1},
                          "compile_ahead": {"threads": 2, "programs": ["rbf", "gt"],
                                            "compile_wall_s": 3.0, "sum_compile_s": 5.0}})
    assert ahead == ["bo rbf: compile 1.0 s; 1 runs in 1.0 s",
                     "compiled ahead on 2 threads: rbf, gt in 3.0 s of wall time "
                     "(one after the other: 5.0 s)"]
    # the shared evaluate program: its own line, cold or warm, no runs
    ev = timing_lines({"evaluate": {"compile_s": 3.0, "trace_lower_s": 1.0, "xla_compile_s": 2.0,
                                    "compile_cache": "miss"},
                       "rbf": {"compile_s": 1.0, "run_s": 1.0, "runs": 1}})
    assert ev[0] == ("bo evaluate (simulator + estimators, one program for every method): cold "
                     "compile 3.0 s = trace+lower 1.0 + XLA 2.0")
    assert ev[1].startswith("bo rbf: compile 1.0 s")


def test_exported_program_loads_without_tracing_and_keys_follow_the_program(cache, monkeypatch):
    # the second `exported` call deserialises the stored program instead of tracing fn and gives
    # the same numbers bit for bit, named tuples (jaxus's own pytree types) and all; another key,
    # another shape or another source file exports anew; a corrupt entry is replaced, not trusted
    pytest.importorskip("flatbuffers")
    traced = []

    def program(x, params):
        traced.append(x.shape)
        y = _program(_Config(3, 0.5))(x)
        return bo.TurboState(jnp.sum(y), jnp.argmax(y), jnp.zeros((), jnp.int32), x.shape[0]), \
            params._replace(log_noise_var=params.log_noise_var + jnp.mean(y))

    x = jnp.linspace(0.1, 1.0, 4)
    params = gp.init_params()
    call, how = compile_cache.exported(program, (x, params), key="cfg-a")
    assert how == "miss" and len(traced) == 1
    first = jax.jit(call)(x, params)
    jax.clear_caches()  # a trace would not be served from JAX's in-memory cache either
    call2, how2 = compile_cache.exported(program, (x, params), key="cfg-a")
    assert how2 == "hit" and len(traced) == 1  # loaded: fn was not traced again
    second = jax.jit(call2)(x, params)
    assert isinstance(second[0], bo.TurboState) and isinstance(second[1], gp.GPParams)
    jax.tree.map(np.testing.assert_array_equal, first, second)
    np.testing.assert_allclose(second[0].length, _reference(_Config(3, 0.5), x).sum(), rtol=1e-6)
    assert compile_cache.exported(program, (x, params), key="cfg-b")[1] == "miss"
    assert compile_cache.exported(program, (x[:3], params), key="cfg-a")[1] == "miss"
    monkeypatch.setattr(compile_cache, "source_hash", lambda: "edited")
    assert compile_cache.exported(program, (x, params), key="cfg-a")[1] == "miss"
    monkeypatch.undo()
    for f in (cache / "exported").glob("*.bin"):
        f.write_bytes(b"not a program")
    n = len(traced)
    jax.clear_caches()
    call3, how3 = compile_cache.exported(program, (x, params), key="cfg-a")
    assert how3 == "miss" and len(traced) == n + 1
    jax.tree.map(np.testing.assert_array_equal, first, jax.jit(call3)(x, params))
    # the study's arguments hold a flax.struct dataclass (the stacked phantoms) and dicts
    from jaxus.phantom import PHANTOMS, stack_phantoms

    phantoms = stack_phantoms([PHANTOMS["P0"], PHANTOMS["P2"]])
    fn = lambda ph, v: {"t": ph.layer_thickness * v["w"]}  # noqa: E731
    args = (phantoms, {"w": jnp.float32(2.0)})
    assert compile_cache.exported(fn, args, key="ph")[1] == "miss"
    call4, how4 = compile_cache.exported(fn, args, key="ph")
    assert how4 == "hit"
    np.testing.assert_array_equal(jax.jit(call4)(*args)["t"], 2.0 * phantoms.layer_thickness)


def test_exported_is_off_without_a_cache_directory():
    compile_cache.disable()
    fn = _program(_Config(2, 0.5))
    call, how = compile_cache.exported(fn, (jnp.ones(3),), key="k")
    assert how == "off" and call is fn


def test_deterministic_flag_reaches_xla_before_the_backend_starts():
    """--deterministic adds XLA's flag once, XLA accepts it (a misspelt flag aborts the process),
    and setting it after the backend has started is refused instead of silently ignored."""
    import argparse
    import os
    import subprocess
    import sys

    code = ("import argparse, os; from jaxus import cli; import jax.numpy as jnp\n"
            "a = cli.build_parser().parse_args(['train-iqe', '--kind', 'unet', '--data', 'd',"
            " '--out', 'o', '--deterministic'])\n"
            "cli._set_deterministic(a); cli._set_deterministic(a)\n"
            "print(float(jnp.arange(4.0).sum())); print(os.environ['XLA_FLAGS'])\n")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"} | {"JAX_PLATFORMS": "cpu"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    total, flags = r.stdout.split("\n")[:2]
    assert float(total) == 6.0 and flags.split() == [cli.DETERMINISTIC_FLAG]
    # the control: the same path with a flag XLA does not know aborts the first computation, so
    # XLA does read what _set_deterministic wrote after `import jax`
    bad = code.replace("cli._set_deterministic(a);",
                       "cli.DETERMINISTIC_FLAG = '--xla_no_such_flag=true'; cli._set_deterministic(a);")
    r = subprocess.run([sys.executable, "-c", bad], capture_output=True, text=True, env=env,
                       timeout=120)
    assert r.returncode != 0 and "xla_no_such_flag" in r.stderr, (r.returncode, r.stderr[-2000:])
    jnp.zeros(1).block_until_ready()  # this process's backend is up
    with pytest.raises(SystemExit, match="before JAX starts"):
        cli._set_deterministic(argparse.Namespace(deterministic=True))
