"""The Sawyer adapter end to end: a real ROS 1 master, a simulated Sawyer node (a subprocess serving
the robot's topics and IK service, backed by SimRobot's physics, recording what it receives) and
`SawyerRobot` in this process. Plus the message classes' md5 sums and wire format, the scan-frame
geometry against independent references, and the config file.

The node compiles SimRobot once (16×16 images) while the pure tests run; one node per module. The
killed-master test stops the module's master, so it runs last.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxus import space
from jaxus.robot import ForceLimitExceeded, RobotError, SafetyError, SafetyLimits, frames
from jaxus.robot.sawyer import SawyerConfig, SawyerRobot, load_config

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning:rospy")  # Debian rospy 1.15
try:
    import genpy  # noqa: F401
    import rospy
except ImportError:  # CI installs ROS (.ci/ros-deps.sh) and sets JAXUS_REQUIRE_ROS=1: fail there, never skip
    if os.environ.get("JAXUS_REQUIRE_ROS") or os.environ.get("CI"):
        raise
    pytest.skip("ROS 1 (rospy, genpy) not importable: run `bash .ci/ros-deps.sh`", allow_module_level=True)

import ros_helpers  # noqa: E402  (tests/, on the path via conftest.py)
from helpers import naive_allowed  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NODE = ROOT / "tests" / "sim_sawyer_node.py"
IMAGE_TOPIC = "/jaxus_test/image"
MAX_STEP = (0.03, 0.015, 6.0, 0.15, 0.15, 0.3)
CONFIG = f"""
[ros]
node_name = "jaxus_test"
state_timeout_s = 1.0
connect_timeout_s = 30
master_check_s = 0.2

[scan_frame]   # 45° about the base z, 10 cm above the base, 65 cm in front
position = [0.65, 0.05, 0.10]
quaternion_xyzw = [0.0, 0.0, 0.3826834323650898, 0.9238795325112867]

[probe]
tool_position = [0.0, 0.0, 0.12]
tool_quaternion_xyzw = [0.0, 0.0, 0.0, 1.0]

[motion]
approach_height = 0.02
retract_height = 0.04
speed = 0.25
angular_speed = 2.5
waypoint_step = 0.01
waypoint_angle = 0.1
settle_hold_s = 0.1
settle_timeout_s = 8.0
motion_timeout_s = 5.0

