"""jaxus and BoTorch compute the same GP posterior and the same EI on the same data: the premise of
``experiments/bench_botorch.py`` (BoTorch's EI with ``best_f = max y + ξ`` is jaxus's EI with
margin ξ, which jaxus applies as ξ / SD(y) on standardised targets). Skipped without botorch
(``pip install -e ".[bench]"``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("botorch")

from botorch.acquisition import ExpectedImprovement  # noqa: E402
from botorch.models import SingleTaskGP  # noqa: E402
from gpytorch.kernels import RBFKernel, ScaleKernel  # noqa: E402

from jaxus import bo, ei, gp, objectives  # noqa: E402

XI = 0.1


def test_posterior_and_ei_with_margin_match_botorch():
    n, rng = 15, np.random.default_rng(0)
    near = np.clip(np.asarray(objectives.HARTMANN6_ARGMAX) + 0.15 * rng.standard_normal((64, 6)), 0, 1)
    x = np.concatenate([rng.uniform(size=(n - 5, 6)), near[:5]])  # q from ~0 to ~1
    y = np.asarray(jax.vmap(objectives.hartmann6)(jnp.asarray(x))) / objectives.HARTMANN6_MAX
    y = y + 0.01 * rng.standard_normal(n)
    xs = np.concatenate([rng.uniform(size=(32, 6)), near[32:]])
    ls, sig, noise = 0.37, 1.3, 0.02  # jaxus's hyperparameters, on its standardised scale
    with jax.enable_x64(True):
        data = gp.Data(jnp.asarray(x), jnp.asarray(y), jnp.ones(n, bool))
        std, mean_y, sd0 = bo._standardise(data)
        params = gp.init_params(ls, sig, noise, dtype=jnp.float64)
        m_s, v_s = gp.posterior(params, std, jnp.asarray(xs))
        best_s = jnp.max(std.y)
        ei_ours = np.asarray(sd0 * ei.expected_improvement(m_s, jnp.sqrt(v_s), best_s, XI / sd0))
        m_raw = np.asarray(mean_y + sd0 * m_s)
        v_raw = np.asarray(sd0**2 * v_s)
        sd0 = float(sd0)

    tx, ty = torch.tensor(x), torch.tensor(y)[:, None]
    model = SingleTaskGP(tx, ty, covar_module=ScaleKernel(RBFKernel()))  # Standardize (ddof = 1)
    sd1 = float(ty.std())
    model.covar_module.base_kernel.lengthscale = ls
    model.covar_module.outputscale = sig * sd0**2 / sd1**2  # the same covariance on the raw scale
    model.likelihood.noise = noise * sd0**2 / sd1**2
    model.eval()
    with torch.no_grad():
        post = model.posterior(torch.tensor(xs))
        m_bt = post.mean[:, 0].numpy()
        v_bt = post.variance[:, 0].numpy()  # latent (no observation noise), like jaxus
        ei_bt = ExpectedImprovement(model, best_f=ty.max() + XI)(torch.tensor(xs)[:, None, :]).numpy()
    np.testing.assert_allclose(m_raw, m_bt, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(v_raw, v_bt, rtol=1e-5, atol=1e-9)
    assert ei_bt.max() > 1e-3  # EI is not trivially zero everywhere here
    np.testing.assert_allclose(ei_ours, ei_bt, rtol=1e-5, atol=1e-9 * ei_bt.max())

