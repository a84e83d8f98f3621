"""The scan frame: a pose ``[x, y, f_z, roll, pitch, yaw]`` on the phantom/patient ↔ a tool pose in
the robot's base frame. Pure NumPy (no ROS), float64.

Frames (all right-handed):

* **base** B: the robot's base frame (Sawyer: ``base``).
* **scan** S: set by the user on the phantom/patient; origin at the centre of region A on the skin
  (gel) surface, ``z`` up out of the surface, ``x`` along region A's x axis. Its pose in the base is
  the config's ``position`` ``p_BS`` and ``quaternion_xyzw`` ``R_BS``.
* **probe** P: origin at the probe tip (centre of the face), columns of ``R_SP = rotation(roll,
  pitch, yaw) = Rz(yaw) Ry(pitch) Rx(roll)`` = lateral, elevation, up; the probe axis (into the
  patient) is ``-R_SP e_z`` — the convention of :func:`jaxus.phantom.contact.rotation`.
* **tool** T: the probe frame turned half a turn about lateral, ``R_PT = diag(1, -1, -1)``: ``x`` =
  lateral, ``y`` = -elevation, ``z`` = the probe axis, pointing into the patient. Forces are
  expressed here (``+z``: the probe presses on the patient) and the force command acts on its ``z``.
* **endpoint** E: the robot's endpoint (Sawyer: ``right_hand``, or a custom endpoint); the tool's
  pose in it is the config's ``[probe]`` ``tool_position`` ``p_ET`` and ``tool_quaternion_xyzw``
  ``R_ET`` (the probe holder's geometry).

A pose maps to the tool pose ``R_BT = R_BS R_SP R_PT``, ``p_BT = p_BS + R_BS [x, y, h]`` (``h``: tip
height above the surface, 0 in contact), and to the endpoint pose ``R_BE = R_BT R_ET^T``,
``p_BE = p_BT - R_BE p_ET``. The inverse recovers ``(x, y, h, roll, pitch, yaw)`` with
``pitch ∈ [-π/2, π/2]`` (unique away from the gimbal lock at ``|pitch| = π/2``, far outside
region A).
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = [
    "R_PT",
    "rotation",
    "euler_from_rotation",
    "quat_to_matrix",
    "matrix_to_quat",
    "ScanFrame",
    "slerp",
]

R_PT = np.diag([1.0, -1.0, -1.0])  # probe → tool: a half turn about the lateral axis


def rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """``Rz(yaw) Ry(pitch) Rx(roll)``, (3, 3) — NumPy twin of :func:`jaxus.phantom.contact.rotation`."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx


def euler_from_rotation(r: np.ndarray) -> tuple[float, float, float]:
    """``(roll, pitch, yaw)`` with ``rotation(roll, pitch, yaw) == r``, ``pitch ∈ [-π/2, π/2]``:
    ``pitch = -asin(r[2,0])``, ``roll = atan2(r[2,1], r[2,2])``, ``yaw = atan2(r[1,0], r[0,0])``."""
    r = np.asarray(r, np.float64)
    pitch = float(-np.arcsin(np.clip(r[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(r[2, 1], r[2, 2]))
    yaw = float(np.arctan2(r[1, 0], r[0, 0]))
    return roll, pitch, yaw


def quat_to_matrix(q_xyzw) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion ``(x, y, z, w)`` (normalised here; ROS's order)."""
    q = np.asarray(q_xyzw, np.float64).reshape(-1)
    n = np.linalg.norm(q)
    if q.shape != (4,) or not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"a quaternion needs 4 finite values (x, y, z, w), not all zero; got {q.tolist()}")
    x, y, z, w = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(x, y, z, w)`` with ``w >= 0`` of a rotation matrix (Shepperd's method)."""
    m = np.asarray(r, np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def slerp(q0, q1, t: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions ``(x, y, z, w)`` (shorter arc), ``t ∈ [0, 1]``."""
    q0, q1 = np.asarray(q0, np.float64), np.asarray(q1, np.float64)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + t * (q1 - q0)
    else:
        th = np.arccos(d)
        q = (np.sin((1 - t) * th) * q0 + np.sin(t * th) * q1) / np.sin(th)
    return q / np.linalg.norm(q)


def _vec3(v, name: str) -> np.ndarray:
    a = np.asarray(v, np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} needs 3 finite values (x, y, z) in metres, got {np.asarray(v).tolist()}")
    return a


@dataclasses.dataclass(frozen=True)
class ScanFrame:
    """The scan frame's pose in the base and the tool's pose in the endpoint (see the module doc).

    Attributes:
      position: (3,) ``p_BS``, m.     quaternion_xyzw: (4,) ``R_BS``.
      tool_position: (3,) ``p_ET``, m.  tool_quaternion_xyzw: (4,) ``R_ET``.
    """

    position: tuple = (0.0, 0.0, 0.0)
    quaternion_xyzw: tuple = (0.0, 0.0, 0.0, 1.0)
    tool_position: tuple = (0.0, 0.0, 0.0)
    tool_quaternion_xyzw: tuple = (0.0, 0.0, 0.0, 1.0)

    def __post_init__(self):
        for name in ("position", "tool_position"):
            object.__setattr__(self, name, tuple(_vec3(getattr(self, name), name).tolist()))
        for name in ("quaternion_xyzw", "tool_quaternion_xyzw"):
            q = np.asarray(getattr(self, name), np.float64).reshape(-1)
            quat_to_matrix(q)  # validates
            object.__setattr__(self, name, tuple((q / np.linalg.norm(q)).tolist()))

    @property
    def R_BS(self) -> np.ndarray:
        return quat_to_matrix(self.quaternion_xyzw)

    @property
    def R_ET(self) -> np.ndarray:
        return quat_to_matrix(self.tool_quaternion_xyzw)

    # -- scan ↔ tool (in the base) -----------------------------------------------------------
    def tool_pose(self, x: float, y: float, height: float, roll: float, pitch: float, yaw: float):
        """``(p_BT (3,), R_BT (3, 3))`` of the tool at scan-frame position ``(x, y, height)`` and
        orientation ``(roll, pitch, yaw)``."""
        r_bs = self.R_BS
        p = np.asarray(self.position) + r_bs @ np.array([x, y, height], np.float64)
        return p, r_bs @ rotation(roll, pitch, yaw) @ R_PT

    def scan_pose(self, p_bt, r_bt) -> np.ndarray:
        """Inverse of :meth:`tool_pose`: ``[x, y, height, roll, pitch, yaw]`` (6,)."""
        r_bs = self.R_BS
        local = r_bs.T @ (np.asarray(p_bt, np.float64) - np.asarray(self.position))
        roll, pitch, yaw = euler_from_rotation(r_bs.T @ np.asarray(r_bt, np.float64) @ R_PT.T)
        return np.array([local[0], local[1], local[2], roll, pitch, yaw])

    # -- tool ↔ endpoint (in the base) -------------------------------------------------------
    def endpoint_from_tool(self, p_bt, r_bt):
        """``(p_BE, R_BE)``: where the robot's endpoint must be for the tool to be at ``(p_bt, r_bt)``."""
        r_be = np.asarray(r_bt, np.float64) @ self.R_ET.T
        return np.asarray(p_bt, np.float64) - r_be @ np.asarray(self.tool_position), r_be

    def tool_from_endpoint(self, p_be, r_be):
        """``(p_BT, R_BT)`` of the tool when the endpoint is at ``(p_be, r_be)``."""
        r_be = np.asarray(r_be, np.float64)
        return np.asarray(p_be, np.float64) + r_be @ np.asarray(self.tool_position), r_be @ self.R_ET

    def endpoint_pose(self, x, y, height, roll, pitch, yaw):
        """``(p_BE (3,), q_BE (x, y, z, w))``: the endpoint target for a scan-frame pose."""
        p, r = self.endpoint_from_tool(*self.tool_pose(x, y, height, roll, pitch, yaw))
        return p, matrix_to_quat(r)

    def scan_from_endpoint(self, p_be, q_be_xyzw) -> np.ndarray:
        """``[x, y, height, roll, pitch, yaw]`` of the tool for a measured endpoint pose."""
        return self.scan_pose(*self.tool_from_endpoint(p_be, quat_to_matrix(q_be_xyzw)))

    def with_origin_at_tool(self, p_bt, r_bt) -> ScanFrame:
        """A scan frame whose origin is the tool tip at ``(p_bt, r_bt)`` and whose axes are the
        untilted probe's there: ``R_BS = R_BT R_PT^T`` (x = lateral, z = -probe axis, up), so that
        this very pose reads ``[0, 0, 0, 0, 0, 0]``. Measuring the frame: touch the surface at
        the centre of region A with the probe upright, lateral along region A's x."""
        r_bs = np.asarray(r_bt, np.float64) @ R_PT.T
        return dataclasses.replace(self, position=tuple(np.asarray(p_bt, float).tolist()),
                                   quaternion_xyzw=tuple(matrix_to_quat(r_bs).tolist()))

    def up_in_base(self) -> np.ndarray:
        """The scan frame's +z (away from the patient) in the base frame, (3,)."""
        return self.R_BS[:, 2].copy()