[capture]
ros_topic = "{IMAGE_TOPIC}"
timeout_s = 3.0
image_size = [16, 16]
"""


# -- message classes -------------------------------------------------------------------------
def test_generated_messages_have_the_robots_md5_sums(tmp_path, monkeypatch):
    """Generate from the shipped definitions into an empty cache, import the result in a fresh
    process and compare the md5 sums with the robot's (intera_common 5.3.0)."""
    from jaxus.robot import intera

    monkeypatch.setattr(intera, "_cache_root", lambda: tmp_path / "cache")
    root = intera._generated_root()
    assert root.is_relative_to(tmp_path) and (root / "intera_core_msgs" / "srv" / "__init__.py").is_file()
    code = (f"import sys; sys.path.insert(0, {str(root)!r}); import json; "
            "import intera_core_msgs.msg as m, intera_core_msgs.srv as s; "
            "print(json.dumps({'source': m.__file__, 'EndpointState': m.EndpointState._md5sum, "
            "'InteractionControlCommand': m.InteractionControlCommand._md5sum, "
            "'JointCommand': m.JointCommand._md5sum, 'SolvePositionIK': s.SolvePositionIK._md5sum, "
            "'SolvePositionIKRequest': s.SolvePositionIKRequest._md5sum, "
            "'types': [m.EndpointState._type, s.SolvePositionIK._type]}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["source"].startswith(str(root))
    assert got["EndpointState"] == "ec04f0f9bc02b3e335181c07d68c2c98"
    assert got["InteractionControlCommand"] == "762b5d197d5d786f83741af7fe6261a6"
    assert got["JointCommand"] == "c8c85922d297da6209a089a906207e5d"
    # b09dd99695bb18639bfea7c92d0a89ca (issue 10's number for SolvePositionIK) is the md5 of the
    # service's *request*; the service md5 that rospy exchanges is that of request + response.
    assert got["SolvePositionIKRequest"] == "b09dd99695bb18639bfea7c92d0a89ca"
    assert got["SolvePositionIK"] == "7ae4607244c30c6c631f3693cd280e45"
    assert got["types"] == ["intera_core_msgs/EndpointState", "intera_core_msgs/SolvePositionIK"]


def test_intera_5_5_definitions_give_5_5s_ik_service(tmp_path):
    """``intera_version = "5.5"``: the same three messages, intera_common 5.5's SolvePositionIK (a
    user_seed_indices field; its md5 as genpy computes it from that file)."""
    from jaxus.robot import intera

    root = tmp_path / "gen"
    intera.generate(root, "5.5")
    code = (f"import sys; sys.path.insert(0, {str(root)!r}); import json; "
            "import intera_core_msgs.msg as m, intera_core_msgs.srv as s; "
            "print(json.dumps([m.EndpointState._md5sum, m.JointCommand._md5sum, "
            "s.SolvePositionIK._md5sum, s.SolvePositionIKRequest._md5sum, "
            "'user_seed_indices' in s.SolvePositionIKRequest.__slots__]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got == ["ec04f0f9bc02b3e335181c07d68c2c98", "c8c85922d297da6209a089a906207e5d",
                   intera.MD5_5_5["SolvePositionIK"], intera.MD5_5_5["SolvePositionIKRequest"], True]
    with pytest.raises(ValueError, match="unknown Intera version '6.0'"):
        intera.generate(root, "6.0")


def test_joint_command_wire_format_matches_a_hand_packed_message():
    from jaxus.robot.intera import load

    m = load(prefer_installed=False)
    cmd = m.JointCommand(mode=m.JointCommand.POSITION_MODE, names=["right_j0", "right_j1"],
                         position=[0.5, -1.25])
    cmd.header.seq, cmd.header.stamp.secs, cmd.header.stamp.nsecs = 7, 11, 13
    import io

    buf = io.BytesIO()
    cmd.serialize(buf)
    names = b"".join(struct.pack("<I", len(n)) + n for n in (b"right_j0", b"right_j1"))
    want = (struct.pack("<IIII", 7, 11, 13, 0) + struct.pack("<i", 1) + struct.pack("<I", 2) + names
            + struct.pack("<I2d", 2, 0.5, -1.25) + struct.pack("<III", 0, 0, 0))
    assert buf.getvalue() == want
    assert m.JointCommand.POSITION_MODE == 1
    assert (m.InteractionControlCommand.IMPEDANCE_MODE, m.InteractionControlCommand.FORCE_MODE) == (1, 2)


def test_ros_image_conversion_handles_encodings_and_padding():
    from sensor_msgs.msg import Image

    from jaxus.robot.sawyer import _image_to_array

    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (3, 4, 3), dtype=np.uint8)
    pad = np.zeros((3, 2), np.uint8)  # row padding: step > width * channels
    rgb_rows = np.concatenate([bgr[:, :, ::-1].reshape(3, 12), pad], axis=1)
    m = Image(height=3, width=4, encoding="rgb8", step=14, data=rgb_rows.tobytes())
    np.testing.assert_array_equal(_image_to_array(m), bgr)
    m16 = rng.integers(0, 65536, (2, 3), dtype=np.uint16)
    m = Image(height=2, width=3, encoding="mono16", is_bigendian=1, step=6, data=m16.astype(">u2").tobytes())
    np.testing.assert_array_equal(_image_to_array(m), m16)
    with pytest.raises(Exception, match="encoding 'yuv422' not supported"):
        _image_to_array(Image(height=1, width=1, encoding="yuv422", step=2, data=b"\0\0"))


# -- geometry --------------------------------------------------------------------------------
def test_rotation_and_quaternion_match_the_phantoms_convention():
    from jaxus.phantom.contact import quaternion, rotation

    rng = np.random.default_rng(1)
    for rpy in rng.uniform(-1.2, 1.2, (20, 3)):
        r = frames.rotation(*rpy)
        np.testing.assert_allclose(r, np.asarray(rotation(*rpy)), atol=1e-6)
        wxyz = np.asarray(quaternion(*rpy), np.float64)
        q = frames.matrix_to_quat(r)
        np.testing.assert_allclose(q * np.sign(q @ np.r_[wxyz[1:], wxyz[0]]), np.r_[wxyz[1:], wxyz[0]],
                                   atol=1e-6)
        np.testing.assert_allclose(frames.euler_from_rotation(r), rpy, atol=1e-9)


