#!/usr/bin/env bash
# Installs PyPI's tensorboard into .venv-tb (git-ignored), for `tensorboard --logdir` and for
# the test that reads metahrl's event files back with TensorBoard's own reader.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [ ! -x "$root/.venv-tb/bin/python" ]; then
  python3 -m venv "$root/.venv-tb"
fi
"$root/.venv-tb/bin/pip" install --quiet "tensorboard==2.*"
"$root/.venv-tb/bin/python" -c "import tensorboard; print('tensorboard', tensorboard.__version__)"
