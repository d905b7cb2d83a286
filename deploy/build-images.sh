#!/usr/bin/env bash
# Builds the images that deploy/docker-compose.yml runs, from parts on this host only, for
# machines that reach no container registry (`docker pull` fails there):
#   1. metahrl/debian:bookworm  a minimal Debian root made by debootstrap from Debian's package
#                               mirror and imported with `docker import` (built once, then kept);
#   2. metahrl:local            deploy/Dockerfile.local on top of it, with the host-built
#                               target/release/metahrl and .mujoco/lib/libmujoco.so.*.
# It also creates deploy/metahrl.env with random tokens if it does not exist yet, and the .env
# files (repository root, deploy/) whose METAHRL_ENV_FILE tells compose where it is and whose
# COMPOSE_PROJECT_NAME makes every way of calling compose address the same project.
# Idempotent: a second run reuses the base image and docker's build cache. Users with a registry
# build deploy/Dockerfile instead (see docs/deploy.md).
#
# Usage: deploy/build-images.sh [all|base|env|tensorboard]   (base: only the Debian base image
# and the env files; env: only the env files, no Docker needed, e.g. before `docker compose up
# --build` on a machine with a registry; tensorboard: the base image if missing and
# metahrl/tensorboard:local for the optional `tensorboard` service, which `all` leaves out)
# Environment: METAHRL_IMAGE (runtime tag, default metahrl:local), METAHRL_BASE_IMAGE (default
# metahrl/debian:bookworm), METAHRL_DEBIAN_MIRROR, METAHRL_REBUILD_BASE=1 to redo the base,
# METAHRL_BIN (the binary to ship, default target/release/metahrl), METAHRL_TENSORBOARD_IMAGE
# (default metahrl/tensorboard:local).
set -euo pipefail

what="${1:-all}"
case "$what" in all|base|env|tensorboard) ;; *) echo "usage: $0 [all|base|env|tensorboard]" >&2; exit 2 ;; esac

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

BASE_IMAGE="${METAHRL_BASE_IMAGE:-metahrl/debian:bookworm}"
IMAGE="${METAHRL_IMAGE:-metahrl:local}"
MIRROR="${METAHRL_DEBIAN_MIRROR:-http://deb.debian.org/debian}"
SUITE=bookworm
# Beyond minbase (which already has bash, coreutils, libc6, libgcc-s1, libstdc++6 and passwd):
# nothing. libmujoco needs only libc/libm/libdl/libpthread/librt for simulation; its EGL/GL use
# (`metahrl render`) is loaded at run time and is not part of the services, see docs/deploy.md.
INCLUDE="${METAHRL_BASE_INCLUDE:-}"

log() { echo "build-images: $*" >&2; }
die() { echo "build-images: error: $*" >&2; exit 1; }

# --- tokens -------------------------------------------------------------------------------
# The compose file reads the tokens from deploy/metahrl.env (git-ignored). A fresh checkout
# gets random ones so that no two deployments share a token by accident.
env_file="$root/deploy/metahrl.env"
if [ ! -f "$env_file" ]; then
  rand() { od -An -tx1 -N32 /dev/urandom | tr -d ' \n'; }
  umask 077
  sed -e "s/^METAHRL_TOKEN=.*/METAHRL_TOKEN=$(rand)/" \
      -e "s/^METAHRL_ACTOR_TOKEN=.*/METAHRL_ACTOR_TOKEN=$(rand)/" \
      "$root/deploy/metahrl.env.example" > "$env_file.tmp"
  mv "$env_file.tmp" "$env_file"
  umask 022
  log "created deploy/metahrl.env with random tokens"
fi

# Compose finds that file through METAHRL_ENV_FILE, whose default is a message (so that a fresh
# clone's `docker compose up` fails naming this script): one line in the `.env` of each directory
# compose runs from, the repository root and deploy/ (compose reads the one beside the first
# compose file). A user's own settings in those files are kept.
#
# COMPOSE_PROJECT_NAME goes into both for the same reason: without it the project is named
# after the directory of the compose file, so `docker-compose up` at the root (project
# `<clone folder>`) and `docker-compose -f deploy/docker-compose.yml ...` (project `deploy`)
# would be two deployments with two networks, and a scale or `ps` through the other file would
# reach the wrong one. A top-level `name:` in the compose file would say it once, but Compose
# 1.29 (Debian bookworm's) refuses that key; `.env` is read by 1.29 and v2 alike. `-p` or the
# variable in the shell still win, which is how the tests keep their projects apart.
set_dotenv() {
  local dotenv="$1" key="$2" value="$3"
  if ! grep -qs "^$key=" "$dotenv"; then
    # A last line without its newline is finished first, not joined to ours.
    if [ -s "$dotenv" ] && [ -n "$(tail -c 1 "$dotenv")" ]; then echo >> "$dotenv"; fi
    echo "$key=$value" >> "$dotenv"
    log "wrote $key=$value into ${dotenv#"$root/"}"
  fi
}
for dotenv in "$root/.env" "$root/deploy/.env"; do
  set_dotenv "$dotenv" METAHRL_ENV_FILE metahrl.env
  set_dotenv "$dotenv" COMPOSE_PROJECT_NAME metahrl
