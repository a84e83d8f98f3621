"""The dense head's input at initialisation, full size (ResNet50, 224²), per pooling (CPU).

    python experiments/simulate_npz.py --n 800 --size 64 --out /tmp/ds64.npz
    python experiments/results/cpu2_s13_bp_scale/head_input_norms.py /tmp/ds64.npz

For 8 images of mixed grades (resized to 224² by the model's input transform): the head input's
dimension, mean ‖f‖², the logits' SD, and the mean pairwise cosine of the features. BP at
bilinear_scale 1 (before session 13) and 8 (since).
"""
import sys

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxus.iqe_flax import ClassifierConfig, build_model, init_variables, train

imgs = np.load(sys.argv[1])["images"][::40][:8]
for pool, scale in (("bilinear", 1.0), ("bilinear", 8.0), ("ssop", 8.0), ("gap", 8.0)):
    m = build_model("classifier-ssop", ClassifierConfig(pooling=pool, bilinear_scale=scale))
    v = init_variables(m, 0)
    x = train._inputs(m, jnp.asarray(imgs))
    feats = {}

    def grab(nf, a, k, c, feats=feats):
        if c.module.name == "head" and c.method_name == "__call__":
            feats["f"] = a[0]
        return nf(*a, **k)

    def fwd(v, x, m=m, grab=grab, feats=feats):
        with nn.intercept_methods(grab):
            out, _ = m.apply(v, x, train=True, mutable=["batch_stats"])
        return out, feats["f"]

    out, f = jax.jit(fwd)(v, x)
    f = np.asarray(f, np.float64)
    fn = f / np.linalg.norm(f, axis=1, keepdims=True)
    off = (fn @ fn.T)[~np.eye(len(f), dtype=bool)]
    print(f"{pool} (scale {scale:g}): dim {f.shape[1]}, |f|^2 {np.mean(np.sum(f ** 2, 1)):.4g}, "
          f"logit SD {np.std(np.asarray(out)):.3g}, mean pairwise cosine {off.mean():.3f}", flush=True)