def test_scan_frame_hand_computed_case():
    """Scan frame turned 90° about the base z at (0.6, 0.1, 0.2); tool 12 cm along the endpoint z."""
    sf = frames.ScanFrame((0.6, 0.1, 0.2), (0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)),
                          tool_position=(0, 0, 0.12))
    p_bt, r_bt = sf.tool_pose(0.01, 0.02, 0.03, 0.0, 0.0, 0.0)
    np.testing.assert_allclose(p_bt, [0.6 - 0.02, 0.1 + 0.01, 0.23], atol=1e-12)
    np.testing.assert_allclose(r_bt[:, 2], [0, 0, -1], atol=1e-12)  # the probe axis points down
    np.testing.assert_allclose(r_bt[:, 0], [0, 1, 0], atol=1e-12)  # lateral = the scan frame's x
    p_be, q_be = sf.endpoint_pose(0.01, 0.02, 0.03, 0.0, 0.0, 0.0)
    np.testing.assert_allclose(p_be, [0.58, 0.11, 0.35], atol=1e-12)  # the flange 12 cm above the tip
    # pitch tilts the probe in the imaging plane: the probe axis leans along -lateral for pitch > 0
    _, r = sf.tool_pose(0, 0, 0, 0.0, 0.3, 0.0)
    np.testing.assert_allclose(r[:, 2], [0, -math.sin(0.3), -math.cos(0.3)], atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6),
       st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1),
       st.lists(st.floats(-0.2, 0.2), min_size=3, max_size=3))
def test_scan_frame_round_trip(pose, q, tool):
    sf = frames.ScanFrame((0.5, -0.2, 0.1), q, tool_position=tool, tool_quaternion_xyzw=(0.1, 0.2, 0.3, 0.9))
    x, y, h, roll, pitch, yaw = np.asarray(pose) * [0.1, 0.1, 0.1, 1.2, 1.2, 3.0]
    p, qe = sf.endpoint_pose(x, y, h, roll, pitch, yaw)
    np.testing.assert_allclose(sf.scan_from_endpoint(p, qe), [x, y, h, roll, pitch, yaw], atol=1e-9)


# -- config ----------------------------------------------------------------------------------
def test_config_errors_name_the_key(tmp_path):
    def cfg(text):
        p = tmp_path / "c.toml"
        p.write_text(text)
        return load_config(p)

    base = "[scan_frame]\nposition = [0, 0, 0]\nquaternion_xyzw = [0, 0, 0, 1]\n"
    assert isinstance(cfg(base), SawyerConfig)
    with pytest.raises(ValueError, match=r"\[motion\]: unknown key\(s\) \['approch_height'\]"):
        cfg(base + "[motion]\napproch_height = 0.02\n")
    with pytest.raises(ValueError, match=r"unknown table\(s\) \['robot'\]"):
        cfg(base + "[robot]\nx = 1\n")
    with pytest.raises(ValueError, match=r"\[scan_frame\] is required"):
        cfg("[ros]\nnode_name = 'a'\n")
    with pytest.raises(ValueError, match="quaternion needs 4 finite values"):
        cfg("[scan_frame]\nposition = [0, 0, 0]\nquaternion_xyzw = [0, 0, 0, 0]\n")
    with pytest.raises(ValueError, match=r"\[capture\].*unknown keys \['devise'\]"):
        cfg(base + "[capture]\ndevise = 0\n")
    with pytest.raises(ValueError, match="retract_height"):
        cfg(base + "[motion]\nretract_height = 0.01\n")
    with pytest.raises(ValueError, match="image_size must be"):
        cfg(base + "[capture]\nfolder = '.'\nimage_size = [2, 2]\n")
    with pytest.raises(ValueError, match="force_sign"):
        cfg(base + "[probe]\nforce_sign = 2\n")


def test_images_are_resized_by_area_averaging():
    from jaxus.robot.sawyer import fit_image

    img = np.random.default_rng(2).random((32, 48)).astype(np.float32)
    np.testing.assert_allclose(fit_image(img, (16, 24)), img.reshape(16, 2, 24, 2).mean((1, 3)), atol=1e-6)
    assert fit_image(img, (32, 48)) is img or np.array_equal(fit_image(img, (32, 48)), img)


