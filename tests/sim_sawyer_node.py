"""A simulated Sawyer: a ROS 1 node serving the robot's own topics and IK service, backed by
`SimRobot`'s physics, recording everything it receives to a JSONL file. Run as a subprocess:

    python tests/sim_sawyer_node.py --config sawyer.toml --record rx.jsonl --ready ready.flag

Publishes ``/robot/limb/right/endpoint_state`` (EndpointState: pose, twist, wrench in the base
frame; the wrench is what the robot exerts, about the endpoint), ``/robot/joint_states`` and the
B-mode image (``sensor_msgs/Image`` mono8 on ``--image-topic``); subscribes to ``joint_command``
(POSITION_MODE), ``interaction_control_command`` and ``set_speed_ratio``; serves
``/ExternalTools/right/PositionKinematicsNode/IKService``; ``/sim_sawyer/stall`` (std_srvs/SetBool)
stops/resumes all publishing (a hung robot); ``/sim_sawyer/spike`` adds 25 N to the measured
contact force (a force spike).

Fake kinematics: the 7 "joints" encode the endpoint pose — position (3), the rotation vector of
``R_ref^T R_BE`` (3; ``R_ref`` = the endpoint orientation of the untilted probe) and 0 — so the
adapter, which treats joints as opaque, is exercised end to end. Motion follows the joint target
rate-limited (0.3 m/s, 3 rad/s). Under interaction control with FORCE mode on the tool z axis the
probe descends along the tool axis at 5 cm/s to the surface of the scan frame; in contact the
physics (`SimRobot`: MJX settle + B-mode) gives the indentation, the measured force and the image.
In position mode below the surface the gel pushes back with 5000 N/m (no physics image).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxus.robot import frames  # noqa: E402
from jaxus.robot.sawyer import load_config  # noqa: E402

GEL_STIFFNESS = 5000.0  # N/m, position mode below the surface
DESCENT_SPEED = 0.05  # m/s under force control before contact
MAX_SPEED, MAX_ANGULAR = 0.3, 3.0  # m/s, rad/s


def rotvec_to_matrix(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    th = float(np.linalg.norm(v))
    if th < 1e-12:
        return np.eye(3)
    k = v / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def matrix_to_rotvec(r) -> np.ndarray:
    r = np.asarray(r, np.float64)
    c = np.clip((np.trace(r) - 1) / 2, -1.0, 1.0)
    th = float(np.arccos(c))
    if th < 1e-9:
        return np.zeros(3)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if th > np.pi - 1e-6:  # near a half turn: from the symmetric part
        k = np.sqrt(np.maximum(np.diag(r) + 1, 0) / 2)
        k = k * np.where(w >= 0, 1, -1)
        return th * k / np.linalg.norm(k)
    return th * w / (2 * np.sin(th))


class SimSawyer:
    def __init__(self, args):
        import rospy
        from geometry_msgs.msg import Point, Pose, Quaternion, Twist, Vector3, Wrench
        from sensor_msgs.msg import Image, JointState
        from std_msgs.msg import Float64
        from std_srvs.srv import SetBool, SetBoolResponse

        from jaxus.phantom import ScanConfig
        from jaxus.robot.intera import load
        from jaxus.robot.sim import SimRobot

        self.rospy = rospy
        self.geo = (Pose, Point, Quaternion, Twist, Vector3, Wrench)
        cfg = load_config(args.config)
        self.msgs = load(version=cfg.ros.intera_version)
        self.frame, self.endpoint = cfg.frame, cfg.probe.endpoint
        limb = cfg.ros.limb
        self.names = [f"{limb}_j{i}" for i in range(7)]
        self.record_file = open(args.record, "a", buffering=1)
        self.rec_lock = threading.Lock()
        t0 = time.monotonic()
        self.sim = SimRobot(args.phantom, ScanConfig(image_size=(args.image_size, args.image_size)),
                            watchdog_s=None)
        self.compile_s = time.monotonic() - t0
        self.ref = self.frame.endpoint_from_tool(*self.frame.tool_pose(0, 0, 0, 0, 0, 0))[1]
        p, r = self.frame.endpoint_from_tool(*self.frame.tool_pose(0.0, 0.0, 0.08, 0, 0, 0))
        self.p, self.r = p, r  # current endpoint pose in the base
        self.target = (p.copy(), r.copy())
        self.ic = None
        self.force = 0.0
        self.image = None
        self.stalled = False
        self.physics_key = None
        self.physics_result = None  # (key, indentation, force, image uint8)
        self.physics_busy = False
        self.lock = threading.Lock()

        rospy.init_node("sim_sawyer", disable_signals=True)
        ns = f"/robot/limb/{limb}/"
        self.pub_state = rospy.Publisher(ns + "endpoint_state", self.msgs.EndpointState, queue_size=1)
        self.pub_joints = rospy.Publisher("/robot/joint_states", JointState, queue_size=1)
        self.pub_image = rospy.Publisher(args.image_topic, Image, queue_size=1)
        self.Image, self.JointState = Image, JointState
        rospy.Subscriber(ns + "joint_command", self.msgs.JointCommand, self.on_joint_command, queue_size=100)
        rospy.Subscriber(ns + "interaction_control_command", self.msgs.InteractionControlCommand,
                         self.on_interaction, queue_size=100)
        rospy.Subscriber(ns + "set_speed_ratio", Float64, self.on_speed, queue_size=10)
        rospy.Service(f"/ExternalTools/{limb}/PositionKinematicsNode/IKService", self.msgs.SolvePositionIK,
                      self.on_ik)

        def stall(req):
            self.stalled = bool(req.data)
            self.record({"kind": "stall", "stalled": self.stalled})
            return SetBoolResponse(success=True, message="stalled" if self.stalled else "running")

        rospy.Service("/sim_sawyer/stall", SetBool, stall)

        def spike(req):
            self.spike = 25.0 if req.data else 0.0
            self.record({"kind": "spike", "spike_n": self.spike})
            return SetBoolResponse(success=True, message=f"spike {self.spike} N")

        self.spike = 0.0
        rospy.Service("/sim_sawyer/spike", SetBool, spike)
        self.rate_hz = args.rate
        self.image_every = max(1, round(args.rate / args.image_rate))

    # -- kinematics --------------------------------------------------------------------------
    def encode(self, p, r):
        return [*map(float, p), *map(float, matrix_to_rotvec(self.ref.T @ r)), 0.0]

    def decode(self, j):
        j = np.asarray(j, np.float64)
        return j[:3].copy(), self.ref @ rotvec_to_matrix(j[3:6])

    def record(self, d):
        d = {"t": time.time(), **d}
        with self.rec_lock:
            self.record_file.write(json.dumps(d) + "\n")

    # -- callbacks ---------------------------------------------------------------------------
    def on_joint_command(self, msg):
        self.record({"kind": "joint_command", "mode": int(msg.mode), "names": list(msg.names),
                     "position": list(msg.position), "md5": msg._md5sum})
        if msg.mode != self.msgs.JointCommand.POSITION_MODE:
            return
        pos = dict(zip(msg.names, msg.position, strict=False))
        if all(n in pos for n in self.names):
            with self.lock:
                self.target = self.decode([pos[n] for n in self.names])

    def on_interaction(self, msg):
        f = msg.interaction_frame
        self.record({"kind": "interaction", "md5": msg._md5sum,
                     "active": bool(msg.interaction_control_active),
                     "mode": list(msg.interaction_control_mode), "force_command": list(msg.force_command),
                     "K_impedance": list(msg.K_impedance), "max_impedance": list(msg.max_impedance),
                     "in_endpoint_frame": bool(msg.in_endpoint_frame), "endpoint_name": msg.endpoint_name,
                     "frame": [f.position.x, f.position.y, f.position.z, f.orientation.x, f.orientation.y,
                               f.orientation.z, f.orientation.w]})
        with self.lock:
            self.ic = msg

    def on_speed(self, msg):
        self.record({"kind": "speed_ratio", "value": float(msg.data)})

    def on_ik(self, req):
        resp = self.msgs.SolvePositionIKResponse()
        poses = []
        for ps, tip in zip(req.pose_stamp, list(req.tip_names) + [""] * len(req.pose_stamp), strict=False):
            p = np.array([ps.pose.position.x, ps.pose.position.y, ps.pose.position.z])
            q = [ps.pose.orientation.x, ps.pose.orientation.y, ps.pose.orientation.z, ps.pose.orientation.w]
            poses.append([*p.tolist(), *q])
            js = self.JointState(name=list(self.names))
            if tip and tip != self.endpoint:
                resp.result_type.append(-3)
            elif np.linalg.norm(p) > 1.3:
                resp.result_type.append(-1)
            else:
                js.position = self.encode(p, frames.quat_to_matrix(q))
                resp.result_type.append(2)
            resp.joints.append(js)
        self.record({"kind": "ik", "md5": req._md5sum, "poses": poses, "tip_names": list(req.tip_names),
                     "seed_mode": int(req.seed_mode), "n_seeds": len(req.seed_angles),
                     "scan": [self.frame.scan_from_endpoint(p[:3], p[3:]).tolist() for p in poses]})
        return resp

    # -- physics -----------------------------------------------------------------------------
    def force_mode(self):
        ic = self.ic
        return (ic is not None and ic.interaction_control_active and len(ic.interaction_control_mode) == 6
                and ic.interaction_control_mode[2] == 2), ic

    def physics(self, key):
        try:
            x, y, f, roll, pitch, yaw = key
            obs = self.sim._move(np.array([x, y, f, roll, pitch, yaw]))
            img = np.round(np.clip(obs.image, 0, 1) * 255).astype(np.uint8)
            self.record({"kind": "physics", "pose": list(key), "force": obs.force,
                         "indentation": obs.info["indentation_m"], "gt_quality": obs.info["gt_quality"],
                         "image_sha": hashlib.sha256(img.tobytes()).hexdigest()})
            self.physics_result = (key, obs.info["indentation_m"], obs.force, img)
        finally:
            self.physics_busy = False

    def step(self, dt):
        with self.lock:
            tp, tr = self.target
            force_on, ic = self.force_mode()
        p_prev, r_prev = self.p.copy(), self.r.copy()
        # position/orientation follow the target, rate-limited
        d = tp - self.p
        n = np.linalg.norm(d)
        self.p = tp.copy() if n <= MAX_SPEED * dt else self.p + d * MAX_SPEED * dt / n
        rel = matrix_to_rotvec(self.r.T @ tr)
        a = np.linalg.norm(rel)
        self.r = tr.copy() if a <= MAX_ANGULAR * dt else self.r @ rotvec_to_matrix(rel * MAX_ANGULAR * dt / a)
        p_bt, r_bt = self.frame.tool_from_endpoint(self.p, self.r)
        s = self.frame.scan_pose(p_bt, r_bt)
        height = s[2]
        force, image = 0.0, None
        if force_on:
            f_cmd = float(ic.force_command[2])
            key = tuple(round(float(v), 6) for v in (s[0], s[1], f_cmd, s[3], s[4], s[5]))
            res = self.physics_result
            if self.hold_height is None:
                self.hold_height = height
            if res is not None and res[0] == key:
                target_h = -res[1]
            else:
                target_h = 0.0
            h = max(self.hold_height - DESCENT_SPEED * dt, target_h)
            self.hold_height = h
            if h <= 0.0 and (res is None or res[0] != key) and not self.physics_busy:
                self.physics_busy = True
                threading.Thread(target=self.physics, args=(key,), daemon=True).start()
            if res is not None and res[0] == key and h <= target_h + 1e-9:
                force, image = res[2], res[3]
            # the force-controlled axis (simplified): the tip moves along the scan frame's z to height h
            p_bt = p_bt + (h - height) * self.frame.up_in_base()
            self.p = self.frame.endpoint_from_tool(p_bt, r_bt)[0]
        else:
            self.hold_height = None
            if height < 0:  # the gel as a spring through the last contact's (indentation, force)
                res = self.physics_result
                k = res[2] / res[1] if res is not None and res[1] > 1e-5 else GEL_STIFFNESS
                force = k * -height
        self.force, self.image = force, image
        v = (self.p - p_prev) / dt
        w = matrix_to_rotvec(r_prev.T @ self.r) / dt
        return v, r_prev @ w, force, image, p_bt, r_bt

    def run(self):
        rospy = self.rospy
        Pose, Point, Quaternion, Twist, Vector3, Wrench = self.geo
        dt = 1.0 / self.rate_hz
        self.hold_height = None
        print(f"READY compile_s={self.compile_s:.1f}", flush=True)
        tick = 0
        t_next = time.monotonic()
        while not rospy.is_shutdown():
            v, w, force, image, p_bt, r_bt = self.step(dt)
            if not self.stalled:
                now = rospy.Time.now()
                st = self.msgs.EndpointState()
                st.header.stamp, st.header.frame_id = now, "base"
                q = frames.matrix_to_quat(self.r)
                st.pose = Pose(position=Point(*self.p), orientation=Quaternion(*q))
                st.twist = Twist(linear=Vector3(*v), angular=Vector3(*w))
                f_b = (force + (self.spike if force > 0 else 0.0)) * r_bt[:, 2]
                tau_b = np.cross(p_bt - self.p, f_b)
                st.wrench = Wrench(force=Vector3(*f_b), torque=Vector3(*tau_b))
                st.valid = True
                self.pub_state.publish(st)
                js = self.JointState(name=["head_pan", *self.names],
                                     position=[0.0, *self.encode(self.p, self.r)])
                js.header.stamp = now
                self.pub_joints.publish(js)
                if tick % self.image_every == 0:
                    img = image if image is not None else np.zeros((self.args_size, self.args_size), np.uint8)
                    m = self.Image(height=img.shape[0], width=img.shape[1], encoding="mono8", is_bigendian=0,
                                   step=img.shape[1], data=img.tobytes())
                    m.header.stamp = now
                    self.pub_image.publish(m)
            tick += 1
            t_next += dt
            time.sleep(max(0.0, t_next - time.monotonic()))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--record", required=True)
    ap.add_argument("--ready")
    ap.add_argument("--phantom", default="P0")
    ap.add_argument("--image-size", type=int, default=32)
    ap.add_argument("--image-topic", default="/jaxus_test/image")
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--image-rate", type=float, default=10.0)
    args = ap.parse_args(argv)
    node = SimSawyer(args)
    node.args_size = args.image_size
    if args.ready:
        Path(args.ready).write_text(f"{node.compile_s:.2f}\n")
    node.run()


if __name__ == "__main__":
    main()
