import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxus import space


def test_region_matches_paper():
    np.testing.assert_allclose(space.REGION.low, [-0.05, -0.02, 5.0, -0.2, -0.2, -0.5])
    np.testing.assert_allclose(space.REGION.high, [0.05, 0.02, 20.0, 0.2, 0.2, 0.5])
    assert space.REGION.low.shape == space.REGION.high.shape == (6,)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=6, max_size=6))
def test_unit_roundtrip(u):
    u = jnp.asarray(u, dtype=jnp.float32)
    p = space.from_unit(u)
    assert bool(space.contains(p + 0.0 * p))
    np.testing.assert_allclose(space.to_unit(p), u, atol=1e-5)


@pytest.mark.parametrize("n", [1, 7, 50])
def test_latin_hypercube_strata(n):
    p = space.latin_hypercube(jax.random.PRNGKey(n), n)
    assert p.shape == (n, 6)
    u = np.asarray(space.to_unit(p))
    assert np.all((u >= 0) & (u <= 1))
    # exactly one point per stratum in every dimension
    for j in range(6):
        strata = np.floor(u[:, j] * n).astype(int)
        assert sorted(np.minimum(strata, n - 1)) == list(range(n))


def test_uniform_is_uniform_over_region_a():
    # each coordinate U(low, high) (Kolmogorov–Smirnov against the uniform CDF), the six drawn
    # independently (no correlation beyond sampling noise), another key other points
    from scipy import stats

    a = np.asarray(space.uniform(jax.random.PRNGKey(0), 2000), np.float64)
    u = (a - np.asarray(space.REGION.low)) / (np.asarray(space.REGION.high) - np.asarray(space.REGION.low))
    for j in range(6):
        assert stats.kstest(u[:, j], "uniform").pvalue > 1e-3, j
    corr = np.corrcoef(u.T)[np.triu_indices(6, 1)]
    assert np.max(np.abs(corr)) < 0.1  # ~4.5 SD of a correlation at n = 2000
    assert not np.allclose(a[:10], np.asarray(space.uniform(jax.random.PRNGKey(1), 2000))[:10])


def test_check_pose_errors_name_the_coordinate():
    ok = space.check_pose([0.0, 0.0, 10.0, 0.0, 0.0, 0.0])
    assert ok.shape == (6,)
    with pytest.raises(ValueError, match="f_z=25.0"):
        space.check_pose([0.0, 0.0, 25.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="yaw=nan"):
        space.check_pose([0.0, 0.0, 10.0, 0.0, 0.0, float("nan")])
    with pytest.raises(ValueError, match="shape"):
        space.check_pose([0.0, 0.0])


def test_clip_and_contains():
    p = jnp.array([1.0, -1.0, 30.0, 0.0, 0.0, 0.0])
    c = space.clip(p)
    assert bool(space.contains(c))
    assert not bool(space.contains(p))
    assert float(c[2]) == space.MAX_FORCE
