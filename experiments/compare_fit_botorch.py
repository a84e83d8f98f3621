"""One GP fit on the same data, jaxus vs BoTorch (issue 11): hyperparameters, each library's MAP
objective at both optima, posterior, log-EI argmax.

    PYTHONPATH=. python experiments/compare_fit_botorch.py --function styblinski_tang6 --n 25

Data: the first ``n`` points of a jaxus ``ard_matern52`` BO run (key ``--key``) on the unit cube
(so clustered like BO data), quality = −f. BoTorch: ``SingleTaskGP`` defaults (ARD RBF, or Matérn-5/2
with ``--kernel matern``, dimension-scaled prior, ConstantMean, Standardize), ``fit_gpytorch_mll``.
jaxus: ``gp.fit`` with the method's FitConfig from ``bo``'s initial params and default restarts,
on ``bo._standardise``d targets (ddof 0; BoTorch's Standardize has ddof 1: constants and noise are
converted where one library's θ is evaluated by the other). Objectives: LML + log prior, summed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import bench_vs_botorch as bvb  # noqa: E402

from jaxus import bo, ei, gp, kernels  # noqa: E402

jax.config.update("jax_enable_x64", True)


def botorch_model(x, y, kernel):
    import torch
    from botorch.models import SingleTaskGP
    from botorch.models.utils.gpytorch_modules import get_covar_module_with_dim_scaled_prior

    tx, ty = torch.tensor(x), torch.tensor(y)[:, None]
    covar = None if kernel == "rbf" else get_covar_module_with_dim_scaled_prior(
        x.shape[1], use_rbf_kernel=False)
    return SingleTaskGP(tx, ty, covar_module=covar), tx, ty


def botorch_objective(model, ls, noise, const):
    """BoTorch's fit objective n·(mll + log priors)/n at given hyperparameters (its own scale)."""
    import torch
    from gpytorch.mlls import ExactMarginalLogLikelihood

    model.covar_module.lengthscale = torch.tensor(ls)[None, :]
    model.likelihood.noise = torch.tensor([noise])
    model.mean_module.constant = torch.tensor(const)
    model.train()
    mll = ExactMarginalLogLikelihood(model.likelihood, model)
    x = model.train_inputs[0]
    n = x.shape[0]
    with torch.no_grad():
        return float(mll(model(x), model.train_targets) * n)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--function", default="styblinski_tang6")
    ap.add_argument("--n", type=int, default=25)
    ap.add_argument("--key", type=int, default=0)
    ap.add_argument("--kernel", default="matern", choices=["rbf", "matern"])
    ap.add_argument("--method", default=None, help="jaxus method (default ard_<kernel>)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    import torch
    from botorch.acquisition import LogExpectedImprovement
    from botorch.fit import fit_gpytorch_mll
    from gpytorch.mlls import ExactMarginalLogLikelihood

    torch.set_default_dtype(torch.float64)
    torch.manual_seed(0)
    method = args.method or ("ard_rbf" if args.kernel == "rbf" else "ard_matern52")
    base = bo.BOConfig(n_steps=args.n - 5, n_init=5, low=(0.0,) * 6, high=(1.0,) * 6, dtype="float64")
    cfg = bo.method_config(method, base)
    q = bvb._unit_objective(args.function)
    key = jax.random.split(jax.random.PRNGKey(0), args.key + 1)[args.key]
    tr = jax.jit(lambda k: bo.run(k, q, cfg))(key)
    x = np.asarray(tr.poses)  # unit cube (low 0, high 1)
    y = np.asarray(tr.qualities)
    n, d = x.shape

    # --- jaxus fit
    data = gp.Data(jnp.asarray(x), jnp.asarray(y), jnp.ones(n, bool))
    sdata, ymean, ysd = bo._standardise(data)
    kern = kernels.KERNELS[cfg.kernel].fn
    p0 = bo._init_params(cfg, d)
    pj = gp.fit(p0, sdata, None, cfg.fit, kernel=kern)

    def jx_obj(params, mean_const=0.0, mean="zero"):
        dd = sdata._replace(y=sdata.y - mean_const)
        v = gp.log_marginal_likelihood(params, dd, kernel=kern, mean=mean)
        return float(v + gp.log_prior(params, d, cfg.fit.prior))

    c_j = float(gp.constant_mean(pj, sdata, kernel=kern)) if cfg.fit.mean == "constant" else 0.0

    # --- BoTorch fit
    model, tx, ty = botorch_model(x, y, args.kernel)
    fit_gpytorch_mll(ExactMarginalLogLikelihood(model.likelihood, model))
    ls_b = model.covar_module.lengthscale.detach().numpy()[0].copy()
    noise_b = float(model.likelihood.noise.detach())
    const_b = float(model.mean_module.constant.detach())
    obj_b_at_b = botorch_objective(model, ls_b, noise_b, const_b)
    # jaxus θ in BoTorch's objective: scale ddof0 → ddof1 (y_bt = c·y_jx, c = s0/s1)
    c = float(np.sqrt((n - 1) / n))
    ls_j, noise_j = np.exp(np.asarray(pj.log_lengthscale)), float(np.exp(pj.log_noise_var))
    obj_b_at_j = botorch_objective(model, ls_j, noise_j, c_j * c)
    obj_b_at_j_scaled = botorch_objective(model, ls_j, noise_j * c**2, c_j * c)
    pb = gp.GPParams(jnp.log(jnp.asarray(ls_b)), jnp.zeros(()), jnp.log(jnp.asarray(noise_b)))
    res = {
        "function": args.function, "n": n, "key": args.key, "kernel": args.kernel, "method": method,
        "jaxus": {"lengthscale": ls_j.tolist(), "signal_var": float(np.exp(pj.log_signal_var)),
                  "noise": noise_j, "mean_const": c_j, "fit_mean": cfg.fit.mean,
                  "obj_jaxus": jx_obj(pj, c_j), "obj_botorch": obj_b_at_j,
                  "obj_botorch_noise_rescaled": obj_b_at_j_scaled},
        "botorch": {"lengthscale": ls_b.tolist(), "noise": noise_b, "mean_const": const_b,
                    "obj_botorch": obj_b_at_b, "obj_jaxus_const0": jx_obj(pb),
                    "obj_jaxus_with_const": jx_obj(pb, const_b / c)},
    }
    # --- posterior at random test points and log-EI argmax over a shared candidate set
    rng = np.random.default_rng(1)
    xs = rng.uniform(size=(20000, d))
    model.covar_module.lengthscale = torch.tensor(ls_b)[None, :]
    model.likelihood.noise = torch.tensor([noise_b])
    model.mean_module.constant = torch.tensor(const_b)
    model.eval()
    with torch.no_grad():
        post = model.posterior(torch.tensor(xs))
        mb, sb = post.mean[:, 0].numpy(), post.variance[:, 0].sqrt().numpy()
        lei_b = LogExpectedImprovement(model, best_f=ty.max())(torch.tensor(xs)[:, None, :]).numpy()
    postj = gp.condition(pj, sdata._replace(y=sdata.y - c_j), kernel=kern)
    mj, vj = gp.predict(postj, jnp.asarray(xs), kernel=kern)
    mj = np.asarray(ymean + ysd * (mj + c_j))
    sj = np.asarray(ysd * jnp.sqrt(vj))
    lei_j = np.asarray(ei.log_expected_improvement(jnp.asarray(mj), jnp.asarray(sj), y.max(), 0.0))
    ib, ij = int(np.argmax(lei_b)), int(np.argmax(lei_j))
    res["posterior"] = {
        "mean_rmse": float(np.sqrt(np.mean((mj - mb) ** 2))), "y_sd": float(np.std(y)),
        "std_ratio_median": float(np.median(sj / sb)), "std_botorch_median": float(np.median(sb)),
        "std_jaxus_median": float(np.median(sj)),
        "logei_argmax_botorch": xs[ib].round(3).tolist(), "logei_argmax_jaxus": xs[ij].round(3).tolist(),
        "argmax_dist": float(np.linalg.norm(xs[ib] - xs[ij])),
        "f_at_argmax_botorch": float(q(jnp.asarray(xs[ib]))),
        "f_at_argmax_jaxus": float(q(jnp.asarray(xs[ij]))),
        "best_y": float(y.max()),
    }
    print(json.dumps(res, indent=1))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
