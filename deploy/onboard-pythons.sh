#!/usr/bin/env bash
# For the tests: the onboard adapter's venv (deploy/onboard-venv.sh) on every older Python this
# machine has that a car's ROS runs (3.8: Noetic, 3.10: Humble), as .venv-onboard3.8 and
# .venv-onboard3.10. A Python that is missing is skipped with a note (tests/test_onboard_python.py
# then skips too); pyenv's interpreters are found under $(pyenv root)/versions.
# Usage: bash deploy/onboard-pythons.sh
set -euo pipefail
cd "$(dirname "$0")/.."
root=${PYENV_ROOT:-$HOME/.pyenv}
for v in 3.8 3.10; do
    py=""
    for c in $(ls -d "$root"/versions/"$v".*/bin/python 2>/dev/null | sort -V -r) "python$v"; do
        # a pyenv shim without that version installed exists but does not run
        if "$c" -c 'import sys' > /dev/null 2>&1; then py=$c; break; fi
    done
    if [ -z "$py" ]; then
        echo "onboard-pythons: no Python $v here; its checks will be skipped" >&2
        continue
    fi
    bash deploy/onboard-venv.sh "$py" ".venv-onboard$v"
done
