#!/usr/bin/env bash
# Make the onboard adapter's venv on a car: the car's own ROS Python (3.8 on Noetic, 3.10 on
# Humble) with the ROS packages visible (--system-site-packages) plus eclipse-zenoh, msgpack and msgspec
# (deploy/onboard-requirements.txt). Nothing else: the adapter imports neither numpy, torch nor
# mujoco (tests/test_onboard_python.py checks). Idempotent: a second run only checks.
#
# Usage: deploy/onboard-venv.sh [PYTHON] [VENV]
#   PYTHON  the ROS Python (default /usr/bin/python3, where rospy / rclpy live)
#   VENV    where to make it (default .venv-onboard in the checkout)
# On Debian or Ubuntu the Python needs its venv module first: apt-get install python3-venv.
# Source the ROS setup first (/opt/ros/noetic/setup.bash) if its packages are not on the default
# path; the venv then still needs it sourced at run time (deploy/onboard.sh does).
set -euo pipefail
HERE=$(cd "$(dirname "$0")/.." && pwd)
PY=${1:-/usr/bin/python3}
VENV=${2:-$HERE/.venv-onboard}
REQ=$HERE/deploy/onboard-requirements.txt

"$PY" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 8) else "the adapter needs Python >= 3.8")'
if [ ! -x "$VENV/bin/python" ]; then
    echo "onboard-venv: creating $VENV with $("$PY" --version 2>&1) ($PY)" >&2
    "$PY" -m venv --system-site-packages "$VENV"
fi
stamp=$VENV/.carpush-onboard-installed
if [ ! -f "$stamp" ] || [ "$REQ" -nt "$stamp" ]; then
    echo "onboard-venv: installing $(grep -v '^#' "$REQ" | tr '\n' ' ')" >&2
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --prefer-binary -r "$REQ"
    touch "$stamp"
fi
"$VENV/bin/python" -c 'import zenoh, msgpack, msgspec' || { echo "onboard-venv: zenoh, msgpack or msgspec missing" >&2; exit 1; }
echo "onboard-venv: $VENV ready ($("$VENV/bin/python" --version 2>&1))" >&2
