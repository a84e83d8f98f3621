import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_allclose
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxus import ei

DTYPES = [jnp.float32, jnp.float64]


@pytest.mark.parametrize("dtype", DTYPES)
def test_ei_matches_monte_carlo(dtype):
    with jax.enable_x64(dtype == jnp.float64):
        rng = np.random.default_rng(0)
        mean = rng.normal(size=6)
        std = rng.uniform(0.05, 2.0, size=6)
        best, xi = 0.3, 0.1
        samples = mean + std * rng.normal(size=(400_000, 6))
        mc = np.maximum(samples - best - xi, 0.0).mean(0)
        se = np.maximum(samples - best - xi, 0.0).std(0) / np.sqrt(samples.shape[0])
        val = ei.expected_improvement(jnp.asarray(mean, dtype), jnp.asarray(std, dtype), best, xi)
        assert val.dtype == dtype
        assert np.all(np.abs(np.asarray(val) - mc) < 5 * se + 1e-6)


@pytest.mark.parametrize("dtype", DTYPES)
def test_ei_zero_std_limit(dtype):
    with jax.enable_x64(dtype == jnp.float64):
        mean = jnp.asarray([-1.0, 0.2, 0.45, 2.0], dtype)
        best, xi = 0.3, 0.1
        expected = np.maximum(np.asarray(mean) - best - xi, 0.0)
        assert_allclose(ei.expected_improvement(mean, jnp.zeros_like(mean), best, xi), expected)
        tiny = ei.expected_improvement(mean, jnp.full_like(mean, 1e-6), best, xi)
        assert_allclose(tiny, expected, atol=1e-5)


@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=25, deadline=None)
@given(st.floats(-3, 3), st.floats(0.01, 3), st.floats(-2, 2))
def test_log_ei_equals_log_of_ei(dtype, mean, std, best):
    with jax.enable_x64(dtype == jnp.float64):
        m, s = jnp.asarray(mean, dtype), jnp.asarray(std, dtype)
        e = ei.expected_improvement(m, s, best)
        if float(e) > 1e-30:
            rtol = 2e-3 if dtype == jnp.float32 else 1e-8
            assert_allclose(ei.log_expected_improvement(m, s, best), np.log(float(e)), rtol=rtol)


@pytest.mark.parametrize("dtype", DTYPES)
def test_log_ei_finite_far_in_the_tail(dtype):
    with jax.enable_x64(dtype == jnp.float64):
        z = jnp.asarray([-5.0, -9.99, -10.01, -40.0, -1e3, -1e5], dtype)
        std = jnp.asarray(0.1, dtype)
        mean = z * std  # best = xi = 0 -> Z = z

        def f(m):
            return ei.log_expected_improvement(m, std, 0.0, 0.0)

        vals = f(mean)
        grads = jax.vmap(jax.grad(f))(mean)
        assert vals.dtype == dtype
        assert np.all(np.isfinite(np.asarray(vals))) and np.all(np.isfinite(np.asarray(grads)))
        assert np.all(np.diff(np.asarray(vals)) < 0)  # decreasing as z falls
        assert np.all(np.asarray(grads) > 0)
        # reference: log h(z) ~ -z²/2 - log(sqrt(2π)) - 2 log|z| for z -> -inf
        ref = -0.5 * np.asarray(z, np.float64) ** 2 - 0.5 * np.log(2 * np.pi) - 2 * np.log(-z)
        ref += np.log(0.1)
        assert_allclose(vals[3:], ref[3:], rtol=1e-3)
        # continuity across the regime switches at z = 0 and z = -10
        for z0 in (0.0, -10.0):
            lo, hi = f(jnp.asarray((z0 - 1e-5) * 0.1, dtype)), f(jnp.asarray((z0 + 1e-5) * 0.1, dtype))
            assert abs(float(lo) - float(hi)) < 1e-3


def test_log_ei_matches_float64_reference_in_float32():
    zs = np.linspace(-30, 5, 71)
    with jax.enable_x64(True):
        ref = np.asarray(ei.log_expected_improvement(jnp.asarray(zs), 1.0, 0.0, 0.0))
    val = np.asarray(ei.log_expected_improvement(jnp.asarray(zs, jnp.float32), 1.0, 0.0, 0.0))
    np.testing.assert_allclose(val, ref, rtol=2e-4, atol=2e-4)


def test_maximize_finds_known_optimum():
    target = jnp.array([0.3, -0.7, 1.2])
    low, high = jnp.array([-1.0, -1.0, 0.0]), jnp.array([1.0, 1.0, 2.0])

    def f(x):
        return -jnp.sum(jnp.square((x - target) / (high - low)))

    x, v = jax.jit(lambda k: ei.maximize(k, f, low, high, n_steps=60))(jax.random.PRNGKey(0))
    assert_allclose(x, target, atol=2e-2)
    assert float(v) == pytest.approx(float(f(x)))


def test_maximize_respects_box_and_ignores_nan():
    low, high = jnp.zeros(2), jnp.ones(2)

    def f(x):  # increasing out of the box; NaN on a stripe
        return jnp.where(x[0] < 0.1, jnp.nan, jnp.sum(x))

    x, v = ei.maximize(jax.random.PRNGKey(1), f, low, high, n_candidates=64, n_steps=20)
    assert np.all((np.asarray(x) >= 0) & (np.asarray(x) <= 1))
    assert float(v) > 1.9 and np.isfinite(float(v))
