"""Inference throughput of the image-quality estimators (images/s), compile time reported apart.

Times the full in-loop path: a batch of (B, S, S) float32 images in [0, 1] -> resize/normalise ->
network -> logits, jit-compiled, with random-initialised weights (throughput does not depend on
the values) and BatchNorm in inference mode. ``classifier-gap`` is plain ResNet50 (global average
pooling), the network of torchvision's reference figure.

    python experiments/bench_iqe.py --batch 256 --out bench.json          # GPU
    python experiments/bench_iqe.py --batch 8 --iters 5 --out bench_cpu.json  # 2-core CPU
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import jax
import jax.numpy as jnp
from coldwarm import add_cache_args, setup_cache

from jaxus.iqe_flax.estimator import build_model, default_config, init_variables
from jaxus.iqe_flax.resnet import ClassifierConfig
from jaxus.iqe_flax.transforms import InputConfig, preprocess_batch

__all__ = ["bench_one", "main"]


def _model(kind: str, dtype: str, size: int, unet_width: int = 64):
    inp = InputConfig(size=size)
    if kind == "unet":
        return build_model(kind, default_config(kind, dtype=dtype, input=inp, width=unet_width))
    if kind == "classifier-gap":
        from jaxus.iqe_flax.resnet import Classifier

        return Classifier(ClassifierConfig(pooling="gap", dtype=dtype, input=inp))
    return build_model(kind, default_config(kind, dtype=dtype, input=inp))


def bench_one(kind: str, dtype: str, batch: int, size: int, iters: int, warmup: int,
              unet_width: int = 64) -> dict:
    """Compile time and steady-state images/s of one estimator at one dtype."""
    model = _model(kind, dtype, size, unet_width)
    variables = init_variables(model, 0)
    fn = jax.jit(lambda v, x: model.apply(v, preprocess_batch(x, model.config.input)))
    x = jax.random.uniform(jax.random.key(1), (batch, size, size), jnp.float32)
    t0 = time.perf_counter()
    compiled = fn.lower(variables, x).compile()
    compile_s = time.perf_counter() - t0
    for _ in range(warmup):
        compiled(variables, x).block_until_ready()
    t0 = time.perf_counter()
    for _ in range(iters):
        out = compiled(variables, x)
    out.block_until_ready()
    dt = time.perf_counter() - t0
    name = kind if kind != "unet" else f"unet-w{unet_width}"
    return {"model": name, "dtype": dtype, "batch": batch, "size": size, "iters": iters,
            "compile_s": round(compile_s, 3), "ms_per_batch": round(1e3 * dt / iters, 3),
            "images_per_s": round(batch * iters / dt, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="classifier-ssop,classifier-bilinear,unet,classifier-gap")
    ap.add_argument("--dtypes", default="float32,bfloat16")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--unet-width", type=int, default=64, help="U-Net first-level filters")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    add_cache_args(ap, cold_warm=False)
    args = ap.parse_args(argv)
    setup_cache(args)
    results = []
    for kind in args.models.split(","):
        for dtype in args.dtypes.split(","):
            r = bench_one(kind, dtype, args.batch, args.size, args.iters, args.warmup,
                          args.unet_width)
            print(json.dumps(r), flush=True)
            results.append(r)
    doc = {"machine": {"platform": platform.platform(), "jax": jax.__version__,
                       "devices": [str(d) for d in jax.devices()],
                       "device_kind": jax.devices()[0].device_kind},
           "args": vars(args), "results": results}
    if args.out:
        with open(args.out, "w") as f:
            json.dump(doc, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
