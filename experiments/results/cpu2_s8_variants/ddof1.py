"""Issue 11, difference 3 of docs/vs_botorch.md: jaxus standardises the targets with the SD's ddof 0,
BoTorch's Standardize with ddof 1. This runs bench_vs_botorch.py's jaxus part with ddof 1 patched
into bo._standardise (traced once per program, so the patch reaches every method):

    PYTHONPATH=. python experiments/results/cpu2_s8_variants/ddof1.py --methods ard_matern52 ard_rbf \
        --runs 20 --botorch-runs 0 --out experiments/results/cpu2_s8_variants/ddof1.json
"""
import sys
from pathlib import Path

import jax.numpy as jnp

from jaxus import bo

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import bench_vs_botorch  # noqa: E402


def _standardise_ddof1(data):
    m = data.mask
    n = jnp.maximum(jnp.sum(m), 1)
    y = jnp.where(m, data.y, 0.0)
    mean = jnp.sum(y) / n
    var = jnp.sum(jnp.where(m, jnp.square(y - mean), 0.0)) / jnp.maximum(n - 1, 1)
    sd = jnp.where(var > 1e-12, jnp.sqrt(var), 1.0)
    return data._replace(y=jnp.where(m, (y - mean) / sd, 0.0)), mean, sd


bo._standardise = _standardise_ddof1
if __name__ == "__main__":
    bench_vs_botorch.main()
