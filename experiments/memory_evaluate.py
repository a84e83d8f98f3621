"""Compiled memory of the study's evaluate program (MJX scan → image → both estimators → q)
against the runs, with and without ``score_batch`` (issue 12: what limits the runs on one card).

    python experiments/memory_evaluate.py --runs 4 16 --score-batch 0 8 [--scan-batch 0 64] --out mem.json

For each (runs per cell R, score_batch) it traces, lowers and compiles (does not run) the evaluate
program of 2 feedbacks × 3 phantoms × R runs at the preset's size, and records XLA's
``memory_analysis()``: temporaries, arguments, outputs (bytes). Randomly initialised estimators
(the shapes are what matter). On the CPU this is XLA:CPU's buffer assignment, not a GPU's; the
slope against R and its change with score_batch are what it shows.
"""
import argparse
import itertools
import json
import time

import jax
import jax.numpy as jnp
from bench_closed_loop import random_estimators

from jaxus.phantom import PHANTOMS, stack_phantoms
from jaxus.study import config as study_config
from jaxus.study import pipeline
from jaxus.study.loop import make_evaluate


def measure(preset: str, runs: int, score_batch: int, scan_batch: int = 0) -> dict:
    cfg = study_config.preset(preset, score_batch=score_batch, scan_batch=scan_batch)
    mc, ms, variables = random_estimators(cfg)
    phantoms = stack_phantoms([PHANTOMS[p] for p in ("P0", "P1", "P2")])
    bc = pipeline.bo_config(cfg)
    poses = jax.ShapeDtypeStruct((2, 3, runs, bc.box.dim), jnp.dtype(bc.dtype))
    fn = make_evaluate(pipeline.scan_config(cfg), mc, ms, cfg.qc_expectation,
                       feedbacks=("qc", "qs"), with_ground_truth=True, dtype=bc.dtype,
                       score_batch=score_batch, scan_batch=scan_batch)
    t0 = time.perf_counter()
    lowered = jax.jit(fn).lower(poses, phantoms, variables)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    m = compiled.memory_analysis()
    out = {"preset": preset, "runs_per_cell": runs, "images_per_feedback": 3 * runs,
           "score_batch": score_batch, "scan_batch": scan_batch, "lower_s": round(t1 - t0, 1),
           "compile_s": round(t2 - t1, 1),
           "device": jax.devices()[0].device_kind, "jax": jax.__version__}
    for k in ("temp_size_in_bytes", "argument_size_in_bytes", "output_size_in_bytes",
              "generated_code_size_in_bytes"):
        out[k] = getattr(m, k, None)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=["paper", "quick"], default="paper")
    ap.add_argument("--runs", type=int, nargs="+", default=[4, 16], help="runs per cell")
    ap.add_argument("--score-batch", type=int, nargs="+", default=[0, 8])
    ap.add_argument("--scan-batch", type=int, nargs="+", default=[0])
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    rows = []
    for r, b, sb in itertools.product(args.runs, args.score_batch, args.scan_batch):
        row = measure(args.preset, r, b, sb)
        rows.append(row)
        print(f"R={r} score_batch={b} scan_batch={sb}: temp "
              f"{row['temp_size_in_bytes'] / 2**20:.1f} MiB, args "
              f"{row['argument_size_in_bytes'] / 2**20:.1f} MiB (compile {row['compile_s']} s)",
              flush=True)
        if args.out:
            with open(args.out, "w") as f:
                json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
