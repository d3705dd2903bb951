#!/usr/bin/env bash
# Create .venv and install carpush with its test tools. Idempotent: a second run only checks.
# Usage: bash deploy/bootstrap.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
# openssl: deploy/make-certs.sh (the fleet's certificates) and the tests that use it
if ! command -v openssl >/dev/null; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "bootstrap: installing openssl" >&2
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq openssl >/dev/null
    else
        echo "bootstrap: openssl is missing (needed by deploy/make-certs.sh): install it" >&2
    fi
fi
if [ ! -x .venv/bin/python ]; then
    echo "bootstrap: creating .venv" >&2
    "$PY" -m venv .venv
fi
stamp=.venv/.carpush-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ deploy/dev-constraints.txt -nt "$stamp" ]; then
    # Several minutes on a fresh machine: say what runs, and let pip show each package it gets.
    start=$SECONDS
    echo "bootstrap: [1/3] upgrading pip" >&2
    .venv/bin/python -m pip install --quiet --upgrade pip
    # Pinned first: an unpinned torch would pull a multi-GB CUDA build.
    echo "bootstrap: [2/3] installing torch 2.13.0 (CPU, about 200 MB)" >&2
    .venv/bin/python -m pip install --progress-bar off torch==2.13.0 2>&1 | sed -nE '/^(Collecting|Successfully|ERROR)/p' >&2
    echo "bootstrap: [3/3] installing carpush and its dependencies (mujoco, zenoh, torch, ...)" >&2
    .venv/bin/python -m pip install --progress-bar off -c deploy/dev-constraints.txt -e '.[dev,video]' 2>&1 | sed -nE '/^(Collecting|Successfully|ERROR)/p' >&2
    .venv/bin/python -c 'import carpush_common, services.cli' || { echo "bootstrap: install failed" >&2; exit 1; }
    echo "bootstrap: done in $((SECONDS - start)) s" >&2
    touch "$stamp"
fi
