"""Why is jaxus's ARD Matérn + log-EI behind BoTorch on levy6 / styblinski_tang6? Variants, same keys."""
import dataclasses, json, sys, time
sys.path.insert(0, "/work/main/experiments")
import jax, jax.numpy as jnp, numpy as np
from jaxus import bo, gp
import bench_vs_botorch as V

names = ["levy6", "styblinski_tang6"]
keys = jax.random.split(jax.random.PRNGKey(0), 20)[:8]   # the first 8 run keys (check below)
variants = {
    "default": {},
    "fit100": {"fit": bo.method_config("ard_matern52").fit._replace(num_iters=100)},
    "acq_strong": {"n_candidates": 2048, "n_starts": 16, "ascent_steps": 100},
}
out = {}
for v, over in variants.items():
    base = bo.BOConfig(n_steps=50, n_init=5, low=(0.0,) * 6, high=(1.0,) * 6)
    cfg_over = over
    def mc(method, base=base, over=over):
        return dataclasses.replace(bo.method_config(method, base), **over)
    orig = bo.method_config
    V.bo.method_config = lambda m, b=None, dk=None, over=over: dataclasses.replace(orig(m, b), **over)
    t0 = time.perf_counter()
    r = V.jaxus_runs("ard_matern52", names, keys, base)
    V.bo.method_config = orig
    out[v] = {n: r[n]["regret"] for n in names}
    print(v, f"{time.perf_counter()-t0:.0f} s", {n: round(float(np.mean(r[n]["regret"][:3])), 3) for n in names},
          {n: round(float(np.mean(r[n]["regret"])), 3) for n in names}, flush=True)
    json.dump(out, open("/tmp/abl/ard_variants.json", "w"), indent=1)
