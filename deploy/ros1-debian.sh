#!/usr/bin/env bash
# A real ROS 1 graph from Debian's own packages, for the ROS tests (tests/fleets/test_ros1_*.py) and for a
# Debian base station. Debian bookworm packages ROS 1 (rospy 1.15, the message packages, rosmaster)
# for its own Python 3.11, /usr/bin/python3; carpush's .venv stays untouched.
#
#   1. apt-get installs rosmaster, rospy, rosbag, rostopic, the std/geometry/nav message packages,
#      genpy (and numpy for the stand-in car, which runs carpush_common.kinematics);
#   2. deploy/onboard-venv.sh makes .venv-ros1: /usr/bin/python3 with the system's ROS packages
#      plus zenoh and msgpack, the same venv a car gets;
#   3. ackermann_msgs (not packaged by Debian) is generated with genpy from
#      deploy/ros1/ackermann_msgs/msg into that venv, and its md5sums are checked against the real
#      package's.
# Needs root (apt) on Debian 12; idempotent. Usage: bash deploy/ros1-debian.sh
set -euo pipefail
cd "$(dirname "$0")/.."
HERE=$PWD
VENV=${CARPUSH_ROS1_VENV:-$HERE/.venv-ros1}
PACKAGES=(
    python3-rospy python3-rosmaster python3-rosbag python3-rostopic python3-rosgraph
    python3-std-msgs python3-geometry-msgs python3-nav-msgs ros-std-msgs
    python3-genpy python3-genmsg python3-numpy python3-venv
)
missing=()
for p in "${PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
    if ! command -v apt-get > /dev/null; then
        echo "ros1-debian: no apt-get: this script is for Debian 12 (bookworm)" >&2
        exit 1
    fi
    echo "ros1-debian: apt-get install ${missing[*]}" >&2
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${missing[@]}" > /dev/null
fi

bash deploy/onboard-venv.sh /usr/bin/python3 "$VENV"

site=$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
out=$site/ackermann_msgs
src=$HERE/deploy/ros1/ackermann_msgs/msg
if [ ! -f "$out/msg/__init__.py" ] || [ -n "$(find "$src" -newer "$out/msg/__init__.py")" ]; then
    echo "ros1-debian: generating ackermann_msgs with genpy into $out" >&2
    rm -rf "$out"
    mkdir -p "$out/msg"
    for f in "$src"/*.msg; do
        /usr/bin/python3 /usr/lib/genpy/genmsg_py.py -p ackermann_msgs -o "$out/msg" \
            -Iackermann_msgs:"$src" -Istd_msgs:/usr/share/std_msgs/msg "$f"
    done
    /usr/bin/python3 /usr/lib/genpy/genmsg_py.py --initpy -p ackermann_msgs -o "$out/msg"
    : > "$out/__init__.py"
fi
# the real package's md5sums: a mismatch would make every real MuSHR mux ignore our commands
"$VENV/bin/python" - << 'PY'
import sys
from ackermann_msgs.msg import AckermannDrive, AckermannDriveStamped
want = {AckermannDrive: "3512e91b48d69674a0e86fadf1ea8231",
        AckermannDriveStamped: "1fd5d7f58889cefd44d29f6653240d0c"}
bad = [f"{c._type}: {c._md5sum} != {m}" for c, m in want.items() if c._md5sum != m]
sys.exit("ros1-debian: md5sum mismatch: " + "; ".join(bad) if bad else 0)
PY
command -v rosmaster > /dev/null || { echo "ros1-debian: no rosmaster on PATH" >&2; exit 1; }
echo "ros1-debian: ROS 1 ready (rosmaster, $VENV)" >&2
