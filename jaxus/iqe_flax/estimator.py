"""Building, initialising, saving and loading an image-quality estimator.

An estimator on disk is a directory with

    meta.json          {"kind": ..., "config": {...}, "format": 1, ...extra}
    variables.msgpack  flax.serialization msgpack of {"params": ..., "batch_stats": ...}

``kind`` is one of ``KINDS``: "classifier-ssop", "classifier-bilinear" (both ``Classifier``) or
"unet". Loading needs no template: msgpack restores the nested dict of arrays directly.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from jaxus.iqe_flax.resnet import Classifier, ClassifierConfig
from jaxus.iqe_flax.unet import UNet, UNetConfig

__all__ = [
    "KINDS",
    "default_config",
    "config_from_dict",
    "build_model",
    "init_variables",
    "save_estimator",
    "load_estimator",
]

KINDS = ("classifier-ssop", "classifier-bilinear", "unet")


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"unknown estimator kind {kind!r}; use one of {KINDS}")


def default_config(kind: str, **overrides):
    """The paper-size config of ``kind`` with ``overrides`` applied."""
    _check_kind(kind)
    if kind == "unet":
        return UNetConfig(**overrides)
    pooling = "ssop" if kind == "classifier-ssop" else "bilinear"
    return ClassifierConfig(pooling=pooling, **overrides)


# ClassifierConfig fields added after estimators were first saved, with the value that gives the
# model of the code before them: a saved config without the field was trained that way (the
# field's default for new models may differ)
_CLASSIFIER_LEGACY = {"bilinear_scale": 1.0}


def config_from_dict(kind: str, d: dict[str, Any]):
    """Inverse of ``dataclasses.asdict`` for the config of ``kind`` (JSON lists become tuples).

    A classifier config written before a field of ``_CLASSIFIER_LEGACY`` existed gets that field's
    legacy value (``bilinear_scale=1``), not the current default, so it rebuilds the model
    its weights were trained for.
    """
    _check_kind(kind)
    if kind == "unet":
        return UNetConfig(**d)
    return ClassifierConfig(**{**_CLASSIFIER_LEGACY, **d})


def build_model(kind: str, config=None):
    """The Flax module for ``kind`` (``config`` defaults to :func:`default_config`)."""
    config = default_config(kind) if config is None else config
    return UNet(config) if kind == "unet" else Classifier(config)


def init_variables(model, seed: int = 0) -> dict:
    """Initial ``{"params", "batch_stats"}`` for a (1, S, S, C) input of ``model.config.input``.

    Uses the "rbg" PRNG for the initialisers: on XLA:CPU compiling the default threefry init of a
    ResNet takes several times longer (measured ~5× here), and initial values need no cross-backend
    bit-stability. Same seed, same machine → same variables.
    """
    return dict(_init_fn(model)(jax.random.key(int(seed), impl="rbg")))


@functools.lru_cache(maxsize=16)
def _init_fn(model):
    c = model.config.input
    x = jnp.zeros((1, c.size, c.size, c.channels), jnp.float32)
    return jax.jit(lambda k: model.init(k, x, train=False))


def save_estimator(path, kind: str, config, variables, **extra) -> Path:
    """Write ``meta.json`` + ``variables.msgpack`` under ``path`` (created); returns the path.

    ``extra`` (JSON-serialisable) is stored in meta.json, e.g. the training config and history.
    """
    _check_kind(kind)
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    meta = {"format": 1, "kind": kind, "config": dataclasses.asdict(config), **extra}
    state = jax.tree.map(np.asarray, {k: v for k, v in dict(variables).items()})
    blob = serialization.msgpack_serialize(serialization.to_state_dict(state))
    for name, data, mode in (("variables.msgpack", blob, "wb"),
                             ("meta.json", json.dumps(meta, indent=2), "w")):
        tmp = path / (name + ".tmp")
        with open(tmp, mode) as f:
            f.write(data)
        os.replace(tmp, path / name)
    return path


def load_estimator(path):
    """Read an estimator directory -> ``(model, variables, meta)``."""
    path = Path(path)
    meta_file, var_file = path / "meta.json", path / "variables.msgpack"
    for f in (meta_file, var_file):
        if not f.is_file():
            raise FileNotFoundError(f"{f}: missing; not an estimator directory")
    meta = json.loads(meta_file.read_text())
    try:
        kind = meta["kind"]
        config = config_from_dict(kind, meta["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{meta_file}: invalid estimator metadata ({e})") from e
    variables = serialization.msgpack_restore(var_file.read_bytes())
    variables = jax.tree.map(jnp.asarray, variables)
    return build_model(kind, config), variables, meta
