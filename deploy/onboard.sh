#!/usr/bin/env bash
# On one MuSHR car: start the onboard adapter (`carpush mushr --id ID`) and the car's controller
# (`carpush car SCENARIO --id ID`) as zenoh clients of the base station's router, and restart
# either one when it exits. SIGINT or SIGTERM stops both (SIGINT to each, then waits).
#
# Usage: deploy/onboard.sh ID SCENARIO.toml [ROUTER_ENDPOINT]
#   ROUTER_ENDPOINT  default $CARPUSH_ROUTER, else tcp/192.168.1.10:7447
# Environment (all optional):
#   CARPUSH_FLEET          fleet name (default "default")
#   CARPUSH_BACKEND        ros1 | ros2 | loopback (default ros1)
#   CARPUSH_ZENOH_DIR      per-role zenoh settings: carID-adapter.json5, carID-controller.json5
#                          (carpush zenoh-config; mutual TLS, docs/security.md)
#   CARPUSH_ZENOH_CONFIG   else one json5 file of zenoh settings for both
#   CARPUSH_ROS_SETUP      a setup.bash to source first (e.g. the car's catkin workspace)
#   CARPUSH_ADAPTER_ARGS   extra flags for carpush mushr (e.g. "--min-speed 0.26")
#   CARPUSH_CAR_ARGS       extra flags for carpush car
#   CARPUSH_NO_CONTROLLER  1: run only the adapter (the controller runs on the base station)
#   CARPUSH_RESTART_DELAY  s between an exit and the restart (default 2)
#   CARPUSH                the carpush command for the controller (default: .venv/bin/carpush)
#   CARPUSH_ONBOARD_PYTHON the car's ROS Python that runs the adapter (default: .venv-onboard's,
#                          made by deploy/onboard-venv.sh; the loopback backend needs numpy)
#   CARPUSH_SKIP_CHECK     1: start without the dry run (`carpush mushr --check`) first
set -euo pipefail

if [ $# -lt 2 ]; then
    sed -n '2,22p' "$0" | sed 's/^# \{0,1\}//' >&2
    exit 2
fi
ID=$1
SCENARIO=$2
ROUTER=${3:-${CARPUSH_ROUTER:-tcp/192.168.1.10:7447}}
FLEET=${CARPUSH_FLEET:-default}
BACKEND=${CARPUSH_BACKEND:-ros1}
DELAY=${CARPUSH_RESTART_DELAY:-2}
HERE=$(cd "$(dirname "$0")/.." && pwd)
CARPUSH=${CARPUSH:-$HERE/.venv/bin/carpush}
ONBOARD_PY=${CARPUSH_ONBOARD_PYTHON:-$HERE/.venv-onboard/bin/python}

case $ID in '' | *[!0-9]*) echo "onboard: ID must be a car number, got '$ID'" >&2; exit 2 ;; esac
[ -f "$SCENARIO" ] || { echo "onboard: no scenario file $SCENARIO" >&2; exit 2; }
if [ -n "${CARPUSH_ROS_SETUP:-}" ]; then
    # shellcheck disable=SC1090
    set +u; source "$CARPUSH_ROS_SETUP"; set -u
fi

common=(--fleet "$FLEET" --mode client --connect "$ROUTER")
adapter_cfg=()
car_cfg=()
if [ -n "${CARPUSH_ZENOH_DIR:-}" ]; then
    adapter_cfg=(--zenoh-config "$CARPUSH_ZENOH_DIR/car$ID-adapter.json5")
    car_cfg=(--zenoh-config "$CARPUSH_ZENOH_DIR/car$ID-controller.json5")
elif [ -n "${CARPUSH_ZENOH_CONFIG:-}" ]; then
    adapter_cfg=(--zenoh-config "$CARPUSH_ZENOH_CONFIG")
    car_cfg=(--zenoh-config "$CARPUSH_ZENOH_CONFIG")
fi

# supervise NAME CMD...: run CMD, restart it DELAY s after it exits, until told to stop.
supervise() {
    local name=$1
    shift
    local child=""
    trap 'if [ -n "$child" ]; then kill -INT "$child" 2>/dev/null || true; wait "$child" 2>/dev/null || true; fi; exit 0' INT TERM
    while true; do
        "$@" &
        child=$!
        rc=0
        wait "$child" || rc=$?
        child=""
        echo "onboard: $name exited with status $rc; restarting in ${DELAY} s" >&2
        sleep "$DELAY" &
        wait $! || true
    done
}

# the adapter runs on the car's ROS Python (rospy / rclpy live there), from this checkout
adapter=(env PYTHONPATH="$HERE" "$ONBOARD_PY" -m services.mushr_adapter)
if [ "$BACKEND" != "loopback" ] && [ "${CARPUSH_SKIP_CHECK:-0}" != "1" ]; then
    # shellcheck disable=SC2086
    if ! "${adapter[@]}" "$SCENARIO" --id "$ID" --backend "$BACKEND" "${common[@]}" "${adapter_cfg[@]}" --check ${CARPUSH_ADAPTER_ARGS:-}; then
        echo "onboard: the dry run failed: car $ID does not start (CARPUSH_SKIP_CHECK=1 overrides)" >&2
        exit 1
    fi
fi

pids=()
# shellcheck disable=SC2086  # the *_ARGS variables are word lists on purpose
supervise "mushr$ID" "${adapter[@]}" "$SCENARIO" --id "$ID" --backend "$BACKEND" "${common[@]}" "${adapter_cfg[@]}" ${CARPUSH_ADAPTER_ARGS:-} &
pids+=($!)
if [ "${CARPUSH_NO_CONTROLLER:-0}" != "1" ]; then
    # shellcheck disable=SC2086
    supervise "car$ID" "$CARPUSH" car "$SCENARIO" --id "$ID" "${common[@]}" "${car_cfg[@]}" ${CARPUSH_CAR_ARGS:-} &
    pids+=($!)
fi
echo "onboard: car $ID of fleet $FLEET via $ROUTER (backend $BACKEND), supervisors ${pids[*]}" >&2

stop() {
    trap - INT TERM
    kill -TERM "${pids[@]}" 2>/dev/null || true
    wait "${pids[@]}" 2>/dev/null || true
    echo "onboard: stopped" >&2
    exit 0
}
trap stop INT TERM
wait "${pids[@]}" || true
echo "onboard: the supervisors ended on their own" >&2
exit 1
