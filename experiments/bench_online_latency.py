"""Benchmark: the time jaxus adds per online step, and the IQE's time per image beside it.

The online loop (`jaxus scan`) per step: propose (GP refit + EI maximisation, compiled) → move →
score → log (one JSON line, fsync'ed; the image PNG written and fsync'ed) → update (compiled). This
measures what jaxus adds — propose + log + update, no motion and no IQE — by running
:func:`jaxus.robot.online.run_scan` with an instant robot (a fixed image, no physics) and a constant
scorer, and reports per step and at 5, 15, 30 and 55 observations; then the time per image of the
estimators (random-init weights; the time does not depend on them) at the paper's and the quick
preset's sizes, one image at a time as the loop scores them.

    python experiments/bench_online_latency.py --out experiments/results/cpu2dev_online_latency.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxus import bo
from jaxus.robot import GatedRobot, Observation
from jaxus.robot.online import OnlineBO, run_scan


class InstantRobot(GatedRobot):
    """Returns a fixed image at once: no motion, no physics (the gate still runs)."""

    def __init__(self, image_size: int):
        super().__init__(watchdog_s=None)
        self.image = np.random.default_rng(0).random((image_size, image_size), dtype=np.float32)

    def move(self, pose):  # skip the worker thread too: its hand-off is not jaxus's BO cost
        safe = self.limits.gate(pose, self.last_sent)
        self.last_sent = safe
        return self._move(safe)

    def _move(self, pose):
        t = time.time()
        return Observation(self.image, float(pose[2]), np.zeros(6), pose, pose, t, t,
                           {"q": float(np.sin(40 * pose[0]) * np.cos(20 * pose[5]) ** 2)})

    def retract(self):
        pass


def bench_loop(steps: int, image_size: int, repeats: int) -> dict:
    t0 = time.perf_counter()
    online = OnlineBO(bo.BOConfig(n_steps=steps))
    compile_s = time.perf_counter() - t0
    per_step = []
    for r in range(repeats):
        with tempfile.TemporaryDirectory() as out:
            res = run_scan(InstantRobot(image_size), online, lambda im, obs: obs.info["q"], out, seed=r,
                           status=lambda s: None)
        per_step.append([(x["ms"]["propose"], x["ms"]["log+update"]) for x in res.records])
    a = np.array(per_step)  # (repeats, n_total, 2)
    added = a.sum(-1)  # propose + log + update per step (ms)
    n_init = online.config.n_init
    at = {}
    for n in (5, 15, 30, 55):
        if n < a.shape[1]:  # record i was proposed with i observations in the buffer
            at[n] = {"propose_ms": float(np.median(a[:, n, 0])),
                     "log_update_ms": float(np.median(a[:, n, 1])),
                     "added_ms": float(np.median(added[:, n]))}
    bo_steps = added[:, n_init:]
    return {"compile_s": compile_s, "steps": steps, "repeats": repeats, "image_size": image_size,
            "added_ms_median_bo_steps": float(np.median(bo_steps)),
            "added_ms_p95_bo_steps": float(np.percentile(bo_steps, 95)),
            "added_ms_max_bo_steps": float(np.max(bo_steps)),
            "propose_ms_median_bo_steps": float(np.median(a[:, n_init:, 0])),
            "log_update_ms_median": float(np.median(a[:, :, 1])),
            "at_observations": at}


def bench_iqe(kind: str, size: int, repeats: int, **over) -> dict:
    from jaxus.iqe_flax import estimator as est
    from jaxus.iqe_flax.score import qc_apply, qs_apply
    from jaxus.iqe_flax.transforms import InputConfig

    cfg = est.default_config(kind, input=InputConfig(size=size), **over)
    model = est.build_model(kind, cfg)
    variables = est.init_variables(model)
    apply = qs_apply if kind == "unet" else qc_apply
    t0 = time.perf_counter()
    f = jax.jit(lambda v, im: apply(model, v, im)).lower(
        variables, jax.ShapeDtypeStruct((size, size), jnp.float32)).compile()
    compile_s = time.perf_counter() - t0
    image = np.random.default_rng(0).random((size, size), dtype=np.float32)
    jax.block_until_ready(f(variables, image))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(variables, image))
        times.append(time.perf_counter() - t0)
    return {"kind": kind, "size": size, **over, "compile_s": compile_s,
            "ms_per_image_median": 1e3 * float(np.median(times)), "repeats": repeats}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=51,
                    help="BO steps (51: the last proposal sees 55 observations)")
    ap.add_argument("--repeats", type=int, default=5, help="scans of n_init + steps evaluations")
    ap.add_argument("--image-size", type=int, default=224, help="size of the PNG written per step")
    ap.add_argument("--iqe-repeats", type=int, default=10)
    ap.add_argument("--no-iqe", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    res = {"machine": {"platform": platform.platform(), "python": platform.python_version(),
                       "jax": jax.__version__, "devices": [str(d) for d in jax.devices()],
                       "cpus": os.cpu_count(), "load_avg_at_start": os.getloadavg()}}
    res["loop"] = bench_loop(args.steps, args.image_size, args.repeats)
    lp = res["loop"]
    print(f"jaxus per online step (propose + log + update; compile {lp['compile_s']:.1f} s before the "
          f"first move): median {lp['added_ms_median_bo_steps']:.1f} ms, "
          f"p95 {lp['added_ms_p95_bo_steps']:.1f} ms over BO steps; log + update "
          f"{lp['log_update_ms_median']:.1f} ms")
    for n, v in lp["at_observations"].items():
        print(f"  with {n:2d} observations: propose {v['propose_ms']:.1f} ms + log/update "
              f"{v['log_update_ms']:.1f} ms = {v['added_ms']:.1f} ms")
    if not args.no_iqe:
        res["iqe"] = [
            bench_iqe("classifier-ssop", 224, args.iqe_repeats),
            bench_iqe("unet", 224, args.iqe_repeats),
            bench_iqe("unet", 224, args.iqe_repeats, width=16),
            bench_iqe("classifier-ssop", 32, args.iqe_repeats, width=8),
            bench_iqe("unet", 32, args.iqe_repeats, width=8, depth=2),
        ]
        for r in res["iqe"]:
            extra = {k: v for k, v in r.items() if k not in ("kind", "size", "compile_s",
                                                             "ms_per_image_median", "repeats")}
            print(f"IQE {r['kind']} {r['size']}px {extra or ''}: {r['ms_per_image_median']:.1f} ms per image "
                  f"(compile {r['compile_s']:.1f} s)")
    res["machine"]["load_avg_at_end"] = os.getloadavg()
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2)
        print("wrote", args.out)


if __name__ == "__main__":
    main()
