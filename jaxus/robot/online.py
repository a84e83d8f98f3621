"""The online loop: BO on a robot, one pose at a time, crash-safe and resumable.

    bo_ = OnlineBO(config)                     # bo.init / propose / update compiled here, once
    result = run_scan(robot, bo_, scorer, out, seed=0)

Per step: ``propose`` (refit + EI; the design first) → ``robot.move`` (through the safety gate) →
``scorer(image, force)`` → the image and one log line written and fsync'ed → ``update``. A crash
loses nothing: ``resume=True`` replays the log through the same compiled ``propose``/``update``
(the replayed proposals are checked against the logged ones) and continues where it stopped, so the
resumed run proposes exactly what the uninterrupted run would have.

The GP learns from the pose that was sent (``pose_sent``: the proposal after the safety gate, equal
to it unless clamping changed it) and the scored quality; a dropped frame scores NaN, which
:func:`jaxus.bo.update` keeps out of the GP.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxus import bo
from jaxus.robot import runlog

__all__ = ["OnlineBO", "ScanResult", "ResumeMismatch", "run_scan", "replay", "write_report"]

LOG_NAME = "log.jsonl"
IMAGE_DIR = "images"


class ResumeMismatch(runlog.RunLogError):
    """``--resume`` with settings that differ from the logged run's."""


class OnlineBO:
    """``bo.init``, ``bo.propose`` and ``bo.update`` for one :class:`jaxus.bo.BOConfig`, compiled
    ahead of time (``jax.jit(...).lower(...).compile()``): nothing compiles between steps, and a
    call with other shapes is an error rather than a silent recompilation.

    Attributes:
      compile_s: seconds spent compiling the three programs.
    """

    def __init__(self, config: bo.BOConfig):
        self.config = config
        t0 = time.perf_counter()
        key = jax.random.PRNGKey(0)
        self._init = jax.jit(lambda k: bo.init(k, config)).lower(key).compile()
        state = jax.eval_shape(lambda k: bo.init(k, config), key)
        self._propose = jax.jit(lambda s: bo.propose(s, config)).lower(state).compile()
        dtype = jnp.dtype(config.dtype)
        pose = jax.ShapeDtypeStruct((len(config.low),), dtype)
        q = jax.ShapeDtypeStruct((), dtype)
        self._update = jax.jit(lambda s, p, y: bo.update(s, p, y, config)).lower(state, pose, q).compile()
        self.compile_s = time.perf_counter() - t0

    def init(self, seed: int) -> bo.BOState:
        return self._init(jax.random.PRNGKey(int(seed)))

    def propose(self, state: bo.BOState) -> tuple[np.ndarray, bo.BOState]:
        """The next pose (float64 (d,), SI units) and the state with the new fit and key.

        A float32 proposal on the box boundary can exceed it by rounding (0.05 m in float32 is
        0.0500000007 m), which the float64 safety gate would refuse: coordinates within 4 float32
        ulps outside the box are put on the boundary; anything further stays for the gate to refuse.
        """
        pose, state = self._propose(state)
        pose = np.asarray(pose, np.float64)
        low, high = np.asarray(self.config.low), np.asarray(self.config.high)
        eps = 4 * np.finfo(np.float32).eps
        pose = np.where((pose < low) & (low - pose <= eps * np.maximum(1.0, np.abs(low))), low, pose)
        pose = np.where((pose > high) & (pose - high <= eps * np.maximum(1.0, np.abs(high))), high, pose)
        return pose, state

    def update(self, state: bo.BOState, pose, quality: float) -> bo.BOState:
        # NumPy conversions: jnp.asarray(x, dtype) would dispatch (and compile) a convert op
        dtype = np.dtype(self.config.dtype)
        return self._update(state, np.asarray(pose, dtype), np.asarray(quality, dtype))


@dataclasses.dataclass
class ScanResult:
    """What a finished (or resumed and finished) scan produced.

    Attributes:
      records: the log's observation records, in order.
      best: the record with the highest finite quality (``None`` if there is none).
      out: the run directory; ``log``, ``report``: paths of the log and report.md.
      n_resumed: observations replayed from an earlier process.
    """

    records: list[dict]
    best: dict | None
    out: Path
    log: Path
    report: Path
    n_resumed: int


def _quality(rec: dict) -> float:
    q = rec.get("quality")
    return float("nan") if q is None else float(q)


def replay(bo_: OnlineBO, seed: int, records: list[dict], log_path=None) -> bo.BOState:
    """The BO state after ``records``: ``init(seed)`` then, per record, ``propose`` (to advance the
    fit and the key exactly as the original run did) and ``update`` with the logged pose and
    quality. Raises :class:`ResumeMismatch` if a replayed proposal differs from the logged one."""
    state = bo_.init(seed)
    for rec in records:
        pose, state = bo_.propose(state)
        logged = np.asarray(rec["pose_proposed"], np.float64)
        if not np.array_equal(pose, logged):
            raise ResumeMismatch(
                f"{log_path or 'log'}: step {rec['step']}: the replayed proposal {pose.tolist()} differs "
                f"from the logged {logged.tolist()} (other code, jax version or machine?); "
                f"start a new run with another --out")
        state = bo_.update(state, rec["pose_sent"], _quality(rec))
    return state