done

# Compose cannot start without these files, whatever else is missing: they come first, and
# alone with `env`.
if [ "$what" = env ]; then
  exit 0
fi

docker info >/dev/null 2>&1 || die "no Docker engine answers (\`docker info\` failed); start dockerd or set DOCKER_HOST"

# --- base image -----------------------------------------------------------------------------
if [ "${METAHRL_REBUILD_BASE:-0}" != 1 ] && docker image inspect "$BASE_IMAGE" >/dev/null 2>&1; then
  log "base image $BASE_IMAGE exists; reusing it (METAHRL_REBUILD_BASE=1 rebuilds it)"
else
  if ! command -v debootstrap >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
      log "installing debootstrap with apt-get"
      apt-get install -y -qq debootstrap >/dev/null \
        || { apt-get update -qq && apt-get install -y -qq debootstrap >/dev/null; } \
        || die "could not install debootstrap"
    else
      die "debootstrap is needed to build $BASE_IMAGE (apt-get install debootstrap, as root)"
    fi
  fi
  [ "$(id -u)" = 0 ] || die "debootstrap must run as root to build $BASE_IMAGE"
  work="$(mktemp -d /var/tmp/metahrl-rootfs.XXXXXX)"
  trap 'rm -rf "$work"' EXIT
  log "debootstrap --variant=minbase $SUITE from $MIRROR (about 2 minutes)"
  debootstrap --variant=minbase ${INCLUDE:+--include="$INCLUDE"} "$SUITE" "$work/root" "$MIRROR" \
    > "$work/debootstrap.log" 2>&1 \
    || { tail -n 30 "$work/debootstrap.log" >&2; die "debootstrap failed (log above)"; }
  # Downloaded .debs and package lists are only build leftovers: 100+ MB the image need not carry.
  rm -rf "$work/root/var/cache/apt/archives/"*.deb "$work/root/var/lib/apt/lists/"* \
         "$work/root/var/log/"*.log "$work/root/tmp/"*
  log "importing the root as $BASE_IMAGE"
  tar -C "$work/root" --numeric-owner -c . | docker import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV LANG=C.UTF-8' \
    --change 'CMD ["/bin/bash"]' \
    --message "debootstrap --variant=minbase $SUITE $MIRROR" \
    - "$BASE_IMAGE" >/dev/null
  rm -rf "$work"
  trap - EXIT
fi

[ "$what" = base ] && exit 0

# --- tensorboard image (only when asked) ---------------------------------------------------------
# tensorboard and its dependencies as wheels fetched by the host's pip, for Debian bookworm's
# python3 (3.11, glibc 2.36) in the image, whatever python the host runs: the image installs
# them offline (see deploy/Dockerfile.tensorboard for why).
if [ "$what" = tensorboard ]; then
  TB_IMAGE="${METAHRL_TENSORBOARD_IMAGE:-metahrl/tensorboard:local}"
  TB_VERSION=2.21.0
  command -v python3 >/dev/null 2>&1 || die "python3 with pip is needed to fetch tensorboard's wheels"
  ctx="$(mktemp -d /var/tmp/metahrl-tb-ctx.XXXXXX)"
  trap 'rm -rf "$ctx"' EXIT
  platforms=(--platform manylinux2014_x86_64)
  for minor in $(seq 17 36); do platforms+=(--platform "manylinux_2_${minor}_x86_64"); done
  log "fetching tensorboard $TB_VERSION and its dependencies as wheels (about 45 MB)"
  python3 -m pip download --quiet --disable-pip-version-check --only-binary=:all: \
    --implementation cp --python-version 3.11 --abi cp311 "${platforms[@]}" \
    -d "$ctx/wheels" "tensorboard==$TB_VERSION" > "$ctx/pip.log" 2>&1 \
    || { cat "$ctx/pip.log" >&2; die "pip download of tensorboard failed (log above)"; }
  cp "$root/deploy/Dockerfile.tensorboard" "$ctx/Dockerfile"
  previous="$(docker image inspect -f '{{.Id}}' "$TB_IMAGE" 2>/dev/null || true)"
  log "building $TB_IMAGE from $BASE_IMAGE (python3 from Debian's mirror; about a minute)"
  docker build --quiet --build-arg BASE_IMAGE="$BASE_IMAGE" --build-arg TENSORBOARD_VERSION="$TB_VERSION" \
    -t "$TB_IMAGE" "$ctx" >/dev/null 2> "$ctx/build.log" \
    || { cat "$ctx/build.log" >&2; die "docker build of $TB_IMAGE failed (log above)"; }
  # The install stage's leftover image, by its label: no other image on the engine is touched.
  docker image prune -f --filter label=metahrl.build-stage=tensorboard-install >/dev/null \
    || log "note: could not remove the tensorboard install stage's image"
  # As for metahrl:local below: the image this tag named before, if nothing else names it.
  current="$(docker image inspect -f '{{.Id}}' "$TB_IMAGE")"
  if [ -n "$previous" ] && [ "$previous" != "$current" ] \
     && [ "$(docker image inspect -f '{{len .RepoTags}}' "$previous" 2>/dev/null || echo 1)" = 0 ]; then
    docker rmi "$previous" >/dev/null 2>&1 || log "note: could not remove the previous $TB_IMAGE ($previous); a container may still use it"
  fi
  log "ok: $TB_IMAGE (tensorboard $(docker run --rm "$TB_IMAGE" --version 2>/dev/null | tail -n 1))"
  exit 0
