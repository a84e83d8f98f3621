"""jaxus.robot: the safety gate, the watchdog and force monitor, the run log, the online loop (against
bo.run), resume after a crash, and the compiled programs (no compilation between steps)."""

import json
import math
import time

import jax
import numpy as np
import pytest
from helpers import naive_allowed  # tests/, on the path via conftest.py
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxus import bo, objectives, space
from jaxus.robot import (
    ForceLimitExceeded,
    GatedRobot,
    Observation,
    RobotError,
    SafetyError,
    SafetyLimits,
    WatchdogTimeout,
    runlog,
)
from jaxus.robot.online import OnlineBO, ResumeMismatch, run_scan

LOW, HIGH = space.REGION.low, space.REGION.high
STEP = np.array([0.01, 0.01, 4.0, 0.1, 0.1, 0.2])


coord = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                  st.floats(-0.1, 0.1), st.floats(-1, 30))
wild_st = st.lists(coord, min_size=6, max_size=6)  # almost never allowed: six coordinates at once
inside_st = st.tuples(*[st.floats(float(a), float(b)) for a, b in zip(LOW, HIGH, strict=True)])
step_st = st.tuples(*[st.floats(-1.3 * s, 1.3 * s) for s in STEP])  # some steps too large


def _pose_near(prev):
    """Poses that exercise every rule: wild ones, ones inside region A, and steps from ``prev``."""
    base = np.array([0.0, 0.0, 10.0, 0.0, 0.0, 0.0]) if prev is None else np.asarray(prev)
    return st.one_of(wild_st, inside_st.map(list), step_st.map(lambda d: list(base + np.asarray(d))))


pose_prev_st = st.one_of(st.none(), inside_st).flatmap(
    lambda prev: st.tuples(_pose_near(prev), st.just(prev)))
pose_st = _pose_near(None)
_GATE = {"allowed": 0, "refused": 0, "step_refused": 0}  # the properties below are not vacuous


@settings(max_examples=300, deadline=None, derandomize=True)  # fixed examples: the count below
@given(pose_prev_st, st.booleans())
def test_gate_refuses_exactly_what_the_rules_forbid(pose_prev, with_step):
    pose, prev = pose_prev
    limits = SafetyLimits(max_step=STEP if with_step else None)
    ok = naive_allowed(pose, prev, limits)
    _GATE["allowed" if ok else "refused"] += 1
    _GATE["step_refused"] += (not ok) and naive_allowed(pose, None, limits)
    if ok:
        np.testing.assert_array_equal(limits.gate(pose, prev), np.asarray(pose, np.float64))
    else:
        with pytest.raises(SafetyError, match="refused"):
            limits.gate(pose, prev)


def test_the_gate_property_saw_every_rule():
    """The property above is not vacuous: allowed poses, refused ones, and poses refused only for
    their step from the previous pose all occurred."""
    if not sum(_GATE.values()):
        pytest.skip("runs after test_gate_refuses_exactly_what_the_rules_forbid in the same session")
    assert min(_GATE.values()) >= 10, _GATE


@settings(max_examples=300, deadline=None)
@given(pose_prev_st)
def test_clamp_projects_finite_poses_onto_the_allowed_box(pose_prev):
    pose, prev = pose_prev
    limits = SafetyLimits(max_step=STEP, clamp=True)
    if not all(math.isfinite(v) for v in pose):
        with pytest.raises(SafetyError, match="not finite"):
            limits.gate(pose, prev)
        return
    out = limits.gate(pose, prev)
    assert naive_allowed(out, prev, limits)
    # the nearest allowed pose, axis by axis (the allowed set is a box)
    for i in range(6):
        lo, hi = LOW[i], HIGH[i]
        if prev is not None:
            lo, hi = max(lo, prev[i] - STEP[i]), min(hi, prev[i] + STEP[i])
        assert out[i] == pytest.approx(min(max(pose[i], lo), hi), abs=1e-12)


