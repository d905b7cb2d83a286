#!/usr/bin/env bash
# Installs the PyTorch reference for `metahrl bench learner --torch` into the git-ignored
# .venv-torch: torch 2.5.1 (CPU use only; PyPI's Linux wheel brings its CUDA libraries, about
# 3.5 GB in all) and numpy. Only the learner benchmark needs it; no test does.
# Idempotent: returns at once when the pinned torch imports.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv-torch"
TORCH_VERSION=2.5.1
NUMPY_VERSION=2.4.6

if "$venv/bin/python" -c "import sys, torch; sys.exit(torch.__version__.split('+')[0] != '$TORCH_VERSION')" 2>/dev/null; then
  exit 0
fi
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet "torch==$TORCH_VERSION" "numpy==$NUMPY_VERSION"
"$venv/bin/python" -c "import torch; print('setup_torch: torch', torch.__version__, 'in $venv')"
