"""The simulated world: MJX probe contact, bladder phantoms P0/P1/P2, B-mode images, ground truth.

Public names: :data:`PHANTOMS`, :class:`Phantom`, :func:`make_phantom`, :func:`stack_phantoms`,
:func:`scan` / :func:`scan_batch` returning :class:`Scan`, :class:`ScanConfig`, :func:`settle`
returning :class:`ContactState`, :class:`ImagingConfig`, :func:`render`.
"""

from jaxus.phantom.contact import ContactState, settle
from jaxus.phantom.phantoms import PHANTOMS, Phantom, make_phantom, stack_phantoms
from jaxus.phantom.scan import Scan, ScanConfig, scan, scan_batch
from jaxus.phantom.ultrasound import ImagingConfig, fan_mask, grade_of, render

__all__ = [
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
