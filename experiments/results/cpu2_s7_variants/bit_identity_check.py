import sys, dataclasses, numpy as np, jax
from jaxus import bo, objectives, deep_kernel
base = bo.BOConfig(n_steps=6, n_init=3, n_candidates=64, n_starts=2, ascent_steps=5)
out = {}
for m in ["rbf", "turbo", "deep"]:
    cfg = bo.method_config(m, base, deep_kernel_params=deep_kernel.init(jax.random.PRNGKey(0), (4,)))
    tr = jax.jit(jax.vmap(lambda k: bo.run(k, objectives.hartmann6_quality, cfg)))(jax.random.split(jax.random.PRNGKey(1), 3))
    out[m] = np.asarray(tr.poses)
np.savez(sys.argv[1], **out)
