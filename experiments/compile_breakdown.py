"""Where the quick study's BO compile goes (issue 14): XLA compile time of the closed-loop program
of one method, then of the same program with parts swapped for cheap stand-ins, each compiled in
this process with no persistent cache:

  full        the study's program (MJX settle + render + the two estimators + GP/EI, over 55 steps)
  no_sim      the simulator replaced by an analytic image (tests/helpers.fake_scan): GP/EI + estimators
  bo_only     that, with the simulator's own label as feedback ("gt"): GP/EI alone
  sim_only    one vmapped scan of all runs' poses (settle + render), no BO, no estimator

    python experiments/compile_breakdown.py --study /tmp/q8 --methods rbf deep \
        --out experiments/results/cpu2_s8_compile_breakdown.json

``--study`` is a finished quick study (its IQE and φ_D stages are read; nothing is written there).
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from jaxus import bo, deep_kernel
from jaxus.phantom import PHANTOMS, scan, stack_phantoms
from jaxus.study import pipeline
from jaxus.study.config import preset
from jaxus.study.loop import make_closed_loop

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import fake_scan  # noqa: E402


def _time(fn, args) -> dict:
    t0 = time.perf_counter()
    lowered = jax.jit(fn).trace(*args).lower()
    t1 = time.perf_counter()
    lowered.compile()
    t2 = time.perf_counter()
    return {"trace_lower_s": round(t1 - t0, 2), "xla_s": round(t2 - t1, 2),
            "hlo_chars": len(lowered.as_text())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", type=Path, required=True)
    ap.add_argument("--methods", nargs="+", default=["rbf", "deep"])
    ap.add_argument("--parts", nargs="+", default=["full", "no_sim", "bo_only", "sim_only"])
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    config = preset("quick")
    stages = json.loads((a.study / "stages.json").read_text())
    mc, ms, variables = pipeline._load_iqes(a.study / stages["iqe"]["dir"])
    dks = [deep_kernel.load(a.study / stages["dk"]["dir"] / f"dk_{fb}.msgpack")
           for fb in config.feedbacks]
    dk_all = jax.tree.map(lambda *x: jnp.stack(x), *dks)
    phantoms = stack_phantoms([PHANTOMS[p] for p in config.phantoms])
    F, P, R = len(config.feedbacks), len(config.phantoms), config.runs
    keys = jax.random.split(jax.random.PRNGKey(0), F * P * R).reshape(F, P, R, -1)
    sc, bc = pipeline.scan_config(config), pipeline.bo_config(config)
    res = {"machine": {"platform": platform.platform(), "jax": jax.__version__,
                       "cpu": pipeline._cpu()}, "runs_per_cell": R, "parts": {}}
    for m in a.methods:
        dk = dk_all if m in bo.DEEP_KERNELS else None
        for part in a.parts:
            if part == "sim_only":
                if m != a.methods[0]:
                    continue
                poses = jnp.zeros((P, F * R, 6), jnp.float32) + jnp.array([0, 0, 10.0, 0, 0, 0])
                fn = jax.vmap(jax.vmap(lambda ph, p: scan(ph, p, sc).image, in_axes=(None, 0)))
                r = _time(fn, (phantoms, poses))
                name = "sim_only"
            else:
                kw = {"full": {}, "no_sim": {"scan_fn": fake_scan},
                      "bo_only": {"scan_fn": fake_scan, "feedbacks": ("gt", "gt")}}[part]
                prog = make_closed_loop(sc, bc, m, mc, ms, config.qc_expectation,
                                        **{"feedbacks": config.feedbacks, **kw})
                r = _time(prog, (keys, phantoms, variables, dk))
                name = f"{m}/{part}"
            res["parts"][name] = r
            print(name, r, flush=True)
    if a.out:
        a.out.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
