"""`SafetyLimits`: the one gate every robot command passes before it leaves the process.

A pose ``p = [x, y, f_z, roll, pitch, yaw]`` (scan frame, SI units) may be sent only if

    every coordinate is finite,
    low_i <= p_i <= high_i                 (region A by default; f_z's range lies in (0, max_force]),
    0 < f_z <= max_force                   (20 N, the paper's limit),
    |p_i - previous_i| <= max_step_i       (per axis, against the last pose sent; optional;
                                           1e-9 of slack for rounding).

With ``clamp=False`` (the default) a violating pose is refused with a :class:`SafetyError` that
names each offending coordinate and its allowed range. With ``clamp=True`` a finite pose is clamped
into the box and its step shortened per axis instead; a non-finite pose is always refused.
Observations are checked too: a measured force above ``max_force`` (or non-finite) is an error.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxus import space

__all__ = ["SafetyError", "ForceLimitExceeded", "SafetyLimits"]


STEP_TOLERANCE = 1e-9  # rounding slack of the step rule (a clamped step of exactly max_step)


class SafetyError(ValueError):
    """A command or a measurement outside the safety limits."""


class ForceLimitExceeded(SafetyError):
    """The measured force exceeded the limit (the probe has been retracted)."""


def _tuple(v, n: int, name: str) -> tuple[float, ...]:
    arr = np.asarray(v, dtype=np.float64).reshape(-1)
    if arr.shape != (n,):
        raise ValueError(f"{name} needs {n} values {space.POSE_NAMES}, got {arr.shape[0]}")
    return tuple(float(a) for a in arr)


@dataclasses.dataclass(frozen=True)
class SafetyLimits:
    """Limits on commanded poses and measured forces.

    Attributes:
      low, high: (6,) the allowed box (region A by default).
      max_force: largest commanded f_z and largest measured force (N); at most 20 N by default.
      max_step: (6,) largest change per axis between consecutive commanded poses, or ``None``
        (no limit beyond the box). The default allows any move within region A; on a patient,
        set it tighter (e.g. 1 cm, 1 cm, 5 N, 0.1, 0.1, 0.25 rad).
      clamp: clamp a finite pose into the limits instead of refusing it.
    """

    low: tuple[float, ...] = tuple(space.REGION.low.tolist())
    high: tuple[float, ...] = tuple(space.REGION.high.tolist())
    max_force: float = space.MAX_FORCE
    max_step: tuple[float, ...] | None = None
    clamp: bool = False

    def __post_init__(self):
        d = len(space.POSE_NAMES)
        low, high = _tuple(self.low, d, "low"), _tuple(self.high, d, "high")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        if not all(np.isfinite(low + high)) or not all(a < b for a, b in zip(low, high, strict=True)):
            raise ValueError(f"need finite low < high per axis, got low={low}, high={high}")
        if not (np.isfinite(self.max_force) and 0 < self.max_force <= space.MAX_FORCE):
            raise ValueError(f"max_force must be in (0, {space.MAX_FORCE:g}] N, got {self.max_force!r}")
        i_f = space.POSE_NAMES.index("f_z")
        if not 0 < high[i_f] or low[i_f] < 0:
            raise ValueError(f"the f_z range must lie in [0, max_force], got [{low[i_f]}, {high[i_f]}]")
        # the box never admits a force above max_force or at/below zero
        object.__setattr__(self, "high", high[:i_f] + (min(high[i_f], self.max_force),) + high[i_f + 1:])
        if self.max_step is not None:
            step = _tuple(self.max_step, d, "max_step")
            if not all(np.isfinite(step)) or min(step) <= 0:
                raise ValueError(f"max_step must be positive and finite per axis, got {step}")
            object.__setattr__(self, "max_step", step)

    @property
    def box(self) -> space.Box:
        return space.Box(np.asarray(self.low), np.asarray(self.high))

    def violations(self, pose, previous=None) -> list[str]:
        """Human-readable descriptions of every limit ``pose`` (6,) breaks (empty: allowed)."""
        p = np.asarray(pose, dtype=np.float64)
        if p.shape != (len(space.POSE_NAMES),):
            return [f"a pose must have shape (6,) {space.POSE_NAMES}, got {p.shape}"]
        out = []
        for i, (name, unit) in enumerate(zip(space.POSE_NAMES, space.POSE_UNITS, strict=True)):
            lo, hi = self.low[i], self.high[i]
            if not np.isfinite(p[i]):
                out.append(f"{name}={float(p[i])!r} is not finite")
            elif name == "f_z" and not 0 < p[i] <= self.max_force:
                out.append(f"f_z={float(p[i])!r} N outside (0, {self.max_force:g}] N")
            elif not lo <= p[i] <= hi:
                out.append(f"{name}={float(p[i])!r} outside the allowed [{lo:g}, {hi:g}] {unit}")
        if previous is not None and self.max_step is not None and not out:
            prev = np.asarray(previous, dtype=np.float64)
            for i, (name, unit) in enumerate(zip(space.POSE_NAMES, space.POSE_UNITS, strict=True)):
                if abs(p[i] - prev[i]) > self.max_step[i] + STEP_TOLERANCE:
                    out.append(f"{name} would change by {p[i] - prev[i]:+.4g} {unit} from "
                               f"{prev[i]:.4g}, more than the allowed step of {self.max_step[i]:g} {unit}")
        return out

    def gate(self, pose, previous=None) -> np.ndarray:
        """The pose that may be sent, as float64 (6,), or :class:`SafetyError`.

        ``previous`` is the last pose sent (``None`` for the first move, or after a retract).
        """
        p = np.asarray(pose, dtype=np.float64)
        if p.shape != (len(space.POSE_NAMES),) or not np.all(np.isfinite(p)) or not self.clamp:
            bad = self.violations(p, previous)
            if bad:
                raise SafetyError("refused pose (nothing sent): " + "; ".join(bad))
            return p.copy()
        p = np.clip(p, self.low, self.high)
        if previous is not None and self.max_step is not None:
            prev = np.asarray(previous, dtype=np.float64)
            step = np.asarray(self.max_step)
            p = np.clip(p, prev - step, prev + step)
            p = np.clip(p, self.low, self.high)  # a previous pose outside the box cannot drag p out
        bad = self.violations(p, previous)
        if bad:  # only if `previous` itself was outside the box: refuse rather than guess
            raise SafetyError("refused pose after clamping (nothing sent): " + "; ".join(bad))
        return p

    def check_observation(self, obs) -> None:
        """Raise :class:`ForceLimitExceeded` if the measured force is non-finite or above the limit."""
        f = float(obs.force)
        if not np.isfinite(f) or f > self.max_force:
            raise ForceLimitExceeded(
                f"measured force {f:.3g} N exceeds the limit of {self.max_force:g} N "
                f"at pose {np.asarray(obs.pose_sent).tolist()}; probe retracted"
            )
