"""Kernels against scikit-learn's (an independent implementation), isotropic and ARD."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_allclose
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Matern

from jaxus import gp, kernels

SK = {"rbf": lambda ls: RBF(ls), "matern52": lambda ls: Matern(ls, nu=2.5)}


def _case(name, seed, d=4):
    rng = np.random.default_rng(seed)
    ard = kernels.KERNELS[name].ard
    ls = rng.uniform(0.2, 2.0, size=d if ard else ())
    sv = float(rng.uniform(0.3, 3.0))
    params = gp.GPParams(jnp.log(jnp.asarray(ls)), jnp.log(jnp.asarray(sv)), jnp.log(jnp.asarray(0.1)))
    base = SK[name.removeprefix("ard_")](np.atleast_1d(ls) if ard else float(ls))
    return params, ConstantKernel(sv) * base, rng.uniform(size=(9, d)), rng.uniform(size=(7, d))


@settings(max_examples=8, deadline=None)
@given(st.sampled_from(sorted(kernels.KERNELS)), st.integers(0, 10_000))
def test_gram_matches_sklearn_and_is_psd(name, seed):
    with jax.enable_x64(True):
        params, ref, xa, xb = _case(name, seed)
        fn = kernels.KERNELS[name].fn
        k = kernels.gram(fn, params, jnp.asarray(xa), jnp.asarray(xb))
        assert_allclose(k, ref(xa, xb), rtol=1e-10, atol=1e-12)
        kaa = np.asarray(kernels.gram(fn, params, jnp.asarray(xa), jnp.asarray(xa)))
        assert np.linalg.eigvalsh(kaa).min() > -1e-10 * float(np.exp(params.log_signal_var))


def test_matern_gradient_finite_at_zero_distance():
    """√r² at r = 0 would give a NaN gradient; the limit is 0 (κ is smooth there)."""
    params = gp.init_params(0.7, 1.3, 0.01, lengthscale_shape=(3,))
    a = jnp.asarray([0.1, 0.2, 0.3])
    g_a, g_p = jax.grad(lambda x, p: kernels.matern52(p, x, a), argnums=(0, 1))(a, params)
    assert np.all(np.asarray(g_a) == 0.0)
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in g_p)


def test_kernels_reject_wrong_shapes():
    with pytest.raises(ValueError, match="single points"):
        kernels.matern52(gp.init_params(), jnp.ones((2, 3)), jnp.ones(3))
    with pytest.raises(ValueError, match="ARD length-scales"):
        kernels.rbf(gp.init_params(lengthscale_shape=(2,)), jnp.ones(3), jnp.ones(3))
    with pytest.raises(ValueError, match="unknown kernel"):
        kernels.lengthscale_shape("periodic", 3)
