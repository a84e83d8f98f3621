"""`SimRobot`: the simulated phantom behind the `Robot` protocol.

``move(pose)`` runs the same pure program as the study — MJX settle of the probe under hybrid
position/force control, B-mode synthesis — compiled once at construction, and returns what a real
robot would: the image, the measured force along the probe axis and a tool-frame wrench, the
achieved pose. Optional measurement noise, latency and injected faults make it a test double for
the online loop's error handling:

* ``"timeout"``: the move takes ``fault_latency_s`` (longer than the watchdog) to return;
* ``"drop"``: the frame is lost (``Observation.image is None``);
* ``"force_spike"``: the measured force reads ``max_force + spike_n`` (the gate must retract);
* ``"error"``: the adapter raises (a lost connection, say).

Noise is drawn from a generator seeded by ``(seed, the pose's bytes)``, so the same pose gives the
same reading, as the speckle does: a resumed run sees exactly what an uninterrupted run saw.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from jaxus.robot.protocol import GatedRobot, Observation
from jaxus.robot.safety import SafetyLimits

__all__ = ["SimRobot", "FAULTS"]

FAULTS = ("timeout", "drop", "force_spike", "error")


class SimRobot(GatedRobot):
    """A simulated probe on a phantom.

    Args:
      phantom: a name in :data:`jaxus.phantom.PHANTOMS` or a :class:`jaxus.phantom.Phantom`.
      scan_config: :class:`jaxus.phantom.ScanConfig` (image size, settle method).
      limits, watchdog_s: see :class:`GatedRobot`.
      force_noise_sd: SD of the measured force (N).
      pose_noise_sd: (6,) SD of the measured pose per axis (SI units), or a scalar for all.
      latency_s: seconds each move takes beyond the computation.
      faults: ``{move index (0-based): fault}`` with faults from :data:`FAULTS`.
      fault_latency_s: duration of a ``"timeout"`` move.
      spike_n: how far a ``"force_spike"`` reading exceeds ``limits.max_force`` (N).
      seed: noise seed.
    """

    def __init__(self, phantom="P0", scan_config=None, *, limits: SafetyLimits | None = None,
                 watchdog_s: float | None = 30.0, force_noise_sd: float = 0.0,
                 pose_noise_sd=0.0, latency_s: float = 0.0, faults: Mapping[int, str] | None = None,
                 fault_latency_s: float = 3600.0, spike_n: float = 5.0, seed: int = 0):
        from jaxus.phantom import PHANTOMS, Phantom, ScanConfig, scan

        super().__init__(limits, watchdog_s)
        if isinstance(phantom, str):
            if phantom not in PHANTOMS:
                raise ValueError(f"unknown phantom {phantom!r}; allowed: {sorted(PHANTOMS)}")
            self.phantom_name, phantom = phantom, PHANTOMS[phantom]
        elif isinstance(phantom, Phantom):
            self.phantom_name = "custom"
        else:
            raise TypeError(f"phantom must be a name or a Phantom, got {type(phantom).__name__}")
        self.phantom = phantom
        self.scan_config = ScanConfig() if scan_config is None else scan_config
        self.faults = dict(faults or {})
        bad = {k: v for k, v in self.faults.items() if v not in FAULTS}
        if bad:
            raise ValueError(f"unknown faults {bad}; allowed: {FAULTS}")
        if force_noise_sd < 0 or latency_s < 0 or np.any(np.asarray(pose_noise_sd) < 0):
            raise ValueError("noise SDs and latency must be >= 0")
        self.force_noise_sd = float(force_noise_sd)
        self.pose_noise_sd = np.broadcast_to(np.asarray(pose_noise_sd, np.float64), (6,)).copy()
        self.latency_s, self.fault_latency_s = float(latency_s), float(fault_latency_s)
        self.spike_n, self.seed = float(spike_n), int(seed)
        self.n_moves = 0
        self.retracted = True
        cfg = self.scan_config
        self._scan = jax.jit(lambda ph, p: scan(ph, p, cfg)).lower(
            phantom, jnp.zeros(6, jnp.float32)).compile()  # compiled once, before any move

    @property
    def image_shape(self) -> tuple[int, int]:
        return tuple(self.scan_config.image_size)

    def _rng(self, pose: np.ndarray) -> np.random.Generator:
        digest = hashlib.sha256(np.ascontiguousarray(pose, np.float64).tobytes()).digest()
        return np.random.default_rng([self.seed, int.from_bytes(digest[:8], "little")])

    def _move(self, pose: np.ndarray) -> Observation:
        index, self.n_moves = self.n_moves, self.n_moves + 1
        fault = self.faults.get(index)
        t_command = time.time()
        if fault == "error":
            raise ConnectionError(f"injected fault at move {index}")
        s = self._scan(self.phantom, jnp.asarray(pose, jnp.float32))
        self.retracted = False
        rng = self._rng(pose)
        force = float(s.force) + self.force_noise_sd * rng.standard_normal()
        achieved = pose + self.pose_noise_sd * rng.standard_normal(6)
        achieved[2] = force
        if fault == "force_spike":
            force = self.limits.max_force + self.spike_n
        delay = self.fault_latency_s if fault == "timeout" else self.latency_s
        if delay:
            time.sleep(delay)
        # the wrench in the tool frame: the contact pushes back along the probe axis (+z tool)
        wrench = np.array([0.0, 0.0, force, 0.0, 0.0, 0.0])
        image = None if fault == "drop" else np.asarray(s.image, np.float32)
        info = {"gt_quality": float(s.quality), "gt_grade": int(s.grade),
                "indentation_m": float(s.contact.indentation),
                "contact_fraction": float(s.contact.contact_fraction), "fault": fault}
        return Observation(image=image, force=force, wrench=wrench, pose_sent=pose.copy(),
                           pose_achieved=achieved, t_command=t_command, t_observed=time.time(),
                           info=info)

    def retract(self) -> None:
        self.retracted = True
