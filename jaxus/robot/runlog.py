"""The crash-safe run log of an online scan: one JSON object per line, fsync'ed per line.

    RUN/log.jsonl     line 1: {"type": "header", ...settings...}
                      then:   {"type": "obs", "step": k, ...} per observation, in order
                              {"type": "event", ...} for faults and interruptions (no observation)

:func:`append` writes one whole line, flushes and fsyncs before returning, so an observation that
the loop has acted on is on disk before the next move. :func:`read` returns the header and records;
a truncated last line (the process was killed mid-write) is dropped with a warning and cut from the
file, so appending continues on a clean line. Non-finite floats are written as ``null`` (strict
JSON) and read back as NaN by the loop.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from pathlib import Path
from typing import Any

__all__ = ["RunLogError", "create", "append", "read", "jsonable"]


class RunLogError(ValueError):
    """The run log is missing, unreadable or does not belong to this run (the message says which)."""


def jsonable(x: Any) -> Any:
    """``x`` with numpy scalars/arrays as Python floats/lists and non-finite floats as ``None``."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if hasattr(x, "tolist"):  # numpy array or scalar, jax array
        return jsonable(x.tolist())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    return x


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def check_start(path, resume: bool) -> None:
    """Refuse, before anything compiles or moves, a new run over a non-empty log (``resume``
    false) or a resume where no log is (``resume`` true): :class:`RunLogError`."""
    path = Path(path)
    if resume and not path.is_file():
        raise RunLogError(f"{path}: no run log here (start a run without --resume)")
    if not resume and path.exists() and path.stat().st_size > 0:
        raise RunLogError(f"{path} already holds a run: continue it with --resume, or choose another --out")


def create(path, header: dict) -> Path:
    """Start a new log at ``path`` with ``header``; refuses to overwrite a non-empty log."""
    path = Path(path)
    check_start(path, resume=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    append(path, {"type": "header", **header})
    _fsync_dir(path.parent)
    return path


def append(path, record: dict) -> None:
    """Append ``record`` as one line; returns after the line is flushed and fsync'ed."""
    line = json.dumps(jsonable(record), allow_nan=False, separators=(",", ":")) + "\n"
    with open(path, "a", encoding="utf-8") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def read(path) -> tuple[dict, list[dict]]:
    """``(header, records)`` of the log at ``path`` (records: every line after the header).

    A last line that is not complete JSON is dropped with a warning and truncated from the file; a
    corrupt line anywhere else is an error naming the line.
    """
    path = Path(path)
    check_start(path, resume=True)
    data = path.read_bytes()
    lines = data.split(b"\n")
    complete, tail = lines[:-1], lines[-1]  # `tail` is b"" when the file ends with a newline
    records, good_end = [], 0
    for i, raw in enumerate(complete):
        try:
            records.append(json.loads(raw))
        except ValueError as err:
            if i == len(complete) - 1 and not tail:
                tail = raw  # the last newline-terminated line is the broken one
                break
            raise RunLogError(f"{path}: line {i + 1} is not valid JSON ({err}); the log is corrupt") from err
        good_end += len(raw) + 1
    if tail:
        try:  # a complete object whose newline was not written yet
            records.append(json.loads(tail))
            with open(path, "ab") as f:
                f.write(b"\n")
                f.flush()
                os.fsync(f.fileno())
        except ValueError:
            warnings.warn(f"{path}: ignoring a truncated last line ({len(tail)} bytes; the run was "
                          f"interrupted while writing it)", stacklevel=2)
            with open(path, "r+b") as f:
                f.truncate(good_end)
                f.flush()
                os.fsync(f.fileno())
    if not records or records[0].get("type") != "header":
        raise RunLogError(f"{path}: the first line is not a jaxus scan header")
    return records[0], records[1:]
