#!/usr/bin/env bash
# The compose file as a Docker Swarm stack on a one-node swarm on loopback: stack deploy
# (docker-compose.yml + stack.yml), `grpcurl list`, the tiny job with actors scaled from 2 to 3
# while it runs, to the end, its result digest the recorded one; then stack rm, its volumes
# removed, and the swarm left again if this script initialised it. Skips like deploy/test.sh
# when no Docker engine answers. The images are deploy/test.sh's when it ran before (as in
# .ci/run): build-images.sh reuses the base image and docker's build cache (about 2 s).
#
# Environment: METAHRL_TEST_JOB (default deploy/tiny-job.json), METAHRL_TEST_JOB_TIMEOUT
# (seconds, default 1800: a liveness bound, not a speed check), METAHRL_IMAGE.
set -euo pipefail
# shellcheck source=deploy/lib.sh
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"

skip_without_docker
find_grpcurl

JOB_FILE="${METAHRL_TEST_JOB:-$deploy_dir/tiny-job.json}"
JOB_TIMEOUT="${METAHRL_TEST_JOB_TIMEOUT:-1800}"
stack="metahrl-swarm-$$"
started=$SECONDS
passed=0
we_initialised=0
had_gwbridge=0
docker network inspect docker_gwbridge >/dev/null 2>&1 && had_gwbridge=1

pass() { passed=$((passed + 1)); log "ok: $*"; }

# stack_containers: the stack's containers, running or not.
stack_containers() { docker ps -aq --filter "label=com.docker.stack.namespace=$stack"; }

cleanup_stack() {
  docker stack rm "$stack" >/dev/null 2>&1 || true
  # stack rm returns before the tasks are gone, and a volume in use cannot be removed.
  for _ in $(seq 60); do
    [ -z "$(stack_containers)" ] && [ -z "$(docker network ls -q --filter "label=com.docker.stack.namespace=$stack")" ] && break
    sleep 1
  done
  # stack rm keeps volumes (they may hold data a user wants): this is a test, they go.
  local v
  for v in $(docker volume ls -q --filter "label=com.docker.stack.namespace=$stack"); do
    docker volume rm "$v" >/dev/null 2>&1 || log "could not remove volume $v"
  done
}

on_exit() {
  local rc=$?
  if [ "$rc" != 0 ]; then
    # The containers' own logs: they outlive failed tasks until stack rm, unlike what
    # `docker service logs` shows of a service whose tasks keep being replaced.
    local c
    for c in $(docker ps -aq --filter "label=com.docker.stack.namespace=$stack" | head -n 6); do
      log "logs of $(docker inspect -f '{{.Name}}' "$c") (last 15 lines):"
      docker logs --tail 15 "$c" >&2 2>&1 || true
    done
  fi
  cleanup_stack
  if [ "$we_initialised" = 1 ]; then
    docker swarm leave --force >/dev/null 2>&1 || log "docker swarm leave failed"
    # swarm init creates docker_gwbridge and leaving keeps it: remove what we brought.
    [ "$had_gwbridge" = 1 ] || docker network rm docker_gwbridge >/dev/null 2>&1 || true
  fi
  [ "$rc" = 0 ] || echo "swarm-test: $passed passed, 1 failed"
}
trap on_exit EXIT

bash "$deploy_dir/build-images.sh"
ensure_env_file
# A stack reads no .env file: the tokens file's name comes from the shell (see stack.yml).
export METAHRL_ENV_FILE=metahrl.env

case "$(docker info -f '{{.Swarm.LocalNodeState}}')" in
  active) log "using the swarm this engine is already part of" ;;
  inactive)
    docker swarm init --advertise-addr 127.0.0.1 >/dev/null || die "docker swarm init --advertise-addr 127.0.0.1 failed"
    we_initialised=1
    pass "one-node swarm initialised on 127.0.0.1" ;;
  *) die "this engine's swarm state is $(docker info -f '{{.Swarm.LocalNodeState}}'); not touching it" ;;
esac

# Free host ports picked here: with empty ones (as deploy/test.sh uses) stack deploy keeps only
# one port per service.
for var in METAHRL_API_PORT METAHRL_LEARNER_PORT METAHRL_ACTOR_PORT METAHRL_COORDINATOR_METRICS_PORT \
           METAHRL_LEARNER_METRICS_PORT; do
  port="$(free_port)" || die "no free port for $var"
  export "$var=$port"
