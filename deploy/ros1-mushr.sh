#!/usr/bin/env bash
# MuSHR's own ROS 1 car software, built from the unmodified snapshots in ../shared/peers/mushr
# (relative to the repository root) for the tests that drive carpush through the real chain
# (tests/fleets/test_mushr_chain.py): the ackermann_cmd_mux nodelet, vesc_ackermann's ackermann_to_vesc
# and vesc_to_odom, throttle_interpolator.py, racecar_state.py, joy_teleop.py, mushr_sim's fake
# VESC driver and ackermann_msgs. Nothing of it is copied into carpush: this script copies the
# sources into a catkin workspace outside the tracked tree, applies the peer's patches (Debian 12
# fixes) with `patch -p1` and runs Debian's catkin_make.
#
#   1. apt-get installs what is missing of the packages the peer's README lists;
#   2. the workspace ($CARPUSH_MUSHR_WS, default ~/.cache/carpush/mushr-ws) is rebuilt only when
#      the sources, the patches or this script changed (a sha256 of them is kept beside the build);
#   3. it prints the workspace and the setup file to source (`devel/setup.bash`).
# Needs root (apt) on Debian 12; idempotent. Usage: bash deploy/ros1-mushr.sh
# Environment: CARPUSH_MUSHR_SRC (the peer folder, default ../shared/peers/mushr),
# CARPUSH_MUSHR_WS (the workspace).
set -euo pipefail
cd "$(dirname "$0")/.."
HERE=$PWD
SRC=${CARPUSH_MUSHR_SRC:-$HERE/../shared/peers/mushr}
WS=${CARPUSH_MUSHR_WS:-${HOME:-/root}/.cache/carpush/mushr-ws}
PACKAGES=(
    catkin python3-catkin-pkg g++ cmake make patch libroscpp-dev libnodeletlib-dev libnodelet-dev
    libnodeletlib-tools pluginlib-dev libclass-loader-dev libdynamic-reconfigure-config-init-mutex-dev
    libtf-dev libtf2-ros-dev libyaml-cpp-dev ros-message-generation ros-message-runtime
    libstd-msgs-dev libgeometry-msgs-dev libnav-msgs-dev libsensor-msgs-dev
    python3-std-msgs python3-geometry-msgs python3-nav-msgs python3-sensor-msgs
    python3-rospy python3-tf python3-tf2-ros python3-dynamic-reconfigure python3-actionlib
    python3-rosservice python3-rosmaster python3-roslaunch rosout rosbash rospack-tools
    python3-rostopic python3-rosnode python3-rosparam python3-numpy python-is-python3
)
if [ ! -d "$SRC/src" ] || [ ! -d "$SRC/patches" ]; then
    echo "ros1-mushr: no MuSHR sources at $SRC (src/ and patches/): set CARPUSH_MUSHR_SRC" >&2
    exit 1
fi
missing=()
for p in "${PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
    if ! command -v apt-get > /dev/null; then
        echo "ros1-mushr: no apt-get: this script is for Debian 12 (bookworm)" >&2
        exit 1
    fi
    echo "ros1-mushr: apt-get install ${missing[*]}" >&2
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${missing[@]}" > /dev/null
fi

# MuSHR's scripts start with `#!/usr/bin/env python`: Debian's Python with rospy must come first,
# not a venv or pyenv (catkin also picks the interpreter from PATH)
export PATH=/usr/bin:/bin:$PATH
unset VIRTUAL_ENV PYTHONPATH

# the sources, the patches and this script (its build steps) decide whether to rebuild
want=$({ (cd "$SRC" && find src patches -type f -print0 | LC_ALL=C sort -z | xargs -0 sha256sum)
    sha256sum < "$HERE/deploy/ros1-mushr.sh"; } | sha256sum | cut -d' ' -f1)
stamp=$WS/.carpush-source-sha256
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -f "$WS/devel/setup.bash" ]; then
    echo "ros1-mushr: up to date (sources unchanged)" >&2
else
    echo "ros1-mushr: building MuSHR's chain from $SRC in $WS" >&2
    rm -rf "$WS"
    mkdir -p "$WS"
    cp -r "$SRC/src" "$WS/src"
    for p in "$SRC"/patches/*.patch; do
        patch -p1 -s -d "$WS/src" < "$p"
    done
    # catkin_make's own output only on failure: it is long and the build takes about a minute
    if ! (cd "$WS" && catkin_make -DCMAKE_BUILD_TYPE=Release -DPYTHON_EXECUTABLE=/usr/bin/python3 \
        > build.log 2>&1); then
        tail -n 40 "$WS/build.log" >&2
        echo "ros1-mushr: catkin_make failed (log: $WS/build.log)" >&2
        exit 1
    fi
    echo "$want" > "$stamp"
fi
# the nodes the tests start must be there (built C++ and the patched scripts)
for f in lib/libackermann_cmd_mux_nodelet.so lib/vesc_ackermann/ackermann_to_vesc_node \
    lib/vesc_ackermann/vesc_to_odom_node; do
    [ -e "$WS/devel/$f" ] || { echo "ros1-mushr: $WS/devel/$f was not built" >&2; exit 1; }
done
echo "ros1-mushr: MuSHR's chain ready: workspace $WS (source $WS/devel/setup.bash)" >&2
echo "$WS"