def _check_header(logged: dict, header: dict, path) -> None:
    """Refuse a resume whose settings differ from the log's (paths may change; contents may not:
    files are compared by their ``*_sha256`` digests)."""
    diff = {k: (logged.get(k), v) for k, v in runlog.jsonable(header).items()
            if k != "created" and not k.endswith("_path") and logged.get(k) != v}
    if diff:
        lines = "; ".join(f"{k}: logged {a!r}, now {b!r}" for k, (a, b) in diff.items())
        raise ResumeMismatch(f"{path}: --resume with other settings than the logged run ({lines}); "
                             f"resume with the same settings, or start a new run with another --out")


def _retract_after(robot, err: BaseException) -> None:
    """Retract after ``err`` (a robot that raised has already retracted: once more is harmless);
    a failing retract is reported, the original error is what propagates."""
    try:
        robot.retract()
    except Exception as again:
        print(f"jaxus scan: retract after {type(err).__name__} failed too: {again}", file=sys.stderr)


@contextlib.contextmanager
def _signals_deferred():
    """Hold SIGINT and SIGTERM for the duration; yields the list of signals that arrived (the caller
    acts on them afterwards). A no-op outside the main thread, where Python delivers no signals."""
    pending: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield pending
        return
    sigs = (signal.SIGINT, signal.SIGTERM)
    previous = {s: signal.getsignal(s) for s in sigs}
    for s in sigs:
        signal.signal(s, lambda signum, frame: pending.append(signum))
    try:
        yield pending
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _write_image(path: Path, image: np.ndarray) -> None:
    """PNG (8-bit) written to a temporary file, fsync'ed and renamed: never a half-written image."""
    import cv2

    ok, buf = cv2.imencode(".png", np.clip(np.round(image * 255.0), 0, 255).astype(np.uint8))
    if not ok:
        raise OSError(f"cannot encode the image for {path}")
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        f.write(buf.tobytes())
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _fmt_pose(p) -> str:
    x, y, f, r, pi, yw = (float(v) for v in p)
    return f"x {x * 1e3:+5.1f} mm y {y * 1e3:+5.1f} mm f {f:4.1f} N r {r:+.2f} p {pi:+.2f} yaw {yw:+.2f}"


