"""Why do ard_matern52 runs 4 and 16 of Ackley-6 fail (regret ~19.7, 23/36 degenerate fits)?
Prints the fitted hyperparameters of every BO step of one run (unit cube, 5 + 50)."""
import sys

import jax
import numpy as np

sys.path.insert(0, "experiments")
import bench_vs_botorch as bvb  # noqa: E402

from jaxus import bo, gp  # noqa: E402

key_i = int(sys.argv[1]) if len(sys.argv) > 1 else 4
fn = sys.argv[2] if len(sys.argv) > 2 else "ackley6"
base = bo.BOConfig(n_steps=50, n_init=5, low=(0.0,) * 6, high=(1.0,) * 6)
cfg = bo.method_config("ard_matern52", base)
key = jax.random.split(jax.random.PRNGKey(0), 20)[key_i]
tr = jax.jit(lambda k: bo.run(k, bvb._unit_objective(fn), cfg))(key)
p = tr.params
ls, nv = np.exp(np.asarray(p.log_lengthscale)), np.exp(np.asarray(p.log_noise_var))
deg = np.asarray(gp.is_degenerate(p, cfg.fit))
np.set_printoptions(precision=3, suppress=True, linewidth=150)
for i in range(0, 50, 5):
    print(i, "ls", ls[i], f"noise {nv[i]:.4g}", "degenerate", bool(deg[i]),
          f"best {-float(tr.best_so_far[5 + i]):.3f}")
print("degenerate", int(deg.sum()), "final regret", float(-tr.best_so_far[-1]))
