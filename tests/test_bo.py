import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxus import bo, deep_kernel, gp, objectives, space

# One small configuration shared by the tests, so the BO program compiles once per kind of run.
SMALL = bo.BOConfig(n_steps=15, n_init=5, n_candidates=128, n_starts=4, ascent_steps=10)
RUNS = 12


@pytest.fixture(scope="module")
def hartmann_traces():
    keys = jax.random.split(jax.random.PRNGKey(0), RUNS)
    run = jax.jit(jax.vmap(lambda k: bo.run(k, objectives.hartmann6_quality, SMALL)))
    return keys, run, run(keys)


def test_trace_shapes_and_bounds(hartmann_traces):
    _, _, tr = hartmann_traces
    n = SMALL.n_total
    assert tr.poses.shape == (RUNS, n, 6) and tr.qualities.shape == (RUNS, n)
    assert bool(jnp.all(space.contains(tr.poses)))
    np.testing.assert_allclose(tr.best_so_far, jax.lax.cummax(tr.qualities, axis=1))
    assert tr.params.log_lengthscale.shape == (RUNS, SMALL.n_steps)
    assert np.all(np.asarray(tr.n_degenerate_fits) <= SMALL.n_steps)
    # the recorded qualities are the objective at the recorded poses
    again = jax.vmap(jax.vmap(objectives.hartmann6_quality))(tr.poses)
    np.testing.assert_allclose(again, tr.qualities, rtol=1e-5)


def test_bo_beats_random_search(hartmann_traces):
    keys, _, tr = hartmann_traces
    n = SMALL.n_total
    rand = jax.vmap(lambda k: jax.vmap(objectives.hartmann6_quality)(space.uniform(k, n)))(
        jax.random.split(jax.random.PRNGKey(99), 200)
    )
    bo_best = np.asarray(tr.best_so_far[:, -1])
    rand_best = np.asarray(rand.max(axis=1))
    # same budget of evaluations: BO's mean final best is far above random search's
    assert bo_best.mean() > rand_best.mean() + 0.2, (bo_best.mean(), rand_best.mean())
    assert np.median(bo_best) > np.quantile(rand_best, 0.9)


def test_same_key_same_trace(hartmann_traces):
    keys, run, tr = hartmann_traces
    again = run(keys)
    np.testing.assert_array_equal(np.asarray(again.poses), np.asarray(tr.poses))
    np.testing.assert_array_equal(np.asarray(again.qualities), np.asarray(tr.qualities))


def test_vmapped_run_equals_single_run(hartmann_traces):
    keys, _, tr = hartmann_traces
    single = jax.jit(lambda k: bo.run(k, objectives.hartmann6_quality, SMALL))(keys[3])
    # Batched and unbatched float32 kernels round differently, and BO amplifies tiny differences
    # (an argmax over candidates can flip), so compare the design and the first BO steps tightly.
    head = SMALL.n_init + 4
    np.testing.assert_allclose(single.poses[:head], tr.poses[3, :head], rtol=1e-3, atol=1e-5)


def test_host_loop_propose_update_matches_run():
    """The robot-style loop (propose → evaluate on the host → update) gives run()'s trace.

    In float64: the two are different compiled programs, and in float32 their rounding differs
    enough for BO to drift apart after a few steps."""
    with jax.enable_x64(True):
        _host_loop_matches_run()


def _host_loop_matches_run():
    cfg = dataclasses.replace(SMALL, n_steps=3, dtype="float64")
    key = jax.random.PRNGKey(7)
    ref = jax.jit(lambda k: bo.run(k, objectives.hartmann6_quality, cfg))(key)
    propose = jax.jit(lambda s: bo.propose(s, cfg))
    update = jax.jit(lambda s, p, q: bo.update(s, p, q, cfg))
    state = bo.init(key, cfg)
    poses = []
    for _ in range(cfg.n_total):
        pose, state = propose(state)
        q = float(objectives.hartmann6_quality(pose))  # the "robot"
        state = update(state, pose, q)
        poses.append(np.asarray(pose))
    np.testing.assert_allclose(np.stack(poses), ref.poses, rtol=1e-6, atol=1e-9)