def test_refusal_names_the_coordinate_and_the_allowed_range():
    limits = SafetyLimits(max_step=STEP)
    with pytest.raises(SafetyError) as e:
        limits.gate([0.0, 0.0, 25.0, 0.0, 0.0, 0.0])
    assert "f_z=25.0" in str(e.value) and "(0, 20]" in str(e.value)
    with pytest.raises(SafetyError) as e:
        limits.gate([0.0, 0.5, 10.0, 0.0, 0.0, 0.0])
    assert "y=0.5" in str(e.value) and "[-0.02, 0.02] m" in str(e.value)
    with pytest.raises(SafetyError, match="x would change by -0.03"):
        limits.gate([0.0, 0.0, 10.0, 0.0, 0.0, 0.0], [0.03, 0.0, 10.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="max_force"):
        SafetyLimits(max_force=25.0)


class RecordingRobot(GatedRobot):
    """A robot whose hardware is a list: what reached it, and a quality from Hartmann-6."""

    def __init__(self, limits=None, watchdog_s=5.0, faults=None, delay=0.0, objective=None):
        super().__init__(limits, watchdog_s)
        self.received, self.retracts, self.faults, self.delay = [], 0, dict(faults or {}), delay
        self.objective = objective or (lambda p: 0.0)

    def _move(self, pose):
        index = len(self.received)
        self.received.append(pose.copy())
        fault = self.faults.get(index)
        if fault == "error":
            raise ConnectionError("link lost")
        if fault == "timeout":
            time.sleep(self.delay)
        q = float(self.objective(pose))
        force = 30.0 if fault == "force_spike" else float(pose[2])
        image = None if fault == "drop" else np.zeros((2, 2), np.float32)
        return Observation(image=image, force=force, wrench=np.zeros(6), pose_sent=pose.copy(),
                           pose_achieved=pose.copy(), t_command=time.time(), t_observed=time.time(),
                           info={"q": q})

    def retract(self):
        self.retracts += 1


def info_scorer(image, obs):
    return obs.info["q"]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(pose_st, min_size=1, max_size=8), st.booleans())
def test_nothing_outside_the_limits_reaches_the_robot(poses, clamp):
    limits = SafetyLimits(max_step=STEP, clamp=clamp)
    robot = RecordingRobot(limits)
    for p in poses:
        try:
            robot.move(p)
        except SafetyError:
            pass
    prev = None
    for sent in robot.received:
        assert naive_allowed(sent, prev, limits)
        prev = sent
    robot.close()


def test_watchdog_force_spike_and_errors_retract_and_raise():
    robot = RecordingRobot(watchdog_s=0.3, faults={0: "timeout", 1: "force_spike", 2: "error"},
                           delay=2.0)
    pose = [0.0, 0.0, 10.0, 0.0, 0.0, 0.0]
    t0 = time.monotonic()
    with pytest.raises(WatchdogTimeout, match="0.3 s"):
        robot.move(pose)
    assert time.monotonic() - t0 < 1.5 and robot.retracts == 1
    time.sleep(2.0)  # let the stalled move finish before the next one uses the worker
    with pytest.raises(ForceLimitExceeded, match="30 N exceeds the limit of 20 N"):
        robot.move(pose)
    assert robot.retracts == 2
    with pytest.raises(RobotError, match="ConnectionError: link lost"):
        robot.move(pose)
    assert robot.retracts == 3
    obs = robot.move(pose)  # the fourth move is healthy
    assert obs.force == 10.0 and robot.retracts == 3
    robot.close()


# -- run log ----------------------------------------------------------------------------------------


def test_runlog_round_trip_and_truncated_last_line(tmp_path):
    path = tmp_path / "log.jsonl"
    runlog.create(path, {"seed": 1})
    runlog.append(path, {"type": "obs", "step": 0, "quality": float("nan"), "pose": np.arange(3.0)})
    runlog.append(path, {"type": "obs", "step": 1, "quality": 0.25})
    with pytest.raises(runlog.RunLogError, match="already holds a run"):
        runlog.create(path, {"seed": 1})
    good = path.read_bytes()
    with open(path, "ab") as f:
        f.write(b'{"type": "obs", "step": 2, "qual')  # killed mid-write
    with pytest.warns(UserWarning, match="truncated last line"):
        header, records = runlog.read(path)
    assert header == {"type": "header", "seed": 1}
    assert [r["step"] for r in records] == [0, 1] and records[0]["quality"] is None
    assert records[0]["pose"] == [0.0, 1.0, 2.0]
    assert path.read_bytes() == good  # cut back to the last whole line
    with open(path, "ab") as f:
        f.write(b'{"type":"obs","step":2}')  # whole object, newline not yet written
    _, records = runlog.read(path)
    assert records[-1]["step"] == 2 and path.read_bytes().endswith(b"}\n")
    lines = path.read_bytes().split(b"\n")
    lines[1] = b"{broken"
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(runlog.RunLogError, match="line 2 is not valid JSON"):
        runlog.read(path)