def test_example_config_loads():
    c = load_config(ROOT / "docs" / "sawyer.example.toml")
    assert c.probe.endpoint == "right_hand" and c.capture is not None and c.image_size == (224, 224)


# -- the node --------------------------------------------------------------------------------
class Node:
    def __init__(self, tmp: Path):
        self.tmp = tmp
        (tmp / "log").mkdir()
        self.master = ros_helpers.RosMaster(log_dir=str(tmp / "log"))
        self.config = tmp / "sawyer.toml"
        self.config.write_text(CONFIG)
        self.record = tmp / "rx.jsonl"
        env = ros_helpers.ros_env(self.master.uri)
        env["ROS_LOG_DIR"] = str(tmp / "log")
        env["JAX_PLATFORMS"] = "cpu"
        self.log = open(tmp / "node.log", "w")
        self.proc = subprocess.Popen(
            [sys.executable, str(NODE), "--config", str(self.config), "--record", str(self.record),
             "--image-size", "16", "--image-topic", IMAGE_TOPIC], env=env, stdout=self.log,
            stderr=subprocess.STDOUT, start_new_session=True)
        self.robot = None

    def wait_ready(self, timeout=240.0):
        deadline = time.monotonic() + timeout
        while "READY" not in (self.tmp / "node.log").read_text():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("simulated Sawyer did not start:\n" + (self.tmp / "node.log").read_text())
            time.sleep(0.2)

    def records(self, since=0.0, kind=None):
        out = []
        for line in self.record.read_text().splitlines():
            d = json.loads(line)
            if d["t"] >= since and (kind is None or d["kind"] == kind):
                out.append(d)
        return out

    def stop(self):
        if self.robot is not None:
            self.robot.close()
        ros_helpers.terminate(self.proc)
        self.master.stop()
        self.log.close()


@pytest.fixture(scope="module", autouse=True)
def node(tmp_path_factory):
    """Master + simulated Sawyer, started at the module's first test (the node compiles while the
    pure tests run)."""
    n = Node(tmp_path_factory.mktemp("sawyer"))
    yield n
    n.stop()


@pytest.fixture(scope="module")
def robot(node):
    """The adapter in this process (rospy.init_node: once per process). Afterwards rospy is shut
    down and what it changed (environment, root logger) restored for the other test modules."""
    import logging

    node.wait_ready()
    keys = ("ROS_MASTER_URI", "ROS_IP", "ROS_LOG_DIR", "ROS_LOG_FILENAME")
    env = {k: os.environ.get(k) for k in keys}
    root = logging.getLogger()
    level, handlers = root.level, list(root.handlers)
    os.environ.update(ROS_MASTER_URI=node.master.uri, ROS_IP="127.0.0.1", ROS_LOG_DIR=str(node.tmp / "log"))
    limits = SafetyLimits(max_step=MAX_STEP)
    node.robot = SawyerRobot.from_config(node.config, limits=limits, watchdog_s=60.0)
    yield node.robot
    node.robot.close()
    rospy.signal_shutdown("jaxus tests done")
    for h in list(root.handlers):
        if h not in handlers:
            root.removeHandler(h)
            h.close()
    for h in handlers:
        if h not in root.handlers:
            root.addHandler(h)
    root.setLevel(level)
    for k, v in env.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def _close(a, b, tol):
    return np.all(np.abs(np.asarray(a, float) - np.asarray(b, float)) <= tol)


