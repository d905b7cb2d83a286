# Each target installs what it needs first (scripts/setup.sh is idempotent), so any of them
# works as the first command on a fresh clone.
.PHONY: setup build run test python bench bench-python bench-torch fmt lint docker-up docker-down docker-notice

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

# The release binary as a file, for targets that need only it (docker-up): `make build` runs
# when the binary is missing or older than any file it is built from (the crates' folders, the
# presets and examples it embeds, the manifests and toolchain). cargo decides what to compile;
# the touch keeps a build that had nothing to relink from running again next time.
RUST_INPUTS := Cargo.toml Cargo.lock rust-toolchain.toml .cargo/config.toml \
	$(shell find src core learner job proto serve actor trainer coordinator bench python/src \
	  python/Cargo.toml presets examples docs/experiments/adaptation -type f -not -name '*.swp' 2>/dev/null)
target/release/metahrl: $(RUST_INPUTS)
	@echo "make: compiling target/release/metahrl (about 10 minutes on 2 cores from a cold cache, seconds when warm)"
	@$(MAKE) --no-print-directory build
	@touch $@

# Docker Compose from the repository root (docs/deploy.md): the binary if missing or stale,
# the images if missing (deploy/build-images.sh; the Debian base by debootstrap once), then
# `up -d` and the next commands. TENSORBOARD=1 adds the optional tensorboard service on :6006.
# docker-notice comes first so that the time a first build takes is said before it starts.
docker-up: docker-notice target/release/metahrl
	@bash deploy/up.sh $(if $(TENSORBOARD),--tensorboard)

docker-notice:
	@if $(MAKE) --no-print-directory -s -q target/release/metahrl; then compile=; else compile=--compile; fi; \
	  bash deploy/up.sh --notice $$compile $(if $(TENSORBOARD),--tensorboard)

# Stops and removes the containers and the network; keeps the volumes, so the jobs (database and
# artifacts, volume metahrl_data) are there at the next docker-up. `bash deploy/compose.sh down -v`
# drops them too.
docker-down:
	@bash deploy/compose.sh down --remove-orphans

fmt:
	$(CARGO) fmt --all

lint: setup
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --release --workspace --all-targets -- -D warnings
