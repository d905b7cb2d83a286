# Each target installs what it needs first (scripts/setup.sh is idempotent), so any of them
# works as the first command on a fresh clone.
.PHONY: setup build run test python bench bench-python bench-torch fmt lint

CARGO ?= cargo
JOB ?= quick

setup:
	@bash scripts/setup.sh

build: setup
	$(CARGO) build --release --workspace --bins

# The main job: the whole pipeline, embedded, on the `quick` preset.
run: build
	./target/release/metahrl run --job $(JOB)

# Every test, in release mode: one optimised build serves the binary and the tests, and the
# learning tests run in seconds rather than minutes.
test: build python
	$(CARGO) test --release --workspace --no-fail-fast
	.venv-py/bin/python -m pytest -q python/tests

# The Python package (python/): builds the abi3 wheel and installs it, with Gymnasium, into
# the git-ignored .venv-py; then `.venv-py/bin/python -c "import metahrl"` works.
python: setup
	bash python/build.sh

bench: build
	./target/release/metahrl bench env --json
	./target/release/metahrl bench learner --json
	./target/release/metahrl bench transport --json

# Env steps/s from Python (SkillEnv, SkillVectorEnv) beside `metahrl bench env`, in rounds.
bench-python: build python
	.venv-py/bin/python python/benches/env_rate.py --rounds 5

# The learner bench in rounds beside its PyTorch reference, the ratios the targets are stated in.
# Installs torch into .venv-torch first (PyPI's wheel with its CUDA libraries: about 3.5 GB).
bench-torch: build
	bash scripts/setup_torch.sh
	./target/release/metahrl bench learner --json --torch .venv-torch/bin/python

fmt:
	$(CARGO) fmt --all

lint: setup
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --release --workspace --all-targets -- -D warnings