def test_move_reaches_the_node_with_force_on_z_only(robot, node):
    assert robot.msgs.JointCommand._md5sum == "c8c85922d297da6209a089a906207e5d"
    assert robot.image_shape == (16, 16)
    t0 = time.time()
    poses = [np.array([0.0, 0.0, 10.0, 0.0, 0.0, 0.0]), np.array([0.02, -0.01, 14.0, 0.1, -0.1, 0.2])]
    for pose in poses:
        t_move = time.time()
        obs = robot.move(pose)
        ic = node.records(t_move, "interaction")
        on = [d for d in ic if d["active"]]
        assert on, "no interaction-control command reached the node"
        assert on[-1]["mode"] == [1, 1, 2, 1, 1, 1]  # FORCE on the tool z only, IMPEDANCE elsewhere
        assert on[-1]["force_command"] == [0.0, 0.0, float(pose[2]), 0.0, 0.0, 0.0]
        assert on[-1]["in_endpoint_frame"] and on[-1]["endpoint_name"] == "right_hand"
        assert on[-1]["frame"] == [0.0, 0.0, 0.12, 0.0, 0.0, 0.0, 1.0]
        assert on[-1]["md5"] == "762b5d197d5d786f83741af7fe6261a6"
        phys = node.records(t_move, "physics")
        assert len(phys) == 1 and _close(phys[0]["pose"], pose, 1e-5)  # the node settled where we asked
        # the image is the node's rendering at that pose, the force its physics' reading
        img_u8 = np.round(obs.image * 255).astype(np.uint8)
        import hashlib

        assert hashlib.sha256(img_u8.tobytes()).hexdigest() == phys[0]["image_sha"]
        assert obs.image.std() > 0.01
        assert abs(obs.force - phys[0]["force"]) < 1e-6 and abs(obs.force - pose[2]) < 1.0
        np.testing.assert_allclose(obs.wrench, [0, 0, obs.force, 0, 0, 0], atol=1e-6)
        assert _close(obs.pose_achieved[[0, 1, 3, 4, 5]], pose[[0, 1, 3, 4, 5]], 1e-4)
        assert obs.pose_achieved[2] == obs.force and obs.info["height_m"] < 0  # indented
        assert obs.t_command <= obs.t_observed
        # the approach passed above the target, at the approach height
        ik = [s for d in node.records(t_move, "ik") for s in d["scan"]]
        assert any(_close(s, [pose[0], pose[1], 0.02, *pose[3:]], 1e-6) for s in ik)
        for d in node.records(t_move, "ik"):
            assert d["md5"] == "b09dd99695bb18639bfea7c92d0a89ca"
            assert d["tip_names"] == ["right_hand"] * len(d["poses"]) and d["seed_mode"] == 0
            assert d["n_seeds"] == len(d["poses"])  # seeded with the current joints
    jc = node.records(t0, "joint_command")
    assert jc and all(d["mode"] == 1 and d["md5"] == "c8c85922d297da6209a089a906207e5d" for d in jc)
    assert node.records(0, "speed_ratio")[0]["value"] == 0.2


_region = st.tuples(*[st.floats(float(lo), float(hi)) for lo, hi in zip(space.REGION.low, space.REGION.high,
                                                                          strict=True)])
_wild = st.tuples(*[st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-100, 100))
                    for _ in range(6)])
_near = st.tuples(*[st.floats(-1.3 * s, 1.3 * s) for s in MAX_STEP])  # steps, some too large
_ok = st.tuples(*[st.floats(-0.9 * s, 0.9 * s) for s in MAX_STEP])  # allowed steps
_SENT = []


