"""B-mode synthesis for a micro-convex probe, with ground-truth mask and quality.

A ray/convolution model in the spirit of Bürger et al. (2013) and Salehi et al. (2015), evaluated
directly on the output pixel grid. Pixel ``(i, j)`` of the ``H × W`` image is the point at lateral
offset ``u_j`` and depth ``w_i`` below the fan's virtual apex in the imaging plane, i.e. at polar
coordinates ``r = |(u, w)|``, ``θ = atan2(u, w)``, and at the 3-D phantom point

    P = apex + u · R e_x − w · R e_z,

inside the fan when ``ρ <= r <= ρ + depth`` and ``|θ| <= half_angle`` (ρ = face radius). Its echo
amplitude is

    A = c(θ) · [e(P) · s(P) + B(P)] · 10^((G_tgc(r) − L(P)) / 20) + reverberation(θ, r),

with ``c`` the coupling of the array element at ``θ`` (probe face geometry and force), ``e`` the
tissue echogenicity (gel, clear ballistic gel, near-anechoic urine), ``s`` the Rayleigh speckle
envelope of two Gaussian scatterer fields hashed on a lattice fixed in the phantom frame and blurred
by a separable Gaussian PSF, ``B`` specular boundary echoes ∝ cos²(incidence) blurred by the
elevation slice thickness, ``L`` the two-way attenuation ``2 f Σ α_k ℓ_k`` along the straight ray
from the face (bladder path via ray-ellipsoid intersection, layer path via the plane ``z = −t``),
and ``G_tgc = 2 f α_tgc (r − ρ)``. The image is ``clip((20 log10 A + gain) / DR, 0, 1)``.

Ground-truth quality (documented in ``docs/phantom.md``):

    q = S(v; 0.5, 0.75) · exp(−½ (θ_c / 0.22)^4) · S(s_b; 0.1, 0.4) · S(κ; 0.8, 0.98)
        · 1[f ≥ f_min],

with ``S(x; lo, hi)`` the smoothstep from 0 at ``lo`` to 1 at ``hi``; ``v`` = coupled visible
bladder area / area of the bladder's largest vertical central section; ``θ_c`` = polar angle of the
bladder centroid seen from the apex (0 = centred); ``s_b`` = boundary sharpness, the mean of
``1 / (1 + 3 |n · e_elev|)`` over the imaged wall (``n`` the wall normal: walls oblique to the
imaging plane blur over the slice thickness); ``κ`` = face contact fraction.
The 1–5 grade is ``1 + floor(5 q)`` capped at 5, and grade 1 whenever ``f < f_min``; so
``q > 0.8`` (the paper's HQR) is grade 5.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxus.phantom.contact import PROBE_RADIUS, ContactState, coupling
from jaxus.phantom.phantoms import Phantom

__all__ = ["ImagingConfig", "Rendered", "render", "grade_of", "fan_mask"]


@dataclasses.dataclass(frozen=True)
class ImagingConfig:
    """Static imaging settings (hashable; pass as a static argument).

    Attributes:
      image_size: (H, W) output pixels.
      fan_half_angle: half the sector angle (rad); 0.7 rad ≈ 40° (an 80° sector).
      depth: imaging depth below the face (m).
      frequency_mhz: centre frequency (MHz) that scales attenuation.
      tgc_attenuation: attenuation the time-gain compensation assumes (dB/cm/MHz).
      dynamic_range_db: displayed dynamic range (dB).
      gain_db: display gain; unit-mean speckle maps to ``gain / DR``.
      speckle_spacing: lattice spacing of the scatterer map (m).
      psf_axial / psf_lateral: Gaussian PSF standard deviations (m).
      slice_thickness: elevation beam width that blurs oblique boundaries (m).
    """

    image_size: tuple[int, int] = (224, 224)
    fan_half_angle: float = 0.7
    depth: float = 0.11
    frequency_mhz: float = 5.0
    tgc_attenuation: float = 0.36
    dynamic_range_db: float = 50.0
    gain_db: float = 22.0
    speckle_spacing: float = 4e-4
    psf_axial: float = 3e-4
    psf_lateral: float = 7e-4
    slice_thickness: float = 3e-3

    def __post_init__(self):
        h, w = self.image_size
        if not (isinstance(h, int) and isinstance(w, int) and h >= 8 and w >= 8):
            raise ValueError(f"image_size must be two ints >= 8, got {self.image_size!r}")
        if not 0 < self.fan_half_angle < np.pi / 2:
            raise ValueError(f"fan_half_angle must be in (0, π/2), got {self.fan_half_angle}")
        if not self.depth > 0:
            raise ValueError(f"depth must be positive, got {self.depth}")

    def grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Pixel-centre coordinates ``u: (W,)`` lateral and ``w: (H,)`` depth below the apex (m)."""
        h, w = self.image_size
        rmax = PROBE_RADIUS + self.depth
        umax = rmax * np.sin(self.fan_half_angle)
        w0 = PROBE_RADIUS * np.cos(self.fan_half_angle)
        du, dw = 2 * umax / w, (rmax - w0) / h
        return (-umax + du * (np.arange(w) + 0.5), w0 + dw * (np.arange(h) + 0.5))


