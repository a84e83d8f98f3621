"""Fixtures for tests that need ROS 1: a free port, a real ``rosmaster --core`` on 127.0.0.1, and a
subprocess helper. ROS comes from the Debian packages (``.ci/ros-deps.sh``)."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import xmlrpc.client


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ros_env(master_uri: str) -> dict:
    env = dict(os.environ)
    env.update(ROS_MASTER_URI=master_uri, ROS_IP="127.0.0.1", ROS_HOSTNAME="127.0.0.1",
               PYTHONUNBUFFERED="1")
    env.pop("ROS_NAMESPACE", None)
    return env


def master_alive(uri: str, timeout: float = 1.0) -> bool:
    class T(xmlrpc.client.Transport):
        def make_connection(self, host):
            c = super().make_connection(host)
            c.timeout = timeout
            return c

    try:
        return xmlrpc.client.ServerProxy(uri, transport=T()).getPid("/probe")[0] == 1
    except (OSError, xmlrpc.client.Error):
        return False


class RosMaster:
    """``rosmaster --core -p PORT`` on 127.0.0.1; ``stop()`` sends SIGTERM (SIGINT is ignored by
    background jobs of a non-interactive shell)."""

    def __init__(self, port: int | None = None, log_dir: str | None = None):
        exe = shutil.which("rosmaster")
        if exe is None:
            raise RuntimeError("rosmaster not found: run `bash .ci/ros-deps.sh` (Debian python3-rosmaster)")
        self.port = port or free_port()
        self.uri = f"http://127.0.0.1:{self.port}"
        env = ros_env(self.uri)
        if log_dir:
            env["ROS_LOG_DIR"] = log_dir
        self.proc = subprocess.Popen([sys.executable, exe, "--core", "-p", str(self.port)], env=env,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     start_new_session=True)
        deadline = time.monotonic() + 20
        while not master_alive(self.uri):
            if self.proc.poll() is not None:
                err = self.proc.stderr.read()[-2000:]
                raise RuntimeError(f"rosmaster exited ({self.proc.returncode}): {err}")
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"rosmaster on port {self.port} did not come up within 20 s")
            time.sleep(0.05)

    def stop(self) -> None:
        terminate(self.proc)


def terminate(proc: subprocess.Popen, timeout: float = 5.0) -> None:
    """SIGTERM the process, then SIGKILL after ``timeout`` s."""
    if proc.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout)
