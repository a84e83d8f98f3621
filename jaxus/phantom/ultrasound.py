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
elevation slice thickness (the lumen/tissue transition too: partial volume over a beam of width
``σ = 0.4 mm + slice · |n · e_elev|``), ``L`` the two-way attenuation ``2 f Σ α_k ℓ_k`` along the straight ray
from the face (bladder path via ray-ellipsoid intersection, layer path via the plane ``z = −t``),
and ``G_tgc = 2 f α_tgc (r − ρ)``. The image is ``clip((20 log10 A + gain) / DR, 0, 1)``.

``c(θ)`` comes from the contact pressure (:func:`jaxus.phantom.contact.pressure_coupling`), so it
grows gradually with force; poorly coupled lines also fill with reverberation haze. An electronic
noise floor is amplified by the TGC, so deep and attenuated regions (the ballistic layer's loss)
lose contrast. Tissue under the probe is compressed: it moves down with the local indentation
(decaying with depth), and the bladder is flattened (volume kept) and pushed down by
``Phantom.bladder_compliance`` × indentation.

Ground truth (the paper's 5-level rubric, measured on what is imaged; ``docs/phantom.md``):

* imaged pixels: inside the fan, on a scan line with coupling >= 0.5, where tissue would show
  above the display floor and 6 dB above the noise; the mask is the lumen inside them (pixels
  whose elevation slice is >= 70 % urine).
* the bladder *appears* when the masked area is >= ``A_APPEAR`` (30 mm²) and one of its two
  walls shows, i.e. has a CNR >= 0.5 and a detectability >= 3 (its darkness stands out of the
  speckle: Rose's criterion, :func:`_wall_contrast`); then grade >= 2, else grade 1, quality 0 and
  an empty mask (grade 1 exactly when the bladder does not appear).
* ``q = 0.2 + 0.8 · score`` when it appears, with
  ``score = S(v; 0.4, 0.95) · S(a; 0.15, 0.7) · S(CNR_w; 0.5, 1.6) · S(s_b; 0.3, 0.6)
  · (1 − 0.35 (1 − m_c)) · (1 − 0.2 (1 − m_t))``:
  ``v`` = masked area / area of the bladder's section by the imaging plane (completeness:
  dropout, fan edges, depth), ``a`` = masked area / largest vertical central section (size),
  ``CNR_w`` = the smaller of the anterior and posterior wall contrast-to-noise ratios measured on
  the image pixels (the lumen's core vs the imaged tissue within 6 mm of it in the image plane,
  outside the anterior and the posterior wall), ``s_b`` = wall sharpness
  (slice-thickness blur of walls oblique to the plane), and the modifiers ``m_c`` (centring,
  polar angle of the mask centroid) and ``m_t`` (in-plane tilt of the section's major axis).
  Grade = ``min(5, 1 + floor(5 q))``, so grade 5 ⇔ ``q >= 0.8``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxus.phantom.contact import PROBE_RADIUS, ContactState, element_height, pressure_coupling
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
    """Output of :func:`render` for one pose: image (H, W) in [0, 1], mask (H, W) in {0, 1} (the
    imaged bladder), the ground-truth quality () in [0, 1], grade () int32 in 1..5, and the
    rubric's measurements () (see the module docstring)."""

    image: jax.Array
    mask: jax.Array
    quality: jax.Array
    grade: jax.Array
    visible: jax.Array  # imaged bladder area / largest central section (size, a)
    centring: jax.Array  # modifier m_c in (0, 1]
    sharpness: jax.Array  # s_b
    centroid_angle: jax.Array  # rad, polar angle of the mask centroid
    contact: jax.Array  # mean pressure coupling over the array
    coupled: jax.Array  # bool: at least one scan line coupled (>= 0.5)
    appears: jax.Array  # bool: the bladder appears (grade >= 2)
    completeness: jax.Array  # v: imaged area / section area in the plane
    cnr_anterior: jax.Array
    cnr_posterior: jax.Array
    dropout: jax.Array  # share of the in-fan section on uncoupled lines
    tilt_angle: jax.Array  # rad, in-plane angle of the section's major axis
    section_area: jax.Array  # m², bladder section by the imaging plane


# Rubric constants (module docstring, docs/phantom.md); tuned so that ≈ 9 % of region A is HQR.
A_APPEAR = 3e-5  # m² (30 mm²): smallest imaged lumen area that "appears"
CNR_APPEAR = 0.5  # and the better of its two walls must show at least this contrast
DETECTABILITY_APPEAR = 3.0  # and its darkness must show above the speckle (_wall_contrast's d)
LUMEN_SHARE = 0.7  # a pixel is lumen where >= 70 % of the slice is urine (partial volume)
Q_COMPLETE = (0.4, 0.95)
Q_SIZE = (0.15, 0.7)
Q_CNR = (0.5, 1.6)
Q_SHARPNESS = (0.3, 0.6)
Q_SHARPNESS_GAIN = 3.0  # k in 1 / (1 + k |n · e_elev|)
CENTRING_SIGMA, CENTRING_WEIGHT = 0.25, 0.35  # rad; score × (1 − w (1 − exp(−½ (θ_c/σ)²)))
TILT_SIGMA, TILT_WEIGHT = 0.4, 0.2
LINE_COUPLED = 0.5  # a scan line with coupling >= this is imaged
DISPLAY_FLOOR = 0.12  # tissue must display above this (of the [0, 1] range) to be imaged
SNR_MIN_DB = 6.0  # and this far above the noise floor
CNR_BAND = 6e-3  # m: the wall CNR's tissue lies within this in-plane distance of the lumen
CORE_SHARE = 0.95  # the CNR's lumen: >= 95 % urine in the slice (its tissue: <= 1 - LUMEN_SHARE)
CNR_MIN_PIXELS = 3
URINE_ATTENUATION = 0.02  # dB/cm/MHz
URINE_ECHO = 0.015
WALL_ECHO = 4.0
LAYER_ECHO_INTERFACE = 2.5
WALL_SIGMA = 4e-4  # m
NOISE_FLOOR = 2.5e-3  # electronic noise amplitude at the face (relative to unit tissue echo)
HAZE = 0.35  # reverberation haze of a fully uncoupled line (relative amplitude)
HAZE_DEPTH = 0.03  # m, decay length of the haze
COMPRESSION_DEPTH = 0.03  # m, decay length of the tissue displacement under the probe
COMPRESSION_WIDTH = 0.03  # m, lateral reach of the bladder's compression
MAX_FLATTENING = 0.5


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


def grade_of(quality: jax.Array, appears: jax.Array) -> jax.Array:
    """The 1–5 grade: ``min(5, 1 + floor(5 q))``, and 1 where ``appears`` is False."""
    g = jnp.minimum(5, 1 + jnp.floor(5.0 * quality).astype(jnp.int32))
    return jnp.where(appears, g, 1).astype(jnp.int32)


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



def _radius_px(radius: float, dx_axial: float, dx_lateral: float) -> tuple[int, int]:
    """A distance (m) in whole pixels along the (axial, lateral) axes, rounded (0 allowed)."""
    return int(round(radius / dx_axial)), int(round(radius / dx_lateral))


def _dilate(m: jax.Array, radius_px: tuple[int, int]) -> jax.Array:
    """Binary dilation of (H, W) ``m`` by a ``(2 r_a + 1) × (2 r_l + 1)`` rectangle (outside the
    image counts as False)."""
    ra, rl = radius_px
    if ra == 0 and rl == 0:
        return m
    return jax.lax.reduce_window(m.astype(jnp.float32), 0.0, jax.lax.max,
                                 (2 * ra + 1, 2 * rl + 1), (1, 1), "SAME") > 0.5


def _masked_stats(x: jax.Array, m: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Count, mean and variance of ``x`` over the boolean mask ``m`` (0 where empty)."""
    mf = m.astype(jnp.float32)
    n = jnp.sum(mf)
    mu = jnp.sum(x * mf) / jnp.maximum(n, 1.0)
    var = jnp.sum((x - mu) ** 2 * mf) / jnp.maximum(n, 1.0)
    return n, mu, var


def _wall_contrast(img: jax.Array, tissue: jax.Array, lumen: jax.Array,
                   px_per_cell: float) -> tuple[jax.Array, jax.Array]:
    """Contrast of the lumen against a tissue region on image pixels: the contrast-to-noise ratio

        CNR = (μ_t − μ_l) / sqrt(σ_t² + σ_l²)

    and its detectability, the two-sample statistic (Rose's criterion for a region of known extent)

        d = (μ_t − μ_l) / (σ_t sqrt(1 / n_t + 1 / n_l)),   n = pixels / px_per_cell

    with ``n`` the number of independent samples (speckle cells; a pixel is one sample when it is
    coarser than a cell). A small dark patch may have a high CNR by chance; ``d`` says whether its
    darkness shows above the speckle. Both are 0 when either region has fewer than
    ``CNR_MIN_PIXELS`` pixels (that wall is not imaged)."""
    nt, mt, vt = _masked_stats(img, tissue)
    nl, ml, vl = _masked_stats(img, lumen)
    ok = (nt >= CNR_MIN_PIXELS) & (nl >= CNR_MIN_PIXELS)
    c = (mt - ml) / jnp.sqrt(vt + vl + 1e-4)
    # the speckle's spread from the tissue (the larger sample): a few lumen pixels can be
    # uniform by chance, and a real lumen is uniform because it is clipped at black
    d = (mt - ml) / jnp.sqrt((vt + 1e-4) * px_per_cell
                             * (1 / jnp.maximum(nt, 1.0) + 1 / jnp.maximum(nl, 1.0)))
    return jnp.where(ok, jnp.maximum(c, 0.0), 0.0), jnp.where(ok, jnp.maximum(d, 0.0), 0.0)


def compressed_bladder(phantom: Phantom, state: ContactState) -> tuple[jax.Array, jax.Array]:
    """Centre (3,) and semi-axes (3,) of the bladder under the probe's indentation.

    With ``δ`` the indentation and ``w = exp(−½ (ρ / 30 mm)²)`` the lateral weight of the probe's
    distance ``ρ`` to the bladder, the vertical strain is ``ε = min(0.5, compliance · δ · w)``: the
    vertical semi-axis becomes ``a_z (1 − ε)``, the horizontal ones ``a / sqrt(1 − ε)`` (volume
    kept), and the centre moves down by ``ε a_z`` (the posterior wall rests on the base) plus the
    tissue's displacement ``δ w exp(−d_top / 30 mm)`` at the anterior wall's depth ``d_top``.
    """
    axes = phantom.effective_axes
    c = phantom.bladder_center
    delta = state.indentation
    rho = jnp.hypot(state.apex[0] - c[0], state.apex[1] - c[1])
    w = jnp.exp(-0.5 * (rho / COMPRESSION_WIDTH) ** 2)
    eps = jnp.clip(phantom.bladder_compliance * delta * w, 0.0, MAX_FLATTENING)
    d_top = jnp.maximum(-(c[2] + axes[2]), 0.0)
    shift = eps * axes[2] + delta * w * jnp.exp(-d_top / COMPRESSION_DEPTH)
    new_axes = axes * jnp.stack([1 / jnp.sqrt(1 - eps), 1 / jnp.sqrt(1 - eps), 1 - eps])
    return c - jnp.stack([0.0 * shift, 0.0 * shift, shift]), new_axes


def section_area(center, axes, rb, point, normal) -> jax.Array:
    """Area (m²) of the section of the ellipsoid ``{x: |diag(1/a) R_bᵀ (x − c)| <= 1}`` by the
    plane through ``point`` with unit ``normal``: ``π (1 − d²/h²)₊ a_x a_y a_z / h`` with
    ``h² = Σ (R_bᵀ n)_i² a_i²`` the ellipsoid's half-width along ``n`` and ``d`` the centre's
    distance to the plane (a sphere gives ``π (r² − d²)``)."""
    nb = rb.T @ normal
    h = jnp.sqrt(jnp.sum((nb * axes) ** 2))
    d = jnp.dot(center - point, normal)
    return jnp.pi * jnp.maximum(1 - (d / h) ** 2, 0.0) * jnp.prod(axes) / h


def render(
    phantom: Phantom, state: ContactState, config: ImagingConfig = ImagingConfig()
) -> Rendered:
    """B-mode image, mask and ground truth of one settled probe (see module docstring)."""
    u_np, w_np = config.grid()
    uu, ww = (jnp.asarray(a, jnp.float32) for a in np.meshgrid(u_np, w_np))
    r = jnp.hypot(uu, ww)
    th = jnp.arctan2(uu, ww)
    fan = jnp.asarray(fan_mask(config))
    lat, elev, up = state.rot[:, 0], state.rot[:, 1], state.rot[:, 2]
    pts = state.apex + uu[..., None] * lat - ww[..., None] * up  # (H, W, 3)
    ray = (pts - state.apex) / jnp.maximum(r, 1e-9)[..., None]  # unit ray direction
    face = state.apex + PROBE_RADIUS * ray
    seg = r - PROBE_RADIUS  # depth below the face along the ray

    # Compression: tissue under each element moves down with that element's indentation,
    # decaying with depth; X is the undeformed (material) point now imaged at P.
    h_face = element_height(state.apex, state.rot, th, 0.0)
    disp = jnp.minimum(h_face, 0.0) * jnp.exp(-jnp.maximum(seg, 0.0) / COMPRESSION_DEPTH)
    mat = pts - disp[..., None] * jnp.array([0.0, 0.0, 1.0])
    z_mat = mat[..., 2]

    # Bladder (compressed) in unit-sphere coordinates.
    centre, axes = compressed_bladder(phantom, state)
    cb, sb = jnp.cos(phantom.bladder_yaw), jnp.sin(phantom.bladder_yaw)
    rb = jnp.array([[cb, -sb, 0.0], [sb, cb, 0.0], [0.0, 0.0, 1.0]])
    to_unit = lambda p: ((p - centre) @ rb) / axes  # noqa: E731
    qp, qf = to_unit(pts), to_unit(face)
    k = jnp.linalg.norm(qp, axis=-1)
    inside = k < 1.0
    grad = (qp / axes) @ rb.T / jnp.maximum(k, 1e-9)[..., None]  # ∇k in the phantom frame
    gnorm = jnp.linalg.norm(grad, axis=-1)
    normal = grad / jnp.maximum(gnorm, 1e-12)[..., None]
    dist = (k - 1.0) / jnp.maximum(gnorm, 1e-9)  # ≈ signed distance to the wall (m)

    # Path lengths along the ray from the face and two-way attenuation (dB).
    z_face, z_pt = face[..., 2], pts[..., 2]
    layer_bottom = -phantom.layer_thickness + jnp.minimum(h_face, 0.0) * jnp.exp(
        -phantom.layer_thickness / COMPRESSION_DEPTH)
    l_bladder = seg * _segment_in_ellipsoid(qf, qp)
    l_layer = seg * _z_overlap(z_face, z_pt, layer_bottom, 0.0)
    l_air = seg * _z_overlap(z_face, z_pt, 0.0, jnp.inf)
    l_gel = jnp.maximum(seg - l_bladder - l_layer - l_air, 0.0)
    fmhz = config.frequency_mhz
    loss_db = 2 * fmhz * 100 * (phantom.gel_attenuation * l_gel
                                + phantom.layer_attenuation * l_layer
                                + URINE_ATTENUATION * l_bladder)
    tgc_db = 2 * fmhz * 100 * config.tgc_attenuation * seg

    # Tissue echogenicity and Rayleigh speckle fixed in the (undeformed) phantom frame.
    in_layer = (z_mat <= 0.0) & (z_mat > -phantom.layer_thickness)
    gel_echo = jnp.where(in_layer, phantom.layer_echo, phantom.gel_echo)
    # partial volume over the elevation slice: a wall oblique to the imaging plane is seen
    # through a beam of width ~ slice_thickness · |n · e_elev|, so lumen and tissue blend over it
    oblique = jnp.abs(normal @ elev)
    sigma_wall = WALL_SIGMA + config.slice_thickness * oblique
    urine_share = 0.5 * jax.scipy.special.erfc(dist / (np.sqrt(2.0) * sigma_wall))
    echo = urine_share * URINE_ECHO + (1 - urine_share) * gel_echo
    echo = jnp.where(z_mat > 0.0, 0.0, echo)
    dx_lat = float(u_np[1] - u_np[0])
    dx_ax = float(w_np[1] - w_np[0])
    ka = _gauss_kernel(config.psf_axial / dx_ax)
    kl = _gauss_kernel(config.psf_lateral / dx_lat)
    var = (2.0 / 3.0) ** 3 * float(np.sum(ka**2) * np.sum(kl**2))

    def rayleigh(salt: int) -> jax.Array:
        seed = _fmix(phantom.speckle_seed + jnp.uint32(salt))
        sa, sbb = _scatterers(mat, seed, config.speckle_spacing)
        sa, sbb = _blur(sa, ka, kl), _blur(sbb, ka, kl)
        return jnp.sqrt((sa**2 + sbb**2) / (2 * var)) / np.sqrt(np.pi / 2) * 0.886

    speckle = rayleigh(0x9E3779B9)
    noise = rayleigh(0x7F4A7C15)

    # Specular echoes: bladder wall and the layer/gel interface, ∝ cos² of the incidence angle,
    # blurred by the slice thickness where the wall is oblique to the imaging plane.
    cos_inc = jnp.abs(jnp.sum(normal * ray, -1))
    wall = WALL_ECHO * cos_inc**2 * (WALL_SIGMA / sigma_wall) * jnp.exp(
        -0.5 * (dist / sigma_wall) ** 2)
    wall = wall * (0.6 + 0.4 * jnp.abs(speckle - 0.5))  # a speckled, not painted, wall
    dz_layer = z_mat + phantom.layer_thickness
    layer_line = jnp.where(
        phantom.layer_thickness > 0,
        LAYER_ECHO_INTERFACE * ray[..., 2] ** 2 * jnp.exp(-0.5 * (dz_layer / 3e-4) ** 2),
        0.0,
    )
    lens = 1.5 * jnp.exp(-0.5 * ((seg - 5e-4) / 4e-4) ** 2)  # the bright skin/lens line

    # Coupling of each scan line from the contact pressure (tabulated over θ, interpolated).
    th_grid = jnp.linspace(-config.fan_half_angle, config.fan_half_angle, 129)
    line_c = pressure_coupling(state.apex, state.rot, th_grid, state.normal_force,
                               phantom.min_force)
    cpl = jnp.interp(th, th_grid, line_c)
    reverb = sum(0.9 * 0.55**n * jnp.exp(-0.5 * ((seg - n * 3.5e-3) / 4e-4) ** 2)
                 for n in range(1, 5))
    haze = HAZE * jnp.exp(-seg / HAZE_DEPTH)
    gain_lin = 10 ** ((tgc_db - loss_db) / 20)
    amp = cpl * (echo * speckle + wall + layer_line + lens) * gain_lin
    amp = amp + (1 - cpl) * (reverb + haze) * (0.5 + 0.5 * speckle)
    noise_amp = NOISE_FLOOR * 10 ** (tgc_db / 20)
    amp = amp + noise_amp * noise
    img = jnp.clip((20 * jnp.log10(amp + 1e-6) + config.gain_db) / config.dynamic_range_db, 0, 1)
    img = jnp.where(fan, img, 0.0).astype(jnp.float32)

    # --- Ground truth from what is imaged.
    tissue_amp = cpl * gel_echo * 0.886 * gain_lin
    tissue_disp = (20 * jnp.log10(tissue_amp + 1e-9) + config.gain_db) / config.dynamic_range_db
    snr_db = 20 * jnp.log10((tissue_amp + 1e-12) / (0.886 * noise_amp))
    imaged = fan & (cpl >= LINE_COUPLED) & (tissue_disp >= DISPLAY_FLOOR) & (snr_db >= SNR_MIN_DB)
    # the lumen shows where the slice holds mostly urine (partial volume at oblique walls)
    raw_mask = (urine_share >= LUMEN_SHARE) & imaged
    px_area = dx_lat * dx_ax
    area = jnp.sum(raw_mask) * px_area

    ax0 = phantom.effective_axes
    a_ref = jnp.pi * jnp.maximum(ax0[0], ax0[1]) * ax0[2]
    a_sec = section_area(centre, axes, rb, state.apex, elev)
    size = jnp.clip(area / a_ref, 0.0, 1.0)
    completeness = jnp.where(a_sec > 0, jnp.clip(area / jnp.maximum(a_sec, 1e-9), 0.0, 1.0), 0.0)
    in_fan = inside & fan
    dropout = jnp.sum(in_fan & (cpl < LINE_COUPLED)) / jnp.maximum(jnp.sum(in_fan), 1)

    # Wall contrast on the image pixels, as a reader sees it: the lumen against the imaged tissue
    # within 6 mm of it *in the image plane* (not in 3-D: a plane grazing the bladder shows a grey,
    # partial-volume section whose 3-D wall distance is small but whose in-plane surroundings are
    # as grey as it), split into the band outside the anterior wall (facing the probe) and the
    # posterior one.
    near = _dilate(raw_mask, _radius_px(CNR_BAND, dx_ax, dx_lat))
    lumen = raw_mask & (urine_share >= CORE_SHARE)  # clear of the wall's partial-volume blend
    lumen = jnp.where(jnp.sum(lumen) >= CNR_MIN_PIXELS, lumen, raw_mask)
    band = imaged & near & (urine_share <= 1 - LUMEN_SHARE)
    facing = jnp.sum(normal * ray, -1)
    cell_area = 4 * config.psf_axial * config.psf_lateral  # (2 σ_axial)(2 σ_lateral): a speckle cell
    px_per_cell = max(1.0, cell_area / px_area)
    cnr_a, det_a = _wall_contrast(img, band & (facing < 0), lumen, px_per_cell)
    cnr_p, det_p = _wall_contrast(img, band & (facing > 0), lumen, px_per_cell)
    cnr_w = jnp.minimum(cnr_a, cnr_p)
    shows = lambda c, d: (c >= CNR_APPEAR) & (d >= DETECTABILITY_APPEAR)  # noqa: E731
    appears = (area >= A_APPEAR) & (shows(cnr_a, det_a) | shows(cnr_p, det_p))
    mask = (raw_mask & appears).astype(jnp.float32)

    wall_band = imaged & (jnp.abs(dist) < 1.5e-3)
    nb = jnp.sum(wall_band)
    sharp_px = 1.0 / (1.0 + Q_SHARPNESS_GAIN * oblique)
    sharpness = jnp.where(nb > 0, jnp.sum(jnp.where(wall_band, sharp_px, 0.0))
                          / jnp.maximum(nb, 1), 0.0)

    msum = jnp.sum(mask)
    u_c = jnp.sum(mask * uu) / jnp.maximum(msum, 1.0)
    w_c = jnp.sum(mask * ww) / jnp.maximum(msum, 1.0)
    theta_c = jnp.where(msum > 0, jnp.arctan2(u_c, w_c), 0.0)
    centring = jnp.exp(-0.5 * (theta_c / CENTRING_SIGMA) ** 2)
    # in-plane tilt: orientation of the mask's major axis against the image's lateral axis
    cuu = jnp.sum(mask * (uu - u_c) ** 2)
    cww = jnp.sum(mask * (ww - w_c) ** 2)
    cuw = jnp.sum(mask * (uu - u_c) * (ww - w_c))
    tilt = jnp.where(msum > 0, 0.5 * jnp.arctan2(2 * cuw, cuu - cww), 0.0)
    tilt_mod = jnp.exp(-0.5 * (tilt / TILT_SIGMA) ** 2)

    score = (_smoothstep(completeness, *Q_COMPLETE) * _smoothstep(size, *Q_SIZE)
             * _smoothstep(cnr_w, *Q_CNR) * _smoothstep(sharpness, *Q_SHARPNESS)
             * (1 - CENTRING_WEIGHT * (1 - centring)) * (1 - TILT_WEIGHT * (1 - tilt_mod)))
    quality = jnp.where(appears, 0.2 + 0.8 * jnp.clip(score, 0.0, 1.0), 0.0).astype(jnp.float32)
    contact = jnp.mean(line_c)
    coupled = jnp.any(line_c >= LINE_COUPLED)
    return Rendered(img, mask, quality, grade_of(quality, appears), size, centring, sharpness,
                    theta_c, contact, coupled, appears, completeness, cnr_a, cnr_p, dropout, tilt,
                    a_sec)
