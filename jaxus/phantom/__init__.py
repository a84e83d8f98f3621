"""The simulated world: MJX probe contact, bladder phantoms P0/P1/P2, B-mode images, ground truth.

Public names: :data:`PHANTOMS`, :class:`Phantom`, :func:`make_phantom`, :func:`stack_phantoms`,
:func:`scan` / :func:`scan_batch` returning :class:`Scan`, :class:`ScanConfig`, :func:`settle`
returning :class:`ContactState`, :class:`ImagingConfig`, :func:`render`.
"""

# Bumped whenever the simulated world (images, ground truth, contact) changes, so cached study
# stages built on an older world are not reused (jaxus.study.pipeline.stage_dirs hashes it).
SIMULATOR_VERSION = "3-issue15-in-plane-wall-contrast"

from jaxus.phantom.contact import ContactState, settle  # noqa: E402
from jaxus.phantom.phantoms import PHANTOMS, Phantom, make_phantom, stack_phantoms  # noqa: E402
from jaxus.phantom.scan import Scan, ScanConfig, scan, scan_batch  # noqa: E402
from jaxus.phantom.ultrasound import ImagingConfig, fan_mask, grade_of, render  # noqa: E402

__all__ = [
    "SIMULATOR_VERSION",
    "PHANTOMS",
    "Phantom",
    "make_phantom",
    "stack_phantoms",
    "Scan",
    "ScanConfig",
    "scan",
    "scan_batch",
    "ContactState",
    "settle",
    "ImagingConfig",
    "render",
    "fan_mask",
    "grade_of",
]
