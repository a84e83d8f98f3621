"""Why is jaxus's ARD Matérn + log-EI behind BoTorch on levy6 / styblinski_tang6? Variants of the
fit's iteration count and of the acquisition maximiser on the same run keys (a one-off
investigation; run from experiments/: ``python results/cpu2_s6_ard_variants/ard_variants.py``)."""

import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # experiments/

import bench_vs_botorch as vs  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

from jaxus import bo  # noqa: E402

NAMES = ["levy6", "styblinski_tang6"]
KEYS = jax.random.split(jax.random.PRNGKey(0), 20)[:8]  # bench_vs_botorch's first 8 run keys
FIT = bo.method_config("ard_matern52").fit
VARIANTS = {
    "default": {},
    "fit100": {"fit": FIT._replace(num_iters=100)},
    "acq_strong": {"n_candidates": 2048, "n_starts": 16, "ascent_steps": 100},
}


def main():
    base = bo.BOConfig(n_steps=50, n_init=5, low=(0.0,) * 6, high=(1.0,) * 6)
    original = bo.method_config
    out = {}
    for name, over in VARIANTS.items():
        vs.bo.method_config = lambda m, b=None, dk=None, over=over: dataclasses.replace(
            original(m, b), **over)
        t0 = time.perf_counter()
        r = vs.jaxus_runs("ard_matern52", NAMES, KEYS, base)
        vs.bo.method_config = original
        out[name] = {n: r[n]["regret"] for n in NAMES}
        print(name, f"{time.perf_counter() - t0:.0f} s",
              {n: round(float(np.mean(r[n]["regret"][:3])), 3) for n in NAMES},
              {n: round(float(np.mean(r[n]["regret"])), 3) for n in NAMES}, flush=True)
    Path("ard_variants.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
