#!/usr/bin/env bash
# The steps of `make docker-up` after the binary (which make builds, only when it is missing or
# stale): the images deploy/build-images.sh makes, `up -d` of the root docker-compose.yml
# (project `metahrl`), a wait until the coordinator answers, and the commands to go on with.
#
# Usage: deploy/up.sh [--tensorboard]              build what is missing, start, print next steps
#        deploy/up.sh --notice [--compile] [--tensorboard]
#                                                  only say what a first start will build and
#                                                  how long it takes (make runs this before
#                                                  compiling; --compile: the binary is stale)
# The times are those measured on this project's 2-core machines.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

notice=0 compile=0 tensorboard=0
for arg in "$@"; do
  case "$arg" in
    --notice) notice=1 ;;
    --compile) compile=1 ;;
    --tensorboard) tensorboard=1 ;;
    *) echo "usage: $0 [--notice [--compile]] [--tensorboard]" >&2; exit 2 ;;
  esac
done

BASE_IMAGE="${METAHRL_BASE_IMAGE:-metahrl/debian:bookworm}"
IMAGE="${METAHRL_IMAGE:-metahrl:local}"
TB_IMAGE="${METAHRL_TENSORBOARD_IMAGE:-metahrl/tensorboard:local}"

say() { echo "docker-up: $*" >&2; }
die() { echo "docker-up: error: $*" >&2; exit 1; }
have_image() { docker image inspect "$1" >/dev/null 2>&1; }
compose() { bash "$root/deploy/compose.sh" "$@"; }

if [ "$notice" = 1 ]; then
  # What cannot work is said before ten minutes of compiling, not after.
  docker info >/dev/null 2>&1 || die "no Docker engine answers (\`docker info\` failed); start dockerd or set DOCKER_HOST"
  docker compose version >/dev/null 2>&1 || command -v docker-compose >/dev/null 2>&1 \
    || die "neither \`docker compose\` (the v2 plugin) nor docker-compose is installed (Debian: apt-get install docker-compose)"
  todo=0
  if [ "$compile" = 1 ]; then
    say "target/release/metahrl is missing or older than its sources: compiling it takes about 10 minutes on 2 cores from a cold cache (679 s measured), seconds when warm"
    todo=1
  fi
  if ! have_image "$BASE_IMAGE"; then
    if ! command -v debootstrap >/dev/null 2>&1; then
      [ "$(id -u)" = 0 ] || die "the base image $BASE_IMAGE is built with debootstrap, which is not installed: apt-get install debootstrap (as root), or run make docker-up as root"
      say "installs the host package debootstrap (apt-get install debootstrap) to build the base image"
    fi
    say "builds the Debian base image $BASE_IMAGE once, by debootstrap from Debian's mirror: about 2 minutes (2 min 10 s measured, with the debootstrap install)"
    todo=1
  fi
  if ! have_image "$IMAGE"; then
    say "builds $IMAGE from the binary and libmujoco: seconds"
    todo=1
  fi
  if [ "$tensorboard" = 1 ] && ! have_image "$TB_IMAGE"; then
    say "builds $TB_IMAGE: about a minute (45 MB of wheels by the host's pip, python3 from Debian's mirror)"
    todo=1
  fi
  [ "$todo" = 1 ] || say "nothing to build; starting the services"
  exit 0
fi

# The runtime image every time: seconds, and it then holds the binary just built (the same
# image, so no container is recreated, when the binary has not changed).
bash "$root/deploy/build-images.sh"
profile=()
if [ "$tensorboard" = 1 ]; then
  have_image "$TB_IMAGE" || bash "$root/deploy/build-images.sh" tensorboard
  profile=(--profile tensorboard)
fi

say "starting project metahrl (coordinator, learner, actor${profile[*]:+, tensorboard})"
compose "${profile[@]}" up -d

# Healthy coordinator and learner: the job API then takes a job at once. Seconds, normally.
for svc in learner coordinator; do
  c="$(compose ps -q "$svc" | head -n 1)"
  [ -n "$c" ] || die "no $svc container after up -d; see: bash deploy/compose.sh logs $svc"
  start=$SECONDS
  until [ "$(docker inspect -f '{{if .State.Health}}{{.State.Health.Status}}{{end}}' "$c")" = healthy ]; do
    [ $((SECONDS - start)) -lt 90 ] || die "$svc not healthy after 90 s; its last log lines:
$(docker logs --tail 10 "$c" 2>&1)"
    sleep 1
  done
done

api="$(compose port coordinator 50051 | tail -n 1)"
api="${api/0.0.0.0/127.0.0.1}"
metrics="$(compose port coordinator 9101 | tail -n 1)"
learner_metrics="$(compose port learner 9102 | head -n 1)"
say "up: job API on $api; /metrics of the coordinator on ${metrics/0.0.0.0/127.0.0.1}, of the learner on ${learner_metrics/0.0.0.0/127.0.0.1}${profile[*]:+; TensorBoard on http://$(compose port tensorboard 6006 | tail -n 1)}"

bin=./target/release/metahrl
addr_note=""
[ "$api" = 127.0.0.1:50051 ] || addr_note="export METAHRL_ADDR=http://$api
"
if "$bin" job --help >/dev/null 2>&1; then
  cat <<EOF

Next (the client reads the token from deploy/metahrl.env):
${addr_note}  $bin job submit deploy/tiny-job.json        # prints the job id; 1.5 to 2 minutes on 2 cores
  $bin job watch job-000001                    # progress until it ends (exit 0: succeeded)
  $bin job results job-000001
  $bin job fetch job-000001 out/               # into out/job-000001/: report.md, metrics.csv, plots, policies
  $bin job submit quick                        # the quick preset: about 10 minutes on 2 cores
EOF
else
  # This binary has no `job` client: the same steps with grpcurl.
  cat <<EOF

Next, with grpcurl (this binary has no \`metahrl job\` client):
  T=\$(sed -n 's/^METAHRL_TOKEN=//p' deploy/metahrl.env); G=.tools/bin/grpcurl; H="authorization: Bearer \$T"
  \$G -plaintext -emit-defaults -H "\$H" -d @ $api metahrl.v1.Coordinator/SubmitJob < deploy/tiny-job.json
  \$G -plaintext -emit-defaults -H "\$H" -d '{"job_id":"job-000001"}' $api metahrl.v1.Coordinator/WatchJob
  \$G -plaintext -emit-defaults -H "\$H" -d '{"job_id":"job-000001"}' $api metahrl.v1.Coordinator/GetResults
EOF
fi
cat <<EOF
Also: bash deploy/compose.sh ps | logs -f coordinator | up -d --no-recreate --scale actor=4 actor
Stop: make docker-down (keeps the jobs' volume metahrl_data)
EOF
