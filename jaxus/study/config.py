"""Study configuration: one frozen dataclass, presets, and per-stage config hashing."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math

__all__ = ["StudyConfig", "PRESETS", "METHODS", "FEEDBACKS", "preset", "parse_overrides",
           "config_hash"]

# = jaxus.bo.METHOD_NAMES and jaxus.study.loop.FEEDBACKS (no jax at import here; a test checks)
METHODS = ("random", "lhs", "rbf", "ard_rbf", "ard_matern52", "turbo", "deep", "dkl")
FEEDBACKS = ("qc", "qs", "gt")


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """Everything a study depends on. Defaults are the paper-size study (``--preset paper``).

    Attributes:
      preset: name of the preset this config came from (recorded, not used).
      seed: the root seed; every stage derives its key from it.
      image_size: simulated image side (paper 224); also the IQE input side.
      settle, settle_iterations: how the probe comes to rest (``ScanConfig``): the equilibrium
        root search (default) or, with ``settle="dynamic"``, ``physics_steps`` MJX time steps of
        ``timestep``.
      n_images, val_fraction, dataset_phantoms: the IQE dataset (paper: 2290 images, 229 val).
      write_png: also write the PNG dataset (needs OpenCV; skipped with a note when missing).
      classifier: overrides of the q_c classifier's ``ClassifierConfig`` (paper: RN50 + SSoP).
      unet: overrides of the q_s U-Net's ``UNetConfig``.
      channels: IQE input channels (3 = gray replicated, the USQNet default; 1 is cheaper).
      iqe_epochs, iqe_batch: IQE training (USQNet: 100 epochs, batch 16).
      classifier_train, unet_train: other ``iqe_flax.train.TrainConfig`` overrides (optimizer, lr).
      qc_expectation: q_c from the expected grade instead of the argmax grade (paper: argmax).
      dk_phantoms, dk_per_phantom: Deep-Kernel data (paper: 600 LHS poses on each of P0 and P1).
      dk_hidden, dk_max_epochs, dk_patience: φ_D training.
      phantoms, feedbacks, methods: the study's cells (phantom × feedback × method). Feedbacks:
        "qc", "qs" (the trained estimators) and "gt" (the simulator's own label: an ablation).
        Methods: ``jaxus.bo.METHOD_NAMES`` — the paper's "rbf" and "deep", and the baselines
        "random", "lhs", "ard_rbf", "ard_matern52", "turbo", "dkl" (see ``bo.method_config``).
      runs: BO runs per cell (paper: 5).
      n_steps, n_init, n_candidates, n_starts, ascent_steps, xi: ``BOConfig`` (paper: 50 steps,
        ξ = 0.1; the BoTorch-like methods use log-EI without margin whatever ``xi`` is).
      score_batch: the estimators score at most this many images at once in the BO loop
        (``jaxus.study.loop.make_evaluate``; 0: all of a feedback's runs in one batch). A memory
        and compile-size setting for large ``runs``: the scores are the same up to float
        round-off, which BO amplifies, so a nonzero value joins the BO stage's hash (as a device
        count above 1 does).
      scan_batch: likewise for the simulator in the BO loop: at most this many poses of each
        phantom settled and imaged at once, P × scan_batch in all (0: all of them).
      gt_chunk: unused since session 8 (the ground truth comes out of each method's loop program);
        kept so that configs that set it still load.
    """

    preset: str = "paper"
    seed: int = 0
    image_size: int = 224
    settle: str = "equilibrium"
    settle_iterations: int = 12  # = phantom.contact.EQUILIBRIUM_ITERATIONS (no jax at import here)
    physics_steps: int = 100
    timestep: float = 0.004
    n_images: int = 2290
    val_fraction: float = 0.1
    dataset_phantoms: tuple[str, ...] = ("P0", "P1", "P2")
    write_png: bool = True
    classifier: tuple[tuple[str, object], ...] = ()
    unet: tuple[tuple[str, object], ...] = ()
    channels: int = 3
    iqe_epochs: int = 100
    iqe_batch: int = 16
    classifier_train: tuple[tuple[str, object], ...] = ()
    unet_train: tuple[tuple[str, object], ...] = ()
    qc_expectation: bool = False
    dk_phantoms: tuple[str, ...] = ("P0", "P1")
    dk_per_phantom: int = 600
    dk_hidden: tuple[int, ...] = (400, 300)
    dk_max_epochs: int = 400
    dk_patience: int = 40
    phantoms: tuple[str, ...] = ("P0", "P1", "P2")
    feedbacks: tuple[str, ...] = ("qc", "qs")
    methods: tuple[str, ...] = ("rbf", "deep")
    runs: int = 5
    n_steps: int = 50
    n_init: int = 5
    n_candidates: int = 512
    n_starts: int = 8
    ascent_steps: int = 30
    xi: float = 0.1
    score_batch: int = 0
    scan_batch: int = 0
    gt_chunk: int = 256

    def __post_init__(self):
        bad = set(self.feedbacks) - set(FEEDBACKS)
        if bad or not self.feedbacks or len(set(self.feedbacks)) < len(self.feedbacks):
            raise ValueError(f"feedbacks: unknown, repeated or no feedback(s) {sorted(bad)}; use "
                             f"some of {', '.join(FEEDBACKS)}")
        bad = set(self.methods) - set(METHODS)
        if bad or not self.methods or len(set(self.methods)) < len(self.methods):
            raise ValueError(f"methods: unknown, repeated or no method(s) {sorted(bad)}; use some "
                             f"of {', '.join(METHODS)}")
        if not (math.isfinite(self.xi) and self.xi >= 0):
            raise ValueError(f"xi must be finite and >= 0, got {self.xi}")
        if self.runs < 1 or self.n_steps < 1 or self.n_init < 1:
            raise ValueError("need runs, n_steps, n_init >= 1")
        from jaxus.phantom.phantoms import PHANTOMS

        for name in ("phantoms", "dk_phantoms", "dataset_phantoms"):
            bad = set(getattr(self, name)) - set(PHANTOMS)
            if bad or not getattr(self, name):
                raise ValueError(f"{name}: unknown or no phantom(s) {sorted(bad)}; use some of "
                                 f"{', '.join(sorted(PHANTOMS))}")
        if not (math.isfinite(self.timestep) and self.timestep > 0) or self.physics_steps < 1:
            raise ValueError(f"need timestep > 0 (got {self.timestep}) and physics_steps >= 1 "
                             f"(got {self.physics_steps})")
        from jaxus.phantom.contact import SETTLE_METHODS

        if self.settle not in SETTLE_METHODS or self.settle_iterations < 1:
            raise ValueError(f"settle must be one of {SETTLE_METHODS} (got {self.settle!r}) and "
                             f"settle_iterations >= 1 (got {self.settle_iterations})")
        for name in ("score_batch", "scan_batch"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"{name} must be an integer >= 0 (0: all in one batch), got "
                                 f"{v!r}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))


PRESETS: dict[str, StudyConfig] = {
    # CPU, <= 10 minutes on a 2-core machine: 32-px images, ~300 images, tiny networks.
    "quick": StudyConfig(
        preset="quick",
        image_size=32,
        physics_steps=60,
        timestep=0.006,
        n_images=300,
        classifier=(("stage_sizes", (1, 1)), ("width", 8), ("ssop_channels", 16), ("ssop_grid", 4)),
        unet=(("width", 8), ("depth", 2)),
        channels=1,
        iqe_epochs=30,
        iqe_batch=32,
        # a tiny net, few epochs: Adam 3e-3 learns (val corr(q_c, truth) 0.85); USQNet's SGD 5e-3
        # stays near chance in 12 epochs
        classifier_train=(("optimizer", "adam"), ("lr", 3e-3), ("weight_decay", 0.0)),
        unet_train=(("lr", 3e-3),),
        dk_hidden=(400, 300),
        dk_max_epochs=200,
        dk_patience=30,
        runs=5,
        n_candidates=128,
        n_starts=4,
        ascent_steps=10,
    ),
    # GPU, the paper's sizes: 224 px, 2290 images, RN50 + SSoP and a U-Net, 5 runs per cell.
    # bfloat16 compute (float32 parameters and scores): ~1.7x faster training and in-loop
    # inference on an H100; the 10-fold CV at bfloat16 gave the Tables I/II in docs/iqe.md.
    # IQE training to convergence within a device session instead of USQNet's fixed 100 epochs
    # (~13 min per model on an H100; 10 fixed epochs left the classifier never predicting grade 5):
    # a 10 % stratified validation split of the training part, early stopping with the best
    # epoch's weights, warm-up + cosine decay. The classifier (Table I's recipe since session 12,
    # docs/iqe.md): batch 64 with the linearly scaled rate (SGD 5e-3 x 64/16), at most 60 epochs,
    # stopping on the validation loss (patience 12, not before epoch 20), the BatchNorm statistics
    # recomputed from 16 batches before each validation (at this rate the running averages lag the
    # weights: the accuracy swung between 0.2 and 0.65 without it). The U-Net: at most 30 epochs,
    # stopping on the validation Dice (patience 6). USQNet's fixed recipe instead: --set
    # iqe_epochs=100 and both *_train with {"val_fraction": 0, "patience": 0, "min_epochs": 0,
    # "schedule": "plateau", "warmup_epochs": 0} (the classifier's also "epochs": 100,
    # "batch_size": 16, "lr_base_batch": 0, "bn_recalibrate": 0).
    "paper": StudyConfig(
        preset="paper", classifier=(("dtype", "bfloat16"),), unet=(("dtype", "bfloat16"),),
        iqe_epochs=30,
        classifier_train=(("epochs", 60), ("batch_size", 64), ("lr_base_batch", 16),
                          ("val_fraction", 0.1), ("monitor", "loss"), ("patience", 12),
                          ("min_epochs", 20), ("schedule", "cosine"), ("warmup_epochs", 2),
                          ("bn_recalibrate", 16)),
        unet_train=(("val_fraction", 0.1), ("patience", 6), ("min_epochs", 8),
                    ("schedule", "cosine"), ("warmup_epochs", 1)),
    ),
}
# GPU: every method of the baselines study beside the paper's two, at the paper's sizes, 100 runs
# per cell (the bootstrap CIs need them); the paper preset's stages are shared (same hashes).
PRESETS["baselines"] = dataclasses.replace(PRESETS["paper"], preset="baselines", methods=METHODS,
                                           runs=100)


def preset(name: str, **overrides) -> StudyConfig:
    """The named preset with ``overrides`` applied (``preset("quick", runs=10)``)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; use one of {sorted(PRESETS)}")
    return dataclasses.replace(PRESETS[name], **overrides)


_PAIR_FIELDS = ("classifier", "unet", "classifier_train", "unet_train")


def _tuples(v):
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def _pair_field_keys(key: str) -> set[str]:
    """The keys a network/training override may name: the fields of the config it overrides."""
    from jaxus.iqe_flax.resnet import ClassifierConfig
    from jaxus.iqe_flax.train import TrainConfig
    from jaxus.iqe_flax.unet import UNetConfig

    cls = {"classifier": ClassifierConfig, "unet": UNetConfig}.get(key, TrainConfig)
    return {f.name for f in dataclasses.fields(cls)} - {"input"}  # input follows image_size/channels


def parse_overrides(items: list[str], base: StudyConfig | None = None) -> dict:
    """``["iqe_epochs=20", 'unet={"width": 16}']`` -> ``{"iqe_epochs": 20, "unet": (...)}``.

    Each item is ``KEY=VALUE`` with KEY a :class:`StudyConfig` field and VALUE JSON (a bare word is
    a string); lists become tuples. The type must match ``base``'s value (default: the paper
    preset's; an int field accepts an int, a float field an int or a float). The network/training
    fields (``classifier``, ``unet``, ``classifier_train``, ``unet_train``) take a JSON object
    whose keys must be fields of the config they override; it is merged into ``base``'s entries,
    so ``unet={"width": 16}`` on the paper preset keeps its ``dtype``.
    """
    fields = {f.name for f in dataclasses.fields(StudyConfig)}
    base = PRESETS["paper"] if base is None else base
    out = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        key = "methods" if key == "kernels" else key  # the field's name before the baselines
        if not sep or key not in fields:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE with KEY one of "
                             f"{', '.join(sorted(fields))}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        if key in _PAIR_FIELDS:
            if not isinstance(value, dict):
                raise ValueError(f"--set {key}=...: expected a JSON object such as "
                                 f"'{{\"width\": 16}}', got {raw!r}")
            bad = set(value) - _pair_field_keys(key)
            if bad:
                raise ValueError(f"--set {key}=...: unknown key(s) {sorted(bad)}; allowed: "
                                 f"{', '.join(sorted(_pair_field_keys(key)))}")
            merged = {**dict(out.get(key, getattr(base, key))),
                      **{k: _tuples(v) for k, v in value.items()}}
            value = tuple(merged.items())
        else:
            value = _tuples(value)
            ref = getattr(base, key)
            ok = (isinstance(value, type(ref)) and not (isinstance(value, bool) != isinstance(ref, bool))
                  or isinstance(ref, float) and isinstance(value, int) and not isinstance(value, bool))
            if not ok:
                raise ValueError(f"--set {key}={raw}: expected {type(ref).__name__} like "
                                 f"{json.dumps(ref)}, got {type(value).__name__}")
            if isinstance(ref, float):
                value = float(value)
        out[key] = value
    return out


def config_hash(d: dict) -> str:
    """Short SHA-256 of a JSON-serialisable dict (sorted keys): names a stage's directory."""
    blob = json.dumps(d, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:10]
