"""``scan(phantom, pose) -> Scan``: settle the probe, then render the image and its ground truth."""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxus.phantom.contact import (
    EQUILIBRIUM_ITERATIONS,
    SETTLE_METHODS,
    ContactState,
    settle,
)
from jaxus.phantom.phantoms import Phantom
from jaxus.phantom.ultrasound import ImagingConfig, render

__all__ = ["ScanConfig", "Scan", "scan", "scan_batch"]


@dataclasses.dataclass(frozen=True)
class ScanConfig:
    """Static settings of one acquisition (hashable). Defaults = the paper's 224×224 images.

    Attributes:
      image_size: (H, W) pixels.
      settle: how the probe comes to rest (:func:`jaxus.phantom.contact.settle`):
        ``"equilibrium"`` (root of the slide force, ``settle_iterations`` + 1 MJX calls) or
        ``"dynamic"`` (``physics_steps`` MJX time steps of ``timestep``).
      settle_iterations: root-search iterations of the equilibrium settle.
      physics_steps: MJX steps of the dynamic settle.
      timestep: MJX time step (s) of the dynamic settle; ``physics_steps * timestep`` is the
        settling time.
      imaging: the remaining :class:`ImagingConfig` fields (its ``image_size`` is overridden).
    """

    image_size: tuple[int, int] = (224, 224)
    settle: str = "equilibrium"
    settle_iterations: int = EQUILIBRIUM_ITERATIONS
    physics_steps: int = 100
    timestep: float = 0.004
    imaging: ImagingConfig = ImagingConfig()

    def __post_init__(self):
        if self.settle not in SETTLE_METHODS:
            raise ValueError(f"settle must be one of {SETTLE_METHODS}, got {self.settle!r}")
        if not (isinstance(self.settle_iterations, int) and self.settle_iterations >= 1):
            raise ValueError(
                f"settle_iterations must be a positive int, got {self.settle_iterations!r}"
            )
        if not (isinstance(self.physics_steps, int) and self.physics_steps >= 1):
            raise ValueError(f"physics_steps must be a positive int, got {self.physics_steps!r}")
        if not 0 < self.timestep <= 0.01:
            raise ValueError(f"timestep must be in (0, 0.01] s, got {self.timestep!r}")
        object.__setattr__(self, "image_size", tuple(int(s) for s in self.image_size))
        object.__setattr__(
            self, "imaging", dataclasses.replace(self.imaging, image_size=self.image_size)
        )


class Scan(NamedTuple):
    """One acquisition; a vmapped call adds leading batch axes to every field.

    Attributes:
      image: (H, W) float32 B-mode image in [0, 1].
      mask: (H, W) float32 ground-truth mask in {0, 1}: the bladder where it is imaged (coupled
        scan lines, tissue above display floor and noise); empty when the bladder does not appear.
      quality: () ground-truth normalised quality in [0, 1]: 0 when the bladder does not appear,
        else 0.2 + 0.8 · rubric score (ultrasound module docstring).
      grade: () int32 ground-truth class 1..5 (``min(5, 1 + floor(5 q))``; 1 ⇔ not appearing).
      force: () settled contact force along the probe axis (N); equals the commanded f_z.
      contact: the full :class:`ContactState` (apex, rot, indentation, normal force, ...).
      visible (size), centring, sharpness, centroid_angle: () rubric measurements.
      coupled: () bool, at least one scan line coupled.
      appears, completeness, cnr_anterior, cnr_posterior, dropout, tilt_angle, section_area: ()
        the remaining rubric measurements (:class:`jaxus.phantom.ultrasound.Rendered`).
    """

    image: jax.Array
    mask: jax.Array
    quality: jax.Array
    grade: jax.Array
    force: jax.Array
    contact: ContactState
    visible: jax.Array
    centring: jax.Array
    sharpness: jax.Array
    centroid_angle: jax.Array
    coupled: jax.Array
    appears: jax.Array
    completeness: jax.Array
    cnr_anterior: jax.Array
    cnr_posterior: jax.Array
    dropout: jax.Array
    tilt_angle: jax.Array
    section_area: jax.Array


@functools.partial(jax.jit, static_argnames=("config",))
def scan(phantom: Phantom, pose: jax.Array, config: ScanConfig = ScanConfig()) -> Scan:
    """Acquire one image at ``pose = [x, y, f_z, roll, pitch, yaw]`` (6,), SI units (see space.py).

    Pure, jit-compiled (``config`` is static) and vmappable over ``phantom`` and ``pose``:
    ``jax.vmap(scan, in_axes=(None, 0))(PHANTOMS["P0"], poses)`` or, over stacked phantoms,
    ``jax.vmap(scan, in_axes=(0, 0))(stack_phantoms([...]), poses)``.
    """
    if not isinstance(phantom, Phantom):
        raise TypeError(f"phantom must be a jaxus.phantom.Phantom, got {type(phantom).__name__}")
    pose = jnp.asarray(pose)
    if pose.shape != (6,):
        raise ValueError(
            f"scan takes one pose of shape (6,) [x, y, f_z, roll, pitch, yaw], got "
            f"{pose.shape}; use jax.vmap(scan, in_axes=(None, 0)) or scan_batch for batches"
        )
    im = config.imaging
    state = settle(
        phantom,
        pose,
        method=config.settle,
        iterations=config.settle_iterations,
        steps=config.physics_steps,
        timestep=config.timestep,
        fan_half_angle=im.fan_half_angle,
    )
    out = render(phantom, state, im)
    return Scan(
        out.image,
        out.mask,
        out.quality,
        out.grade,
        state.force,
        state,
        out.visible,
        out.centring,
        out.sharpness,
        out.centroid_angle,
        out.coupled,
        out.appears,
        out.completeness,
        out.cnr_anterior,
        out.cnr_posterior,
        out.dropout,
        out.tilt_angle,
        out.section_area,
    )


@functools.partial(jax.jit, static_argnames=("config", "chunk"))
def scan_batch(
    phantom: Phantom, poses: jax.Array, config: ScanConfig = ScanConfig(), chunk: int | None = None
) -> Scan:
    """``vmap(scan)`` over poses ``(n, 6)`` on one phantom; fields gain a leading (n,) axis.

    ``chunk`` bounds memory for large ``n``: the poses are processed as ``lax.map`` over blocks of
    ``chunk`` vmapped poses (``n`` must be a multiple of ``chunk``).
    """
    poses = jnp.asarray(poses)
    if poses.ndim != 2 or poses.shape[-1] != 6:
        raise ValueError(f"scan_batch takes poses of shape (n, 6), got {poses.shape}")
    one = jax.vmap(lambda p: scan(phantom, p, config))
    n = poses.shape[0]
    if chunk is None or chunk >= n:
        return one(poses)
    if n % chunk:
        raise ValueError(f"n = {n} poses is not a multiple of chunk = {chunk}")
    out = jax.lax.map(one, poses.reshape(n // chunk, chunk, 6))
    return jax.tree_util.tree_map(lambda a: a.reshape(n, *a.shape[2:]), out)
