"""Image-quality estimators (IQEs) in Flax: RN50+SSoP / RN50+BP classifiers (q_c), U-Net (q_s).

Public API (see docs/iqe.md):

* models: ``Classifier(ClassifierConfig)``, ``UNet(UNetConfig)``, ``InputConfig``;
* losses: ``dice_loss``, ``jaccard_loss``, ``bce_loss``, ``djb_loss``;
* scores: ``make_qc(model, variables, expectation=False)``, ``make_qs(model, variables)``,
  ``qc_with_force(q, force, f_min)``; ``qc_apply(model, variables, image)`` /
  ``qs_apply(...)`` take the variables as a traced argument (for big jit-compiled studies);
* estimators on disk: ``save_estimator(path, kind, config, variables)``,
  ``load_estimator(path) -> (model, variables, meta)``.

Disk I/O (``data``), training (``train``) and cross-validation (``cv``) are separate modules;
importing this package needs no OpenCV.
"""

from jaxus.iqe_flax.estimator import (
    KINDS,
    build_model,
    default_config,
    init_variables,
    load_estimator,
    save_estimator,
)
from jaxus.iqe_flax.losses import bce_loss, dice_loss, djb_loss, jaccard_loss
from jaxus.iqe_flax.resnet import Classifier, ClassifierConfig
from jaxus.iqe_flax.score import make_qc, make_qs, qc_apply, qc_with_force, qs_apply
from jaxus.iqe_flax.transforms import InputConfig, preprocess
from jaxus.iqe_flax.unet import UNet, UNetConfig

__all__ = [
    "KINDS",
    "build_model",
    "default_config",
    "init_variables",
    "load_estimator",
    "save_estimator",
    "bce_loss",
    "dice_loss",
    "djb_loss",
    "jaccard_loss",
    "Classifier",
    "ClassifierConfig",
    "make_qc",
    "make_qs",
    "qc_with_force",
    "qc_apply",
    "qs_apply",
    "InputConfig",
    "preprocess",
    "UNet",
    "UNetConfig",
]
