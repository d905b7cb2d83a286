#!/usr/bin/env bash
# Installs the Stable-Baselines3 reference for scripts/sb3_reference.py into the git-ignored
# .venv-sb3: stable-baselines3, gymnasium, numpy and torch (PyPI's default Linux wheel, which
# brings its CUDA libraries, several GB in all; only the CPU is used), and the metahrl package
# (the project's own env, the wheel `make python` builds; built here first when missing). Only
# the SB3 reference runs need it; no test does.
# Idempotent: the pinned packages are installed once; the metahrl wheel is reinstalled each
# time, so the venv always steps the checkout's env.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv-sb3"
SB3_VERSION=2.9.2
GYMNASIUM_VERSION=1.4.0
NUMPY_VERSION=2.4.6
TORCH_VERSION=2.15.0

# Versions from the installed metadata (importing torch would take seconds).
if ! "$venv/bin/python" - 2>/dev/null <<PY
import sys
from importlib.metadata import version
want = {"stable-baselines3": "$SB3_VERSION", "gymnasium": "$GYMNASIUM_VERSION",
        "numpy": "$NUMPY_VERSION", "torch": "$TORCH_VERSION"}
sys.exit(any(version(name).split("+")[0] != v for name, v in want.items()))
PY
then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check \
    "stable-baselines3==$SB3_VERSION" "gymnasium==$GYMNASIUM_VERSION" \
    "numpy==$NUMPY_VERSION" "torch==$TORCH_VERSION"
fi
if ! ls "$root"/python/dist/metahrl-*.whl >/dev/null 2>&1; then
  bash "$root/python/build.sh"
fi
"$venv/bin/pip" install --quiet --disable-pip-version-check --force-reinstall --no-deps "$root"/python/dist/metahrl-*.whl
"$venv/bin/python" -c "import stable_baselines3, gymnasium, metahrl, torch; print('setup_sb3: stable-baselines3', stable_baselines3.__version__, 'gymnasium', gymnasium.__version__, 'torch', torch.__version__, 'metahrl', metahrl.__file__, 'in $venv')"
