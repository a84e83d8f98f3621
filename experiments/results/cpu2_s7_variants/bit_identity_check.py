"""rbf / turbo / deep traces of this code vs an older jaxus (run once per PYTHONPATH, compare)."""
import sys

import jax
import numpy as np

from jaxus import bo, deep_kernel, objectives

base = bo.BOConfig(n_steps=6, n_init=3, n_candidates=64, n_starts=2, ascent_steps=5)
keys = jax.random.split(jax.random.PRNGKey(1), 3)
phi = deep_kernel.init(jax.random.PRNGKey(0), (4,))
out = {}
for m in ["rbf", "turbo", "deep"]:
    cfg = bo.method_config(m, base, deep_kernel_params=phi)
    tr = jax.jit(jax.vmap(lambda k, c=cfg: bo.run(k, objectives.hartmann6_quality, c)))(keys)
    out[m] = np.asarray(tr.poses)
np.savez(sys.argv[1], **out)
