"""The real-robot half: a small `Robot` protocol, the safety gate, a simulated and a Sawyer adapter,
image sources and the crash-safe online BO loop behind ``jaxus scan``.

ROS is imported lazily (only by :mod:`jaxus.robot.sawyer`), so this package works without it.
"""

from jaxus.robot.protocol import GatedRobot, Observation, Robot, RobotError, WatchdogTimeout
from jaxus.robot.safety import ForceLimitExceeded, SafetyError, SafetyLimits

__all__ = [
    "Robot",
    "GatedRobot",
    "Observation",
    "RobotError",
    "WatchdogTimeout",
    "SafetyLimits",
    "SafetyError",
    "ForceLimitExceeded",
]