fi

# --- host parts -------------------------------------------------------------------------------
bin="${METAHRL_BIN:-$root/target/release/metahrl}"
if [ ! -x "$bin" ] && [ -z "${METAHRL_BIN:-}" ]; then
  log "target/release/metahrl is missing: running make build"
  make -C "$root" build
fi
[ -x "$bin" ] || die "no executable binary at $bin"
mujoco_lib() { find "$root/.mujoco/lib" -maxdepth 1 -name "libmujoco.so.*.*.*" 2>/dev/null | sort | head -n 1 || true; }
lib="$(mujoco_lib)"
if [ -z "$lib" ]; then
  bash "$root/scripts/setup.sh"
  lib="$(mujoco_lib)"
fi
[ -n "$lib" ] || die "no .mujoco/lib/libmujoco.so.X.Y.Z after scripts/setup.sh"
# A binary older than the last commit of the Rust sources is shipped as it is, but said, since
# the image would not match the source. (Commits to deploy/ or docs do not count.)
src_time="$(git -C "$root" log -1 --format=%ct -- Cargo.toml Cargo.lock src core learner job proto serve actor trainer coordinator bench 2>/dev/null || true)"
if [ -n "$src_time" ] && [ "$(stat -c %Y "$bin")" -lt "$src_time" ]; then
  log "note: $bin is older than the last commit to the Rust sources; rebuild it (make build) for an image that matches HEAD"
fi

# --- runtime image -----------------------------------------------------------------------------
# A context of just the two files (a few MB) instead of the repository: the legacy builder
# would otherwise send target/ (GBs) to the daemon on every build.
ctx="$(mktemp -d /var/tmp/metahrl-ctx.XXXXXX)"
trap 'rm -rf "$ctx"' EXIT
cp "$bin" "$ctx/metahrl"
cp "$lib" "$ctx/$(basename "$lib")"
cp "$root/deploy/Dockerfile.local" "$ctx/Dockerfile"
previous="$(docker image inspect -f '{{.Id}}' "$IMAGE" 2>/dev/null || true)"
log "building $IMAGE from $BASE_IMAGE + $bin + $(basename "$lib")"
docker build --quiet --build-arg BASE_IMAGE="$BASE_IMAGE" --build-arg MUJOCO_LIB="$(basename "$lib")" \
  -t "$IMAGE" "$ctx" >/dev/null 2> "$ctx/build.log" \
  || { cat "$ctx/build.log" >&2; die "docker build of $IMAGE failed (log above)"; }

# The image this tag named before, now untagged, would only take up disk (200 MB a build).
# Only that one: other dangling images on the engine are not this script's.
current="$(docker image inspect -f '{{.Id}}' "$IMAGE")"
if [ -n "$previous" ] && [ "$previous" != "$current" ] \
   && [ "$(docker image inspect -f '{{len .RepoTags}}' "$previous" 2>/dev/null || echo 1)" = 0 ]; then
  docker rmi "$previous" >/dev/null 2>&1 || log "note: could not remove the previous $IMAGE ($previous); a container may still use it"
fi

# --- check the image ---------------------------------------------------------------------------
# Every shared library the binary links must resolve inside the image: a missing one would only
# show when a service starts.
missing="$(docker run --rm --entrypoint /usr/bin/ldd "$IMAGE" /usr/local/bin/metahrl | grep 'not found' || true)"
[ -z "$missing" ] || die "libraries missing in $IMAGE: $missing"
docker run --rm "$IMAGE" --help >/dev/null || die "\`metahrl --help\` fails inside $IMAGE"
log "ok: $IMAGE ($(docker image inspect -f '{{.Size}}' "$IMAGE" | awk '{printf "%.0f MB", $1/1e6}'))"
