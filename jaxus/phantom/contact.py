"""MJX contact model: a micro-convex probe pressed on the phantom under hybrid position/force
control.

The scene (:data:`SCENE_XML`): the gel surface is a frictionless plane (ultrasound gel lubricates);
a static *carriage* body is posed per sample at ``(x, y, 0)`` with orientation
``R = Rz(yaw) Ry(pitch) Rx(roll)`` (the position-controlled axes); the probe hangs from it on a
slide joint along the probe axis ``-R e_z``, driven by a motor with ``ctrl = f_z`` (the force
loop). The probe face is a capsule of radius 10 mm whose axis is the elevation direction ``R e_y``:
its cross-section in the imaging plane (``R e_x``, ``-R e_z``) is the 10 mm arc of the
micro-convex array. Gravity is off: the robot's force controller compensates the probe's weight.
MuJoCo's soft contact is an acceleration-level constraint whose stiffness scales with the
effective mass; the settle rescales the phantom's time constant by ``sqrt(m / PROBE_MASS_REF)``
so the gel's stiffness in N/m, hence the indentation at a given force, does not depend on the
probe's mass (``test_indentation_does_not_depend_on_probe_mass``).

At rest the slide joint is in equilibrium, so the contact force projected on the probe axis equals
the commanded ``f_z`` (the quantity a wrist force sensor reports); with a frictionless contact the
normal force on the surface is ``f_z / cos(tilt)``.

Calibration (soft contact; see ``docs/phantom.md``): for a MuJoCo soft constraint at rest the
penetration is ``r = f (1 - d(r)) / (d(r) k m_eff)`` with ``k = 1 / (d_max^2 τ^2 ζ^2)``; ``solimp``
makes the impedance ``d`` rise from 0.8 to 0.95 over 8 mm of penetration, so the gel stiffens
with force. The capsule-plane pair makes two contact points that share the load, which is folded
into the calibrated ``τ`` (``Phantom.contact_timeconst``). With τ = 45 ms (P0) the untilted probe
indents ≈1.5 mm at 5 N and ≈4 mm at 20 N.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxus.phantom.phantoms import Phantom

__all__ = [
    "SCENE_XML",
    "PROBE_RADIUS",
    "ELEVATION_HALF_WIDTH",
    "ContactState",
    "rotation",
    "quaternion",
    "mjx_model",
    "settle",
    "SETTLE_METHODS",
    "element_height",
    "coupling",
    "pressure_coupling",
    "scene_xml",
    "COUPLING_PRESSURE",
]

PROBE_RADIUS = 0.010  # m, radius of curvature of the micro-convex face (MC10-5R10S)
ELEVATION_HALF_WIDTH = 0.0025  # m, half the elevation aperture (capsule half-length)
PROBE_MASS = 0.2  # kg
PROBE_MASS_REF = 0.2  # kg: the mass that Phantom.contact_timeconst is calibrated for
SLIDE_DAMPING = 60.0  # N s / m; ≈ critical damping of the probe on the gel
COUPLING_TOLERANCE = 3e-4  # m: gel fills gaps thinner than this between face and surface
COUPLING_SOFTNESS = 1e-4  # m: width of the smooth step at the tolerance

def scene_xml(mass: float = PROBE_MASS) -> str:
    """The MJX scene with a probe of ``mass`` kg (:data:`SCENE_XML` is the default mass)."""
    return _SCENE_TEMPLATE.format(mass=mass)


_SCENE_TEMPLATE = f"""
<mujoco model="jaxus_phantom">
  <option timestep="0.002" gravity="0 0 0" cone="pyramidal"/>
  <default><geom condim="1" solref="0.045 1" solimp="0.8 0.95 0.008 0.5 2"/></default>
  <worldbody>
    <geom name="gel" type="plane" size="0.3 0.3 0.01"/>
    <body name="carriage" pos="0 0 0">
      <body name="probe" pos="0 0 0">
        <joint name="slide" type="slide" axis="0 0 -1" damping="{SLIDE_DAMPING}"/>
        <geom name="face" type="capsule" size="{PROBE_RADIUS}" mass="{{mass}}"
              fromto="0 {-ELEVATION_HALF_WIDTH} {PROBE_RADIUS}
                      0 {ELEVATION_HALF_WIDTH} {PROBE_RADIUS}"/>
      </body>
    </body>
  </worldbody>
  <actuator><motor joint="slide" gear="1" ctrllimited="false"/></actuator>
