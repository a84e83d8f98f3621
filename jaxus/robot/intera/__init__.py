"""The Sawyer's own ROS message types (``intera_core_msgs``), with or without the Intera SDK.

    from jaxus.robot.intera import load
    msgs = load()          # msgs.EndpointState, msgs.InteractionControlCommand, msgs.JointCommand,
                           # msgs.SolvePositionIK (+ Request/Response), msgs.source

A robot workstation with the Intera SDK has the ``intera_core_msgs`` Python package: it is used as
is. Elsewhere the classes are generated at run time by ``genpy`` (ROS 1's own generator) from the
definitions shipped in ``definitions/`` — copied byte for byte from RethinkRobotics' intera_common
5.3.0, plus 5.5's SolvePositionIK (see ``definitions/SOURCES.md``), with their
std/geometry/sensor_msgs dependencies — into a
cache folder keyed by the definitions' hash, and imported from there under the real package name
``intera_core_msgs``. The generated ``_md5sum`` values are therefore those of the robot, so a
publisher or a service call made with them is accepted by the robot's nodes.

ROS (``genpy``/``genmsg``, ``rospy`` and the ``std_msgs``/``geometry_msgs``/``sensor_msgs`` Python
packages) must be importable: the Debian packages on Debian/Ubuntu (see ``.ci/ros-deps.sh``), or a
ROS Noetic installation.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import os
import sys
import tempfile
from pathlib import Path

__all__ = ["Messages", "load", "DEFINITIONS", "MESSAGES", "SERVICES", "generate", "ROBOT_MD5", "VERSIONS",
           "RosUnavailable"]

DEFINITIONS = Path(__file__).resolve().parent / "definitions"
PACKAGE = "intera_core_msgs"
MESSAGES = ("EndpointState", "InteractionControlCommand", "JointCommand")
SERVICES = ("SolvePositionIK",)
DEPENDENCIES = ("std_msgs", "geometry_msgs", "sensor_msgs")
# Intera software versions with their own definitions: 5.5 changed SolvePositionIK only (added
# user_seed_indices); its files overlay the 5.3.0 ones.
VERSIONS = ("5.3", "5.5")

# The md5 sums of the robot's (intera_common 5.3.0) types. For the service, genpy's class carries the
# service md5 (request and response together) and the request class the request's md5.
ROBOT_MD5 = {
    "EndpointState": "ec04f0f9bc02b3e335181c07d68c2c98",
    "InteractionControlCommand": "762b5d197d5d786f83741af7fe6261a6",
    "JointCommand": "c8c85922d297da6209a089a906207e5d",
    "SolvePositionIKRequest": "b09dd99695bb18639bfea7c92d0a89ca",
    "SolvePositionIKResponse": "d47b4ca70898ba1b2f99ffdf9b81d911",
    "SolvePositionIK": "7ae4607244c30c6c631f3693cd280e45",
}
# Intera 5.5's SolvePositionIK, computed from intera_common's file (not checked against a robot).
MD5_5_5 = {"SolvePositionIKRequest": "8a07bed7ecfaeb4c45bcbf0138112d26",
           "SolvePositionIK": "bfaf95727b5cb485d8a6213686b8ea37"}


class RosUnavailable(ImportError):
    """ROS 1 Python packages are not importable (the message says how to install them)."""


ROS_HINT = ("ROS 1 Python packages are needed for the Sawyer adapter: on Debian bookworm run "
            "`bash .ci/ros-deps.sh` inside the project's virtual environment (it apt-installs "
            "python3-rospy, python3-genpy, ... and links /usr/lib/python3/dist-packages into the "
            "venv); on a ROS Noetic workstation `source /opt/ros/noetic/setup.bash` first")


@dataclasses.dataclass(frozen=True)
class Messages:
    """The message and service classes, and where they came from (``"installed"`` or the path of
    the generated package)."""

    EndpointState: type
    InteractionControlCommand: type
    JointCommand: type
    SolvePositionIK: type
    SolvePositionIKRequest: type
    SolvePositionIKResponse: type
    source: str
    version: str = "5.3"


def _check_version(version: str) -> None:
    if version not in VERSIONS:
        raise ValueError(f"unknown Intera version {version!r}; allowed: {list(VERSIONS)}")


def _definition(kind: str, name: str, version: str) -> Path:
    """The shipped file of ``intera_core_msgs/<kind>/<name>`` for an Intera version."""
    overlay = DEFINITIONS / f"{PACKAGE}-{version}" / kind / (name + "." + kind)
    return overlay if overlay.is_file() else DEFINITIONS / PACKAGE / kind / (name + "." + kind)


def _definitions_hash(version: str) -> str:
    h = hashlib.sha256(version.encode())
    files = [_definition("msg", n, version) for n in MESSAGES] + [_definition("srv", n, version)
                                                                  for n in SERVICES]
    files += sorted(p for d in DEPENDENCIES for p in (DEFINITIONS / d).rglob("*.msg"))
    for p in files:
        h.update(str(p.relative_to(DEFINITIONS)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _cache_root() -> Path:
    base = os.environ.get("JAXUS_CACHE") or os.environ.get("XDG_CACHE_HOME")
    root = Path(base) / "jaxus" if base else Path.home() / ".cache" / "jaxus"
    return root / "intera_msgs"


def generate(outdir: Path, version: str = "5.3") -> Path:
    """Generate the Python package ``intera_core_msgs`` (msg + srv) of an Intera version from
    :data:`DEFINITIONS` into ``outdir/intera_core_msgs`` with genpy; returns that package folder."""
    _check_version(version)
    try:
        import genpy.generator
        from genpy.generate_initpy import write_modules
    except ImportError as err:
        raise RosUnavailable(f"cannot import genpy ({err}); {ROS_HINT}") from err
    search_path = {p: [str(DEFINITIONS / p / "msg")] for p in (PACKAGE, *DEPENDENCIES)}
    pkg = Path(outdir) / PACKAGE
    for kind, generator, names in (("msg", genpy.generator.MsgGenerator(), MESSAGES),
                                   ("srv", genpy.generator.SrvGenerator(), SERVICES)):
        files = [str(_definition(kind, n, version)) for n in names]
        rc = generator.generate_messages(PACKAGE, files, str(pkg / kind), search_path)
        if rc:
            raise RuntimeError(f"genpy failed to generate {PACKAGE}/{kind} from {DEFINITIONS} (rc {rc})")
        write_modules(str(pkg / kind))
    (pkg / "__init__.py").write_text("# generated by jaxus.robot.intera from shipped definitions\n")
    return pkg


def _generated_root(version: str = "5.3") -> Path:
    """The cache folder holding the generated package (generated once per definitions hash;
    written to a temporary folder and renamed, so concurrent processes never see half a package)."""
    root = _cache_root() / _definitions_hash(version)
    if (root / PACKAGE / "srv" / "__init__.py").is_file():
        return root
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".gen-", dir=root.parent))
    generate(tmp, version)
    try:
        os.rename(tmp, root)
    except OSError:  # another process won the race: use its copy
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    return root


def _import_installed():
    msg = importlib.import_module(f"{PACKAGE}.msg")
    srv = importlib.import_module(f"{PACKAGE}.srv")
    return msg, srv


_LOADED: Messages | None = None


def load(prefer_installed: bool = True, version: str = "5.3") -> Messages:
    """The intera message classes: the installed ``intera_core_msgs`` if importable (and
    ``prefer_installed``), else classes generated from the shipped definitions of Intera
    ``version`` (:data:`VERSIONS`). One process holds one ``intera_core_msgs``.

    Raises:
      RosUnavailable: genpy / the ROS message packages are not importable.
      RuntimeError: another version's generated classes are already imported in this process.
    """
    global _LOADED
    _check_version(version)
    if _LOADED is not None and (prefer_installed or _LOADED.source != "installed"):
        if _LOADED.source != "installed" and _LOADED.version != version:
            raise RuntimeError(f"intera_core_msgs for Intera {_LOADED.version} is already imported in "
                               f"this process; cannot also load {version}")
        return _LOADED
    msg = srv = None
    source = "installed"
    if prefer_installed:
        try:
            msg, srv = _import_installed()
        except ImportError:
            msg = None
    if msg is None:
        try:
            import geometry_msgs.msg  # noqa: F401  (the generated code imports these)
            import sensor_msgs.msg  # noqa: F401
            import std_msgs.msg  # noqa: F401
        except ImportError as err:
            raise RosUnavailable(f"cannot import the ROS message packages ({err}); {ROS_HINT}") from err
        root = _generated_root(version)
        loaded = sys.modules.get(PACKAGE)
        if loaded is not None and not str(getattr(loaded, "__file__", "")).startswith(str(root)):
            for name in [m for m in sys.modules if m == PACKAGE or m.startswith(PACKAGE + ".")]:
                del sys.modules[name]  # an installed package was imported first; use the generated
        if str(root) not in sys.path:
            sys.path.insert(0, str(root))
        importlib.invalidate_caches()
        msg, srv = _import_installed()
        source = str(root / PACKAGE)
    _LOADED = Messages(
        EndpointState=msg.EndpointState, InteractionControlCommand=msg.InteractionControlCommand,
        JointCommand=msg.JointCommand, SolvePositionIK=srv.SolvePositionIK,
        SolvePositionIKRequest=srv.SolvePositionIKRequest,
        SolvePositionIKResponse=srv.SolvePositionIKResponse, source=source, version=version)
    return _LOADED
