"""``jaxus study``: the paper's study end to end (dataset → IQEs → DK data → DK → BO runs → report).

Public names: :class:`StudyConfig`, :func:`preset`, :func:`run_study` (the cached stage pipeline),
:func:`make_closed_loop` (the closed-loop program: pose → MJX settle → image → IQE → GP/EI),
:func:`summarise` (the headline numbers from traces).
"""

from jaxus.study.config import PRESETS, StudyConfig, preset
from jaxus.study.loop import make_closed_loop, make_ground_truth
from jaxus.study.pipeline import STAGES, run_study
from jaxus.study.report import summarise, write_report

__all__ = [
    "PRESETS",
    "StudyConfig",
    "preset",
    "make_closed_loop",
    "make_ground_truth",
    "STAGES",
    "run_study",
    "summarise",
    "write_report",
]