def run_scan(robot, bo_: OnlineBO, scorer: Callable, out, *, seed: int = 0, resume: bool = False,
             header: dict | None = None, status: Callable[[str], None] | None = None,
             save_images: bool = True) -> ScanResult:
    """Run (or resume) an online scan of ``bo_.config.n_total`` evaluations; see the module docstring.

    Args:
      robot: a :class:`jaxus.robot.Robot`.
      bo_: the compiled :class:`OnlineBO`.
      scorer: ``(image (H, W) in [0, 1], observation) -> quality`` (host function; the force gate and
        the estimator live inside).
      out: the run directory (``log.jsonl``, ``images/``, ``report.md``).
      seed: BO seed (the initial design and the maximiser's randomness).
      resume: continue the run logged in ``out`` (its settings must equal ``header``).
      header: settings recorded in the log's first line and compared on resume.
      status: called with one status line per step (default: a line on stderr).
      save_images: write each image to ``images/NNNN.png``.

    Errors of the robot (:class:`jaxus.robot.SafetyError`, :class:`jaxus.robot.RobotError`,
    ``KeyboardInterrupt``) are logged as an event line and re-raised after the robot retracted;
    every observation before them is in the log.
    """
    out = Path(out)
    log_path = out / LOG_NAME
    header = dict(header or {})
    header.update(seed=int(seed), n_init=bo_.config.n_init, n_steps=bo_.config.n_steps,
                  kernel=bo_.config.kernel, acquisition=bo_.config.acquisition, xi=bo_.config.xi,
                  low=list(bo_.config.low), high=list(bo_.config.high))
    if status is None:
        def status(line):
            print(line, file=sys.stderr, flush=True)
    if resume:
        logged, records = runlog.read(log_path)
        _check_header(logged, header, log_path)
        records = [r for r in records if r.get("type") == "obs"]
        state = replay(bo_, seed, records, log_path)
        runlog.append(log_path, {"type": "event", "kind": "resumed", "after_step": len(records),
                                 "time": time.time()})
        status(f"resumed {log_path}: {len(records)} observations replayed")
    else:
        runlog.create(log_path, {**header, "created": time.time()})
        records, state = [], bo_.init(seed)
    n_resumed = len(records)
    if save_images:
        (out / IMAGE_DIR).mkdir(parents=True, exist_ok=True)
    best = max((r for r in records if math.isfinite(_quality(r))), key=_quality, default=None)
    n_total = bo_.config.n_total

    def event(err, step, pose=None):
        runlog.append(log_path, {"type": "event", "kind": type(err).__name__, "step": step,
                                 "pose_proposed": pose, "message": str(err), "time": time.time()})
        err._jaxus_logged = True  # noqa: SLF001 — the outer handler must not log it twice

    try:
        for step in range(len(records), n_total):
            pose = None
            try:
                t0 = time.perf_counter()
                pose, state_next = bo_.propose(state)
                t1 = time.perf_counter()
                obs = robot.move(pose)
                t2 = time.perf_counter()
                quality = float(scorer(obs.image, obs)) if obs.image is not None else float("nan")
                t3 = time.perf_counter()
            except (Exception, KeyboardInterrupt) as err:
                event(err, step, pose=pose)
                _retract_after(robot, err)
                raise
            # the image, the log line and the update are not interrupted halfway: a Ctrl-C or
            # SIGTERM that arrives here takes effect once the observation is on disk
            with _signals_deferred() as pending:
                image_rel = None
                if save_images and obs.image is not None:
                    image_rel = f"{IMAGE_DIR}/{step:04d}.png"
                    _write_image(out / image_rel, obs.image)
                rec = {"type": "obs", "step": step,
                       "phase": "design" if step < bo_.config.n_init else "bo",
                       "pose_proposed": pose, "pose_sent": obs.pose_sent,
                       "pose_achieved": obs.pose_achieved, "force": obs.force, "wrench": obs.wrench,
                       "quality": quality, "image": image_rel, "t_command": obs.t_command,
                       "t_observed": obs.t_observed, "info": obs.info,
                       "ms": {"propose": 1e3 * (t1 - t0), "move": 1e3 * (t2 - t1),
                              "score": 1e3 * (t3 - t2)}}
                t4 = time.perf_counter()
                runlog.append(log_path, rec)
                state = bo_.update(state_next, obs.pose_sent, quality)
                jax.block_until_ready(state.count)
                t5 = time.perf_counter()
                rec["ms"]["log+update"] = 1e3 * (t5 - t4)  # in memory only: the line is on disk
                records.append(runlog.jsonable(rec))
            rec = records[-1]
            if pending:
                err = KeyboardInterrupt(f"signal {pending[0]} after step {step}")
                event(err, step + 1)
                robot.retract()
                raise err
            if math.isfinite(quality) and (best is None or quality > _quality(best)):
                best = rec
            best_q = "–" if best is None else f"{_quality(best):.3f}"
            status(f"step {step + 1:2d}/{n_total} q {quality:.3f} best {best_q} | "
                   f"{_fmt_pose(obs.pose_sent)} | measured {obs.force:5.2f} N | propose "
                   f"{1e3 * (t1 - t0):.0f} ms move {1e3 * (t2 - t1):.0f} ms score "
                   f"{1e3 * (t3 - t2):.0f} ms")
    except (Exception, KeyboardInterrupt) as err:
        # a signal between two steps (after the deferred block, before the next move) or an error
        # of the status line: logged and the probe retracted like one inside a step
        if not getattr(err, "_jaxus_logged", False):
            event(err, len(records))
            _retract_after(robot, err)
        raise
    robot.retract()
    report = write_report(out, records, best)
    return ScanResult(records=records, best=best, out=out, log=log_path, report=report,
                      n_resumed=n_resumed)


def write_report(out, records: list[dict], best: dict | None) -> Path:
    """``report.md``, ``best.png`` (the best image) and ``best_so_far.png`` in ``out``."""
    out = Path(out)
    q = np.array([_quality(r) for r in records])
    finite = np.where(np.isfinite(q), q, -np.inf)
    best_so_far = np.maximum.accumulate(finite) if len(q) else q
    try:
        import matplotlib
    except ImportError:  # a dependency, but a bare benchmark machine may lack it: report without plot
        matplotlib = None
    if matplotlib is not None:
        _plot_best_so_far(out / "best_so_far.png", q, best_so_far)
    lines = ["# jaxus scan", "", f"- log: `{out / LOG_NAME}`", f"- evaluations: {len(records)}",
             f"- non-finite qualities (dropped frames): {int(np.sum(~np.isfinite(q)))}",
             f"- evaluations with q > 0.8: {int(np.sum(q > 0.8))}"]
    if best is not None:
        lines += [f"- best quality: {_quality(best):.4f} at evaluation {best['step'] + 1}",
                  "- best pose [x, y, f_z, roll, pitch, yaw]: "
                  f"{[round(float(v), 6) for v in best['pose_sent']]} (m, m, N, rad, rad, rad)",
                  f"- measured force there: {best['force']:.3f} N"]
        if best.get("image"):
            shutil.copyfile(out / best["image"], out / "best.png")
            lines += ["", "![best image](best.png)"]
    if matplotlib is not None:
        lines += ["", "![best so far](best_so_far.png)"]
    lines += [""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def _plot_best_so_far(path: Path, q: np.ndarray, best_so_far: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3))
    ax.plot(np.arange(1, len(q) + 1), q, "o", ms=3, color="0.6", label="quality")
    ax.plot(np.arange(1, len(q) + 1), np.where(np.isfinite(best_so_far), best_so_far, np.nan),
            color="C3", label="best so far")
    ax.axhline(0.8, ls=":", color="k", lw=0.8)
    ax.set(xlabel="evaluation", ylabel="q", ylim=(-0.05, 1.05))
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
