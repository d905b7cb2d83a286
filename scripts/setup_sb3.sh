#!/usr/bin/env bash
# Installs the Stable-Baselines3 reference for scripts/sb3_reference.py into the git-ignored
# .venv-sb3: stable-baselines3, gymnasium, the MuJoCo Python bindings (the same 3.17.0 that
# scripts/setup.sh puts under .mujoco/ for the Rust build), numpy and torch (PyPI's default Linux
# wheel, which brings its CUDA libraries, several GB in all; only the CPU is used). Only the SB3
# reference runs need it; no test does. The model itself comes from target/release/metahrl.
# Idempotent: returns at once when the pinned versions import.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv-sb3"
SB3_VERSION=2.9.2
GYMNASIUM_VERSION=1.4.0
MUJOCO_VERSION=3.17.0
NUMPY_VERSION=2.4.6
TORCH_VERSION=2.15.0

# Versions from the installed metadata (importing torch would take seconds).
if "$venv/bin/python" - 2>/dev/null <<PY
import sys
from importlib.metadata import version
want = {"stable-baselines3": "$SB3_VERSION", "gymnasium": "$GYMNASIUM_VERSION",
        "mujoco": "$MUJOCO_VERSION", "numpy": "$NUMPY_VERSION", "torch": "$TORCH_VERSION"}
sys.exit(any(version(name).split("+")[0] != v for name, v in want.items()))
PY
then
  exit 0
fi
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --disable-pip-version-check \
  "stable-baselines3==$SB3_VERSION" "gymnasium==$GYMNASIUM_VERSION" "mujoco==$MUJOCO_VERSION" \
  "numpy==$NUMPY_VERSION" "torch==$TORCH_VERSION"
"$venv/bin/python" -c "import stable_baselines3, gymnasium, mujoco, torch; print('setup_sb3: stable-baselines3', stable_baselines3.__version__, 'gymnasium', gymnasium.__version__, 'mujoco', mujoco.__version__, 'torch', torch.__version__, 'in $venv')"
