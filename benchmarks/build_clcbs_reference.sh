#!/usr/bin/env bash
# Build the C++ CL-CBS reference (APRIL-ZJU/CL-CBS) as the baseline of benchmarks/bench_clcbs.py.
#
#   bash benchmarks/build_clcbs_reference.sh SRC [BUILD]
#
# SRC is a checkout of the reference (git clone https://github.com/APRIL-ZJU/CL-CBS); nothing of
# it is part of carpush. BUILD defaults to SRC/build-carpush. Prints the binary's path, to pass as
# `python benchmarks/bench_clcbs.py --reference PATH`. On Debian bookworm the libraries come from
# apt (installed when missing and run as root). Debian ships OMPL's CMake file as omplConfig.cmake
# while the reference asks for find_package(OMPL): a one-line OMPLConfig.cmake shim bridges it.
set -euo pipefail

src=${1:?usage: build_clcbs_reference.sh SRC [BUILD]}
build=${2:-$src/build-carpush}
[[ -f $src/CMakeLists.txt ]] || { echo "$src: no CMakeLists.txt (a CL-CBS checkout?)" >&2; exit 2; }

packages=(cmake g++ make pkg-config libompl-dev libyaml-cpp-dev libboost-program-options-dev
  libeigen3-dev libboost-serialization-dev libboost-filesystem-dev libboost-system-dev)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  if [[ $(id -u) -ne 0 ]]; then
    echo "missing Debian packages (run as root or install them): ${missing[*]}" >&2
    exit 2
  fi
  echo "installing ${missing[*]}" >&2
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >&2
fi

ompl=$(ls /usr/share/ompl/cmake/omplConfig.cmake 2>/dev/null || true)
[[ -n $ompl ]] || { echo "omplConfig.cmake not found (libompl-dev?)" >&2; exit 2; }
mkdir -p "$build/shim"
echo "include($ompl)" >"$build/shim/OMPLConfig.cmake"

echo "configuring in $build" >&2
cmake -S "$src" -B "$build" -DCMAKE_BUILD_TYPE=Release -DOMPL_DIR="$build/shim" >"$build/cmake.log" 2>&1 \
  || { tail -20 "$build/cmake.log" >&2; exit 1; }
echo "building CL-CBS ($(nproc) jobs)" >&2
cmake --build "$build" --target CL-CBS -j "$(nproc)" >"$build/make.log" 2>&1 \
  || { tail -20 "$build/make.log" >&2; exit 1; }
echo "$build/CL-CBS"