# -- the online loop ----------------------------------------------------------------------------------

SMALL = dict(n_steps=6, n_init=4, n_candidates=64, n_starts=2, ascent_steps=5)
N_TOTAL = SMALL["n_init"] + SMALL["n_steps"]
VOLATILE = ("t_command", "t_observed", "ms")


def _stable(records):
    return [{k: v for k, v in r.items() if k not in VOLATILE} for r in records]


@pytest.fixture(scope="module")
def online64():
    """The compiled float64 BO of the loop tests, with a NumPy Hartmann-6 "robot" objective (the
    robot's move runs in a worker thread, where jax.enable_x64's thread-local context is off)."""
    with jax.enable_x64(True):
        bo_ = OnlineBO(bo.BOConfig(**SMALL, dtype="float64"))
    bo_.hartmann = hartmann6_numpy
    yield bo_


def hartmann6_numpy(pose):
    u = (np.asarray(pose, np.float64) - LOW) / (HIGH - LOW)
    inner = np.sum(objectives._A * (u - objectives._P) ** 2, axis=-1)
    return float(np.sum(objectives._ALPHA * np.exp(-inner)) / objectives.HARTMANN6_MAX)


def hartmann_robot(bo_, **kw):
    return RecordingRobot(objective=bo_.hartmann, **kw)


