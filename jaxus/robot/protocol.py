"""The `Robot` protocol: what the online loop needs from a probe-holding robot, real or simulated.

    obs = robot.move(pose)     # pose = [x, y, f_z, roll, pitch, yaw] in the scan frame (SI units)
    robot.retract()            # lift the probe off the patient / phantom; safe to call at any time
    robot.close()              # release hardware / ROS resources

Every adapter derives from :class:`GatedRobot`, whose ``move`` is the one door to the hardware:
the pose passes :meth:`jaxus.robot.safety.SafetyLimits.gate` (region A, 0 < f_z <= 20 N, the
largest step between poses, nothing non-finite) before the adapter's ``_move`` sees it, a watchdog
retracts when no observation arrives in time, and a measured force above the limit retracts and
raises. Adapters implement ``_move(pose) -> Observation``, ``retract`` and ``close``.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import time
from typing import Any, Protocol, runtime_checkable

import numpy as np

from jaxus.robot.safety import SafetyLimits

__all__ = [
    "Observation",
    "Robot",
    "GatedRobot",
    "RobotError",
    "WatchdogTimeout",
]


class RobotError(RuntimeError):
    """The robot could not complete a command (the probe has been retracted where possible)."""


class WatchdogTimeout(RobotError):
    """No observation arrived within the watchdog timeout; the probe was retracted."""


@dataclasses.dataclass(frozen=True)
class Observation:
    """What one move returns.

    Attributes:
      image: (H, W) float32 B-mode image in [0, 1], or ``None`` for a dropped frame (the loop then
        records a non-finite quality, which the GP masks out).
      force: measured contact force along the probe axis (N), the quantity the force loop holds.
      wrench: (6,) measured [f_x, f_y, f_z, τ_x, τ_y, τ_z] in the tool frame (N, N m).
      pose_sent: (6,) the pose that passed the safety gate and was commanded (scan frame).
      pose_achieved: (6,) the measured pose [x, y, f_z (measured force), roll, pitch, yaw].
      t_command: wall-clock time (``time.time()``) when the command left the process.
      t_observed: wall-clock time when the observation was complete.
      info: adapter-specific extras (JSON-serialisable), e.g. the simulator's ground truth.
    """

    image: np.ndarray | None
    force: float
    wrench: np.ndarray
    pose_sent: np.ndarray
    pose_achieved: np.ndarray
    t_command: float
    t_observed: float
    info: dict[str, Any] = dataclasses.field(default_factory=dict)


@runtime_checkable
class Robot(Protocol):
    """A probe-holding robot under hybrid position/force control (see the module docstring)."""

    limits: SafetyLimits

    def move(self, pose) -> Observation: ...

    def retract(self) -> None: ...

    def close(self) -> None: ...


class GatedRobot:
    """Base class of every adapter: the safety gate, the watchdog and the force monitor.

    Args:
      limits: the :class:`SafetyLimits` every command must pass.
      watchdog_s: seconds to wait for an observation before retracting (``None``: no watchdog).
    """

    def __init__(self, limits: SafetyLimits | None = None, watchdog_s: float | None = 30.0):
        self.limits = SafetyLimits() if limits is None else limits
        if watchdog_s is not None and not watchdog_s > 0:
            raise ValueError(f"watchdog_s must be > 0 seconds or None, got {watchdog_s!r}")
        self.watchdog_s = watchdog_s
        self.last_sent: np.ndarray | None = None
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="jaxus-move")

    # -- to implement ------------------------------------------------------------------------
    def _move(self, pose: np.ndarray) -> Observation:
        """Command the (already gated) pose and return the observation. Adapter-specific."""
        raise NotImplementedError

    def retract(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)

    # -- the one door ------------------------------------------------------------------------
    def move(self, pose) -> Observation:
        """Gate ``pose``, command it, wait for the observation (watchdog), check the force.

        Raises:
          SafetyError: the pose was refused (nothing was sent), or the measured force exceeded the
            limit (the probe was retracted).
          WatchdogTimeout: no observation within ``watchdog_s`` (the probe was retracted).
          RobotError: the adapter failed (the probe was retracted).
        """
        safe = self.limits.gate(pose, self.last_sent)
        self.last_sent = safe
        t0 = time.monotonic()
        future = self._pool.submit(self._move, safe.copy())
        try:
            obs = future.result(timeout=self.watchdog_s)
        except concurrent.futures.TimeoutError:
            self._retract_quietly()
            raise WatchdogTimeout(
                f"no observation within the watchdog timeout of {self.watchdog_s:g} s "
                f"(waited {time.monotonic() - t0:.1f} s) for pose {safe.tolist()}; probe retracted"
            ) from None
        except KeyboardInterrupt:  # Ctrl-C while waiting: the move may still be in flight
            self._retract_quietly()
            raise
        except Exception as err:
            self._retract_quietly()
            if isinstance(err, RobotError):
                raise
            raise RobotError(f"{type(self).__name__} failed while moving to {safe.tolist()}: "
                             f"{type(err).__name__}: {err}; probe retracted") from err
        try:
            self.limits.check_observation(obs)
        except Exception:
            self._retract_quietly()
            raise
        return obs

    def _retract_quietly(self) -> None:
        try:
            self.retract()
        except Exception as err:  # the original error matters more; say that retract failed too
            print(f"jaxus.robot: retract after an error failed too: {type(err).__name__}: {err}")
        self.last_sent = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        try:
            self.retract()
        finally:
            self.close()