@settings(max_examples=16, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(st.one_of(_region, _wild, _near.map(lambda d: ("step", d)), _ok.map(lambda d: ("step", d)),
                 _ok.map(lambda d: ("step", d)), st.floats(20.0, 1e6).map(lambda f: (0.0, 0.0, f, 0, 0, 0))))
def test_nothing_outside_the_limits_is_published(robot, node, proposal):
    if proposal[0] == "step":  # a step from the last pose sent, up to twice the allowed one
        prev = robot.last_sent if robot.last_sent is not None else np.array([0.0, 0.0, 10.0, 0, 0, 0])
        proposal = prev + np.asarray(proposal[1])
    prev = None if robot.last_sent is None else robot.last_sent.copy()
    t0 = time.time()
    h_start = robot.measured(robot._state[1])[0][2]
    expected_ok = naive_allowed(proposal, prev, robot.limits)  # the rules restated, not the gate's code
    try:
        robot.move(proposal)
        sent = True
    except SafetyError as err:
        sent = False
        assert "nothing sent" in str(err)
    assert sent == expected_ok
    time.sleep(0.05)  # let the node's record catch up
    low, high = np.asarray(robot.limits.low), np.asarray(robot.limits.high)
    for d in node.records(t0, "interaction"):
        assert d["mode"] in ([1, 1, 2, 1, 1, 1], [1] * 6)
        f = d["force_command"]
        assert f[:2] == [0.0, 0.0] and f[3:] == [0.0, 0.0, 0.0]
        assert (0 < f[2] <= robot.limits.max_force) if d["active"] else f[2] == 0.0
    descents = []
    for d in node.records(t0, "ik"):
        for s in d["scan"]:
            s = np.asarray(s)
            assert np.all(np.isfinite(s))
            assert np.all(s[[0, 1, 3, 4, 5]] >= low[[0, 1, 3, 4, 5]] - 1e-6), s
            assert np.all(s[[0, 1, 3, 4, 5]] <= high[[0, 1, 3, 4, 5]] + 1e-6), s
            assert -0.01 <= s[2] <= max(robot.config.motion.retract_height, h_start) + 1e-6, s
            if abs(s[2]) < 1e-9:
                descents.append(s)
    assert len(descents) == int(sent)
    _SENT.append(sent)
    if sent:
        on = [d for d in node.records(t0, "interaction") if d["active"]]
        pose = np.array([*descents[0][:2], on[-1]["force_command"][2], *descents[0][3:]])
        np.testing.assert_allclose(pose, proposal, atol=1e-6)
        if prev is not None:
            assert np.all(np.abs(pose - prev) <= np.asarray(MAX_STEP) + 1e-6)


def test_the_limits_test_sent_some_poses():
    """The property above is not vacuous: some proposals passed the gate and reached the node."""
    if not _SENT:
        pytest.skip("runs after test_nothing_outside_the_limits_is_published in the same session")
    assert sum(_SENT) >= 3 and not all(_SENT), _SENT


def _height_targets(node, since):
    """Scan-frame heights of the joint targets the node received (decoded by its fake kinematics)."""
    sf = load_config(node.config).frame
    out = []
    for d in node.records(since, "joint_command"):
        j = np.asarray(d["position"])
        sys.path.insert(0, str(NODE.parent))
        from sim_sawyer_node import rotvec_to_matrix

        ref = sf.endpoint_from_tool(*sf.tool_pose(0, 0, 0, 0, 0, 0))[1]
        out.append(sf.scan_pose(*sf.tool_from_endpoint(j[:3], ref @ rotvec_to_matrix(j[3:6])))[2])
    return np.asarray(out)


def _stall(on: bool):
    from std_srvs.srv import SetBool

    rospy.wait_for_service("/sim_sawyer/stall", timeout=5)
    rospy.ServiceProxy("/sim_sawyer/stall", SetBool)(on)


def _fresh_start(robot):
    """Forget the last pose sent (as after an error), so a test's first pose is not a step from the
    previous test's last one."""
    robot.last_sent = None


def test_stalled_node_makes_the_adapter_retract_and_raise(robot, node):
    _fresh_start(robot)
    robot.move([0.0, 0.0, 8.0, 0.0, 0.0, 0.0])  # in contact
    t0 = time.time()
    timer = threading.Timer(0.3, _stall, (True,))
    timer.start()
    try:
        with pytest.raises(RobotError, match="stopped publishing"):
            robot.move([0.01, 0.005, 9.0, 0.05, 0.0, 0.1])
        t_err = time.time()
    finally:
        timer.join()
        time.sleep(0.3)
        _stall(False)
    time.sleep(0.2)
    after = [d for d in node.records(t_err - 0.5, "interaction")]
    assert after and not after[-1]["active"]  # interaction control switched off
    h = _height_targets(node, t_err - 0.5)
    assert h.max() >= robot.config.motion.retract_height - 1e-6  # the lift was commanded
    assert node.records(t0, "stall")[0]["stalled"]


def test_measure_frame_reads_the_probe_pose(robot, node):
    """After a move to an untilted pose, the measured frame has its origin at the probe tip and its
    axes equal to the configured scan frame's; in it the current pose reads zero."""
    from jaxus.robot.sawyer import measure_scan_frame, scan_frame_toml

    _fresh_start(robot)
    obs = robot.move([0.01, -0.005, 6.0, 0.0, 0.0, 0.0])
    f = measure_scan_frame(robot.config)
    sf = robot.frame
    want_p = np.asarray(sf.position) + sf.R_BS @ [0.01, -0.005, obs.info["height_m"]]
    np.testing.assert_allclose(f.position, want_p, atol=1e-6)
    np.testing.assert_allclose(f.R_BS, sf.R_BS, atol=1e-6)
    c = SawyerConfig.from_dict({"scan_frame": {"position": list(f.position),
                                               "quaternion_xyzw": list(f.quaternion_xyzw)}})
    assert scan_frame_toml(f).startswith("[scan_frame]\nposition = [")
    st_msg = robot._state[1]
    p, q = st_msg.pose.position, st_msg.pose.orientation
    m = dataclasses.replace(c.frame, tool_position=sf.tool_position)
    np.testing.assert_allclose(m.scan_from_endpoint([p.x, p.y, p.z], [q.x, q.y, q.z, q.w]), 0, atol=1e-6)


def _spike(on: bool):
    from std_srvs.srv import SetBool

    rospy.wait_for_service("/sim_sawyer/spike", timeout=5)
    rospy.ServiceProxy("/sim_sawyer/spike", SetBool)(on)


def test_force_spike_during_a_move_retracts_and_raises(robot, node):
    _fresh_start(robot)
    _spike(True)
    t0 = time.time()
    try:
        with pytest.raises(ForceLimitExceeded, match="exceeds the limit of 20 N") as info:
            robot.move([0.0, 0.01, 10.0, 0.0, 0.0, 0.0])  # reads 35 N once in contact
        assert isinstance(info.value, RobotError)
    finally:
        _spike(False)
    time.sleep(0.3)
    ic = node.records(t0, "interaction")
    assert [d["active"] for d in ic][-1] is False and any(d["active"] for d in ic)
    assert _height_targets(node, t0)[-1] >= robot.config.motion.retract_height - 1e-6


def test_a_far_start_is_refused_before_any_motion(robot, node):
    _fresh_start(robot)
    robot.retract()
    old = robot.config
    robot.config = dataclasses.replace(old, motion=dataclasses.replace(old.motion,
                                                                       max_approach_distance=0.01))
    x_now = robot.measured(robot._state[1])[0][0]
    t0 = time.time()
    try:
        with pytest.raises(RobotError, match="max_approach_distance"):
            robot.move([0.04, 0.0, 8.0, 0.0, 0.0, 0.0])
    finally:
        robot.config = old
    time.sleep(0.2)
    # no approach or descent was solved or commanded: only the retract's hold/lift at the start pose
    assert not [d for d in node.records(t0, "interaction") if d["active"]]
    assert all(abs(s[0] - x_now) < 1e-4 for d in node.records(t0, "ik") for s in d["scan"])


def test_ctrl_c_during_a_move_retracts_and_raises(robot, node):
    _fresh_start(robot)
    robot.move([0.0, 0.0, 8.0, 0.0, 0.0, 0.0])
    t0 = time.time()
    # Ctrl-C as a terminal sends it, to the main thread (os.kill lets the kernel pick any thread
    # of this process, and a ROS thread that takes it does not wake the main thread's wait), with
    # Python's default handler whatever the test runner installed (CI once saw it not raise)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    timer = threading.Timer(0.25, signal.pthread_kill, (threading.main_thread().ident,
                                                        signal.SIGINT))
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):  # GatedRobot.move retracts, then re-raises it
            robot.move([-0.02, 0.0, 12.0, 0.0, 0.1, -0.2])  # lift + approach + descent: > 1 s
    finally:
        timer.join()
        signal.signal(signal.SIGINT, previous)
    time.sleep(0.3)
    ic = node.records(t0, "interaction")
    assert ic and not ic[-1]["active"]
    assert _height_targets(node, t0)[-1] >= robot.config.motion.retract_height - 1e-6
    assert robot.last_sent is None
    obs = robot.move([0.0, 0.0, 8.0, 0.0, 0.0, 0.0])  # the robot works again afterwards
    assert abs(obs.force - 8.0) < 1.0


def test_zz_killed_master_makes_the_adapter_retract_and_raise(robot, node):
    """Last: stops the module's master. The adapter pings the master during a move; the node still
    receives the retract over the existing peer-to-peer connections."""
    _fresh_start(robot)
    robot.move([0.0, 0.0, 8.0, 0.0, 0.0, 0.0])
    node.master.stop()
    t0 = time.time()
    with pytest.raises(RobotError, match="lost the ROS master"):
        robot.move([0.01, 0.0, 9.0, 0.0, 0.0, 0.0])
    time.sleep(0.3)
    ic = node.records(t0, "interaction")
    assert ic and not ic[-1]["active"]
    assert _height_targets(node, t0)[-1] >= robot.config.motion.retract_height - 1e-6
