#!/usr/bin/env bash
# Builds the `metahrl` wheel (abi3, libmujoco inside) and installs it, with Gymnasium, into the
# git-ignored .venv-py of the checkout (`make python`). Only PyPI is reached: pinned versions.
# Idempotent: the venv and its packages are made once; the wheel is rebuilt and reinstalled.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
venv="$root/.venv-py"
py="$venv/bin/python"

# The build and test tools, and what the package itself needs at run time (the client: grpcio).
REQS=(maturin==1.16.0 gymnasium==1.4.0 numpy==2.4.6 pytest==9.2.0 grpcio==1.85.1 grpcio-tools==1.85.1 protobuf==7.37.1)

if [ ! -x "$py" ]; then
  python3 -m venv "$venv"
fi
stamp="$venv/.metahrl-reqs"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "${REQS[*]}" ]; then
  "$py" -m pip install --quiet --disable-pip-version-check "${REQS[@]}"
  echo "${REQS[*]}" > "$stamp"
fi

# The extension finds libmujoco beside itself ($ORIGIN in its RUNPATH, from .cargo/config.toml).
cp -f "$root"/.mujoco/lib/libmujoco.so.3.* "$root/python/metahrl/"

# Generated gRPC stubs of the job API (package metahrl.v1, so they land as metahrl/v1/*_pb2*.py
# and import each other as the protos do), shipped in the wheel for metahrl.Client.
rm -rf "$root/python/metahrl/v1"
"$py" -m grpc_tools.protoc -I "$root/proto/proto" --python_out="$root/python" \
  --grpc_python_out="$root/python" "$root"/proto/proto/metahrl/v1/*.proto
touch "$root/python/metahrl/v1/__init__.py"

rm -rf "$root/python/dist"
(cd "$root/python" && "$venv/bin/maturin" build --release --quiet --compatibility linux --auditwheel skip -o dist)
"$py" -m pip install --quiet --disable-pip-version-check --force-reinstall --no-deps "$root"/python/dist/metahrl-*.whl
"$py" -c "import metahrl; print('make python: metahrl', metahrl.__file__)"