class Rendered(NamedTuple):
    """Output of :func:`render` for one pose: image (H, W) in [0, 1], mask (H, W) in {0, 1}, the
    ground-truth quality () in [0, 1], grade () int32 in 1..5, and the quality factors ()."""

    image: jax.Array
    mask: jax.Array
    quality: jax.Array
    grade: jax.Array
    visible: jax.Array
    centring: jax.Array
    sharpness: jax.Array
    centroid_angle: jax.Array
    contact: jax.Array
    coupled: jax.Array


# Quality-rule constants (see the module docstring); tuned so that ≈9% of region A is HQR on P0-P2.
Q_VISIBLE = (0.5, 0.75)  # visible-area share: smoothstep from .. to
Q_CENTRING_SIGMA = 0.22  # rad, of the flat-top centring exp(-½ (θ_c / σ)^4)
Q_SHARPNESS_GAIN = 3.0  # k in 1 / (1 + k |n · e_elev|)
Q_SHARPNESS = (0.1, 0.4)
Q_CONTACT = (0.8, 0.98)
FORCE_GATE_SOFTNESS = 0.25  # N
URINE_ATTENUATION = 0.02  # dB/cm/MHz
URINE_ECHO = 0.015
WALL_ECHO = 4.0
LAYER_ECHO_INTERFACE = 2.5
WALL_SIGMA = 4e-4  # m


def fan_mask(config: ImagingConfig) -> np.ndarray:
    """(H, W) bool: pixels inside the fan ``ρ <= r <= ρ + depth, |θ| <= half_angle``."""
    u, w = config.grid()
    uu, ww = np.meshgrid(u, w)
    r, th = np.hypot(uu, ww), np.arctan2(uu, ww)
    return (
        (r >= PROBE_RADIUS)
        & (r <= PROBE_RADIUS + config.depth)
        & (np.abs(th) <= config.fan_half_angle)
    )


def grade_of(quality: jax.Array, coupled: jax.Array) -> jax.Array:
    """The 1–5 grade: ``min(5, 1 + floor(5 q))``, and 1 where ``coupled`` is False."""
    g = jnp.minimum(5, 1 + jnp.floor(5.0 * quality).astype(jnp.int32))
    return jnp.where(coupled, g, 1).astype(jnp.int32)


def _smoothstep(x: jax.Array, lo: float, hi: float) -> jax.Array:
    """``3t² − 2t³`` with ``t = clip((x − lo) / (hi − lo), 0, 1)``: 0 below lo, 1 above hi."""
    t = jnp.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _fmix(h: jax.Array) -> jax.Array:
    """murmur3's 32-bit finaliser, a bijective avalanche mix of uint32."""
    h = h ^ (h >> jnp.uint32(16))
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> jnp.uint32(13))
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> jnp.uint32(16))