</mujoco>
"""
SCENE_XML = scene_xml()
_CARRIAGE = 1  # body id (0 is the world)
_PROBE = 2


class ContactState(NamedTuple):
    """The settled probe. Shapes are for one pose; a vmapped call adds leading batch axes.

    Attributes:
      apex: (3,) centre of the face arc (the fan's virtual apex) in the phantom frame (m).
      rot: (3, 3) probe orientation ``R``; columns = lateral, elevation, up (probe axis is -col 2).
      slide: () settled slide-joint displacement along the probe axis (m).
      indentation: () depth of the lowest face point below the undeformed surface (m), >= 0.
      force: () contact force along the probe axis at rest (N); equals the commanded f_z.
      normal_force: () normal force on the gel surface (N), ``force / cos(tilt)``.
      contact_fraction: () share of the face (arc × elevation) coupled to the gel, in [0, 1].
      speed: () residual slide speed after settling (m/s): ≈ 0 for the dynamic settle, exactly 0
        for the equilibrium settle (a state at rest by construction).
    """

    apex: jax.Array
    rot: jax.Array
    slide: jax.Array
    indentation: jax.Array
    force: jax.Array
    normal_force: jax.Array
    contact_fraction: jax.Array
    speed: jax.Array


def rotation(roll: jax.Array, pitch: jax.Array, yaw: jax.Array) -> jax.Array:
    """``R = Rz(yaw) Ry(pitch) Rx(roll)``, shape (3, 3): roll tilts the imaging plane out of plane
    (about the lateral axis), pitch tilts it in plane (about the elevation axis), yaw turns it
    about the vertical."""
    cr, sr = jnp.cos(roll), jnp.sin(roll)
    cp, sp = jnp.cos(pitch), jnp.sin(pitch)
    cy, sy = jnp.cos(yaw), jnp.sin(yaw)
    one, zero = jnp.ones_like(cr), jnp.zeros_like(cr)
    rx = jnp.array([[one, zero, zero], [zero, cr, -sr], [zero, sr, cr]])
    ry = jnp.array([[cp, zero, sp], [zero, one, zero], [-sp, zero, cp]])
    rz = jnp.array([[cy, -sy, zero], [sy, cy, zero], [zero, zero, one]])
    return rz @ ry @ rx


def quaternion(roll: jax.Array, pitch: jax.Array, yaw: jax.Array) -> jax.Array:
    """The unit quaternion ``(w, x, y, z)`` of :func:`rotation`:
    ``q = q_z(yaw) q_y(pitch) q_x(roll)``."""
    cr, sr = jnp.cos(roll / 2), jnp.sin(roll / 2)
    cp, sp = jnp.cos(pitch / 2), jnp.sin(pitch / 2)
    cy, sy = jnp.cos(yaw / 2), jnp.sin(yaw / 2)
    return jnp.stack(
        [
            cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
        ]
    )


# Newton-solver caps. MuJoCo's defaults (100 iterations, 50 line-search steps) are upper bounds of
# while-loops; under vmap every lane waits for the slowest, and on a GPU each loop trip costs a
# host round trip. This scene (one capsule on a plane) converges in <= 2: on 768 LHS poses of
# P0/P1/P2 at both presets' step sizes the settled force, slide and contact fraction are bit-identical
# to the defaults' and settling is ~2.5x faster on the 2-core CPU (tests/test_phantom.py checks it).
SOLVER_ITERATIONS = 2
LS_ITERATIONS = 8


@functools.cache
def mjx_model(iterations: int = SOLVER_ITERATIONS, ls_iterations: int = LS_ITERATIONS,
              mass: float = PROBE_MASS):
    """The MJX model of :func:`scene_xml` (probe of ``mass`` kg) with the solver capped at
    ``iterations`` Newton steps of ``ls_iterations`` line-search steps (built once per setting)."""
    import mujoco
    from mujoco import mjx

    m = mujoco.MjModel.from_xml_string(scene_xml(mass))
    m.opt.iterations, m.opt.ls_iterations = iterations, ls_iterations
    with jax.ensure_compile_time_eval():  # a cached model must hold concrete arrays, not tracers
        return mjx.put_model(m)


def element_height(apex: jax.Array, rot: jax.Array, theta: jax.Array, elev: jax.Array) -> jax.Array:
    """Height above the undeformed surface of the face point at arc angle ``theta`` and elevation
    offset ``elev``: ``z(apex + R (ρ sinθ, e, -ρ cosθ))`` with ρ the face radius. Broadcasts."""
    return (
        apex[2]
        + PROBE_RADIUS * (jnp.sin(theta) * rot[2, 0] - jnp.cos(theta) * rot[2, 2])
        + elev * rot[2, 1]
    )


def coupling(apex: jax.Array, rot: jax.Array, theta: jax.Array, n_elevation: int = 5) -> jax.Array:
    """Acoustic coupling in [0, 1] of the array element at arc angle ``theta`` (any shape):
    the mean over ``n_elevation`` points across the elevation aperture of
    ``σ((tol - h) / s)``, the smooth indicator that the face point is within ``tol`` of the gel."""
    elev = jnp.linspace(-ELEVATION_HALF_WIDTH, ELEVATION_HALF_WIDTH, n_elevation)
    h = element_height(apex, rot, theta[..., None], elev)
    return jnp.mean(jax.nn.sigmoid((COUPLING_TOLERANCE - h) / COUPLING_SOFTNESS), axis=-1)


# Pressure coupling: an element couples fully when its contact pressure reaches
# COUPLING_PRESSURE[1] × the phantom's nominal pressure f_min / A_face, and not below
# COUPLING_PRESSURE[0] × it (gel with trapped micro-bubbles needs pressure to wet the lens).
COUPLING_PRESSURE = (0.25, 1.6)


def pressure_coupling(apex: jax.Array, rot: jax.Array, theta: jax.Array, normal_force: jax.Array,
                      min_force: jax.Array, n_elevation: int = 5) -> jax.Array:
    """Acoustic coupling in [0, 1] of each element at arc angles ``theta`` (1-D, the whole array)
    from the contact pressure of a Winkler (bed-of-springs) contact.

    Each face point's compression is ``δ = s·softplus((tol − h) / s)`` (h its height above the
    undeformed surface; the gel film fills gaps thinner than ``tol``); the normal force spreads
    over the face in proportion to ``δ``, so the pressure relative to the nominal pressure
    ``f_min / A_face`` is ``ρ = (F_n / f_min) · δ / mean(δ)``. The coupling is the mean over the
    elevation aperture of ``σ((tol − h)/s) · S(ρ; 0.25, 1.6)`` (S the smoothstep): it grows with
    force gradually — the coupled footprint of the convex face widens as the probe indents — with
    no step at ``f_min``. ``min_force`` is the nominal contact force: 1.6 × its evenly spread
    pressure couples an element fully.
    """
    elev = jnp.linspace(-ELEVATION_HALF_WIDTH, ELEVATION_HALF_WIDTH, n_elevation)
    h = element_height(apex, rot, theta[..., None], elev)
    x = (COUPLING_TOLERANCE - h) / COUPLING_SOFTNESS
    delta = COUPLING_SOFTNESS * jax.nn.softplus(x)
    rho = (normal_force / min_force) * delta / jnp.maximum(jnp.mean(delta), 1e-9)
    lo, hi = COUPLING_PRESSURE
    t = jnp.clip((rho - lo) / (hi - lo), 0.0, 1.0)
    return jnp.mean(jax.nn.sigmoid(x) * t * t * (3.0 - 2.0 * t), axis=-1)


SETTLE_METHODS = ("equilibrium", "dynamic")
EQUILIBRIUM_ITERATIONS = 12
EQUILIBRIUM_BRACKET = 0.02  # m: slide travel below the surface start that the root search covers


def settle(
    phantom: Phantom,
    pose: jax.Array,
    *,
    method: str = "equilibrium",
    iterations: int = EQUILIBRIUM_ITERATIONS,
    steps: int = 200,
    timestep: float = 0.002,
    fan_half_angle: float = 0.7,
) -> ContactState:
    """Settle the probe at ``pose = [x, y, f_z, roll, pitch, yaw]`` (6,) on ``phantom``.

    The carriage is at ``(x, y, 0)`` with orientation :func:`rotation`, the motor at
    ``ctrl = f_z``; the slide starts with the lowest face point on the surface. Two methods give
    the same rest state:

    * ``"equilibrium"`` (default): the slide position ``q*`` where the probe is at rest, i.e. the
      root of the net slide force ``g(q) = f_z + qfrc_constraint(q)`` at zero velocity
      (``mjx.forward``; ``g`` decreases with depth), found by ``iterations`` Illinois
      (regula-falsi) steps on the bracket [surface, surface + 20 mm]: ``1 + iterations`` MJX
      calls. With 12 iterations the slide is within ~2 µm of where MuJoCo's C simulator comes to
      rest and the contact force within 0.14 % of ``f_z`` (docs/phantom.md).
    * ``"dynamic"``: ``steps`` MJX time steps of ``timestep`` (``lax.fori_loop``), the force loop
      run in time; the critically damped slide settles in ~0.3 s.

    Pure and vmappable over ``phantom`` and ``pose``. ``fan_half_angle`` (rad) bounds the arc
    over which ``contact_fraction`` is measured.
    """
    from mujoco import mjx

    if method not in SETTLE_METHODS:
        raise ValueError(f"settle method must be one of {SETTLE_METHODS}, got {method!r}")
    pose = jnp.asarray(pose, dtype=jnp.float32)
    if pose.shape != (6,):
        raise ValueError(
            f"settle takes one pose of shape (6,) [x, y, f_z, roll, pitch, yaw]; "
            f"got {pose.shape} (vmap for batches)"
        )
    x, y, f_z, roll, pitch, yaw = (pose[i] for i in range(6))
    rot = rotation(roll, pitch, yaw)
    base = mjx_model()
    # the soft contact's stiffness is k·m with k ∝ 1/τ²: scale τ by sqrt(m / m_ref) so the
    # indentation at a given force does not depend on the probe's mass
    tau = phantom.contact_timeconst * jnp.sqrt(base.body_mass[_PROBE] / PROBE_MASS_REF)
    solref = jnp.stack([tau, jnp.ones_like(tau)])
    model = base.replace(
        body_pos=base.body_pos.at[_CARRIAGE].set(jnp.stack([x, y, jnp.zeros_like(x)])),
        body_quat=base.body_quat.at[_CARRIAGE].set(quaternion(roll, pitch, yaw)),
        geom_solref=jnp.broadcast_to(solref, base.geom_solref.shape),
        opt=base.opt.replace(timestep=jnp.asarray(timestep, dtype=base.opt.timestep.dtype)),
    )

    # Lowest point of the capsule at slide 0: its centre line is R (0, ±e, ρ) from the carriage.
    def lowest(q):
        ends = jnp.array([0.0, 1.0, 0.0]) * ELEVATION_HALF_WIDTH
        centre_z = rot[2, 2] * (PROBE_RADIUS - q)
        return centre_z - jnp.abs(rot[2] @ ends) - PROBE_RADIUS

    q_surface = lowest(0.0) / rot[2, 2]  # slide that puts the face on the surface (axis z = -rot[2,2])
    data = mjx.make_data(model)
    data = data.replace(qpos=data.qpos.at[0].set(q_surface), ctrl=data.ctrl.at[0].set(f_z))
    if method == "dynamic":
        data = jax.lax.fori_loop(0, steps, lambda _, d: mjx.step(model, d), data)
        q, force, speed = data.qpos[0], -data.qfrc_constraint[0], jnp.abs(data.qvel[0])
    else:
        q, force = _equilibrium(model, data, q_surface, f_z, iterations)
        speed = jnp.zeros_like(q)
    # The slide axis is -R e_z and positive q moves along it; the carriage sits on the surface.
    apex = jnp.stack([x, y, 0.0 * x]) + rot @ jnp.array([0.0, 0.0, PROBE_RADIUS]) - rot[:, 2] * q
    theta = jnp.linspace(-fan_half_angle, fan_half_angle, 32)
    return ContactState(
        apex=apex,
        rot=rot,
        slide=q,
        indentation=jnp.maximum(0.0, -lowest(q)),
        force=force,
        normal_force=force / rot[2, 2],
        contact_fraction=jnp.mean(coupling(apex, rot, theta)),
        speed=speed,
    )


def _equilibrium(model, data, q_surface, f_z, iterations):
    """Root of the net slide force at rest, ``g(q) = f_z + qfrc_constraint(q)`` with
    ``qvel = 0``, by the Illinois method on [q_surface, q_surface + EQUILIBRIUM_BRACKET].

    ``g(q_surface)`` is taken as ``f_z`` (no MJX call: the value with no contact). ``g`` is not
    continuous there — just inside the surface the acceleration-level soft contact already
    carries most of ``f_z`` — so the first few Illinois steps mostly shrink that end's weight;
    12 iterations still converge (docs/phantom.md). ``g`` at the deep end must be negative: it is
    for every force in region A on phantoms with ``contact_timeconst`` up to
    ``phantoms.MAX_CONTACT_TIMECONST`` (``make_phantom`` refuses softer ones). Returns (q, contact
    force ``-qfrc_constraint`` at q).
    """
    from mujoco import mjx

    def net(q):
        d = mjx.forward(model, data.replace(qpos=data.qpos.at[0].set(q)))
        return f_z + d.qfrc_constraint[0]

    deep = q_surface + EQUILIBRIUM_BRACKET

    def illinois(i, c):
        # step 0 only evaluates the deep end, g(deep): inside the loop, so the program holds one
        # copy of MJX's forward pass instead of two (the biggest part of the simulator's compile)
        a, g_a, b, g_b = c
        first = i == 0
        den = g_b - g_a
        q = jnp.where(den != 0, b - g_b * (b - a) / jnp.where(den != 0, den, 1.0), b)
        q = jnp.where(first, deep, q)
        g_q = net(q)
        crossed = g_q * g_b < 0  # the root lies between b and q: b becomes the kept end
        a = jnp.where(first, a, jnp.where(crossed, b, a))
        g_a = jnp.where(first, g_a, jnp.where(crossed, g_b, 0.5 * g_a))
        return a, g_a, q, g_q

    start = (q_surface, f_z, deep, f_z)  # (b, g_b) = (deep, g(deep)) after step 0
    _, _, q, g_q = jax.lax.fori_loop(0, iterations + 1, illinois, start)
    return q, f_z - g_q
