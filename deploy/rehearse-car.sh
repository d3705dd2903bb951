#!/usr/bin/env bash
# Rehearse one MuSHR car for a lab, step by step, before it may move (docs/real-cars.md):
#   1. install   the adapter's venv on the car's ROS Python (deploy/onboard-venv.sh) and, unless
#                the controller runs on the base station, carpush's .venv (deploy/bootstrap.sh);
#   2. certificates  the zenoh settings (CARPUSH_ZENOH_DIR/carID-adapter.json5, else
#                CARPUSH_ZENOH_CONFIG) load, and every certificate and key
#                file they name exists and is readable (the security script issues them per car);
#   3. systemd   the units carpush-mushr@ID and carpush-car@ID, checked with systemd-analyze when
#                it is there; with --install copied to /etc/systemd/system (not enabled);
#   4. dry run   `carpush mushr --id ID --check`: the car's ROS topics (pose, odometry, the mux's
#                inputs and output) and the fleet (router, clock, the car id free), while only
#                zeros go to the mux's safety input. Its exit status is this script's.
#
# Usage: deploy/rehearse-car.sh ID SCENARIO.toml ROUTER_ENDPOINT [--install]
# Environment: as deploy/onboard.sh (CARPUSH_FLEET, CARPUSH_BACKEND, CARPUSH_ROS_SETUP,
#   CARPUSH_ONBOARD_PYTHON, CARPUSH_ROS_PYTHON (the Python the onboard venv is made from, default
#   /usr/bin/python3), CARPUSH_ZENOH_DIR, CARPUSH_ZENOH_CONFIG, CARPUSH_ADAPTER_ARGS, CARPUSH_NO_CONTROLLER).
set -euo pipefail

if [ $# -lt 3 ]; then
    sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//' >&2
    exit 2
fi
ID=$1
SCENARIO=$2
ROUTER=$3
INSTALL=${4:-}
HERE=$(cd "$(dirname "$0")/.." && pwd)
FLEET=${CARPUSH_FLEET:-default}
BACKEND=${CARPUSH_BACKEND:-ros1}
ONBOARD_PY=${CARPUSH_ONBOARD_PYTHON:-$HERE/.venv-onboard/bin/python}
# the adapter's zenoh settings: its role's file (docs/security.md), else CARPUSH_ZENOH_CONFIG
ZCFG=${CARPUSH_ZENOH_CONFIG:-}
[ -z "${CARPUSH_ZENOH_DIR:-}" ] || ZCFG=$CARPUSH_ZENOH_DIR/car$ID-adapter.json5
case $ID in '' | *[!0-9]*) echo "rehearse: ID must be a car number, got '$ID'" >&2; exit 2 ;; esac
[ -f "$SCENARIO" ] || { echo "rehearse: no scenario file $SCENARIO" >&2; exit 2; }
if [ -n "${CARPUSH_ROS_SETUP:-}" ]; then
    # shellcheck disable=SC1090
    set +u; source "$CARPUSH_ROS_SETUP"; set -u
fi
step() { echo; echo "== rehearse car $ID: $*"; }

step "1. install"
if [ ! -x "$ONBOARD_PY" ]; then
    bash "$HERE/deploy/onboard-venv.sh" "${CARPUSH_ROS_PYTHON:-/usr/bin/python3}" "$(dirname "$(dirname "$ONBOARD_PY")")"
fi
echo "adapter: $("$ONBOARD_PY" --version 2>&1) at $ONBOARD_PY"
if [ "$BACKEND" = "ros1" ]; then
    "$ONBOARD_PY" -c 'import rospy, ackermann_msgs.msg, geometry_msgs.msg, nav_msgs.msg' \
        || { echo "rehearse: rospy or the message packages do not import (CARPUSH_ROS_SETUP?)" >&2; exit 1; }
elif [ "$BACKEND" = "ros2" ]; then
    "$ONBOARD_PY" -c 'import rclpy, ackermann_msgs.msg, geometry_msgs.msg, nav_msgs.msg' \
        || { echo "rehearse: rclpy or the message packages do not import (CARPUSH_ROS_SETUP?)" >&2; exit 1; }
fi
if [ "${CARPUSH_NO_CONTROLLER:-0}" = "1" ]; then
    echo "controller: on the base station (CARPUSH_NO_CONTROLLER=1)"
else
    bash "$HERE/deploy/bootstrap.sh"
    echo "controller: $("$HERE/.venv/bin/python" --version 2>&1) in $HERE/.venv"
fi

step "2. certificates"
if [ -n "$ZCFG" ]; then
    PYTHONPATH=$HERE "$ONBOARD_PY" - "$ZCFG" << 'PY'
import json, os, sys
import zenoh
path = sys.argv[1]
cfg = zenoh.Config.from_file(path)  # raises on a file zenoh cannot read
tls = json.loads(cfg.get_json("transport/link/tls") or "null") or {}
files = {k: v for k, v in tls.items() if isinstance(v, str) and k.endswith(("certificate", "private_key"))}
bad = [f"{k}: {v}" for k, v in files.items() if not os.access(v, os.R_OK)]
if bad:
    sys.exit("rehearse: unreadable TLS files: " + "; ".join(bad))
print(f"{path}: loads; TLS files: {', '.join(sorted(files)) or 'none (no TLS configured)'}")
PY
else
    echo "no CARPUSH_ZENOH_DIR or CARPUSH_ZENOH_CONFIG: plain TCP (only on a closed lab network; docs/security.md)"
fi

step "3. systemd units"
units=(carpush-mushr@.service)
[ "${CARPUSH_NO_CONTROLLER:-0}" = "1" ] || units+=(carpush-car@.service)
for u in "${units[@]}"; do
    if command -v systemd-analyze > /dev/null; then
        # the install path may not exist on a rehearsal machine: report, do not fail
        systemd-analyze verify "$HERE/deploy/systemd/$u" 2>&1 | sed 's/^/  /' || true
    fi
    if [ "$INSTALL" = "--install" ]; then
        install -m 0644 "$HERE/deploy/systemd/$u" /etc/systemd/system/
        echo "installed /etc/systemd/system/$u (enable with: systemctl enable --now ${u/@./@$ID.})"
    else
        echo "$u: systemctl enable --now ${u/@./@$ID.} after copying it to /etc/systemd/system"
    fi
done

step "4. dry run"
common=(--fleet "$FLEET" --mode client --connect "$ROUTER")
[ -z "$ZCFG" ] || common+=(--zenoh-config "$ZCFG")
rc=0
# shellcheck disable=SC2086
PYTHONPATH=$HERE "$ONBOARD_PY" -m services.mushr_adapter "$SCENARIO" --id "$ID" --backend "$BACKEND" \
    "${common[@]}" --check ${CARPUSH_ADAPTER_ARGS:-} || rc=$?
echo
if [ "$rc" = 0 ]; then
    echo "rehearse: car $ID PASSED: it may move (deploy/onboard.sh or the systemd units)"
else
    echo "rehearse: car $ID FAILED the dry run (status $rc): fix the lines marked FAIL" >&2
fi
exit "$rc"