def _lattice_pair(idx: jax.Array, seed: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Two independent zero-mean, unit-variance uniform values per lattice point ``idx: (..., 3)``
    (the 16-bit halves of one hash; blending and the PSF make the field near-Gaussian)."""
    i = idx.astype(jnp.uint32)
    h = _fmix(
        i[..., 0] * jnp.uint32(0x8DA6B343)
        ^ i[..., 1] * jnp.uint32(0xD8163841)
        ^ i[..., 2] * jnp.uint32(0xCB1AB31F)
        ^ seed
    )
    lo = (h & jnp.uint32(0xFFFF)).astype(jnp.float32)
    hi = (h >> jnp.uint32(16)).astype(jnp.float32)
    scale = np.sqrt(12.0) / 65536.0
    return (lo + 0.5) * scale - np.sqrt(3.0), (hi + 0.5) * scale - np.sqrt(3.0)


def _scatterers(p: jax.Array, seed: jax.Array, spacing: float) -> tuple[jax.Array, jax.Array]:
    """Trilinearly interpolated Gaussian scatterer fields at phantom points ``p: (..., 3)``."""
    g = p / spacing
    g0 = jnp.floor(g)
    t = g - g0
    g0 = g0.astype(jnp.int32)
    a = jnp.zeros(p.shape[:-1])
    b = jnp.zeros(p.shape[:-1])
    for corner in np.ndindex(2, 2, 2):
        off = jnp.asarray(corner, dtype=jnp.int32)
        wgt = jnp.prod(jnp.where(off == 1, t, 1.0 - t), axis=-1)
        ga, gb = _lattice_pair(g0 + off, seed)
        a, b = a + wgt * ga, b + wgt * gb
    return a, b


def _gauss_kernel(sigma_px: float) -> np.ndarray:
    sigma_px = max(sigma_px, 0.3)
    half = max(1, int(np.ceil(2.5 * sigma_px)))
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma_px) ** 2)
    return (k / k.sum()).astype(np.float32)


def _shift_sum(x: jax.Array, k: np.ndarray, axis: int) -> jax.Array:
    """'Same' correlation of ``x`` with the symmetric taps ``k`` along ``axis`` (zero padding)."""
    half = len(k) // 2
    pad = [(0, 0)] * x.ndim
    pad[axis] = (half, half)
    xp = jnp.pad(x, pad)
    n = x.shape[axis]
    return sum(float(w) * jax.lax.slice_in_dim(xp, i, i + n, axis=axis) for i, w in enumerate(k))


def _blur(x: jax.Array, k_axial: np.ndarray, k_lateral: np.ndarray) -> jax.Array:
    """Separable Gaussian PSF on an (H, W) image (axis 0 axial, axis 1 lateral)."""
    return _shift_sum(_shift_sum(x, k_axial, 0), k_lateral, 1)


def _segment_in_ellipsoid(f: jax.Array, p: jax.Array) -> jax.Array:
    """Fraction of the segment f→p (unit-sphere coordinates, (..., 3)) inside the unit sphere."""
    d = p - f
    a = jnp.sum(d * d, -1) + 1e-12
    b = 2 * jnp.sum(f * d, -1)
    c = jnp.sum(f * f, -1) - 1.0
    disc = b * b - 4 * a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    t1 = jnp.clip((-b - sq) / (2 * a), 0.0, 1.0)
    t2 = jnp.clip((-b + sq) / (2 * a), 0.0, 1.0)
    return jnp.where(disc > 0, t2 - t1, 0.0)


def _z_overlap(z_from: jax.Array, z_to: jax.Array, lo, hi) -> jax.Array:
    """Fraction of the straight segment between heights z_from→z_to that lies in [lo, hi]."""
    zmin, zmax = jnp.minimum(z_from, z_to), jnp.maximum(z_from, z_to)
    inter = jnp.maximum(0.0, jnp.minimum(zmax, hi) - jnp.maximum(zmin, lo))
    span = zmax - zmin
    inside = (z_to >= lo) & (z_to <= hi)
    return jnp.where(span > 1e-9, inter / jnp.maximum(span, 1e-9), inside.astype(jnp.float32))


def render(
    phantom: Phantom, state: ContactState, config: ImagingConfig = ImagingConfig()
) -> Rendered:
    """B-mode image, mask and ground-truth quality of one settled probe (see module docstring)."""
    u_np, w_np = config.grid()
    h, w = config.image_size
    uu, ww = (jnp.asarray(a, jnp.float32) for a in np.meshgrid(u_np, w_np))
    r = jnp.hypot(uu, ww)
    th = jnp.arctan2(uu, ww)
    fan = jnp.asarray(fan_mask(config))
    lat, elev, up = state.rot[:, 0], state.rot[:, 1], state.rot[:, 2]
    pts = state.apex + uu[..., None] * lat - ww[..., None] * up  # (H, W, 3)
    ray = (pts - state.apex) / jnp.maximum(r, 1e-9)[..., None]  # unit ray direction
    face = state.apex + PROBE_RADIUS * ray

    # Bladder in unit-sphere coordinates.
    axes = phantom.effective_axes
    cb, sb = jnp.cos(phantom.bladder_yaw), jnp.sin(phantom.bladder_yaw)
    rb = jnp.array([[cb, -sb, 0.0], [sb, cb, 0.0], [0.0, 0.0, 1.0]])
    to_unit = lambda p: ((p - phantom.bladder_center) @ rb) / axes  # noqa: E731
    qp, qf = to_unit(pts), to_unit(face)
    k = jnp.linalg.norm(qp, axis=-1)
    inside = k < 1.0
    grad = (qp / axes) @ rb.T / jnp.maximum(k, 1e-9)[..., None]  # ∇k in the phantom frame
    gnorm = jnp.linalg.norm(grad, axis=-1)
    normal = grad / jnp.maximum(gnorm, 1e-12)[..., None]
    dist = (k - 1.0) / jnp.maximum(gnorm, 1e-9)  # ≈ signed distance to the wall (m)

    # Path lengths along the ray from the face and two-way attenuation (dB).
    seg = r - PROBE_RADIUS
    z_face, z_pt = face[..., 2], pts[..., 2]
    l_bladder = seg * _segment_in_ellipsoid(qf, qp)
    l_layer = seg * _z_overlap(z_face, z_pt, -phantom.layer_thickness, 0.0)
    l_air = seg * _z_overlap(z_face, z_pt, 0.0, jnp.inf)
    l_gel = jnp.maximum(seg - l_bladder - l_layer - l_air, 0.0)
    fmhz = config.frequency_mhz
    loss_db = (
        2
        * fmhz
        * 100
        * (
            phantom.gel_attenuation * l_gel
            + phantom.layer_attenuation * l_layer
            + URINE_ATTENUATION * l_bladder
        )
    )
    tgc_db = 2 * fmhz * 100 * config.tgc_attenuation * seg

    # Tissue echogenicity and Rayleigh speckle fixed in the phantom frame.
    in_layer = (z_pt <= 0.0) & (z_pt > -phantom.layer_thickness)
    echo = jnp.where(inside, URINE_ECHO, jnp.where(in_layer, phantom.layer_echo, phantom.gel_echo))
    echo = jnp.where(z_pt > 0.0, 0.0, echo)
    dx_lat = float(u_np[1] - u_np[0])
    dx_ax = float(w_np[1] - w_np[0])
    ka = _gauss_kernel(config.psf_axial / dx_ax)
    kl = _gauss_kernel(config.psf_lateral / dx_lat)
    seed = _fmix(phantom.speckle_seed + jnp.uint32(0x9E3779B9))
    sa, sbb = _scatterers(pts, seed, config.speckle_spacing)
    sa, sbb = _blur(sa, ka, kl), _blur(sbb, ka, kl)
    # Var of a trilinear blend of iid N(0,1) averages (2/3)^3; the PSF scales it by Σk².
    var = (2.0 / 3.0) ** 3 * float(np.sum(ka**2) * np.sum(kl**2))
    speckle = jnp.sqrt((sa**2 + sbb**2) / (2 * var)) / np.sqrt(np.pi / 2) * 0.886

    # Specular echoes: bladder wall and the layer/gel interface, ∝ cos² of the incidence angle,
    # blurred by the slice thickness where the wall is oblique to the imaging plane.
    cos_inc = jnp.abs(jnp.sum(normal * ray, -1))
    oblique = jnp.abs(normal @ elev)
    sigma_wall = WALL_SIGMA + config.slice_thickness * oblique
    wall = (
        WALL_ECHO
        * cos_inc**2
        * (WALL_SIGMA / sigma_wall)
        * jnp.exp(-0.5 * (dist / sigma_wall) ** 2)
    )
    wall = wall * (0.6 + 0.4 * jnp.abs(speckle - 0.5))  # a speckled, not painted, wall
    dz_layer = z_pt + phantom.layer_thickness
    layer_line = jnp.where(
        phantom.layer_thickness > 0,
        LAYER_ECHO_INTERFACE * ray[..., 2] ** 2 * jnp.exp(-0.5 * (dz_layer / 3e-4) ** 2),
        0.0,
    )
    lens = 1.5 * jnp.exp(-0.5 * ((seg - 5e-4) / 4e-4) ** 2)  # the bright skin/lens line

    # Coupling of each scan line (element at angle θ) and the force gate.
    gate = jax.nn.sigmoid((state.force - phantom.min_force) / FORCE_GATE_SOFTNESS)
    # Coupling depends on θ only: tabulate it on a fine θ grid, then interpolate per pixel.
    th_grid = jnp.linspace(-config.fan_half_angle, config.fan_half_angle, 129)
    cpl = jnp.interp(th, th_grid, coupling(state.apex, state.rot, th_grid)) * gate
    reverb = sum(
        0.9 * 0.55**n * jnp.exp(-0.5 * ((seg - n * 3.5e-3) / 4e-4) ** 2) for n in range(1, 5)
    )
    amp = cpl * (echo * speckle + wall + layer_line + lens) * 10 ** ((tgc_db - loss_db) / 20)
    amp = amp + (1 - cpl) * reverb * (0.5 + 0.5 * speckle) + 1e-3 * speckle
    img = jnp.clip((20 * jnp.log10(amp + 1e-6) + config.gain_db) / config.dynamic_range_db, 0, 1)
    img = jnp.where(fan, img, 0.0).astype(jnp.float32)

    # Ground truth.
    mask = (inside & fan).astype(jnp.float32)
    px_area = dx_lat * dx_ax
    a_ref = jnp.pi * jnp.maximum(axes[0], axes[1]) * axes[2]
    visible = jnp.clip(jnp.sum(mask * cpl) * px_area / a_ref, 0.0, 1.0)
    msum = jnp.sum(mask)
    # Centring: polar angle of the bladder centroid seen from the apex (x and pitch move it).
    u_c = jnp.sum(mask * uu) / jnp.maximum(msum, 1.0)
    w_c = jnp.sum(mask * ww) / jnp.maximum(msum, 1.0)
    theta_c = jnp.arctan2(u_c, w_c)
    centring = jnp.where(msum > 0, jnp.exp(-0.5 * (theta_c / Q_CENTRING_SIGMA) ** 4), 0.0)
    band = fan & (jnp.abs(dist) < 1.5e-3)
    nb = jnp.sum(band)
    sharp_px = 1.0 / (1.0 + Q_SHARPNESS_GAIN * oblique)
    sharpness = jnp.where(nb > 0, jnp.sum(jnp.where(band, sharp_px, 0.0)) / jnp.maximum(nb, 1), 0.0)
    contact = jnp.mean(
        coupling(
            state.apex, state.rot, jnp.linspace(-config.fan_half_angle, config.fan_half_angle, 32)
        )
    )
    coupled = state.force >= phantom.min_force
    quality = (
        _smoothstep(visible, *Q_VISIBLE)
        * centring
        * _smoothstep(sharpness, *Q_SHARPNESS)
        * _smoothstep(contact, *Q_CONTACT)
    )
    quality = jnp.where(coupled, jnp.clip(quality, 0.0, 1.0), 0.0).astype(jnp.float32)
    del h, w
    return Rendered(
        img,
        mask,
        quality,
        grade_of(quality, coupled),
        visible,
        centring,
        sharpness,
        theta_c,
        contact,
        coupled,
    )