def test_nonfinite_qualities_never_enter_the_gp():
    """64 vmapped runs on an objective that returns NaN/inf on part of the box: every fit, pose and
    best-so-far stays finite and every non-finite value is counted. (That masked NaNs change
    nothing in the GP itself is tested in test_gp.py, where the padding is NaN.)"""

    def flaky(pose):
        q = objectives.hartmann6_quality(pose)
        u = space.to_unit(pose)
        return jnp.where(u[0] < 0.25, jnp.nan, jnp.where(u[1] > 0.85, jnp.inf, q))

    cfg = dataclasses.replace(SMALL, n_steps=6)
    keys = jax.random.split(jax.random.PRNGKey(3), 64)
    tr = jax.jit(jax.vmap(lambda k: bo.run(k, flaky, cfg)))(keys)
    q = np.asarray(tr.qualities)
    assert (~np.isfinite(q)).any()  # the test exercises the guard
    np.testing.assert_array_equal(np.asarray(tr.n_nonfinite), (~np.isfinite(q)).sum(1))
    for leaf in tr.params:
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.all(np.isfinite(np.asarray(tr.poses)))
    best = np.asarray(tr.best_so_far[:, -1])
    finite_best = np.where(np.isfinite(q), q, -np.inf).max(1)
    np.testing.assert_allclose(best, finite_best)


def test_update_masks_and_counts():
    cfg = dataclasses.replace(SMALL, n_init=1, n_steps=2)
    s = bo.init(jax.random.PRNGKey(0), cfg)
    pose = jnp.asarray(space.from_unit(jnp.full(6, 0.5)))
    s = bo.update(s, pose, jnp.nan, cfg)
    s = bo.update(s, pose, 0.4, cfg)
    s = bo.update(s, pose, 0.6, cfg)
    s = bo.update(s, pose, 0.9, cfg)  # buffer full: ignored, nothing overwritten
    assert int(s.count) == 3 and int(s.n_nonfinite) == 1
    np.testing.assert_array_equal(np.asarray(s.data.mask), [False, True, True])
    np.testing.assert_allclose(np.asarray(s.data.y)[1:], [0.4, 0.6])


def test_config_errors_are_clear():
    with pytest.raises(ValueError, match="kernel"):
        bo.BOConfig(kernel="matern")
    with pytest.raises(ValueError, match="deep_kernel_params"):
        bo.BOConfig(kernel="deep")
    with pytest.raises(ValueError, match="acquisition"):
        bo.BOConfig(acquisition="ucb")


def test_deep_kernel_end_to_end():
    """Train φ_D on samples of the objective, then run vmapped BO with the Deep Kernel."""
    key = jax.random.PRNGKey(11)
    poses = space.latin_hypercube(key, 400)
    q = jax.vmap(objectives.hartmann6_quality)(poses)
    res = deep_kernel.train(
        key, poses, q, deep_kernel.TrainConfig(hidden=(64, 32), max_epochs=150, patience=30)
    )
    assert res.val_loss[res.best_epoch] < 0.5 * res.val_loss[0]
    test_poses = space.uniform(jax.random.PRNGKey(5), 200)
    pred = deep_kernel.apply(res.params, space.to_unit(test_poses))[:, 0]
    truth = jax.vmap(objectives.hartmann6_quality)(test_poses)
    assert np.corrcoef(np.asarray(pred), np.asarray(truth))[0, 1] > 0.6

    cfg = dataclasses.replace(SMALL, n_steps=8, kernel="deep", deep_kernel_params=res.params)
    keys = jax.random.split(jax.random.PRNGKey(1), 8)
    tr = jax.jit(jax.vmap(lambda k: bo.run(k, objectives.hartmann6_quality, cfg)))(keys)
    assert np.all(np.isfinite(np.asarray(tr.qualities)))
    assert bool(jnp.all(space.contains(tr.poses)))
    # with a budget of 13 evaluations the DK beats random search with the same budget clearly
    rand = jax.vmap(lambda k: jax.vmap(objectives.hartmann6_quality)(space.uniform(k, cfg.n_total)))(
        jax.random.split(jax.random.PRNGKey(98), 200)
    )
    assert np.asarray(tr.best_so_far[:, -1]).mean() > float(rand.max(axis=1).mean()) + 0.1
    assert gp.GPParams is type(tr.params)
