#!/usr/bin/env bash
# ROS 1 (Debian bookworm's packages) for the Sawyer adapter and its tests: apt-installs what is missing
# and makes the active Python (a virtual environment) see /usr/lib/python3/dist-packages through a
# .pth file (appended to sys.path, so the venv's own packages still come first).
# Run inside the activated venv. Needs root or sudo for apt-get when a package is missing.
set -euo pipefail
pkgs=(python3-rospy python3-rosmaster python3-roslaunch python3-geometry-msgs python3-sensor-msgs
      python3-std-srvs python3-genpy python3-genmsg python3-actionlib ros-std-msgs ros-geometry-msgs
      ros-sensor-msgs ros-actionlib-msgs)
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
# Without apt (not Debian/Ubuntu) or root/sudo this only warns — the Sawyer tests then skip — unless
# JAXUS_REQUIRE_ROS is set (CI), where it fails.
give_up() {
  echo "ros-deps.sh: $1; the Sawyer adapter's tests will be skipped (see docs/robot.md)" >&2
  [ -z "${JAXUS_REQUIRE_ROS:-}" ] && exit 0 || exit 1
}
if ((${#missing[@]})); then
  command -v apt-get >/dev/null || give_up "apt-get not found; install ROS 1 (rospy, genpy, *_msgs) yourself"
  sudo=""
  if [ "$(id -u)" -ne 0 ]; then
    { command -v sudo >/dev/null && sudo -n true 2>/dev/null; } || give_up "need root or sudo to install ${missing[*]}"
    sudo="sudo"
  fi
  echo "ros-deps.sh: installing ${missing[*]}"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi
site="$(python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
echo /usr/lib/python3/dist-packages > "$site/jaxus-ros-debian.pth"
python -c 'import rospy, genpy, geometry_msgs.msg, sensor_msgs.msg' \
  || give_up "rospy still not importable from $(command -v python)"
echo "ros-deps.sh: ROS 1 ready for $(command -v python) ($site/jaxus-ros-debian.pth)"
