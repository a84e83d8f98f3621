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

from jaxus import bo, ei, gp, kernels, objectives  # noqa: E402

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



def _botorch_map_objective(model):
    """BoTorch's fit objective at the model's current hyperparameters, times n: the exact
    log marginal likelihood of the (standardised) targets plus the log priors."""
    from gpytorch.mlls import ExactMarginalLogLikelihood

    model.train()
    x = model.train_inputs[0]
    with torch.no_grad():
        mll = ExactMarginalLogLikelihood(model.likelihood, model)
        return float(mll(model(x), model.train_targets)) * x.shape[0]


@pytest.mark.parametrize("method", ["ard_rbf", "ard_matern52"])
def test_botorch_like_map_fit_matches_single_task_gp(method):
    """The BoTorch-like methods' model is SingleTaskGP's (issue 11): ARD kernel without output
    scale, dimension-scaled LogNormal length-scale prior, LogNormal(−4, 1) noise prior and a
    fitted ConstantMean. On the same standardised data (ddof 1, so BoTorch's Standardize is the
    identity) jaxus's MAP objective equals BoTorch's at BoTorch's optimum, BoTorch's fitted constant
    is jaxus's GLS constant there, and jaxus's fit reaches at least BoTorch's objective."""
    from botorch.fit import fit_gpytorch_mll
    from botorch.models.utils.gpytorch_modules import get_covar_module_with_dim_scaled_prior
    from gpytorch.mlls import ExactMarginalLogLikelihood

    torch.set_default_dtype(torch.float64)
    torch.manual_seed(0)
    n, d, rng = 24, 6, np.random.default_rng(3)
    x = rng.uniform(size=(n, d))
    f = objectives.ANALYTIC["styblinski_tang6"]
    y = -np.asarray(jax.vmap(f.fn)(jnp.asarray(f.low + x * (f.high - f.low))), np.float64)
    y = (y - y.mean()) / y.std(ddof=1)
    rbf = method == "ard_rbf"
    covar = None if rbf else get_covar_module_with_dim_scaled_prior(d, use_rbf_kernel=False)
    model = SingleTaskGP(torch.tensor(x), torch.tensor(y)[:, None], covar_module=covar)
    fit_gpytorch_mll(ExactMarginalLogLikelihood(model.likelihood, model))
    ls_b = model.covar_module.lengthscale.detach().numpy()[0].copy()
    noise_b = float(model.likelihood.noise.detach())
    const_b = float(model.mean_module.constant.detach())
    obj_b = _botorch_map_objective(model)

    cfg = bo.method_config(method)
    assert cfg.fit.mean == "constant" and cfg.fit.signal_var == (1.0, 1.0)
    kern = kernels.KERNELS[cfg.kernel].fn
    with jax.enable_x64(True):
        data = gp.Data(jnp.asarray(x), jnp.asarray(y), jnp.ones(n, bool))

        def ours(p):
            return float(gp.log_marginal_likelihood(p, data, kernel=kern, mean="constant")
                         + gp.log_prior(p, d, cfg.fit.prior))

        pb = gp.GPParams(jnp.log(jnp.asarray(ls_b)), jnp.zeros(()), jnp.log(jnp.asarray(noise_b)))
        c_ours = float(gp.constant_mean(pb, data, kernel=kern))
        p0 = gp.init_params(dtype=jnp.float64, lengthscale_shape=(d,))
        fitted = jax.jit(gp.fit, static_argnames=("config", "kernel"))(
            p0, data, config=cfg.fit._replace(num_iters=100), kernel=kern)
        obj_j = ours(fitted)
        obj_jb = ours(pb)
    # the same objective: at BoTorch's θ with BoTorch's constant ≈ the GLS one (its optimum)
    assert abs(c_ours - const_b) < 1e-2 * (1.0 + abs(const_b)), (c_ours, const_b)
    assert abs(obj_jb - obj_b) < 1e-3 * abs(obj_b) + 1e-3, (obj_jb, obj_b)
    # jaxus's optimiser is no worse than BoTorch's (scipy L-BFGS-B) on that objective
    assert obj_j >= obj_b - 1e-3 * abs(obj_b) - 1e-2, (obj_j, obj_b)
