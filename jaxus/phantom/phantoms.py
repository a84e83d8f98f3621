"""Parameterised bladder phantoms P0, P1, P2 as pytrees of arrays.

A phantom lives in its own frame: the gel surface is the plane ``z = 0``, tissue is ``z < 0``,
``x`` runs along the long side of the box (the paper's scan direction) and ``y`` across it. The
urinary bladder is an ellipsoid

    ((R_b^T (p - c)) / a)^2 summed over axes <= 1,   a = axes * fill^(1/3),

with ``R_b`` a rotation by ``bladder_yaw`` about ``z``. P1 and P2 cover P0 with a ballistic-gel
layer of 0.38 in (9.7 mm) and 0.63 in (16 mm): the bladder sits deeper by the layer thickness, the
layer is stiffer (less indentation) and attenuates more, so the quality landscape shifts.

A :class:`Phantom` is a ``flax.struct.dataclass`` whose every field is an array, so a batch of
phantoms (:func:`stack_phantoms`) is itself a ``Phantom`` and ``vmap(scan, in_axes=(0, 0))`` works.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from types import MappingProxyType

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

# softest surface (MuJoCo solref time constant, s) that the equilibrium settle's 20-mm bracket
# holds at 20 N (contact.settle): at 0.1 s the deep end has 0.24 N to spare, at 0.3 s the rest
# position lies outside it
MAX_CONTACT_TIMECONST = 0.08

__all__ = [
    "Phantom", "make_phantom", "stack_phantoms", "PHANTOMS", "INCH", "MAX_CONTACT_TIMECONST",
    "RANDOM_RANGES",
]

INCH = 0.0254  # m


@struct.dataclass
class Phantom:
    """A bladder phantom; all fields are arrays (scalars have shape ()), SI units.

    Attributes:
      bladder_center: (3,) bladder centre in the phantom frame (m); ``z < 0`` is below the surface.
      bladder_axes: (3,) semi-axes of the full bladder (m) along its own x, y, z.
      bladder_yaw: () rotation of the bladder about the vertical axis (rad).
      bladder_fill: () fill level; the semi-axes scale with ``fill^(1/3)`` (volume ∝ fill).
      layer_thickness: () ballistic-gel layer on top (m); 0 for none.
      gel_attenuation: () attenuation of the tissue gel (dB/cm/MHz).
      layer_attenuation: () attenuation of the ballistic-gel layer (dB/cm/MHz).
      gel_echo: () scatter amplitude of the gel (relative).
      layer_echo: () scatter amplitude of the ballistic gel (relative; clear gel scatters little).
      contact_timeconst: () MuJoCo solref time constant of the surface (s); larger is softer.
      min_force: () nominal contact force (N): its pressure spread evenly over the face couples
        an element fully (``contact.pressure_coupling``; coupling grows gradually below it), and
        the paper's feedback rule sets q = 0 below it (``iqe_flax.score.qc_with_force``).
      speckle_seed: () uint32 seed of the scatterer map (fixed in the phantom frame).
      bladder_compliance: () vertical strain of the bladder per metre of probe indentation (1/m):
        the bladder flattens (volume kept) under the probe (``ultrasound.compressed_bladder``).
    """

    bladder_center: jax.Array
    bladder_axes: jax.Array
    bladder_yaw: jax.Array
    bladder_fill: jax.Array
    layer_thickness: jax.Array
    gel_attenuation: jax.Array
    layer_attenuation: jax.Array
    gel_echo: jax.Array
    layer_echo: jax.Array
    contact_timeconst: jax.Array
    min_force: jax.Array
    speckle_seed: jax.Array
    bladder_compliance: jax.Array

    @property
    def effective_axes(self) -> jax.Array:
        """(…, 3) semi-axes after filling: ``a = bladder_axes * fill^(1/3)``."""
        return self.bladder_axes * jnp.cbrt(self.bladder_fill)[..., None]


def _positive(name: str, v: float) -> float:
    v = float(v)
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive finite number, got {v!r}")
    return v


def _timeconst(value) -> float:
    value = _positive("contact_timeconst", value)
    if value > MAX_CONTACT_TIMECONST:
        raise ValueError(f"contact_timeconst must be <= {MAX_CONTACT_TIMECONST} s (softer surfaces "
                         f"do not hold 20 N within the settle's 20-mm bracket), got {value}")
    return value


_DEFAULTS = dict(
    bladder_center=(0.004, 0.002, -0.050),
    bladder_axes=(0.036, 0.018, 0.020),
    bladder_yaw=0.2,
    bladder_fill=1.0,
    layer_thickness=0.0,
    gel_attenuation=0.4,
    layer_attenuation=0.9,
    gel_echo=1.0,
    layer_echo=0.25,
    contact_timeconst=0.045,
    min_force=6.0,
    speckle_seed=0,
    bladder_compliance=40.0,
)

# Ranges of make_phantom(key): uniform in [lo, hi] per parameter (per axis for the 3-vectors).
RANDOM_RANGES = dict(
    bladder_center=((-0.010, -0.005, -0.060), (0.010, 0.005, -0.042)),
    bladder_axes=((0.026, 0.013, 0.014), (0.042, 0.022, 0.023)),
    bladder_yaw=(-0.4, 0.4),
    bladder_fill=(0.6, 1.0),
    layer_thickness=(0.0, 0.018),
    gel_attenuation=(0.3, 0.6),
    layer_attenuation=(0.7, 1.1),
    gel_echo=(0.7, 1.3),
    layer_echo=(0.15, 0.4),
    contact_timeconst=(0.03, 0.06),
    min_force=(5.5, 7.5),
    bladder_compliance=(15.0, 60.0),
)


def _random_params(key: jax.Array) -> dict:
    keys = jax.random.split(key, len(RANDOM_RANGES) + 1)
    out = {}
    for k, (name, (lo, hi)) in zip(keys, RANDOM_RANGES.items(), strict=False):
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        u = np.asarray(jax.random.uniform(k, lo.shape), np.float64)
        v = lo + u * (hi - lo)
        out[name] = tuple(v) if v.ndim else float(v)
    out["speckle_seed"] = int(jax.random.randint(keys[-1], (), 0, 2**31 - 1))
    return out


def make_phantom(key: jax.Array | None = None, **params) -> Phantom:
    """Build a validated :class:`Phantom` (float32 arrays).

    ``make_phantom(**params)`` takes the keyword fields below (defaults: P0's bladder, no layer);
    ``make_phantom(key, **params)`` draws every field not given from :data:`RANDOM_RANGES`
    (a random phantom instance for generalisation studies; same key → same phantom).

    Fields: ``bladder_center`` (3,), ``bladder_axes`` (3,), ``bladder_yaw``, ``bladder_fill``,
    ``layer_thickness``, ``gel_attenuation``, ``layer_attenuation``, ``gel_echo``, ``layer_echo``,
    ``contact_timeconst``, ``min_force``, ``speckle_seed``, ``bladder_compliance`` (see
    :class:`Phantom`). ``bladder_center`` is given for the phantom *without* a layer; the layer
    pushes it down by ``layer_thickness`` (the layer is poured on top of the same phantom, as in
    the paper).

    Raises:
      ValueError: on an unknown field, non-finite or out-of-range parameters (non-positive
        axes/fill/time constant, negative layer or compliance, a bladder that pokes through the
        surface, a seed outside uint32).
    """
    unknown = sorted(set(params) - set(_DEFAULTS))
    if unknown:
        raise ValueError(f"make_phantom: unknown field(s) {unknown}; allowed: {sorted(_DEFAULTS)}")
    base = dict(_DEFAULTS) if key is None else {**_DEFAULTS, **_random_params(key)}
    return _build(**{**base, **params})


def _build(*, bladder_center, bladder_axes, bladder_yaw, bladder_fill, layer_thickness,
           gel_attenuation, layer_attenuation, gel_echo, layer_echo, contact_timeconst,
           min_force, speckle_seed, bladder_compliance) -> Phantom:
    c = np.asarray(bladder_center, dtype=np.float64)
    a = np.asarray(bladder_axes, dtype=np.float64)
    if c.shape != (3,) or a.shape != (3,):
        raise ValueError(
            f"bladder_center and bladder_axes need shape (3,), got {c.shape}, {a.shape}"
        )
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(a)) and np.all(a > 0)):
        raise ValueError(f"bladder_axes must be positive and finite, got {a}, centre {c}")
    fill = _positive("bladder_fill", bladder_fill)
    t = float(layer_thickness)
    if not (np.isfinite(t) and t >= 0):
        raise ValueError(f"layer_thickness must be >= 0, got {t!r}")
    if c[2] + a[2] * np.cbrt(fill) >= 0:
        raise ValueError("the bladder must lie below the gel surface (centre z + axis z < 0)")
    if not (0 <= int(speckle_seed) < 2**32):
        raise ValueError(f"speckle_seed must fit in uint32, got {speckle_seed!r}")
    for name, v in (("gel_attenuation", gel_attenuation), ("layer_attenuation", layer_attenuation),
                    ("bladder_compliance", bladder_compliance)):
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be >= 0, got {v!r}")
    f32 = lambda v: jnp.asarray(v, dtype=jnp.float32)  # noqa: E731
    return Phantom(
        bladder_center=f32(c - np.array([0.0, 0.0, t])),
        bladder_axes=f32(a),
        bladder_yaw=f32(bladder_yaw),
        bladder_fill=f32(fill),
        layer_thickness=f32(t),
        gel_attenuation=f32(gel_attenuation),
        layer_attenuation=f32(layer_attenuation),
        gel_echo=f32(gel_echo),
        layer_echo=f32(layer_echo),
        contact_timeconst=f32(_timeconst(contact_timeconst)),
        min_force=f32(_positive("min_force", min_force)),
        speckle_seed=jnp.asarray(int(speckle_seed), dtype=jnp.uint32),
        bladder_compliance=f32(bladder_compliance),
    )


def stack_phantoms(phantoms: Sequence[Phantom]) -> Phantom:
    """Stack phantoms into one batched ``Phantom`` whose fields have a leading axis (n, ...)."""
    if not phantoms:
        raise ValueError("stack_phantoms needs at least one phantom")
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *phantoms)


# P1/P2: ballistic gel is stiffer than the bladder phantom's gel (smaller time constant, less
# indentation), attenuates more, and needs a little more force to couple through. Each phantom
# also holds its own bladder (size, shape, depth, orientation, fill, compliance) and body wall
# (gel attenuation and echogenicity), so P2 (unseen by φ_D) is not P0 with a layer.
PHANTOMS: Mapping[str, Phantom] = MappingProxyType(
    {
        "P0": make_phantom(speckle_seed=0),
        "P1": make_phantom(
            bladder_center=(-0.003, -0.001, -0.047), bladder_axes=(0.032, 0.016, 0.018),
            bladder_yaw=-0.15, bladder_fill=0.9, gel_attenuation=0.45, gel_echo=0.9,
            bladder_compliance=30.0,
            layer_thickness=0.38 * INCH, contact_timeconst=0.038, min_force=6.5, speckle_seed=1
        ),
        "P2": make_phantom(
            bladder_center=(0.007, 0.003, -0.051), bladder_axes=(0.040, 0.020, 0.022),
            bladder_yaw=0.35, bladder_fill=0.85, gel_attenuation=0.5, gel_echo=1.1,
            bladder_compliance=50.0,
            layer_thickness=0.63 * INCH, contact_timeconst=0.034, min_force=7.0, speckle_seed=2
        ),
    }
)