done
export METAHRL_ACTORS=2
out="$(docker stack deploy -c "$deploy_dir/docker-compose.yml" -c "$deploy_dir/stack.yml" "$stack" 2>&1)" \
  || die "docker stack deploy failed: $out"
pass "stack $stack deployed"

# replicas_running SERVICE N TIMEOUT_S: until N tasks of the service run and are healthy.
replicas_running() {
  local svc="${stack}_$1" n="$2" timeout="$3" start=$SECONDS got
  while :; do
    got=0
    for c in $(docker ps -q --filter "label=com.docker.swarm.service.name=$svc"); do
      [ "$(docker inspect -f '{{if .State.Health}}{{.State.Health.Status}}{{else}}none{{end}}' "$c")" = healthy ] && got=$((got + 1))
    done
    [ "$got" -ge "$n" ] && return 0
    # A task that keeps failing will not become healthy: stop waiting after three.
    if [ "$(docker service ps --format '{{.CurrentState}}' "$svc" | grep -cE '^(Failed|Rejected)')" -ge 3 ]; then
      die "$svc: tasks keep failing: $(docker service ps --no-trunc --format '{{.CurrentState}} {{.Error}}' "$svc" | head -3)"
    fi
    [ $((SECONDS - start)) -lt "$timeout" ] \
      || die "$svc: $got of $n tasks healthy after ${timeout}s: $(docker service ps --no-trunc --format '{{.CurrentState}} {{.Error}}' "$svc" | head -5)"
    sleep 2
  done
}
replicas_running coordinator 1 180
replicas_running learner 1 180
replicas_running actor 2 180
pass "coordinator, learner and 2 actors healthy"

port="$(docker service inspect -f '{{range .Endpoint.Ports}}{{if eq .TargetPort 50051}}{{.PublishedPort}}{{end}}{{end}}' "${stack}_coordinator")"
[ -n "$port" ] || die "the coordinator service publishes no port for 50051"
addr="127.0.0.1:$port"
wait_api "$addr" 60
pass "grpcurl list on the published port (host mode) at $addr"

job="$(submit_job "$addr" "$JOB_FILE")"
t_job=$SECONDS scaled=0
while :; do
  read -r status _ unit _ _ steps _ _ < <(job_state "$addr" "$job") || die "GetJob $job failed"
  case "$status" in
    succeeded) break ;;
    failed|cancelled) die "job $job ended $status: $(rpc "$addr" GetJob "{\"job_id\":\"$job\"}" | json_get error)" ;;
  esac
  [ $((SECONDS - t_job)) -lt "$JOB_TIMEOUT" ] || die "job $job not finished after ${JOB_TIMEOUT}s ($status $unit)"
  if [ "$scaled" = 0 ] && [ "$status" = running ] && [ "$steps" -gt 0 ]; then
    docker service scale --detach "${stack}_actor=3" >/dev/null || die "docker service scale failed"
    replicas_running actor 3 120
    pass "actors scaled to 3 while the job runs (at $steps env steps)"
    scaled=1
  fi
  sleep 2
done
[ "$scaled" = 1 ] || die "the job ended before the actors could be scaled: make it longer"
read -r rows_t1 rows_f2 rows_t2 < <(expected_rows "$JOB_FILE")
digest="$(results_digest "$addr" "$job" "$rows_t1" "$rows_f2" "$rows_t2")"
pass "job $job succeeded in $((SECONDS - t_job))s, digest $digest"
if [ "$JOB_FILE" = "$deploy_dir/tiny-job.json" ]; then
  [ "$digest" = "$TINY_DIGEST" ] \
    || die "result digest $digest under the stack differs from the recorded $TINY_DIGEST of tiny-job.json"
  pass "result digest = the recorded one of tiny-job.json"
fi

cleanup_stack
[ -z "$(stack_containers)" ] || die "containers of $stack left after stack rm"
[ -z "$(docker volume ls -q --filter "label=com.docker.stack.namespace=$stack")" ] || die "volumes of $stack left"
pass "stack removed, no container or volume left"
echo "swarm-test: wall time $((SECONDS - started))s; digest $digest"
echo "swarm-test: $passed passed, 0 failed"