def test_online_loop_matches_bo_run_and_compiles_nothing(tmp_path, online64):
    """run_scan over the compiled propose/update proposes what bo.run proposes (float64: two compiled
    programs), and nothing is traced or compiled once the loop runs."""
    with jax.enable_x64(True):
        key = jax.random.PRNGKey(3)
        ref = jax.jit(lambda k: bo.run(k, objectives.hartmann6_quality, online64.config))(key)
        robot = hartmann_robot(online64)
        events = []
        jax.monitoring.register_event_duration_secs_listener(
            lambda name, secs, **kw: events.append(name))
        before = len(events)
        res = run_scan(robot, online64, info_scorer, tmp_path / "run", seed=3, save_images=False,
                       status=lambda s: None)
        during = [e for e in events[before:] if "compile" in e or "trace" in e]
    assert during == []
    poses = np.array([r["pose_proposed"] for r in res.records])
    np.testing.assert_allclose(poses, np.asarray(ref.poses), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose([r["quality"] for r in res.records], np.asarray(ref.qualities), rtol=1e-6)
    assert robot.retracts == 1  # at the end
    assert (tmp_path / "run" / "report.md").is_file() and (tmp_path / "run" / "best_so_far.png").is_file()


def test_crash_and_resume_continues_with_the_same_proposals(tmp_path, online64):
    with jax.enable_x64(True):
        full = run_scan(hartmann_robot(online64), online64, info_scorer, tmp_path / "a", seed=5,
                        save_images=False, status=lambda s: None)
        crashing = hartmann_robot(online64, faults={6: "error"})
        with pytest.raises(RobotError):
            run_scan(crashing, online64, info_scorer, tmp_path / "b", seed=5, save_images=False,
                     status=lambda s: None)
        _, logged = runlog.read(tmp_path / "b" / "log.jsonl")
        assert [r["type"] for r in logged] == ["obs"] * 6 + ["event"]
        assert logged[-1]["kind"] == "RobotError"
        with open(tmp_path / "b" / "log.jsonl", "ab") as f:
            f.write(b'{"type":"obs","step":6,"pose_')  # and the process died mid-line
        with pytest.warns(UserWarning, match="truncated"):
            resumed = run_scan(hartmann_robot(online64), online64, info_scorer, tmp_path / "b", seed=5,
                               resume=True, save_images=False, status=lambda s: None)
        assert resumed.n_resumed == 6
        assert _stable(resumed.records) == _stable(runlog.read(tmp_path / "a" / "log.jsonl")[1])
        assert _stable(runlog.read(tmp_path / "b" / "log.jsonl")[1][-N_TOTAL + 6:]) == \
            _stable(full.records)[6:]
        with pytest.raises(ResumeMismatch, match="seed: logged 5, now 6"):
            run_scan(hartmann_robot(online64), online64, info_scorer, tmp_path / "b", seed=6, resume=True,
                     save_images=False, status=lambda s: None)
        with pytest.raises(runlog.RunLogError, match="already holds a run"):
            run_scan(hartmann_robot(online64), online64, info_scorer, tmp_path / "b", seed=5,
                     save_images=False, status=lambda s: None)


def test_interrupt_between_steps_is_logged_and_retracts(tmp_path, online64):
    # a Ctrl-C (or SIGTERM, which `jaxus scan` turns into one) that lands after an observation is
    # on disk and before the next move — here while the status line of step 3 is printed — is
    # logged as the last line and retracts the probe, as one during a move does
    def status(line):
        if line.startswith("step  3/"):
            raise KeyboardInterrupt("between steps")

    with jax.enable_x64(True):
        robot = hartmann_robot(online64)
        with pytest.raises(KeyboardInterrupt, match="between steps"):
            run_scan(robot, online64, info_scorer, tmp_path / "i", seed=5, save_images=False,
                     status=status)
    _, logged = runlog.read(tmp_path / "i" / "log.jsonl")
    assert [r["type"] for r in logged] == ["obs"] * 3 + ["event"]
    assert logged[-1]["kind"] == "KeyboardInterrupt" and logged[-1]["step"] == 3
    assert robot.retracts == 1


def test_dropped_frame_is_logged_and_kept_out_of_the_gp(tmp_path, online64):
    with jax.enable_x64(True):
        res = run_scan(hartmann_robot(online64, faults={2: "drop"}), online64, info_scorer, tmp_path / "c",
                       seed=1, save_images=False, status=lambda s: None)
        state = online64.init(1)
        for r in res.records:  # the GP data of the run, rebuilt independently of run_scan
            _, state = online64.propose(state)
            state = online64.update(state, r["pose_sent"], np.nan if r["quality"] is None else r["quality"])
    assert res.records[2]["quality"] is None and res.records[2]["image"] is None
    assert int(state.n_nonfinite) == 1 and not bool(state.data.mask[2])
    assert int(np.sum(state.data.mask)) == N_TOTAL - 1


def test_online_bo_refuses_other_shapes(online64):
    with jax.enable_x64(True):
        state = online64.init(0)
        with pytest.raises((TypeError, ValueError)):
            online64.update(state, np.zeros(5), 0.5)


def test_sim_robot_reports_the_commanded_force_and_faults():
    from jaxus.phantom import ScanConfig
    from jaxus.robot.sim import SimRobot

    robot = SimRobot("P0", ScanConfig(image_size=(16, 16)), watchdog_s=5.0,
                     faults={1: "drop", 2: "force_spike"}, force_noise_sd=0.0)
    obs = robot.move([0.0, 0.0, 12.0, 0.05, 0.0, 0.1])
    # the equilibrium settle holds the commanded force (within 0.14 %, docs/phantom.md)
    assert obs.force == pytest.approx(12.0, rel=2e-3) and obs.image.shape == (16, 16)
    assert 0.0 <= obs.image.min() and obs.image.max() <= 1.0 and not robot.retracted
    assert robot.move([0.0, 0.0, 12.0, 0.05, 0.0, 0.1]).image is None
    with pytest.raises(ForceLimitExceeded):
        robot.move([0.0, 0.0, 12.0, 0.05, 0.0, 0.1])
    assert robot.retracted
    with pytest.raises(SafetyError):
        robot.move([0.0, 0.0, float("nan"), 0.0, 0.0, 0.0])
    assert robot.n_moves == 3  # the refused pose never reached the simulator
    robot.close()


def test_header_records_settings(tmp_path, online64):
    with jax.enable_x64(True):
        run_scan(hartmann_robot(online64), online64, info_scorer, tmp_path / "d", seed=2, save_images=False,
                 header={"robot": "test"}, status=lambda s: None)
    header = json.loads((tmp_path / "d" / "log.jsonl").read_text().splitlines()[0])
    assert header["robot"] == "test" and header["n_steps"] == SMALL["n_steps"] and header["seed"] == 2
