"""The BoTorch BO loop of the benchmarks, written as a BoTorch user would, shared by
``bench_vs_botorch.py`` (its defaults: ARD RBF + LogEI) and ``bench_botorch.py`` (jaxus's problem:
isotropic RBF + EI with best_f + ξ).

One step (:func:`propose`): a fresh ``SingleTaskGP`` on all data (its default ``Standardize``
outcome transform), ``fit_gpytorch_mll`` on the exact marginal log likelihood, the acquisition
built on the fitted model, ``optimize_acqf(q=1, num_restarts=10, raw_samples=512)`` on the unit
cube. :func:`run` repeats it ``n_steps`` times from a given initial design, timing every step.

    x, y, step_s = run(evaluate, design, n_steps, make_model, make_acqf, device="cpu")
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable


def torch_setup(device: str = "cpu"):
    """(torch, torch.device); float64 everywhere, as BoTorch recommends."""
    import torch

    torch.set_default_dtype(torch.float64)
    return torch, torch.device(device)


def default_model(x, y):
    """BoTorch's default model: ``SingleTaskGP(x, y)`` (ARD RBF, dimension-scaled prior)."""
    from botorch.models import SingleTaskGP

    return SingleTaskGP(x, y).to(x)  # .to: every module on x's device and dtype


def matern_model(x, y):
    """``SingleTaskGP`` with its default covariance's Matérn-5/2 variant
    (``get_covar_module_with_dim_scaled_prior(use_rbf_kernel=False)``): jaxus's ``ard_matern52``."""
    from botorch.models import SingleTaskGP
    from botorch.models.utils.gpytorch_modules import get_covar_module_with_dim_scaled_prior

    covar = get_covar_module_with_dim_scaled_prior(x.shape[-1], use_rbf_kernel=False)
    return SingleTaskGP(x, y, covar_module=covar).to(x)


def isotropic_rbf_model(x, y):
    """``SingleTaskGP`` with one length-scale: ``ScaleKernel(RBFKernel())`` (no ARD, no priors on
    the kernel), BoTorch's default likelihood and ``Standardize`` outcome transform."""
    from botorch.models import SingleTaskGP
    from gpytorch.kernels import RBFKernel, ScaleKernel

    return SingleTaskGP(x, y, covar_module=ScaleKernel(RBFKernel())).to(x)


def log_ei(model, y):
    """``LogExpectedImprovement(best_f = max y)``."""
    from botorch.acquisition import LogExpectedImprovement

    return LogExpectedImprovement(model, best_f=y.max())


def ei_with_margin(xi: float) -> Callable:
    """EI with margin ξ on the raw target scale: ``ExpectedImprovement(best_f = max y + ξ)``.

    BoTorch's EI has no ξ; EI with margin ξ is EI with the incumbent raised by ξ. The model's
    posterior is on the raw scale (``Standardize`` is undone), so ξ is in raw units — the same
    criterion as jaxus, which standardises y and uses ξ / SD(y) against the standardised
    incumbent (EI scales with SD, so both pick the same point)."""

    def make(model, y):
        from botorch.acquisition import ExpectedImprovement

        return ExpectedImprovement(model, best_f=y.max() + xi)

    return make


def propose(x, y, make_model: Callable, make_acqf: Callable, bounds, num_restarts: int = 10,
            raw_samples: int = 512):
    """The next point (1, d): fit a fresh model on (x (n, d), y (n, 1)), maximise the acquisition."""
    from botorch.fit import fit_gpytorch_mll
    from botorch.optim import optimize_acqf
    from gpytorch.mlls import ExactMarginalLogLikelihood

    model = make_model(x, y)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # EI's "use LogEI" advice; fit retries are counted by BoTorch
        fit_gpytorch_mll(ExactMarginalLogLikelihood(model.likelihood, model))
        acqf = make_acqf(model, y)
        cand, _ = optimize_acqf(acqf, bounds=bounds, q=1, num_restarts=num_restarts,
                                raw_samples=raw_samples)
    return cand.detach()


def run(evaluate: Callable, design, n_steps: int, make_model: Callable, make_acqf: Callable,
        device: str = "cpu", seed: int = 0, max_seconds: float | None = None):
    """One BO run from ``design`` (n_init, d) on the unit cube.

    ``evaluate(x (m, d) torch, on CPU) -> (m, 1) torch``. Stops early once the steps so far took
    more than ``max_seconds`` (the caller then extrapolates and says so).

    Returns (x (n, d), y (n, 1)) on the CPU and the seconds of every step (propose + evaluate;
    the first includes BoTorch's one-off warm-up).
    """
    torch, dev = torch_setup(device)
    torch.manual_seed(seed)
    d = design.shape[1]
    bounds = torch.stack([torch.zeros(d), torch.ones(d)]).to(dev)
    x = torch.as_tensor(design, dtype=torch.float64)
    y = evaluate(x)
    x, y = x.to(dev), y.to(dev)
    step_s: list[float] = []
    for _ in range(n_steps):
        t0 = time.perf_counter()
        cand = propose(x, y, make_model, make_acqf, bounds)
        y_new = evaluate(cand.cpu()).to(dev)  # .cpu() waits for the GPU
        x, y = torch.cat([x, cand]), torch.cat([y, y_new])
        step_s.append(time.perf_counter() - t0)
        if max_seconds is not None and sum(step_s) > max_seconds:
            break
    return x.cpu(), y.cpu(), step_s
